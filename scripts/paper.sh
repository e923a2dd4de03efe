#!/usr/bin/env bash
# The runs of docs/RESULTS.md's "Which Robust-PPO-NoClip the paper ran": 62 runs of 1,000,000 steps (Table 1 settings
# unless stated), each recorded in the results store as it finishes. Two lanes of one worker each run side by side
# (two cores); resumable like scripts/tamed.sh (a run the store records is never run again, an interrupted one
# continues from its checkpoint); a sweep with a failed run is reported and the lane goes on. ~22 core-hours.
# OUT=DIR the run directories, STORE=DIR the store; LANE=a or LANE=b runs one lane only (in the foreground).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-disable}
OUT=${OUT:-runs/paper}
STORE=${STORE:-docs/results}
MUJOCO=(Hopper-v5 HalfCheetah-v5 Walker2d-v5)
DM_CONTROL=(dm_control/cheetah-run-v0 dm_control/walker-walk-v0)
ANNEALED_TASK=dm_control/cheetah-run-v0
SCREENED_ALGOS="ppo-noclip robust-ppo-noclip"
mkdir -p "$(dirname "$OUT")"

sweep() {
  .venv/bin/robustgrad-sweep --total-steps 1000000 --probe --workers 1 "$@" || echo "a run failed in: sweep $*" >&2
}

on_five_tasks() {
  # one reading on the 5 tasks, 3 MuJoCo seeds and 2 dm-control: on_five_tasks NAME SWEEP-OPTION...; snapshots
  # every 8 iterations for the Adam-ε table (examples/adam_eps_share.py) and the off-policy stages
  local name=$1
  shift
  sweep --envs "${MUJOCO[@]}" "$@" --snapshot-every 8 --seeds 1 2 3 --out "$OUT/$name" --store "$STORE/paper/$name"
  sweep --envs "${DM_CONTROL[@]}" "$@" --snapshot-every 8 --seeds 1 2 --out "$OUT/$name" --store "$STORE/paper/$name"
}

lane_a() {
  # (a) the other reading of Alg. 1: the block SGD built with the model's lr (8e-5), so that Adam sees 8e-5 x the
  #     median and its eps = 1e-5 acts as 0.125 on the gradient
  on_five_tasks inner-lr --algos robust-ppo-noclip --gmom-inner-lr 8e-5
  # (b) the control: the same damping, Adam(g, eps = 1e-5 / 8e-5), on the plain mean
  on_five_tasks adam-eps --algos ppo-noclip --adam-eps 0.125
  # (c)'s Walker2d seed 2 of PPO-NoClip (below) before (e): the screening decides whether more runs follow, (e)
  # decides nothing; lane b runs Robust-PPO-NoClip's (disjoint points keep the lanes from running one twice)
  screen_lr Walker2d-v5 ppo-noclip 2
  # (e) where (a) beats PPO-NoClip at the constant lr (the rule of RESULTS.md's section: its mean final return above
  #     PPO-NoClip's by more than half the larger of the two seed ranges; decided on (a)'s 13 runs, table
  #     "paper-returns"): (a) and (b) again with the lr annealed, as the paper's code base does. dm-control
  #     cheetah-run only (+15 > 9); Walker2d's +7 is a tie, the other three tasks are below. (a) here, (b) in lane b
  sweep --envs "$ANNEALED_TASK" --algos robust-ppo-noclip --gmom-inner-lr 8e-5 --anneal-lr --snapshot-every 8 \
      --seeds 1 2 --out "$OUT/inner-lr-anneal" --store "$STORE/paper/inner-lr-anneal"
}

screen_lr() {
  # (c) the paper's lr grid (Table 1's caption), screened below Table 1's 8e-5: screen_lr TASK "ALGO..." SEED...
  local task=$1 algos=$2
  shift 2
  sweep --envs "$task" --algos $algos --learning-rate 2.5e-5 5e-5 --seeds "$@" --out "$OUT/lr" --store "$STORE/paper/lr"
}

lane_b() {
  # (d) the annealed comparison to 5 seeds on each MuJoCo task (the store holds seeds 1-2, HalfCheetah 1-3)
  sweep --envs Hopper-v5 Walker2d-v5 --algos ppo-noclip robust-ppo-noclip --anneal-lr --seeds 3 4 5 \
      --out "$OUT/anneal" --store "$STORE/anneal"
  sweep --envs HalfCheetah-v5 --algos ppo-noclip robust-ppo-noclip --anneal-lr --seeds 4 5 \
      --out "$OUT/anneal" --store "$STORE/anneal"
  screen_lr HalfCheetah-v5 "$SCREENED_ALGOS" 1 2
  screen_lr Walker2d-v5 "$SCREENED_ALGOS" 1
  screen_lr Walker2d-v5 robust-ppo-noclip 2
  # (e)'s control (b), annealed (lane a runs (e)'s (a))
  sweep --envs "$ANNEALED_TASK" --algos ppo-noclip --adam-eps 0.125 --anneal-lr --snapshot-every 8 --seeds 1 2 \
      --out "$OUT/adam-eps-anneal" --store "$STORE/paper/adam-eps-anneal"
}

case "${LANE:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > "$OUT.lane-a.log" 2>&1 & lane_b > "$OUT.lane-b.log" 2>&1 & wait ;;
esac
