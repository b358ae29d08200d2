"""The bringup level: what composes nodes of several packages (control_chain)."""
