"""The model and the controller: arm kinematics, the simulated plant, the control laws, the IK,
the scenario and one closed loop; the node kit (ros/) and the control nodes (nodes/). The bottom
layer (docs/architecture.md): no ROS import outside ros/ and nodes/."""
