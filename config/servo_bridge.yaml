# servo_bridge: /joint_command -> joint drives over CAN -> /joint_states (replaces plant_sim).
# Defaults for real drives: EPOS4 (CiA 402 CSP) on SocketCAN can0, free-run on the wall clock.
# scripts/run_hw.sh adds a per-run params file (interface, channel, timing, ...) on top of this.
servo_bridge:
  ros__parameters:
    use_sim_time: false        # free-run: stamps are the wall clock at each SYNC
    scenario: flat             # robot (gear ratio, limits) and control period
    stop_after_s: 0.0          # 0: the scenario's duration; < 0: until stopped
    rate_hz: 0.0               # Hz; 0: the scenario's control_period_s
    set: [""]                  # scenario overrides KEY=VALUE, as avic sim --set
    interface: socketcan       # python-can interface: socketcan, pcan, kvaser, slcan, virtual, udp_multicast, avic_udp
    channel: can0
    bitrate: 1000000           # bit/s of an interface opened with one (pcan, kvaser, slcan); socketcan: the link's (ip link)
    profile: epos4             # epos4 (CiA 402 CSP) or myrio (docs/myrio_can_protocol.md)
    node_ids: [1, 2, 3]        # epos4: CANopen node id per joint
    counts_per_rev: 4096       # encoder increments per motor revolution (4 x 1024 lines)
    gear_ratio: 60.0           # motor turns per joint turn (Maxon GP 32 C, 60:1)
    velocity_unit: rpm         # epos4 0x606C unit
    rated_torque_mNm: 93.4     # DC-X 35 L rated torque (0x6076)
    qd_max_rad_s: 3.0          # joint speed limit (commands rate-limited)
    command_timeout_s: 0.05    # watchdog: quick stop after 50 ms without /joint_command
    heartbeat_ms: 50
    heartbeat_timeout_s: 0.25  # a silent drive quick-stops the others
    end_on_fault: true         # a latched fault ends the run (exit 1); false: latched until ~/reset
    following_error_rad: 0.1
    timing: free-run           # lockstep only with emulated drives (scripts/run_hw.sh --emulate)
    fifo_priority: 50          # free-run: SCHED_FIFO for the executor thread the cycle runs on (0: not); docs/hardware.md "8. The first real run"
    lock_memory: true          # free-run: lock the process's memory (mlockall) before the first cycle (false: not)
    cpu_latency_us: 0          # free-run: idle CPUs poll while the cycles run (/dev/cpu_dma_latency; -1: not); docs/hardware.md "8. The first real run"
    resend_timeout_s: 0.2      # lockstep: resend the current step after this wall time
    max_resends: 25            # lockstep: a step unanswered after this many resends (5 s) fails the run
    expected_subscribers: 2    # /joint_states subscribers before the first SYNC
    wait_ready: ["/recorder/ready"]  # the recorder has matched every publisher ([""]: no recorder)
