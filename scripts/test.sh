#!/usr/bin/env bash
# The README's test command: set-up, then the default test suite (pytest exit 5, "no tests ran", fails too).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-disable}
.venv/bin/python -m pytest "$@"
