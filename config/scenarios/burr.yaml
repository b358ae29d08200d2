# Sec. 4.4: flat surface with a burr (a sharp-edged projection left by drilling or cutting), Fig. 10.
description: "Sec. 4.4 / Fig. 10: wall with a 5 mm burr crossed at 1-2.4 s, k_e 7000 -> 6000 -> 5000 N/m at 4 s and 6 s"
duration_s: 10.0          # sec. 4.4: k_e schedule defined on 0 <= t <= 10 s
control_period_s: 0.001   # 1 ms sampling period xi (eq. 35, eq. 51)

surface:
  # Geometry from Table 1 (the text gives none): the wall x = 0.165 m of rows 1-3 and 9-17,
  # material at x > 0.165 (inward normal +x, tangent t = (-n_y, n_x) = (0, 1), so s = y - 0.17).
  # The paper shows the burr's spikes at 1-3 s like the crack's, so it spans the crack's
  # interval: y = 0.12 to 0.05 m, s in [-0.12, -0.05] m, crossed from t = 1 s to 2.4 s.
  profile: burr
  origin_m: [0.165, 0.17]
  normal: [1.0, 0.0]
  s_start_m: -0.12
  s_end_m: -0.05
  height_m: 0.005         # assumption: the paper gives no height; offset -height: the bump stands out of the material

stiffness:                 # sec. 4.4, K_e(t)
  times_s: [0.0, 4.0, 6.0]
  k_e_N_m: [7000.0, 6000.0, 5000.0]

trajectory:
  # Same path as the flat and crack cases (Table 1: y = 17.0 to -32.3 cm in 10 s).
  start_m: [0.165, 0.17]
  velocity_m_s: [0.0, -0.05]
  q_seed_rad: [-0.85, 2.16, 0.39]   # Table 1 row 1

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
  k_e_nominal: 7000.0       # eq. 26's x_r = x_e + f_d / k_e with the initial k_e (assumption: paper silent)

avic:
  M: [1.0, 1.0]             # sec. 4.4: M kept constant at diag[1; 1]
  B: [290.0, 280.0]         # sec. 4.4: initial B = diag[290; 280]
  K_free: [40.0, 40.0]      # free-space stiffness of eq. 32 (assumption: the classical K's 40 on both axes)
  gamma: [0.05, 0.05]       # not in the paper: ~1/4 of the loop's linear limit (0.189, avic stability burr)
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
