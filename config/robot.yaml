# Default robot of avic (sec. 4 of the paper): a 3R planar arm driven by maxon DCX 35 L motors
# with 60:1 gearheads, each joint closed by a PID position servo that outputs motor voltage.
# SI units. Every list has one entry per joint.
arm:
  lengths_m: [0.221, 0.156, 0.197]      # L1..L3 (paper)
  masses_kg: [0.25, 0.25, 0.25]         # m1..m3 (paper)
  # com_m and inertia_kg_m2 are optional: thin rods by default (L/2 and m L^2 / 12).
  joint_limits_rad: [[-2.8, 2.8], [-2.8, 2.8], [-2.8, 2.8]]
gravity_m_s2: [0.0, -9.81]              # vertical plane (the paper does not say; docs/conventions.md)
# The tool mounted after the wrist F/T sensor (the paper names none): its weight is in every raw
# F/T sample (avic_control/tool_load.py). com_m is in ft_sensor, x along the last link. The arm's
# dynamics take the tool as part of link 3's mass (assumption); only the sensor sees it apart.
tool:
  mass_kg: 0.0
  com_m: [0.0, 0.0]
# Joint-side friction of motor + gearhead (the paper gives none). A DCX 35 L draws a no-load
# current of the order of 0.1 A, i.e. ~3 mN m at the rotor, ~0.1 N m through a 60:1, 70 %
# gearhead; split here into a Coulomb part and a viscous part of the same order at 5 rad/s.
# Both are small next to gravity (~2 N m at joint 1) and to the back-EMF damping
# (N^2 eta k_t k_b / R ~ 9 N m s/rad), so they perturb but do not dominate the servo.
friction:
  viscous_Nms_rad: [0.01, 0.01, 0.01]
  coulomb_Nm: [0.05, 0.05, 0.05]
  coulomb_velocity_rad_s: 1.0e-3        # width of the smooth tanh Coulomb step
# maxon DCX 35 L GB KL 24 V: catalogue nominal values, to be checked against the datasheet of
# the actual motor (the paper names the motor and the 60:1 ratio, nothing else).
motor:
  resistance_ohm: 0.317
  inductance_h: 1.27e-4
  torque_constant_nm_a: 0.0340
  speed_constant_rpm_v: 281.0
  rotor_inertia_kg_m2: 7.96e-6          # 79.6 g cm^2
  gear_ratio: 60.0                      # paper
  gear_efficiency: 0.70                 # assumption: three-stage planetary
  voltage_limit_v: 24.0                 # supply
# Written by `avic tune-pid` (avic_sim.pid_tuning.tune_pid): SLSQP on the real plant from rest
# at the ends of the task (Table 1 rows 1 and 17). Cost: ITAE of the joint errors on a 0.02 rad
# quintic move in 0.1 s, a 0.002 rad step and a 10 N tool load. Constraints: overshoot <= 2 %,
# peak voltage <= 0.8 V_max, load deflection left after 0.15 s <= 50 %. Result: ITAE 0.00835
# s^2; overshoot move 1.8/1.8/1.8 %, step 2.0/1.8/1.9 %; step rise time (10-90 %) 4/4/4 ms; peak
# voltage 14.3 V; load deflection left 43.3/43.2/39.7 %.
# kp V/rad, ki V/(rad s), kd V s/rad; derivative_filter_s: time constant of the derivative's
# filter (s); anti_windup: back-calculation gain (1/s). Both fixed, not tuned.
servo:
  kp: [611.116, 593.668, 626.942]
  ki: [4925.59, 4358.82, 4782.97]
  kd: [6.76418, 4.07322, 2.34834]
  derivative_filter_s: 0.001
  anti_windup: 100
physics:
  substeps: 10                          # physics step = control period / substeps = 0.1 ms
