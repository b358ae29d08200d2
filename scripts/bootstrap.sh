#!/usr/bin/env bash
# Create (or refresh) the project venv in .venv with every dependency and avic installed editable.
# Idempotent: re-running only reinstalls when a requirements file or setup.py changed, and only
# compiles the kernels (python -m avic_control.aot, about a minute) when their build is not current.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${AVIC_VENV:-$root/.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  echo "bootstrap: creating $venv" >&2
  "$python" -m venv "$venv"
fi
stamp="$venv/.avic-requirements"
want="$(cat "$root/requirements.txt" "$root/requirements-dev.txt" "$root/setup.py" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "bootstrap: installing dependencies into $venv (about a minute on a fresh machine)" >&2
  "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$root/requirements-dev.txt" 2>&1 \
    | grep -v "^WARNING: Location" >&2 || true
  "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e "$root" 2>&1 \
    | grep -v "^WARNING: Location" >&2 || true
  "$venv/bin/python" -c "import avic_sim, rclpy, numpy, scipy, yaml, matplotlib, tqdm" \
    || { echo "bootstrap: the install is incomplete" >&2; exit 1; }
  echo "$want" > "$stamp"
fi
(cd "$root" && "$venv/bin/python" -m avic_control.aot)   # the kernels (avic_control/jit.py): silent while current
