"""The simulated robot: arm dynamics (eq. 12-13), DC motors, PID joint servos, contact and the
wrist F/T sensor; robot.Plant puts them together."""
