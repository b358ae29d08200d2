#!/usr/bin/env bash
# Create (or refresh) the project venv in .venv with every dependency and avic installed editable.
# Idempotent: re-running only reinstalls when a requirements file or setup.py changed, and only
# compiles the kernels (python -m avic_control.aot, about a minute) when their build is not current.
# While pip works, a line every 3 s says how long it has taken and what pip is at (its log: .venv/pip.log).
# AVIC_VENV=DIR: the venv there instead of .venv; one whose avic is another checkout's is refused
# (exit 2): each checkout runs its own code.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${AVIC_VENV:-$root/.venv}"
python="${PYTHON:-python3}"

watched() {  # watched WHAT LOG CMD...: run CMD (output to LOG) with a line every 3 s; its exit status
  local what="$1" log="$2" pid rc=0 start=$SECONDS said=$SECONDS at; shift 2
  "$@" >"$log" 2>&1 &
  pid=$!
  trap 'kill "$pid" 2>/dev/null || true' EXIT
  while kill -0 "$pid" 2>/dev/null; do
    sleep 0.5
    [ $((SECONDS - said)) -ge 3 ] || continue
    said=$SECONDS
    at="$(sed -nE 's/^(Collecting|Downloading|Building wheel for) ([^ ]+).*/\L\1\E \2/p
                   s/^Installing collected packages.*/installing the packages/p' "$log" | tail -n 1)"
    echo "bootstrap: $what, $((SECONDS - start)) s${at:+: $at}" >&2
  done
  trap - EXIT
  wait "$pid" || rc=$?
  [ "$rc" = 0 ] || { echo "bootstrap: $what failed (exit status $rc); the end of $log:" >&2
                     tail -n 15 "$log" | sed 's/^/bootstrap:   | /' >&2; }
  return "$rc"
}

if [ ! -x "$venv/bin/python" ]; then
  echo "bootstrap: creating $venv" >&2
  mkdir -p "$venv"
  watched "creating the venv" "$venv/venv.log" "$python" -m venv "$venv" || exit 1
fi
# A venv whose avic is another checkout's (installed editable there): installing this one into it
# would switch that checkout's scripts to this tree's code without a word, and back again later.
other="$("$venv/bin/python" -P -c 'import importlib.util, os
spec = importlib.util.find_spec("avic_sim")
tree = os.path.dirname(os.path.dirname(os.path.realpath(spec.origin))) if spec and spec.origin else ""
print(tree if os.path.isfile(os.path.join(tree, "setup.py")) else "")' 2>/dev/null || true)"
if [ -n "$other" ] && [ "$other" != "$(cd "$root" && pwd -P)" ]; then
  echo "bootstrap: $venv runs avic from $other, not from this checkout ($root): give this checkout" \
       "a venv of its own (unset AVIC_VENV for $root/.venv, or point it at another directory)" >&2
  exit 2
fi
stamp="$venv/.avic-requirements"
want="$(cat "$root/requirements.txt" "$root/requirements-dev.txt" "$root/setup.py" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "bootstrap: installing dependencies into $venv (2-3 minutes on a fresh machine; once only)" >&2
  start=$SECONDS
  pip=("$venv/bin/python" -m pip install --disable-pip-version-check --progress-bar off)
  watched "installing" "$venv/pip.log" \
    bash -c '"${@:2}" -r "$1/requirements-dev.txt" && "${@:2}" --no-deps -e "$1"' _ "$root" "${pip[@]}" || exit 1
  "$venv/bin/python" -c "import avic_sim, rclpy, numpy, scipy, yaml, matplotlib, tqdm" \
    || { echo "bootstrap: the install is incomplete" >&2; exit 1; }
  echo "$want" > "$stamp"
  echo "bootstrap: installed in $((SECONDS - start)) s" >&2
fi
(cd "$root" && "$venv/bin/python" -m avic_control.aot)   # the kernels (avic_control/jit.py): silent while current
