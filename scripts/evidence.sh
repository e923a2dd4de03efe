#!/usr/bin/env bash
# The 1M-step evidence behind docs/RESULTS.md: 61 runs of 1,000,000 steps (Table 1 settings), each recorded in the
# results store as it finishes (docs/results/, robustgrad/experiments/records.py). Resumable: a run recorded in the store is
# never run again, an interrupted one continues from its checkpoint. ~23 core-hours on a 2-core machine.
# WORKERS=N sets the process pool (default 2), OUT=DIR the run directories, STORE=DIR the store.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-disable}
OUT=${OUT:-runs/evidence}
STORE=${STORE:-docs/results}
MUJOCO=(Hopper-v5 HalfCheetah-v5 Walker2d-v5)
DM_CONTROL=(dm_control/cheetah-run-v0 dm_control/walker-walk-v0)
ALGOS=(ppo ppo-noclip robust-ppo-noclip)
# --probe: on-policy reports every 10th iteration; --snapshot-every 8: the off-policy stages (init, ~50 % and max
# return) are chosen from the returns once a run is over and probed from the nearest snapshot (offpolicy.py)
SWEEP=(.venv/bin/robustgrad-sweep --total-steps 1000000 --probe --snapshot-every 8 --workers "${WORKERS:-2}")
[ -f "$STORE/random_returns.json" ] || .venv/bin/robustgrad-plot random-returns --envs "${MUJOCO[@]}" \
    "${DM_CONTROL[@]}" --episodes 10 --out "$STORE/random_returns.json"
# C1-C6: the three PPO variants, 3 seeds on MuJoCo and 2 on dm-control; A2C (C1) on MuJoCo, 2 seeds
"${SWEEP[@]}" --envs "${MUJOCO[@]}" --algos "${ALGOS[@]}" --seeds 1 2 3 --out "$OUT/main" --store "$STORE/main"
"${SWEEP[@]}" --envs "${DM_CONTROL[@]}" --algos "${ALGOS[@]}" --seeds 1 2 --out "$OUT/main" --store "$STORE/main"
"${SWEEP[@]}" --envs "${MUJOCO[@]}" --algos a2c --seeds 1 2 --out "$OUT/main" --store "$STORE/main"
# C7: the KL trust region with the learning rate annealed linearly to 0 (the paper's code base; Table 1 is silent)
"${SWEEP[@]}" --envs Hopper-v5 Walker2d-v5 "${DM_CONTROL[@]}" --algos ppo-noclip robust-ppo-noclip --anneal-lr \
    --seeds 1 2 --out "$OUT/anneal" --store "$STORE/anneal"
