"""The node kit every avic node uses and the graph's contract: the topics, the ROS environment,
the runtime (parameters, spin, stop), the AvicNode base, lockstep, composition and in-process
delivery, message conversions, managed nodes; and the control loop's two nodes (nodes/).
Above avic_control, below avic_sim and avic_hw_bridge (docs/architecture.md)."""
