"""Speed of the reference PPO on HalfCheetah-v5, 1 env, 1 torch thread (benchmarks, not timed tests).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_ppo.py --benchmark-only -q -s

- ``test_ppo_steps_per_second``: env steps/s of ``ppo`` over ITERATIONS iterations of 2048 steps
  (rollout + 10 value epochs + 10 policy epochs of 32 minibatches each). ``extra_info["sps"]`` counts
  the loop (sum of the iterations' wall_s); ``extra_info["sps_end_to_end"]`` includes start-up
  (imports excluded), logging and checkpoints. Target ≥ 1300 (a well-known single-file PPO: ~850 here).
- ``test_robust_vs_noclip_iteration_time``: median wall time per iteration of ``robust-ppo-noclip`` over
  ``ppo-noclip`` with autograd's step (``--no-explicit-update``: the step the robust estimators extend), all
  measured in this run: ROBUST_RUNS robust runs, each between two ppo-noclip runs; the median of their ratios
  (``extra_info["ratio"]``) and the pooled ratio. Target ≤ 1.25.
- ``test_update_step_explicit_vs_autograd``: one minibatch step of ``ppo`` (64 samples, HalfCheetah-v5's sizes)
  written out in NumPy (``robustgrad.ppo.explicit``) over autograd's step (the step before it), interleaved.
  Target ≤ 0.65.
- ``test_whole_run_vs_previous_release``: ``robustgrad-ppo --algo ppo --total-steps 20480`` on HalfCheetah-v5 as a
  whole process (start-up included), this checkout against the loop before the lean rollout and the written-out
  step (``PREVIOUS``, a git worktree under ``benchmarks/.previous/``, made on first use), alternating, ROUNDS
  rounds. Target: ≥ 1.5× faster.
"""

from __future__ import annotations

import itertools
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from common import interleaved_benchmark, size
from robustgrad.ppo import preset, rundir
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.train import actor_step, critic_step, make_optimizer, train

ENV = "HalfCheetah-v5"
ITERATIONS = size(10, 1)
ROBUST_RUNS = size(5, 1)
ROUNDS = size(3, 1)
PREVIOUS = "ce25e30"
"""The last commit before the lean rollout and the written-out step (the performance issue)."""
ROOT = Path(__file__).resolve().parents[1]
_runs = itertools.count()


def _train(algo: str, root: Path, **overrides) -> list[dict]:
    run_dir = train(preset(algo, env=ENV, total_steps=ITERATIONS * 2048, run_dir=str(root / f"run{next(_runs)}"),
                           **overrides))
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
    baseline = [_train("ppo-noclip", tmp_path, explicit_update=False)]
    robust = []
    for _ in range(ROBUST_RUNS):
        robust.append(_train("robust-ppo-noclip", tmp_path))
        baseline.append(_train("ppo-noclip", tmp_path, explicit_update=False))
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


def _steps(explicit: bool, network: str):
    """One `ppo` minibatch step of a fresh actor or critic on a fixed minibatch (obs 17, actions 6, 64 samples)."""
    args = preset("ppo", explicit_update=explicit)
    g = torch.Generator().manual_seed(0)
    obs, actions, adv = torch.randn(64, 17, generator=g), torch.randn(64, 6, generator=g), torch.randn(64, generator=g)
    torch.manual_seed(0)
    if network == "actor":
        actor = Actor(17, 6)
        with torch.no_grad():
            old_log_prob = gaussian_log_prob(actions, actor(obs), actor.log_std) + 0.1 * torch.randn(64, generator=g)
        step = actor_step(args, actor, make_optimizer(args, actor))
        return lambda: step(obs, actions, old_log_prob, adv)
    critic = Critic(17)
    with torch.no_grad():
        old_values = critic(obs) + 0.1 * torch.randn(64, generator=g)
    value_step = critic_step(args, critic, make_optimizer(args, critic))
    return lambda: value_step(obs, old_values, old_values + adv)


@pytest.mark.parametrize("network", ["actor", "critic"])
def test_update_step_explicit_vs_autograd(benchmark, network):
    benchmark.group = "update step"
    interleaved_benchmark(benchmark, _steps(True, network), _steps(False, network),
                          f"{network} step, written out / autograd")


LAUNCH = ("import sys; sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in type(f).__module__]; "
          "sys.path.insert(0, sys.argv.pop(1)); from robustgrad.ppo.cli import train_main; train_main()")
"""Run the CLI of the source tree in argv[1] (the editable install's import hook removed: it would import the
checkout whatever the path says)."""


def _previous_release() -> Path:
    worktree = ROOT / "benchmarks" / ".previous" / PREVIOUS
    if not (worktree / "robustgrad").is_dir():
        made = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(worktree), PREVIOUS],
                              capture_output=True, text=True)
        if made.returncode:
            pytest.skip(f"commit {PREVIOUS} is not in this clone (a shallow clone?): {made.stderr.strip()}")
    return worktree


def _whole_run(source: Path, run_dir: Path) -> float:
    command = [sys.executable, "-c", LAUNCH, str(source), "--env", ENV, "--algo", "ppo",
               "--total-steps", str(ITERATIONS * 2048), "--run-dir", str(run_dir)]
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    return time.perf_counter() - start


def test_whole_run_vs_previous_release(benchmark, tmp_path):
    previous = _previous_release()
    times: dict[str, list[float]] = {"previous": [], "this": []}
    for k in range(ROUNDS):
        for name, source in (("previous", previous), ("this", ROOT)):
            times[name].append(_whole_run(source, tmp_path / f"{name}{k}"))
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    speedups = [p / t for p, t in zip(times["previous"], times["this"])]
    benchmark.extra_info.update(previous_s=times["previous"], this_s=times["this"], speedups=speedups,
                                speedup_median=statistics.median(speedups))
    print(f"\nwhole run, {ITERATIONS * 2048} steps, previous release {PREVIOUS} / this checkout: {benchmark.extra_info}")
