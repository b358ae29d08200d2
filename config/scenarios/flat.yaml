# Sec. 4.1: force tracking on a flat surface (X_e' = X_e'' = 0 along the normal), the case the
# paper runs with both the classical PBIC (Fig. 6) and AVIC (Fig. 7). SI units throughout.
description: "Sec. 4.1 / Fig. 6-7: flat wall, k_e 10000 -> 8000 -> 6000 N/m at 3.5 s and 7 s"
duration_s: 10.0          # sec. 4.1: k_e schedule defined on 0 <= t <= 10 s
control_period_s: 0.001   # 1 ms: the sampling period xi of eq. 35 and of eq. 51's gamma bound (0.001 x 260)

surface:
  # Geometry from Table 1 (the paper gives none in the text): rows 1-3 and 9-17 sit at
  # x = 16.5 cm, so the wall is x = 0.165 m with the material at x > 0.165 (inward normal +x).
  profile: flat
  origin_m: [0.165, 0.17]  # Table 1 row 1: (16.5, 17.0) cm, where the run starts
  normal: [1.0, 0.0]       # inward: into the material; tangent t = (-n_y, n_x) = (0, 1)

stiffness:                 # sec. 4.1, K_e(t)
  times_s: [0.0, 3.5, 7.0]
  k_e_N_m: [10000.0, 8000.0, 6000.0]

trajectory:
  # Table 1 runs from y = 17.0 to -32.3 cm in the 10 s: about -0.05 m/s along the wall.
  start_m: [0.165, 0.17]
  velocity_m_s: [0.0, -0.05]
  q_seed_rad: [-0.85, 2.16, 0.39]   # Table 1 row 1 (fk gives (0.161, 0.180) m with sec. 4's link lengths)

force:
  # The paper gives no f_d; 20 N is a polishing-scale contact force (assumption). Torque
  # check, J^T f_d plus gravity at Table 1's poses: up to ~7 N m at joint 2, ~0.16 N m at the
  # motor through the 60:1 gear at motor.py's 70 % efficiency. That is far below the stall
  # torque (~2.6 N m at 24 V) but above a DC-X 35 L's continuous rating (of the order of
  # 0.1 N m; check the datasheet): fine for 10 s runs, not for continuous duty.
  desired_N: 20.0
  contact_threshold_N: 1.0  # |f_e| above which AVIC uses its contact law (K = 0, eq. 33-34); 5 % of f_d, 50x the sensor noise

classical:                  # sec. 4.1: M = diag[1; 1], B = diag[200; 200], K = diag[40; 0]
  M: [1.0, 1.0]
  B: [200.0, 200.0]
  K: [40.0, 0.0]
  k_e_nominal: 10000.0      # eq. 26's x_r = x_e + f_d / k_e with the initial k_e (assumption: paper silent)

avic:
  M: [1.0, 1.0]             # sec. 4.1: constant M = diag[1; 1]
  B: [260.0, 260.0]         # sec. 4.1: initial B = diag[260; 260]
  K_free: [40.0, 40.0]      # free-space stiffness of eq. 32 (assumption: the classical K's 40 on both axes)
  gamma: [0.05, 0.05]       # not in the paper: ~1/4 of the loop's linear limit (0.187, avic stability flat); rings after a k_e step above ~0.12
  delta_x_e_m: 0.002        # eq. 31 over-estimate of the surface position, > 0 (assumption: 2 mm)

ik:                         # eq. 6-7 and 11 (values not given in the paper: assumptions)
  kappa_m: 0.05             # singular region size on sigma_min of J (m)
  lambda_max_m: 0.03        # maximum damping factor (m)
  k1: 0.5                   # eq. 11 null-space gain, 0 <= k1 <= 1
  mu: 0.0                   # eq. 8 gradient-projection gain (unused: eq. 11's Yoshikawa term is used instead)

sensor:
  noise_std_N: 0.02         # force-channel noise, of the order of a small 6-axis strain-gauge sensor (assumption)
  bias: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # [Fx, Fy, Fz, Tx, Ty, Tz]; tared sensor
  seed: 1                   # noise seed: batch and ROS runs of this scenario see the same noise
  rated_force_N: 660.0      # rated range assumption (ATI Mini45-class): well above the 20 N f_d and the paper's 62 N overshoot
  cutoff_hz: 200.0          # Butterworth low-pass: well above the impedance bandwidth (~1-10 Hz), below Nyquist (500 Hz)
  gravity_compensation: true  # remove the expected weight of robot.tool from each sample (avic_control/tool_load.py)
