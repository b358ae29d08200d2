"""Run recordings in MCAP (ROS 2 profile), written by the batch simulator and the ROS recorder.

A recording holds the topics of docs/topics.md (the contract: avic_ros.topics) exactly as
the ROS graph carries them: schema encoding `ros2msg` (the concatenated .msg text rosbag2
stores), message encoding `cdr`, channel metadata `offered_qos_profiles` (rosbag2's YAML), and
one metadata record `avic_run` (scenario, node parameters, package version, git commit, start
time) from which the run's metrics and figures are rebuilt. No rclpy import: the batch
simulator encodes with mcap_ros2.

This package holds no names: import each from the module that defines it.

- `schemas`: message definitions (`message_definition`, ros2msg), `qos_yaml`, `cdr_encoder`,
  `cdr_decoder`
- `metadata`: the run metadata records (`run_metadata`, `parse_run_metadata`,
  `scenario_from_metadata`), `package_version`, the git commit
- `writer`: `McapRunWriter`, crash-safe to ~100 ms of data, and its unbuffered file
- `piped`: `PipedRunWriter`, a run's file written by a process of its own, fed over a pipe
- `feed`: `MessageFeed`, messages queued on the publisher's thread, written on one of its own
- `cdr_layout`: fixed-layout CDR, numpy encode/decode of whole columns (`Layout`)
- `batch`: a batch RunLog to MCAP (`write_run_mcap`), `stamps_ns`
- `reader`: file checks (`check_mcap_file`, `is_complete`), CRC-checked records,
  `iter_raw_messages`, `iter_messages`, `read_metadata`, `CorruptChunk`, `CorruptChunkError`,
  `TruncatedRecordingWarning`
- `recover`: `recover`, a truncated or damaged file rewritten complete
- `scan`: `FastScan`, the fast binary scanner of topics into numpy columns
- `steps`: the steps of a run, on sim time or the wall clock (free-run hardware), where a
  failed run ended, which of them each topic lacks, and the stray messages, stamped for no step
  (`wall_clock_stamps`, `steps_of_run`, `run_steps`, `failed_end`, `steps_missing`,
  `cycles_skipped`, `step_messages`, `stray_note`)
- `series`: analysis of a recorded run (`series_from_mcap`, `run_log_from_mcap`,
  `recording_status`, `expected_end_s`)

Imports run down this list: no module imports one listed after it.
"""
