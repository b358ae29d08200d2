# recorder: every topic of the graph into one MCAP file per run.
recorder:
  ros__parameters:
    use_sim_time: true
    scenario: flat
    stop_after_s: 0.0
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    output: ""                 # empty: runs/<UTC time>/run.mcap
    markers_hz: 50.0           # /markers (the arm for Foxglove's 3D panel) at this rate of the steps; 0: none
    lockstep_queue: 0          # composed in a lockstep run: the chain waits while this many messages wait for the file (run_sim.sh and run_hw.sh set 500)
    fifo_priority: 0           # composed in free-run: SCHED_FIFO for the recording thread, below every real-time thread (run_hw.sh free-run: 39)
