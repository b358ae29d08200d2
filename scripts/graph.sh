# Shared by run_sim.sh and run_hw.sh (sourced): start avic nodes as processes, stop them by PID.
# Each node runs `ros2 run avic <exe>` when a ros2 CLI exists (a Jazzy install after colcon
# build), else the entry point installed in the venv. Logs go to $AVIC_RUN_DIR/<exe>.log.

AVIC_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
AVIC_VENV="${AVIC_VENV:-$AVIC_ROOT/.venv}"
AVIC_PIDS=()
AVIC_NAMES=()

avic_ros_environment() {
  # Loopback-only Fast DDS profile, LOCALHOST discovery, a fresh domain id (avic_control.ros_env).
  eval "$("$AVIC_VENV/bin/python" -c '
import shlex
from avic_control.ros_env import ros_environment
for k, v in ros_environment(None, {}).items():
    print(f"export {k}={shlex.quote(v)}")')"
  echo "graph: ROS_DOMAIN_ID=$ROS_DOMAIN_ID, discovery LOCALHOST, profile $FASTRTPS_DEFAULT_PROFILES_FILE" >&2
}

avic_spawn() {  # avic_spawn EXE [args...]: start one executable of avic in the background
  local exe="$1"; shift
  local cmd
  if command -v ros2 >/dev/null 2>&1; then
    cmd=(ros2 run avic "$exe")
  else
    cmd=("$AVIC_VENV/bin/$exe")
  fi
  "${cmd[@]}" "$@" >"$AVIC_RUN_DIR/$exe.log" 2>&1 </dev/null &
  AVIC_PIDS+=("$!")
  AVIC_NAMES+=("$exe")
  echo "graph: started $exe (pid $!)" >&2
}

avic_start() {  # avic_start EXE [ros args...]: one node with config/EXE.yaml, then the args
  local exe="$1"; shift
  avic_spawn "$exe" --ros-args --params-file "$AVIC_ROOT/config/$exe.yaml" "$@"
}

avic_stop_all() {  # SIGTERM our own PIDs, then SIGKILL what is left after 5 s
  local pid
  for pid in "${AVIC_PIDS[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for _ in $(seq 50); do
    local alive=0
    for pid in "${AVIC_PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [ "$alive" = 0 ] && return 0
    sleep 0.1
  done
  for pid in "${AVIC_PIDS[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
}

declare -A AVIC_STATUS=()

avic_reap() {  # avic_reap PID: wait for it once, remember its exit status
  if [ -z "${AVIC_STATUS[$1]+x}" ]; then
    local rc=0
    wait "$1" || rc=$?
    AVIC_STATUS[$1]=$rc
  fi
  return "${AVIC_STATUS[$1]}"
}

avic_wait_pid() {  # avic_wait_pid PID TIMEOUT_S: its exit status, 124 on timeout, 1 as soon as
  local pid="$1" deadline=$((SECONDS + $2)) other   # another of our nodes has failed
  while kill -0 "$pid" 2>/dev/null; do
    [ "$SECONDS" -ge "$deadline" ] && return 124
    for other in "${AVIC_PIDS[@]}"; do
      if [ "$other" != "$pid" ] && ! kill -0 "$other" 2>/dev/null; then
        avic_reap "$other" || { echo "graph: pid $other failed" >&2; return 1; }
      fi
    done
    sleep 0.1
  done
  avic_reap "$pid"
}

avic_duration() {  # avic_duration SCENARIO VALUE: the --duration of a run of SCENARIO in s, as a ROS
  # double (Scenario.run_duration: 0 the scenario's duration_s, at most its max_duration_s); exit 2 if invalid
  "$AVIC_VENV/bin/python" - "$(basename "$0")" "$@" <<'PY'
import sys
from avic_sim.scenario import load_scenario
prog, name, value = sys.argv[1:]
def refuse(message):
    print(f"{prog}: {message}", file=sys.stderr)
    sys.exit(2)
try:
    scenario = load_scenario(name)
except ValueError as exc:
    refuse(exc)
try:
    seconds = float(value)
except ValueError:
    refuse(f"--duration must be a number of seconds, got {value!r}")
try:
    print(f"{scenario.run_duration(seconds):.9f}")
except ValueError as exc:
    refuse(f"--duration: {exc}")
PY
}

avic_wait_rest() {  # avic_wait_rest TIMEOUT_S SKIP_PID...: after the run's owner ended, each other node
  # gets TIMEOUT_S to end on its own (it does when the last step reached it); one that has not
  # (a free-run node whose last step was lost) is stopped with SIGTERM, which ends it cleanly.
  # Returns 1 if a node failed.
  local timeout="$1" i pid rc failed=0; shift
  for i in "${!AVIC_PIDS[@]}"; do
    pid="${AVIC_PIDS[$i]}"
    [[ " $* " == *" $pid "* ]] && continue
    rc=0; avic_wait_pid "$pid" "$timeout" || rc=$?
    if [ "$rc" = 124 ]; then
      echo "graph: ${AVIC_NAMES[$i]} had not ended ${timeout} s after the run; stopping it" >&2
      kill -TERM "$pid" 2>/dev/null || true
      rc=0; avic_wait_pid "$pid" 10 || rc=$?
    fi
    [ "$rc" = 0 ] || { echo "graph: ${AVIC_NAMES[$i]} failed (status $rc)" >&2; failed=1; }
  done
  return "$failed"
}
