#!/usr/bin/env bash
# Set up the venv (scripts/bootstrap.sh), check the import layers (.importlinter) and run the
# whole test suite.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
cd "$root"
# the layers of docs/architecture.md; --no-cache: a fresh answer on every run
"$root/.venv/bin/lint-imports" --no-cache
exec "$root/.venv/bin/python" -m pytest -q "$@"
