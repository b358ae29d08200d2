"""The paper's model and controller and the simulated plant: arm kinematics, the control laws,
the IK, the scenario and one closed loop. The bottom layer (docs/architecture.md): numbers
only, no ROS import."""
