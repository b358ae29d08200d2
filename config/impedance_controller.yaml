# impedance_controller: AVIC (eq. 34-35) or classical PBIC (eq. 16-26) outer loop.
# Gains left unset (or desired_force_N 0) come from the scenario file; all can be changed at run time.
impedance_controller:
  ros__parameters:
    use_sim_time: true
    scenario: flat
    stop_after_s: 0.0
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    controller: avic           # avic | classical
    desired_force_N: 0.0       # 0: the scenario's force.desired_N
    # M: [1.0, 1.0]            # kg, per axis (unset: the scenario's)
    # B: [260.0, 260.0]        # N s/m, per axis
    # gamma: [0.05, 0.05]      # AVIC update rate; refused outside the implemented loop's stability region
    # K: [40.0, 40.0]          # classical stiffness / AVIC free-space stiffness, N/m
    max_age_s: 0.05            # hold on older wrench data
    force_limit_N: 300.0       # retract above this force
    retract_m: 0.005
