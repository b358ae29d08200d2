# plant_sim: arm + motors + PID servo + environment + simulated F/T sensor (lockstep owner of /clock).
plant_sim:
  ros__parameters:
    use_sim_time: true
    scenario: flat             # config/scenarios/<name>.yaml or a YAML path
    stop_after_s: 0.0          # 0: the scenario's duration
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    lockstep: true             # false: free-run on the wall clock (deadline misses counted)
    resend_timeout_s: 0.2      # lockstep: resend the current step after this wall time
    max_resends: 25            # lockstep: a step unanswered after this many resends (5 s) fails the run
    # Start once the graph is complete: subscribers per topic, recorder and plant_sim's own included
    # (TOPIC=COUNT; plant_sim watches /wrench and /commanded_pose to name a node that goes silent).
    wait_for: ["/joint_states=3", "/ft_sensor/raw=2", "/wrench=3", "/commanded_pose=3", "/joint_command=2",
               "/impedance_controller/mode=1"]
    wait_ready: ["/recorder/ready"]  # hold at step 0 until the recorder has it on every topic ([""]: none)
    settle_s: 0.1              # then this much wall time for the last endpoint matches (a lost step 0 is resent)
    discovery_timeout_s: 30.0
