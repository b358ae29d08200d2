# Shared by run_sim.sh and run_hw.sh (sourced): start avic nodes as processes, stop them by PID.
# Each node runs `ros2 run avic <exe>` when a ros2 CLI exists (a Jazzy install after colcon
# build), else the entry point installed in the venv. Logs go to $AVIC_RUN_DIR/<exe>.log.
# A run ends when its owner (plant_sim or servo_bridge) ends, or as soon as any node fails: the
# node that failed first is named once (pid, its cause, exit status or signal, the end of its log) and
# the others, stopped by the script, are reported as stopped. avic_traps: on SIGINT (a terminal's
# Ctrl-C, which reaches every process of its group) or SIGTERM a script stops every node it started
# and exits 130 after SIGINT, 143 after SIGTERM (128 + the signal: avic_interrupted).
# What the nodes tell the person running the graph (AvicNode.tell: their `<name>.progress` logger,
# e.g. `ready`, the run's progress once a second, `recording closed`) is relayed from their logs to
# stderr as `<name>: <line>` while the script waits (avic_relay); on a terminal the progress lines
# are one bar, redrawn in place.

AVIC_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
AVIC_VENV="${AVIC_VENV:-$AVIC_ROOT/.venv}"
AVIC_PIDS=()
declare -A AVIC_EXE=()      # pid -> the executable started as it
AVIC_FAILURE=""           # "NAME (pid PID): REASON" of the node that failed first
declare -A AVIC_STATUS=()   # pid -> exit status, once reaped
declare -A AVIC_STOPPED=()  # pid -> 1 if the script stopped it
declare -A AVIC_LOG_FD=()   # pid -> the fd its log is read on (avic_relay), until it is reaped
declare -A AVIC_LOG_PART=() # pid -> the start of a line of its log not ended yet
declare -A AVIC_RELAY_ALL=()  # pid -> 1: every line of its log is for people (AVIC_RELAY=all avic_spawn)
AVIC_BAR=0                  # 1 while a progress bar is drawn on the terminal's last line
declare -A AVIC_READY=()    # pid -> 1 once it told `ready`
AVIC_SAID_AT=$SECONDS       # when the last line was relayed (or a node started): avic_heartbeat
AVIC_QUIET_S="${AVIC_QUIET_S:-4}"   # a heartbeat line after this many seconds without one (whole s)
AVIC_WAITING=""             # what the script waits for the running nodes to do, for avic_heartbeat

# Slowest lockstep real-time factor measured on the 2-core development machine (bench_graph
# 0.17-0.37, run_hw.sh --emulate ~0.22); a run's deadline allows AVIC_RATE_MARGIN times slower,
# plus AVIC_STARTUP_S for start-up (discovery and the recorder's readiness, 30 s each at most).
# Each can be set in the environment (e.g. a slower machine).
AVIC_SLOWEST_RTF="${AVIC_SLOWEST_RTF:-0.17}"
AVIC_RATE_MARGIN="${AVIC_RATE_MARGIN:-4}"
AVIC_STARTUP_S="${AVIC_STARTUP_S:-90}"
# A node asked to stop (SIGTERM) has released what it holds (the recorder: its recording closed)
# within DELIVERY_TIMEOUT_S + CLEANUP_TIMEOUT_S of avic_ros.runtime (12 s), its exit code
# settled; what may follow is only the DDS tear-down (avic_ros.teardown). The script's
# SIGKILL comes AVIC_STOP_GRACE_S after its SIGTERM.
AVIC_STOP_GRACE_S="${AVIC_STOP_GRACE_S:-15}"

avic_ros_environment() {  # avic_ros_environment [--new]: loopback Fast DDS profile, LOCALHOST discovery
  # (avic_ros.env) and the ROS_DOMAIN_ID already set, if any (to join a graph), else a
  # free one. --new (the scripts: a graph of their own) refuses a set domain that is in use.
  local out
  out="$("$AVIC_VENV/bin/python" -P - "$@" <<'EOF'
import os, shlex, sys
from avic_ros.env import domain_in_use, ros_environment
given = os.environ.get("ROS_DOMAIN_ID", "").strip()
try:
    env = ros_environment(None, os.environ)
except ValueError as exc:
    sys.exit(f"graph: error: {exc}")
domain = int(env["ROS_DOMAIN_ID"])
if given and "--new" in sys.argv[1:] and domain_in_use(domain):
    sys.exit(f"graph: error: ROS_DOMAIN_ID={domain} is in use on this host (another graph?); unset "
             "ROS_DOMAIN_ID for a free one")
for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTRTPS_DEFAULT_PROFILES_FILE",
          "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION"):
    print(f"export {k}={shlex.quote(env[k])}")
for k in set(os.environ) - set(env):
    print(f"unset {k}")
print(f"AVIC_DOMAIN_FROM={shlex.quote('from the environment' if given else 'a free one')}")
EOF
)" || return 2
  eval "$out"
  echo "graph: ROS_DOMAIN_ID=$ROS_DOMAIN_ID ($AVIC_DOMAIN_FROM), discovery LOCALHOST," \
       "profile $FASTRTPS_DEFAULT_PROFILES_FILE" >&2
}

avic_deadline() {  # avic_deadline SCENARIO [DURATION_S]: wall seconds the run's owner gets to end
  "$AVIC_VENV/bin/python" -P - "$1" "${2:-}" "$AVIC_SLOWEST_RTF" "$AVIC_RATE_MARGIN" "$AVIC_STARTUP_S" <<'EOF'
import math, sys
from avic_control.scenario import load_scenario
scenario, duration, rtf, margin, startup = sys.argv[1:]
try:
    duration = float(duration) if duration else load_scenario(scenario).duration_s
except ValueError as exc:
    sys.exit(f"graph: error: {exc}")
print(math.ceil(float(startup) + duration * float(margin) / float(rtf)))
EOF
}

avic_spawn() {  # avic_spawn EXE [args...]: start one executable of avic in the background (at nice
  # AVIC_NICE if set: avic_observer)
  local exe="$1"; shift
  local cmd
  if command -v ros2 >/dev/null 2>&1; then
    cmd=(ros2 run avic "$exe")
  else
    cmd=("$AVIC_VENV/bin/$exe")
  fi
  [ -z "${AVIC_NICE:-}" ] || cmd=(nice -n "$AVIC_NICE" "${cmd[@]}")
  local log="$AVIC_RUN_DIR/$exe.log" fd
  : >"$log"
  exec {fd}<"$log"       # read from its start by avic_relay (opened before the process writes)
  AVIC_SPAWNING="$exe"   # for a signal between the start and the next line (avic_interrupted)
  "${cmd[@]}" "$@" >>"$log" 2>&1 </dev/null &
  AVIC_PIDS+=("$!")
  AVIC_EXE[$!]="$exe"
  AVIC_LOG_FD[$!]="$fd"
  [ "${AVIC_RELAY:-}" != all ] || AVIC_RELAY_ALL[$!]=1
  AVIC_SAID_AT=$SECONDS
  echo "graph: started $exe (pid $!)" >&2
}

avic_relay() {  # relay the lines for people that the nodes logged since the last call (module doc). It
  # runs in the signal trap too (avic_stop_all): no command substitution, every return explicit.
  local pid line
  for pid in "${!AVIC_LOG_FD[@]}"; do
    while IFS= read -r -u "${AVIC_LOG_FD[$pid]}" line; do
      avic_say "$pid" "${AVIC_LOG_PART[$pid]-}$line"
      AVIC_LOG_PART[$pid]=""
    done
    AVIC_LOG_PART[$pid]+="$line"   # a line being written: the rest comes later
  done
  avic_heartbeat
  return 0
}

avic_heartbeat() {  # after AVIC_QUIET_S without a line: one saying which nodes are still starting, or
  # which are running (the script is waiting on them); so that no 5 s pass in silence
  [ $((SECONDS - AVIC_SAID_AT)) -ge "$AVIC_QUIET_S" ] || return 0
  local pid starting="" running=""
  for pid in "${AVIC_PIDS[@]}"; do
    [ -n "${AVIC_LOG_FD[$pid]+x}" ] || continue                  # reaped
    if [ -n "${AVIC_READY[$pid]+x}" ] || [ -n "${AVIC_RELAY_ALL[$pid]+x}" ]; then
      running+="${running:+, }${AVIC_EXE[$pid]}"
    else
      starting+="${starting:+, }${AVIC_EXE[$pid]}"
    fi
  done
  avic_bar_clear
  if [ -n "$starting" ]; then
    echo "graph: still starting (imports, kernels, parameters): $starting${running:+; ready: $running}" >&2
  elif [ -n "$running" ]; then
    echo "graph: waiting for $running${AVIC_WAITING:+ $AVIC_WAITING} (nothing new in their logs for" \
         "$((SECONDS - AVIC_SAID_AT)) s)" >&2
  fi
  AVIC_SAID_AT=$SECONDS
  return 0
}

avic_relay_end() {  # avic_relay_end PID: relay what is left of PID's log (it has ended), stop reading it
  local fd="${AVIC_LOG_FD[$1]-}"
  [ -n "$fd" ] || return 0
  avic_relay
  [ -z "${AVIC_LOG_PART[$1]-}" ] || avic_say "$1" "${AVIC_LOG_PART[$1]}"
  unset "AVIC_LOG_FD[$1]" "AVIC_LOG_PART[$1]"
  exec {fd}<&-
  return 0
}

avic_say() {  # avic_say PID LINE: one line of PID's log, on stderr if it is for people: a node's
  # `[LEVEL] [stamp] [NAME.progress]: TEXT` as `NAME: TEXT`, or (AVIC_RELAY_ALL) any line as `EXE: LINE`.
  # A progress line (avic_ros.progress.run_line) is drawn as a bar on a terminal, kept once complete.
  local name text fill
  if [[ "$2" =~ ^\[[A-Z]+\]\ \[[0-9.]+\]\ \[([A-Za-z0-9_]+)\.progress\]:\ (.*)$ ]]; then
    name="${BASH_REMATCH[1]}" text="${BASH_REMATCH[2]}"
  elif [ -n "${AVIC_RELAY_ALL[$1]+x}" ] && [ -n "$2" ]; then
    name="${AVIC_EXE[$1]}" text="$2"
  else
    return 0
  fi
  AVIC_SAID_AT=$SECONDS
  [[ "$text" != ready* ]] || AVIC_READY[$1]=1
  if [[ "$text" =~ ^(simulated|ran)\ ([0-9.]+)\ /\ ([0-9.]+)\ s\ \(([0-9]+)\ %\) ]]; then
    [ "${BASH_REMATCH[2]}" != "${BASH_REMATCH[3]}" ] || AVIC_WAITING="to end after the run"   # its last line
    if [ -t 2 ]; then
      printf -v fill '%*s' $(( BASH_REMATCH[4] > 100 ? 20 : BASH_REMATCH[4] / 5 )) ''
      printf -v fill '%-20s' "${fill// /#}"
      printf '\r\033[K%s: |%s| %s' "$name" "$fill" "$text" >&2
      AVIC_BAR=1
      [ "${BASH_REMATCH[2]}" = "${BASH_REMATCH[3]}" ] || return 0
      printf '\n' >&2               # the last one stays
      AVIC_BAR=0
      return 0
    fi
  fi
  avic_bar_clear
  printf '%s: %s\n' "$name" "$text" >&2
  return 0
}

avic_bar_clear() {  # remove the progress bar from the terminal's last line, if one is drawn there
  [ "$AVIC_BAR" = 1 ] || return 0
  printf '\r\033[K' >&2
  AVIC_BAR=0
  return 0
}

avic_start() {  # avic_start EXE [ros args...]: one node with config/EXE.yaml, then the args
  local exe="$1"; shift
  avic_spawn "$exe" --ros-args --params-file "$AVIC_ROOT/config/$exe.yaml" "$@"
}

avic_observer() {  # avic_observer TIMING EXE [ros args...]: avic_start for a node that only watches the
  # run (recorder, live_view); in free-run at nice 10, so that it never takes a core the wall-clock
  # loop and the drives need (it has the slack of its queues; the recorder counts what it missed per topic)
  local timing="$1"; shift
  if [ "$timing" = free-run ]; then AVIC_NICE=10 avic_start "$@"; else avic_start "$@"; fi
}

AVIC_CHAIN=()
avic_compose() {  # avic_compose EXE [ros args...]: one node of the next control_chain (avic_spawn control_chain
  # "${AVIC_CHAIN[@]}"), with config/EXE.yaml, then the args: what avic_start gives its own process
  local exe="$1"; shift
  AVIC_CHAIN+=(--node "$exe" --ros-args --params-file "$AVIC_ROOT/config/$exe.yaml" "$@")
}

avic_node() {  # avic_node COMPOSED EXE [ros args...]: avic_start (COMPOSED 0: its own process) or
  # avic_compose (1: a node of the next control_chain)
  local composed="$1"; shift
  if [ "$composed" = 1 ]; then avic_compose "$@"; else avic_start "$@"; fi
}

avic_lifecycle_up() {  # avic_lifecycle_up NODE...: step each managed node (autostart false) configure ->
  # activate through its lifecycle services (avic_lifecycle set, as `ros2 lifecycle set`), in order;
  # 1 as soon as a transition (its reason in avic_lifecycle.log) or another of our nodes fails, named (avic_fail)
  local node
  for node in "$@"; do
    AVIC_RELAY=all avic_spawn avic_lifecycle set "$node" configure activate
    avic_wait_pid "${AVIC_PIDS[-1]}" "$AVIC_STARTUP_S" || { avic_fail "${AVIC_PIDS[-1]}" "$node not active"; return 1; }
  done
}

avic_reap() {  # avic_reap PID: wait for it once, remember its exit status
  if [ -z "${AVIC_STATUS[$1]+x}" ]; then
    local rc=0
    wait "$1" 2>/dev/null || rc=$?
    AVIC_STATUS[$1]=$rc
    avic_relay_end "$1"
  fi
  return "${AVIC_STATUS[$1]}"
}

avic_status_text() {  # avic_status_text RC: "exit status RC" or "killed by SIGNAME"
  if [ "$1" -gt 128 ] && kill -l "$(($1 - 128))" >/dev/null 2>&1; then
    echo "killed by SIG$(kill -l "$(($1 - 128))")"
  else
    echo "exit status $1"
  fi
}

avic_fail() {  # avic_fail PID REASON: name the first node that failed, with its cause (the last
  # `NAME: error: ...` line of its log, the one line an avic executable fails with) and the end of its log
  [ -z "$AVIC_FAILURE" ] || return 0
  avic_bar_clear
  local name="${AVIC_EXE[$1]}" log cause=""
  log="$AVIC_RUN_DIR/$name.log"
  [ ! -s "$log" ] || cause="$(sed -n "s/^$name: error: //p" "$log" | tail -n 1)"
  AVIC_FAILURE="$name (pid $1): ${cause:+$cause (}$2${cause:+)}"
  if [ -s "$log" ]; then
    echo "graph: $name (pid $1) failed first: $2; the end of $log:" >&2
    # without servo_bridge's end-of-run summary (its "end: " lines: run_hw.sh prints them whole)
    { grep -v '^\[[A-Z]*\] \[[0-9.]*\] \[servo_bridge\]: end: ' "$log" || true; } | tail -n 5 | sed 's/^/graph:   | /' >&2
  else
    echo "graph: $name (pid $1) failed first: $2; its log $log is empty" >&2
  fi
}

avic_wait_pid() {  # avic_wait_pid PID TIMEOUT_S: wait for PID to end; its exit status, 124 on timeout,
  # 1 as soon as another of our nodes has failed. A failed node is named (avic_fail).
  local pid="$1" deadline=$((SECONDS + $2)) other rc
  while kill -0 "$pid" 2>/dev/null && [ -z "${AVIC_STATUS[$pid]+x}" ]; do
    [ "$SECONDS" -ge "$deadline" ] && return 124
    for other in "${AVIC_PIDS[@]}"; do
      if [ "$other" != "$pid" ] && [ -z "${AVIC_STOPPED[$other]+x}" ] && ! kill -0 "$other" 2>/dev/null; then
        rc=0; avic_reap "$other" || rc=$?
        [ "$rc" = 0 ] || { avic_fail "$other" "$(avic_status_text "$rc")"; return 1; }
      fi
    done
    avic_relay
    sleep 0.1
  done
  rc=0; avic_reap "$pid" || rc=$?
  [ "$rc" = 0 ] || avic_fail "$pid" "$(avic_status_text "$rc")"
  return "$rc"
}

avic_wait_owner() {  # avic_wait_owner PID TIMEOUT_S: the run's owner; 0 if it ended well, else 1
  # (the node that failed first named; an owner past its deadline is one)
  local rc=0
  avic_wait_pid "$1" "$2" || rc=$?
  [ "$rc" = 124 ] && avic_fail "$1" "still running after its deadline of $2 s (scenario duration at a real-time \
factor of $AVIC_SLOWEST_RTF / $AVIC_RATE_MARGIN, plus $AVIC_STARTUP_S s of start-up)"
  [ "$rc" = 0 ]
}

avic_stop_all() {  # stop every node that has not ended: SIGTERM to each one still running, named on one
  # line (`graph: stopped NAME (pid PID), ...`; also one already marked stopped, AVIC_STOPPED, that
  # ended before it got the SIGTERM: on a terminal's SIGINT), then AVIC_STOP_GRACE_S for them to end,
  # then SIGUSR1 (an avic node writes its threads' stacks into its log: where it hung) and SIGKILL
  # for what is left; every one reaped. It runs in the signal trap too (avic_interrupted): no command
  # substitution, every return explicit (a bare `return` there gives the status before the trap).
  local pid stopped="" alive deadline
  for pid in "${AVIC_PIDS[@]}"; do
    [ -z "${AVIC_STATUS[$pid]+x}" ] || continue        # reaped: it had ended
    if kill -0 "$pid" 2>/dev/null; then
      kill -TERM "$pid" 2>/dev/null || true
    elif [ -z "${AVIC_STOPPED[$pid]+x}" ]; then
      avic_reap "$pid" || true                          # it ended on its own
      continue
    fi
    AVIC_STOPPED[$pid]=1
    stopped+="${stopped:+, }${AVIC_EXE[$pid]} (pid $pid)"
  done
  avic_relay
  avic_bar_clear
  [ -n "$stopped" ] || return 0
  echo "graph: stopped $stopped" >&2
  AVIC_WAITING="to end (SIGTERM sent)"   # avic_heartbeat
  deadline=$((SECONDS + AVIC_STOP_GRACE_S))
  while :; do
    alive=()
    for pid in "${!AVIC_STOPPED[@]}"; do
      [ -z "${AVIC_STATUS[$pid]+x}" ] && kill -0 "$pid" 2>/dev/null && alive+=("$pid")
    done
    [ "${#alive[@]}" -gt 0 ] && [ "$SECONDS" -lt "$deadline" ] || break
    avic_relay
    sleep 0.1
  done
  if [ "${#alive[@]}" -gt 0 ]; then
    for pid in "${alive[@]}"; do
      echo "graph: ${AVIC_EXE[$pid]} (pid $pid) still running $AVIC_STOP_GRACE_S s after SIGTERM: SIGKILL" >&2
      kill -USR1 "$pid" 2>/dev/null || true
    done
    sleep 0.5
    for pid in "${alive[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
  fi
  for pid in "${!AVIC_STOPPED[@]}"; do avic_reap "$pid" || true; done
  return 0
}

avic_interrupted() {  # avic_interrupted SIGNAME: the scripts' SIGINT/SIGTERM trap (avic_traps). Every node
  # that had not ended counts as stopped (with a terminal's Ctrl-C each got the SIGINT too, and may
  # have ended already) and is stopped by PID (avic_stop_all); the run's recording, if there is
  # one (AVIC_RUN_DIR/run.mcap), is named with the command that analyses it; then exit 130 (INT)
  # or 143 (TERM), as a shell reports a command its signal ended. It runs to its end:
  # errexit off, and SIGINT and SIGTERM ignored from here on (a second Ctrl-C changes nothing, the
  # grace is kept: the recorder gets its time to close the recording). The script's own, not its
  # nodes': each of those got the terminal's second SIGINT too, a stop request it already has.
  trap '' INT TERM
  set +e
  avic_bar_clear
  local pid last="${!:-}"
  if [ -n "$last" ] && [ -z "${AVIC_EXE[$last]+x}" ]; then   # started, not yet listed (avic_spawn)
    AVIC_PIDS+=("$last")
    AVIC_EXE[$last]="$AVIC_SPAWNING"
  fi
  echo "${0##*/}: SIG$1: stopping the nodes (SIGKILL for any left $AVIC_STOP_GRACE_S s after its SIGTERM;" \
       "another Ctrl-C is ignored)" >&2
  for pid in "${AVIC_PIDS[@]}"; do [ -n "${AVIC_STATUS[$pid]+x}" ] || AVIC_STOPPED[$pid]=1; done
  avic_stop_all
  if [ -n "${AVIC_RUN_DIR:-}" ] && [ -s "$AVIC_RUN_DIR/run.mcap" ]; then
    echo "${0##*/}: the run up to the stop is in $AVIC_RUN_DIR/run.mcap; its metrics and figures:" \
         "$AVIC_VENV/bin/avic analyze $AVIC_RUN_DIR/run.mcap --plot $AVIC_RUN_DIR" >&2
  fi
  [ "$1" = TERM ] && exit 143
  exit 130
}

avic_traps() {  # the scripts' traps, set before their first node: SIGINT, SIGTERM -> avic_interrupted;
  # EXIT (any other way out) -> avic_stop_all
  trap 'avic_interrupted INT' INT
  trap 'avic_interrupted TERM' TERM
  trap avic_stop_all EXIT
}

avic_needs_value() {  # avic_needs_value OPTION ARGS_LEFT: a usage error (exit 2) if OPTION is the last argument
  [ "$2" -ge 2 ] || { echo "$(basename "$0"): $1 needs a value" >&2; exit 2; }
}

avic_readable_file() {  # avic_readable_file OPTION PATH: PATH made absolute if it is a file that can be read;
  # else one line naming it and what is wrong, status 2 (the script exits 2 before anything starts)
  local problem=""
  if [ ! -e "$2" ]; then problem="no such file"
  elif [ -d "$2" ]; then problem="a directory, not a file"
  elif [ ! -r "$2" ]; then problem="cannot read it (permission denied)"
  fi
  [ -z "$problem" ] || { echo "${0##*/}: $1 $2: $problem" >&2; return 2; }
  echo "$(cd "$(dirname "$2")" && pwd)/$(basename "$2")"
}

avic_duration() {  # avic_duration SCENARIO DURATION RATE [KEY=VALUE...]: check the scenario with the nodes'
  # overrides (set:=[KEY=VALUE...], rate_hz:=RATE; RATE "" or 0: the scenario's) and print DURATION as a ROS
  # double (Scenario.run_duration: 0 the scenario's duration_s, at most its max_duration_s; "" stays "");
  # exit 2 naming the problem if any is invalid
  "$AVIC_VENV/bin/python" -P - "$(basename "$0")" "$@" <<'PY'
import sys
from avic_control.scenario import load_scenario, parse_overrides, rate_override
prog, name, value, *rest = sys.argv[1:]
rate, sets = (rest[0], rest[1:]) if rest else ("", [])
def refuse(message):
    print(f"{prog}: {message}", file=sys.stderr)
    sys.exit(2)
try:
    rate_hz = float(rate or 0)
except ValueError:
    refuse(f"--rate must be a number of Hz, got {rate!r}")
try:
    overrides = parse_overrides(sets)
    if rate_hz:
        overrides.update(rate_override(rate_hz))
    scenario = load_scenario(name, overrides)
except ValueError as exc:
    refuse(exc)
if not value:
    sys.exit(0)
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

avic_set_list() {  # avic_set_list [KEY=VALUE...]: the nodes' `set` parameter, a YAML list of strings
  local items=() item
  for item in "$@"; do
    case "$item" in *'"'*|*'\\'*) echo "$(basename "$0"): --set $item: no quotes or backslashes" >&2; return 2 ;; esac
    items+=("\"$item\"")
  done
  [ "${#items[@]}" -gt 0 ] || items=('""')   # none: [""], an empty list has no type for ROS
  local IFS=,
  echo "[${items[*]}]"
}

avic_wait_rest() {  # avic_wait_rest TIMEOUT_S SKIP_PID...: after the run's owner ended, each other node
  # gets TIMEOUT_S to end on its own (it does when the last step reached it); one that has not
  # (a free-run node whose last step was lost) is stopped with SIGTERM, which ends it cleanly.
  # Returns 1 if a node failed (named by avic_fail).
  local timeout="$1" pid rc; shift
  for pid in "${AVIC_PIDS[@]}"; do
    [[ " $* " == *" $pid "* ]] && continue
    rc=0; avic_wait_pid "$pid" "$timeout" || rc=$?
    if [ "$rc" = 124 ]; then
      echo "graph: ${AVIC_EXE[$pid]} had not ended ${timeout} s after the run; stopping it" >&2
      AVIC_STOPPED[$pid]=1
      kill -TERM "$pid" 2>/dev/null || true
      rc=0; avic_wait_pid "$pid" 10 || rc=$?
    fi
    [ "$rc" = 0 ] || return 1
  done
}
