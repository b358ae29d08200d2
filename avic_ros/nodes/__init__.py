"""rclpy nodes of the control loop: thin wrappers over avic_control's pure modules."""
