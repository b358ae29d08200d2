#!/usr/bin/env bash
# Run the hardware graph: servo_bridge in place of plant_sim, ft_sensor_driver on its Net F/T
# backend, impedance_controller, ik_resolver and recorder, each as its own process; record it to
# MCAP (DIR/run.mcap; --out DIR, default runs/hw-SCENARIO-CONTROLLER-IK-TIME) and print its metrics
# (`avic analyze`, the same code as `avic sim` and run_sim.sh; --json: as JSON on stdout; a real-time
# factor only in lockstep, a free-run goes at the wall clock's pace), then servo_bridge's summary on
# stderr, a failed run's too: the bus, state, cycles, skipped cycles (free-run: deadlines missed),
# missed feedback, watchdog trips, each latched fault (a drive's with its EMCY text) and what to check;
# a warning line when more than 1 % of the cycles were skipped.
#   scripts/run_hw.sh [SCENARIO] [--controller avic|classical] [--ik dls|dls-sa] [--duration S]
#                     [--rate HZ] [--set KEY=VALUE]... [--composed] [--live] [--out DIR] [--json] [--emulate] [--profile epos4|myrio]
#                     [--timing free-run|lockstep] [--interface IF --channel CH]
#                     [--netft-host IP] [--calibration FILE] [--params-file EXTRA.yaml] [--inject KIND@S[:joint=J,...]]...
# Defaults: scenario flat, --controller avic, --ik dls, --duration the scenario's duration_s, --profile epos4.
# Real drives (no --emulate): --interface/--channel name the CAN adapter (default socketcan can0, whose
# bit rate is the link's; e.g. pcan PCAN_USBBUS1), --netft-host the sensor (default 192.168.1.1);
# timing free-run (wall clock). In free-run servo_bridge says first, then takes, SCHED_FIFO 50 for its
# cycle (fifo_priority in config/servo_bridge.yaml) and a memory lock (lock_memory); turn either off
# in a --params-file (servo_bridge: ros__parameters: fifo_priority: 0, lock_memory: false).
# --emulate also starts drive_emulator: emulated drives on an avic_udp bus (avic_hw_bridge.udp_can:
# python-can's udp_multicast transport, compact frames, no own echoes; --interface udp_multicast
# for python-can's own) in the interface-local ff11:: scope (never leaves the host) and an emulated ATI Net F/T on 127.0.0.1;
# timing lockstep by default (sim time, /clock from servo_bridge); --inject (repeatable, checked first:
# drive_emulator --check-inject) is passed to it (a fault S s after the first SYNC, e.g. heartbeat_loss@3:joint=1). AVIC_EMULATOR_FIFO=N
# runs the emulator's threads at SCHED_FIFO N (default: 40 in free-run, below servo_bridge's cycle at
# 50, as real drives answer on processors of their own; 0 in lockstep; docs/hardware.md).
# Stops every process it started (by PID) at the end or on Ctrl-C (as run_sim.sh: SIGTERM, SIGKILL after
# AVIC_STOP_GRACE_S, exit 130, 143 on SIGTERM); a --params-file that cannot be read is refused first. A node that fails (e.g. servo_bridge
# on a latched drive or F/T fault) ends the run at once, exit 1, naming it and its cause. Node parameters:
# config/<exe>.yaml, then DIR/params.yaml (written here), then --calibration FILE (servo_bridge's
# offsets_rad and directions, as `avic hw calibrate` measures and writes them; checked as --params-file
# is), then --params-file. --rate and --set
# change the scenario as `avic sim --rate/--set` do (every node and the emulator get them).
# --composed: ft_sensor_driver, impedance_controller, ik_resolver, servo_bridge and the recorder in one
# process (control_chain, in-process delivery; the recorder encodes the chain's messages after each
# command and a process of its own writes the file, open before the first SYNC); drive_emulator in its own. AVIC_RECORDER_PROCESS=1 (for
# bench/bench_rates.py --recorder process): the recorder in a process of its own, fed over DDS, as
# without --composed.
# servo_bridge and ft_sensor_driver are managed nodes started unconfigured (autostart false): the
# script steps them configure -> activate through their lifecycle services (graph.sh avic_lifecycle_up).
# --live: live_view too, the run live in Foxglove on ws://127.0.0.1:8765 (another address: host in
# --params-file; AVIC_LIVE_PORT another port, 0 a free one).
# Exit codes: 0 a complete run with the drives RUNNING at its end; 1 a failed run or drives not
# RUNNING at the end; 2 bad input (nothing started); 3 the recording does not hold the whole run
# (avic analyze); 130 Ctrl-C, 143 SIGTERM.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$here/bootstrap.sh"
source "$here/graph.sh"

scenario=flat controller=avic ik=dls duration="" out="" json=0 emulate=0 profile=epos4 timing=""
interface="" channel="" netft_host="" extra_params="" calibration="" inject=() rate="" sets=() composed=0 live=0
while [ $# -gt 0 ]; do
  case "$1" in --controller|--ik|--duration|--out|--profile|--timing|--interface|--channel|--netft-host|--inject|--params-file|--calibration|--rate|--set) avic_needs_value "$1" $# ;; esac
  case "$1" in
    --rate) rate="$2"; shift 2 ;;
    --set) sets+=("$2"); shift 2 ;;
    --controller) controller="$2"; shift 2 ;;
    --ik) ik="$2"; shift 2 ;;
    --duration) duration="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --json) json=1; shift ;;
    --emulate) emulate=1; shift ;;
    --profile) profile="$2"; shift 2 ;;
    --timing) timing="$2"; shift 2 ;;
    --interface) interface="$2"; shift 2 ;;
    --channel) channel="$2"; shift 2 ;;
    --netft-host) netft_host="$2"; shift 2 ;;
    --inject) inject+=(--inject "$2"); shift 2 ;;
    --params-file) extra_params="$(avic_readable_file --params-file "$2")" || exit 2; shift 2 ;;
    --calibration) calibration="$(avic_readable_file --calibration "$2")" || exit 2; shift 2 ;;
    --composed) composed=1; shift ;;
    --live) live=1; shift ;;
    -h|--help) sed -n '2,/^set -euo/{/^#/p}' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "run_hw.sh: unknown option $1" >&2; exit 2 ;;
    *) scenario="$1"; shift ;;
  esac
done
case "$controller" in avic|classical) ;; *) echo "run_hw.sh: --controller avic|classical" >&2; exit 2 ;; esac
case "$ik" in dls|dls-sa) ;; *) echo "run_hw.sh: --ik dls|dls-sa" >&2; exit 2 ;; esac
duration="$(avic_duration "$scenario" "$duration" "$rate" ${sets[@]+"${sets[@]}"})" || exit 2
set_list="$(avic_set_list ${sets[@]+"${sets[@]}"})" || exit 2
rate="$(printf '%.9f' "${rate:-0}")"   # a ROS double: 500 would be an integer
case "$profile" in epos4|myrio) ;; *) echo "run_hw.sh: --profile epos4|myrio" >&2; exit 2 ;; esac
[ -n "$timing" ] || { [ "$emulate" = 1 ] && timing=lockstep || timing=free-run; }
case "$timing" in free-run|lockstep) ;; *) echo "run_hw.sh: --timing free-run|lockstep" >&2; exit 2 ;; esac
if [ "${#inject[@]}" -gt 0 ] && [ "$emulate" = 0 ]; then
  echo "run_hw.sh: --inject needs emulated drives (--emulate)" >&2; exit 2
fi
if [ "$timing" = lockstep ] && [ "$emulate" = 0 ]; then
  echo "run_hw.sh: lockstep needs emulated drives (--emulate); real drives run free-run" >&2; exit 2
fi
emulator_sets=(); for item in ${sets[@]+"${sets[@]}"}; do emulator_sets+=(--set "$item"); done
if [ "${#inject[@]}" -gt 0 ]; then   # each fault checked against this run before anything starts
  "$AVIC_VENV/bin/python" -P -m avic_hw_bridge.nodes.drive_emulator --check-inject --scenario "$scenario" --rate "$rate" \
    --profile "$profile" --run-duration "${duration:-0}" ${emulator_sets[@]+"${emulator_sets[@]}"} "${inject[@]}" || exit 2
fi

export AVIC_RUN_DIR="${out:-$AVIC_ROOT/runs/hw-$scenario-$controller-$ik-$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$AVIC_RUN_DIR"
AVIC_RUN_DIR="$(cd "$AVIC_RUN_DIR" && pwd)"
avic_ros_environment --new || exit 2
deadline="$(avic_deadline "$scenario" "$duration")" || exit 2
avic_traps

# Free ports of this run: the emulated bus (one per domain id) and the emulated sensor.
can_port=$((44000 + ROS_DOMAIN_ID))
netft_port=49152
if [ "$emulate" = 1 ]; then
  interface="${interface:-avic_udp}"
  channel="${channel:-ff11:7079:7468:6f6e:6465:6d6f:6d63:6173}"
  netft_host=127.0.0.1
  netft_port="$("$AVIC_VENV/bin/python" -c 'import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
fi
sim_time=false; [ "$timing" = lockstep ] && sim_time=true
inside=$composed; [ "${AVIC_RECORDER_PROCESS:-0}" = 1 ] && inside=0   # the recorder in control_chain
# The recorder is ready once every recorded topic has its publisher: no /ft_sensor/raw on this
# graph (the driver reads the sensor itself), and /clock only in lockstep.
require='"/joint_states", "/wrench", "/commanded_pose", "/impedance_controller/desired_wrench", '\
'"/impedance_controller/force_error", "/impedance_controller/psi", "/impedance_controller/mode", '\
'"/joint_command", "/ik_resolver/manipulability"'
[ "$timing" = lockstep ] && require="\"/clock\", $require"
# Lockstep: servo_bridge holds step 0 until the recorder has received every topic (no step lost);
# free-run: it waits for the recorder's matches before the first SYNC (a first few may be lost, counted).
ready_on=matched; [ "$timing" = lockstep ] && ready_on=received
# Emulation runs six Python processes that can stall each other for 100s of ms on 2 cores: a
# longer heartbeat time-out there; real drives keep the node's 0.25 s.
heartbeat_timeout=0.25; [ "$emulate" = 1 ] && heartbeat_timeout=1.0
watchdog=0.05; [ "$timing" = lockstep ] && watchdog=5.0   # the emulated myRIO's setpoint watchdog (wall s)
# A Net F/T record's age on the wall clock means nothing in lockstep, which runs slower than real time
# (the emulator sends step k's record before the drives answer SYNC k): under load a step's /joint_states
# reached the driver over the 10 ms default after its record, so the step went unanswered.
sample_age=0.01; [ "$timing" = lockstep ] && sample_age=1.0

params="$AVIC_RUN_DIR/params.yaml"
cat > "$params" <<EOF
/**:
  ros__parameters:
    scenario: "$scenario"
    rate_hz: $rate
    set: $set_list
    use_sim_time: $sim_time
    stop_after_s: ${duration:-0.0}
servo_bridge:
  ros__parameters:
    interface: "${interface:-socketcan}"
    channel: "${channel:-can0}"
    udp_port: $can_port
    profile: "$profile"
    timing: "$timing"
    expected_subscribers: 3
    wait_ready: [$([ "$inside" = 1 ] && echo '""' || echo '"/recorder/ready"')]
    heartbeat_timeout_s: $heartbeat_timeout
    autostart: false
ft_sensor_driver:
  ros__parameters:
    autostart: false
    backend: netft
    max_sample_age_s: $sample_age
    netft_host: "${netft_host:-192.168.1.1}"
    netft_port: $netft_port
impedance_controller:
  ros__parameters:
    controller: "$controller"
ik_resolver:
  ros__parameters:
    ik: "$ik"
recorder:
  ros__parameters:
    output: "$AVIC_RUN_DIR/run.mcap"
    controller: "$controller"
    ik: "$ik"
    require: [$require]
    ready_on: $ready_on
    lockstep_queue: $([ "$timing" = lockstep ] && echo 500 || echo 0)
    fifo_priority: $([ "$timing" = free-run ] && echo 39 || echo 0)
EOF
ros_args=(--params-file "$params")
[ -n "$calibration" ] && ros_args+=(--params-file "$calibration")
[ -n "$extra_params" ] && ros_args+=(--params-file "$extra_params")

echo "run_hw.sh: $scenario, controller $controller, ik $ik, $profile drives on ${interface:-socketcan}:${channel:-can0}," \
     "$timing$([ "$emulate" = 1 ] && echo ', emulated') -> $AVIC_RUN_DIR" >&2
[ -z "$calibration" ] || echo "run_hw.sh: servo_bridge calibration (offsets_rad, directions): $calibration" >&2
if [ "$emulate" = 1 ]; then
  default_fifo=0; [ "$timing" = free-run ] && default_fifo=40
  emulator_fifo="${AVIC_EMULATOR_FIFO:-$default_fifo}"   # SCHED_FIFO for the emulated drives (drive_emulator --fifo-priority)
  avic_spawn drive_emulator --scenario "$scenario" --rate "$rate" --profile "$profile" --timing "$timing" --interface "$interface" \
    --channel "$channel" --port "$can_port" --netft-port "$netft_port" --watchdog-s "$watchdog" --fifo-priority "$emulator_fifo" \
    --run-duration "${duration:-0}" \
    ${emulator_sets[@]+"${emulator_sets[@]}"} ${inject[@]+"${inject[@]}"}
  for i in $(seq 400); do
    grep -q '^READY' "$AVIC_RUN_DIR/drive_emulator.log" 2>/dev/null && break
    [ $((i % 80)) != 0 ] || echo "run_hw.sh: waiting for drive_emulator's READY ($((i / 20)) s of 20)" >&2
    sleep 0.05
  done
  grep -q '^READY' "$AVIC_RUN_DIR/drive_emulator.log" || { echo "run_hw.sh: drive_emulator did not start" >&2;
    tail -n 20 "$AVIC_RUN_DIR/drive_emulator.log" >&2; exit 1; }
  echo "drive_emulator: ready: $(sed -n 's/^READY drive_emulator //p' "$AVIC_RUN_DIR/drive_emulator.log" | head -n 1)" >&2
  AVIC_READY[${AVIC_PIDS[0]}]=1   # for graph.sh's heartbeat: up, not starting
fi
nodes=$((5 + live))   # composed: the chain holds all but live_view
procs=$([ "$composed" = 1 ] && echo "$((nodes - 3 - inside))" || echo "$nodes")
echo "run_hw.sh: starting $nodes nodes in $procs process$([ "$procs" = 1 ] || echo es);" \
     "each says when it is ready, then the run its progress once a second" >&2
[ "$inside" = 1 ] || avic_observer "$timing" recorder "${ros_args[@]}"
[ "$live" = 0 ] || avic_observer "$timing" live_view "${ros_args[@]}" -p "port:=${AVIC_LIVE_PORT:-8765}"
avic_node "$composed" ft_sensor_driver "${ros_args[@]}"
avic_node "$composed" impedance_controller "${ros_args[@]}"
avic_node "$composed" ik_resolver "${ros_args[@]}"
avic_node "$composed" servo_bridge "${ros_args[@]}"
[ "$inside" = 0 ] || avic_compose recorder "${ros_args[@]}"
[ "$composed" = 0 ] || avic_spawn control_chain "${AVIC_CHAIN[@]}"
bridge_pid="${AVIC_PIDS[-1]}"

status=0
skip=("$bridge_pid"); [ "$emulate" = 1 ] && skip+=("${AVIC_PIDS[0]}")   # the emulator runs until stopped
if avic_lifecycle_up ft_sensor_driver servo_bridge && avic_wait_owner "$bridge_pid" "$deadline"; then
  avic_wait_rest 15 "${skip[@]}" || status=1
else
  status=1     # e.g. a latched drive fault: servo_bridge quick-stopped the drives and exited 1
fi
avic_stop_all
bridge_log="$AVIC_RUN_DIR/${AVIC_EXE[$bridge_pid]}.log"   # servo_bridge.log, or control_chain.log
# servo_bridge's summary for people, failed run or not: the "end: " lines of its last summary
# (ServoBridge.log_summary, from its "end: bus" line), a warning on a line of its own
bridge_summary() {
  local summary
  summary="$(awk '/\[servo_bridge\]: end: bus /{n = 0} /\[servo_bridge\]: end: /{sub(/^.*\[servo_bridge\]: end: /, ""); l[n++] = $0}
    END{for (i = 0; i < n; i++) print (l[i] ~ /^warning: / ? "run_hw.sh: " : "  ") l[i]}' "$bridge_log" 2>/dev/null || true)"
  [ -z "$summary" ] || { echo "run_hw.sh: servo_bridge at the end of the run:"; printf '%s\n' "$summary"; } >&2
}
if [ "$status" != 0 ]; then
  bridge_summary
  echo "run_hw.sh: the run failed: $AVIC_FAILURE; logs in $AVIC_RUN_DIR" >&2
  exit 1
fi
done_line="$(grep -h "\[servo_bridge\]: done: " "$bridge_log" | tail -n 1 | sed 's/^.*done: //')"
analyzed=0   # its exit code is the script's (3: the recording is not the whole run)
echo "run_hw.sh: analysing the recording (avic analyze)" >&2
if [ "$json" = 1 ]; then
  "$AVIC_VENV/bin/avic" analyze "$AVIC_RUN_DIR/run.mcap" --json || analyzed=$?
else
  "$AVIC_VENV/bin/avic" analyze "$AVIC_RUN_DIR/run.mcap" --plot "$AVIC_RUN_DIR" || analyzed=$?
fi
bridge_summary
[ "$analyzed" = 0 ] || exit "$analyzed"
if [[ "$done_line" != *"'state': 'RUNNING'"* ]]; then   # quick-stopped or faulted: a safe end, not a run
  echo "run_hw.sh: the drives did not finish the run in RUNNING (see the state above and $bridge_log)" >&2
  exit 1
fi
