#!/usr/bin/env bash
# The first, reduced-scale reproduction (150k steps; docs/early/README.md): the sweeps (resumable: finished runs are
# skipped), random-agent returns, the figures (docs/early/fig_*.png) and the numbers (runs/results/summary.json).
# ~40 min on 2 cores. The 1M-step evidence of docs/RESULTS.md is scripts/evidence.sh's.
# WORKERS=N sets the process pool (default 2), OUT=DIR the run directories (default runs/results).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-disable}
OUT=${OUT:-runs/results}
SWEEP=(.venv/bin/robustgrad-sweep --total-steps 150000 --probe --probe-offpolicy-at 1,37,70 --workers "${WORKERS:-2}")
ALGOS=(--algos ppo ppo-noclip robust-ppo-noclip a2c)
# C1-C6: the four algorithms on MuJoCo Hopper and dm-control cheetah-run, seeds 1 and 2
"${SWEEP[@]}" --envs Hopper-v5 dm_control/cheetah-run-v0 "${ALGOS[@]}" --seeds 1 2 --out "$OUT/main"
# C4: 20 and 30 off-policy epochs for PPO-NoClip (10 epochs is the main sweep's run)
"${SWEEP[@]}" --envs Hopper-v5 --algos ppo-noclip --seeds 1 --policy-epochs 20 30 --out "$OUT/epochs"
# Sec. 4.1 (Fig. 3a): advantage clipping
"${SWEEP[@]}" --envs Hopper-v5 --algos ppo-advclip --seeds 1 --out "$OUT/advclip"
# more seeds and a third task
"${SWEEP[@]}" --envs Hopper-v5 "${ALGOS[@]}" --seeds 3 --out "$OUT/main"
"${SWEEP[@]}" --envs HalfCheetah-v5 "${ALGOS[@]}" --seeds 1 --out "$OUT/main"
.venv/bin/robustgrad-plot random-returns --envs Hopper-v5 HalfCheetah-v5 dm_control/cheetah-run-v0 \
    --episodes 10 --out "$OUT/random_returns.json"
.venv/bin/robustgrad-plot paper "$OUT"/main/* "$OUT"/epochs/* "$OUT"/advclip/* --out "$OUT/figures" \
    --random-returns "$OUT/random_returns.json" --summary "$OUT/summary.json"
# docs/early/: MuJoCo (Hopper + HalfCheetah, with the ablations) and dm-control, each as the mean over its tasks
.venv/bin/robustgrad-plot paper "$OUT"/main/Hopper* "$OUT"/main/HalfCheetah* "$OUT"/epochs/* "$OUT"/advclip/* \
    --out docs/early --dpi 64 --family mujoco --random-returns "$OUT/random_returns.json"
.venv/bin/robustgrad-plot paper "$OUT"/main/dm_control-* --out docs/early --dpi 64 --family dm_control \
    --random-returns "$OUT/random_returns.json"
# App. G: PPO on HalfCheetah with the batch advantages of every probed iteration (advantages.jsonl): histograms of log|Â|
.venv/bin/robustgrad-sweep --total-steps 150000 --probe --workers 1 --envs HalfCheetah-v5 --algos ppo --seeds 1 \
    --out "$OUT/hist"
.venv/bin/robustgrad-plot paper "$OUT"/hist/* --out "$OUT/hist_figures" --dpi 64
cp "$OUT/hist_figures/fig_advantage_hist_HalfCheetah-v5.png" docs/early/fig_advantage_hist_halfcheetah.png
