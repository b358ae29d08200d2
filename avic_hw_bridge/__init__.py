"""Hardware side of avic: the F/T sensor and drive protocols, the bridge's supervision and the
emulated devices (pure modules; ROS nodes in nodes/)."""
