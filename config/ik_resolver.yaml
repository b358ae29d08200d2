# ik_resolver: DLS inverse kinematics (eq. 6-7) with optional null-space singularity avoidance (eq. 11).
ik_resolver:
  ros__parameters:
    use_sim_time: true
    scenario: flat             # the ik section gives kappa_m, lambda_max_m, k1
    stop_after_s: 0.0
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    ik: dls                    # dls | dls-sa
    k1: -1.0                   # < 0: the scenario's
    max_age_s: 0.05            # hold when the newest joint state is older than this
