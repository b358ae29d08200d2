#!/usr/bin/env bash
# Run the simulated ROS 2 graph on one scenario, record it to MCAP and print its metrics.
#   scripts/run_sim.sh [SCENARIO] [--controller avic|classical] [--ik dls|dls-sa] [--duration S]
#                      [--rate HZ] [--set KEY=VALUE]... [--composed] [--live] [--out DIR] [--json]
# Starts plant_sim, ft_sensor_driver, impedance_controller, ik_resolver and recorder, each as
# its own process, in lockstep simulated time; stops them (by PID) at the end or on Ctrl-C (the
# terminal's, to the whole group, or a SIGINT/SIGTERM to the script): SIGTERM to every node, SIGKILL
# to what is left AVIC_STOP_GRACE_S (15 s) later, a second Ctrl-C ignored meanwhile; exit 130, 143 on SIGTERM.
# The run fails (exit 1) as soon as a node fails, or when plant_sim has not ended by a deadline
# from the duration (graph.sh avic_deadline); the line before the exit names the node that
# failed first. ROS_DOMAIN_ID: the one set in the environment (refused if in use), else a free one.
# The metrics come from the recording, computed by the same code as `avic sim`. --rate and --set
# change the scenario as `avic sim --rate/--set` do (every node gets rate_hz and set). --composed:
# ft_sensor_driver, impedance_controller, ik_resolver, plant_sim and the recorder in one process
# (control_chain, in-process delivery; the recorder encodes the chain's messages after each command, a process of its own writes them). --live: live_view too, the run live in Foxglove on
# ws://127.0.0.1:8765 (config/live_view.yaml; AVIC_LIVE_PORT another port, 0 a free one; README
# "Live view in Foxglove"); the run's step 0 waits until the viewer has matched the graph.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$here/bootstrap.sh"
source "$here/graph.sh"

scenario=flat controller=avic ik=dls duration="" out="" json=0 rate="" sets=() composed=0 live=0
while [ $# -gt 0 ]; do
  case "$1" in --controller|--ik|--duration|--out|--rate|--set) avic_needs_value "$1" $# ;; esac
  case "$1" in
    --rate) rate="$2"; shift 2 ;;
    --set) sets+=("$2"); shift 2 ;;
    --controller) controller="$2"; shift 2 ;;
    --ik) ik="$2"; shift 2 ;;
    --duration) duration="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --json) json=1; shift ;;
    --composed) composed=1; shift ;;
    --live) live=1; shift ;;
    -h|--help) sed -n '2,/^set -euo/{/^#/p}' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    -*) echo "run_sim.sh: unknown option $1" >&2; exit 2 ;;
    *) scenario="$1"; shift ;;
  esac
done
case "$controller" in avic|classical) ;; *) echo "run_sim.sh: --controller avic|classical" >&2; exit 2 ;; esac
case "$ik" in dls|dls-sa) ;; *) echo "run_sim.sh: --ik dls|dls-sa" >&2; exit 2 ;; esac
duration="$(avic_duration "$scenario" "$duration" "$rate" ${sets[@]+"${sets[@]}"})" || exit 2
set_list="$(avic_set_list ${sets[@]+"${sets[@]}"})" || exit 2
rate="$(printf '%.9f' "${rate:-0}")"   # a ROS double: 500 would be an integer

export AVIC_RUN_DIR="${out:-$AVIC_ROOT/runs/sim-$scenario-$controller-$ik-$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$AVIC_RUN_DIR"
AVIC_RUN_DIR="$(cd "$AVIC_RUN_DIR" && pwd)"
avic_ros_environment --new || exit 2
deadline="$(avic_deadline "$scenario" "$duration")" || exit 2
avic_traps

common=(-p "scenario:=$scenario" -p "rate_hz:=$rate" -p "set:=$set_list")
[ -n "$duration" ] && common+=(-p "stop_after_s:=$duration")
echo "run_sim.sh: $scenario, controller $controller, ik $ik -> $AVIC_RUN_DIR" >&2
nodes=$((5 + live))   # composed: the chain holds all but live_view
procs=$([ "$composed" = 1 ] && echo "$((nodes - 4))" || echo "$nodes")
echo "run_sim.sh: starting $nodes nodes in $procs process$([ "$procs" = 1 ] || echo es);" \
     "each says when it is ready, then the run its progress once a second" >&2
recording=("${common[@]}" -p "output:=$AVIC_RUN_DIR/run.mcap" -p "controller:=$controller" -p "ik:=$ik")
[ "$composed" = 1 ] || avic_start recorder "${recording[@]}"
[ "$live" = 0 ] || avic_start live_view "${common[@]}" -p "port:=${AVIC_LIVE_PORT:-8765}"
avic_node "$composed" ft_sensor_driver "${common[@]}"
avic_node "$composed" impedance_controller "${common[@]}" -p "controller:=$controller"
avic_node "$composed" ik_resolver "${common[@]}" -p "ik:=$ik"
# step 0 waits for the recorder (composed: none, it is open before the chain's first step) and,
# --live, the viewer, which then sees the whole run
ready=(); [ "$composed" = 1 ] || ready+=('"/recorder/ready"'); [ "$live" = 0 ] || ready+=('"/live_view/ready"')
plant=("${common[@]}" -p "wait_ready:=[$(IFS=,; echo "${ready[*]:-\"\"}")]")
avic_node "$composed" plant_sim "${plant[@]}"
[ "$composed" = 0 ] || { avic_compose recorder "${recording[@]}" -p lockstep_queue:=500   # ~45 steps
                         avic_spawn control_chain "${AVIC_CHAIN[@]}"; }
plant_pid="${AVIC_PIDS[-1]}"

status=0
if avic_wait_owner "$plant_pid" "$deadline"; then
  avic_wait_rest 15 "$plant_pid" || status=1
else
  status=1
fi
avic_stop_all
if [ "$status" != 0 ]; then
  echo "run_sim.sh: the run failed: $AVIC_FAILURE; logs in $AVIC_RUN_DIR" >&2
  exit 1
fi
echo "run_sim.sh: analysing the recording (avic analyze)" >&2
if [ "$json" = 1 ]; then
  "$AVIC_VENV/bin/avic" analyze "$AVIC_RUN_DIR/run.mcap" --json
else
  "$AVIC_VENV/bin/avic" analyze "$AVIC_RUN_DIR/run.mcap" --plot "$AVIC_RUN_DIR"
fi
