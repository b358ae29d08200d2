# Sec. 4.2: force tracking on a slope, x and y both varying (X_e' != 0, X_e'' = 0), Fig. 8.
description: "Sec. 4.2 / Fig. 8: slope x = y = 0.15 + 0.0075 t m, k_e 8000 -> 7000 -> 6000 N/m at 3.5 s and 7 s"
duration_s: 10.0          # sec. 4.2: k_e schedule defined on 0 <= t <= 10 s
control_period_s: 0.001   # 1 ms sampling period xi (eq. 35, eq. 51)

surface:
  # The paper's profile x = y = 15 + 0.75 t cm is the line x = y; the contact point moves
  # along it from (0.15, 0.15) m. A slope is flat geometry with a normal that is not an axis.
  profile: slope
  origin_m: [0.15, 0.15]
  # Inward normal (1, -1)/sqrt(2), normalised on load: the material lies on the x > y side.
  # Assumption: Fig. 8 does not show which side the material is on. Tangent t = (-n_y, n_x)
  # = (1, 1)/sqrt(2), so s grows along the motion.
  normal: [1.0, -1.0]

stiffness:                 # sec. 4.2, K_e(t)
  times_s: [0.0, 3.5, 7.0]
  k_e_N_m: [8000.0, 7000.0, 6000.0]

trajectory:
  start_m: [0.15, 0.15]            # sec. 4.2: x = y = 15 cm at t = 0
  velocity_m_s: [0.0075, 0.0075]   # sec. 4.2: 0.75 cm/s on each axis
  # Elbow configuration of Table 1's branch (q2 > 0), moved onto (0.15, 0.15) by pseudo-inverse
  # steps from Table 1 row 1 and rounded: fk gives (0.1503, 0.1503) m.
  q_seed_rad: [-1.04, 2.23, 0.48]

force:
  # The paper gives no f_d; 20 N is a polishing-scale contact force (assumption). Torque
  # check, J^T f_d plus gravity at Table 1's poses: up to ~7 N m at joint 2, ~0.16 N m at the
  # motor through the 60:1 gear at motor.py's 70 % efficiency. That is far below the stall
  # torque (~2.6 N m at 24 V) but above a DC-X 35 L's continuous rating (of the order of
  # 0.1 N m; check the datasheet): fine for 10 s runs, not for continuous duty.
  desired_N: 20.0
  contact_threshold_N: 1.0  # |f_e| above which AVIC uses its contact law (K = 0, eq. 33-34); 5 % of f_d, 50x the sensor noise

classical:                  # sec. 4.1's PBIC gains (the paper runs PBIC on the flat case only; kept for comparison)
  M: [1.0, 1.0]
  B: [200.0, 200.0]
  K: [40.0, 0.0]
  k_e_nominal: 8000.0       # eq. 26's x_r = x_e + f_d / k_e with the initial k_e (assumption: paper silent)

avic:
  M: [1.0, 1.0]             # sec. 4.2 gives no M: sec. 4.1/4.3/4.4's constant diag[1; 1]
  B: [250.0, 240.0]         # sec. 4.2: initial B = diag[250; 240]
  K_free: [40.0, 40.0]      # free-space stiffness of eq. 32 (assumption: the classical K's 40 on both axes)
  gamma: [0.05, 0.05]       # not in the paper: ~1/4 of the loop's linear limit (0.185, avic stability slope)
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
