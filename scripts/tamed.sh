#!/usr/bin/env bash
# The runs of docs/RESULTS.md's "Which aggregator tames PPO-NoClip": 76 runs of 1,000,000 steps (Table 1 settings,
# constant lr unless --anneal-lr), each recorded in the results store as it finishes. Two lanes of one worker each
# run side by side (two cores), each a list of sweeps in order of importance; resumable like scripts/evidence.sh
# (a run the store records is never run again, an interrupted one continues from its checkpoint); a sweep with a
# failed run is reported and the lane goes on. ~30 core-hours, ~15 h on a 2-core machine.
# OUT=DIR the run directories, STORE=DIR the store; LANE=a or LANE=b runs one lane only (in the foreground).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-disable}
OUT=${OUT:-runs/tamed}
STORE=${STORE:-docs/results}
MUJOCO=(Hopper-v5 HalfCheetah-v5 Walker2d-v5)
DM_CONTROL=(dm_control/cheetah-run-v0 dm_control/walker-walk-v0)
ROBUST=(--algos robust-ppo-noclip)
mkdir -p "$(dirname "$OUT")"

sweep() {
  .venv/bin/robustgrad-sweep --total-steps 1000000 --probe --workers 1 "$@" || echo "a run failed in: sweep $*" >&2
}

estimator() {
  # 2. one estimator on the tasks given: estimator "SEED..." AGGREGATOR TASK... (the clipped mean at c = 1 and 2)
  local seeds aggregator=$2
  read -ra seeds <<< "$1"
  shift 2
  local options=(--aggregator "$aggregator")
  if [[ $aggregator == clipped-mean ]]; then options+=(--clip-factor 1 2); fi
  sweep --envs "$@" "${ROBUST[@]}" "${options[@]}" --seeds "${seeds[@]}" \
      --out "$OUT/$aggregator" --store "$STORE/tamed/$aggregator"
}

lane_a() {
  # 1. the mechanism: Block-GMOM with the log-std on the plain mean (3 MuJoCo x 3 seeds, 2 dm-control x 2)
  sweep --envs "${MUJOCO[@]}" "${ROBUST[@]}" --log-std-aggregator mean --seeds 1 2 3 \
      --out "$OUT/logstd-mean" --store "$STORE/tamed/logstd-mean"
  sweep --envs "${DM_CONTROL[@]}" "${ROBUST[@]}" --log-std-aggregator mean --seeds 1 2 \
      --out "$OUT/logstd-mean" --store "$STORE/tamed/logstd-mean"
  # 2. seed 2 of the screening, shared with lane B and before the grid: it picks the two estimators that go on
  estimator 2 coordinate-median "${MUJOCO[@]}"
  estimator 2 trimmed-mean Walker2d-v5
  #    the two best by IQM over both seeds on every task with the full seeds (lane B: dm-control): the trimmed
  #    mean (0.48) and the coordinate median (0.35; the clipped mean 0.31 at c = 2, 0.20 at c = 1)
  estimator "1 2 3" coordinate-median "${MUJOCO[@]}"
  estimator "1 2 3" trimmed-mean "${MUJOCO[@]}"
  # 4. the lineage-faithful grid: PPO with the lr annealed, as the paper's code base does, and C6 on that schedule
  sweep --envs "${MUJOCO[@]}" --algos ppo --anneal-lr --seeds 1 2 3 --out "$OUT/anneal" \
      --store "$STORE/anneal"
  sweep --envs "${DM_CONTROL[@]}" --algos ppo --anneal-lr --seeds 1 2 --out "$OUT/anneal" \
      --store "$STORE/anneal"
  sweep --envs HalfCheetah-v5 --algos ppo-noclip robust-ppo-noclip --anneal-lr --seeds 1 2 3 \
      --out "$OUT/anneal" --store "$STORE/anneal"
}

lane_b() {
  # 2. the screening on the 3 MuJoCo tasks, one seed at a time over every estimator (a verdict on all four early)
  for aggregator in clipped-mean coordinate-median trimmed-mean; do estimator 1 "$aggregator" "${MUJOCO[@]}"; done
  estimator 2 clipped-mean "${MUJOCO[@]}"
  estimator 2 trimmed-mean Hopper-v5 HalfCheetah-v5
  estimator "1 2" coordinate-median "${DM_CONTROL[@]}"
  estimator "1 2" trimmed-mean "${DM_CONTROL[@]}"
  # 3. PPO-NoClip again with snapshots (App. E protocol settings of scripts/evidence.sh), for the mechanism's
  #    sample-by-sample analysis (examples/estimators_on_snapshots.py); no record: the store has these runs in main/.
  #    Seed 1's rows were measured first; the example's --out merges these runs' rows into the same file.
  sweep --envs "${MUJOCO[@]}" --algos ppo-noclip --snapshot-every 8 --seeds 2 3 --out "$OUT/snapshots"
}

case "${LANE:-both}" in
  a) lane_a ;;
  b) lane_b ;;
  both) lane_a > "$OUT.lane-a.log" 2>&1 & lane_b > "$OUT.lane-b.log" 2>&1 & wait ;;
esac
