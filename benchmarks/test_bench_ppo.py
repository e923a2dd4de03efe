"""Speed of the reference PPO on HalfCheetah-v5, 1 env, 1 torch thread (benchmarks, not timed tests).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_ppo.py --benchmark-only -q -s

- ``test_ppo_steps_per_second``: env steps/s of ``ppo`` over ITERATIONS iterations of 2048 steps
  (rollout + 10 value epochs + 10 policy epochs of 32 minibatches each). ``extra_info["sps"]`` counts
  the loop (sum of the iterations' wall_s); ``extra_info["sps_end_to_end"]`` includes start-up
  (imports excluded), logging and checkpoints. Target ≥ 1300 (a well-known single-file PPO: ~850 here).
- ``test_robust_vs_noclip_iteration_time``: median wall time per iteration of ``robust-ppo-noclip`` over
  ``ppo-noclip``, all measured in this run: ROBUST_RUNS robust runs, each between two ppo-noclip runs; the median
  of their ratios (``extra_info["ratio"]``) and the pooled ratio. Target ≤ 1.25.
"""

from __future__ import annotations

import itertools
import statistics
from pathlib import Path

from common import size
from robustgrad.ppo import preset, rundir
from robustgrad.ppo.train import train

ENV = "HalfCheetah-v5"
ITERATIONS = size(10, 1)
ROBUST_RUNS = size(5, 1)
_runs = itertools.count()


def _train(algo: str, root: Path) -> list[dict]:
    run_dir = train(preset(algo, env=ENV, total_steps=ITERATIONS * 2048, run_dir=str(root / f"run{next(_runs)}")))
    return rundir.read_jsonl(run_dir / rundir.METRICS)


def test_ppo_steps_per_second(benchmark, tmp_path):
    records = benchmark.pedantic(_train, args=("ppo", tmp_path), rounds=1, iterations=1)
    steps = records[-1]["global_step"]
    benchmark.extra_info["sps"] = steps / sum(record["wall_s"] for record in records)
    if benchmark.stats is not None:
        benchmark.extra_info["sps_end_to_end"] = steps / benchmark.stats.stats.max
    benchmark.extra_info["rollout_s_per_iteration"] = statistics.median(r["time/rollout_s"] for r in records)
    benchmark.extra_info["update_s_per_iteration"] = statistics.median(r["time/update_s"] for r in records)
    print(f"\nppo on {ENV}: {benchmark.extra_info}")


def _median_wall(records: list[dict]) -> float:
    return statistics.median(record["wall_s"] for record in records)


def test_robust_vs_noclip_iteration_time(benchmark, tmp_path):
    # this machine's speed drifts between minutes: ppo-noclip and robust runs alternate, each robust run is compared
    # with the mean of the ppo-noclip runs before and after it, and the median of those ratios is reported (a slow
    # minute during one run moves one ratio); the pooled ratio over all iterations is reported too
    baseline = [_train("ppo-noclip", tmp_path)]
    robust = []
    for _ in range(ROBUST_RUNS):
        robust.append(_train("robust-ppo-noclip", tmp_path))
        baseline.append(_train("ppo-noclip", tmp_path))
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    ratios = [_median_wall(run) / statistics.fmean([_median_wall(before), _median_wall(after)])
              for run, before, after in zip(robust, baseline, baseline[1:])]
    pooled_noclip, pooled_robust = (_median_wall([r for run in runs for r in run]) for runs in (baseline, robust))
    benchmark.extra_info.update(
        ratio=statistics.median(ratios), ratios=ratios, pooled_ratio=pooled_robust / pooled_noclip,
        noclip_wall_s=pooled_noclip, robust_wall_s=pooled_robust,
        noclip_update_s=statistics.median(r["time/update_s"] for run in baseline for r in run),
        robust_update_s=statistics.median(r["time/update_s"] for run in robust for r in run),
    )
    print(f"\nrobust-ppo-noclip / ppo-noclip wall time per iteration: {benchmark.extra_info}")
