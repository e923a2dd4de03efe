#!/usr/bin/env bash
# The README's main-job command: set-up, then the reference PPO (Robust-PPO-NoClip on HalfCheetah-v5 unless told otherwise).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-disable}
if [ "$#" -eq 0 ]; then
  set -- --env HalfCheetah-v5 --algo robust-ppo-noclip --run-dir runs/halfcheetah-robust
fi
exec .venv/bin/robustgrad-ppo "$@"
