#!/usr/bin/env bash
# The README's main-job command: set-up, then the reference PPO. Robust-PPO-NoClip on HalfCheetah-v5 unless told
# otherwise: any robustgrad-ppo flags may be added, and --env or --algo given here replace those two defaults only.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-disable}
defaults=()
given() { local flag=$1; shift; for arg in "$@"; do [[ $arg == "$flag" || $arg == "$flag="* ]] && return 0; done; return 1; }
given --env "$@" || defaults+=(--env HalfCheetah-v5)
given --algo "$@" || defaults+=(--algo robust-ppo-noclip)
exec .venv/bin/robustgrad-ppo "${defaults[@]}" "$@"
