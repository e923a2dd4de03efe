"""Env steps/s through the factory vs the bare env, and the PPO loop on both families (1 env, 1 torch thread).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_envs.py --benchmark-only -q

Groups (the conftest prints each test's mean time over its group's ``baseline``):

- ``steps HalfCheetah-v5`` / ``steps dm_control/cheetah-run-v0``: STEPS steps of the same fixed
  random actions (resets included). ``baseline_bare`` is ``gym.make(id)`` (for dm-control: Shimmy's
  Dict of float64 observations); ``factory_raw`` the factory's stack without the running statistics
  (flatten, episode statistics, action clipping, float32); ``factory_full`` the default stack
  (plus observation normalisation and clipping, reward scaling and clipping). For dm-control,
  ``native_dm_control`` steps ``dm_control.suite`` directly and concatenates the observation dict:
  below 1 by the share of the step that Shimmy's conversion costs.
- ``ppo loop``: ``ppo`` preset, paper settings (2048 steps per iteration, 10 + 10 epochs of 32
  minibatches), ITERATIONS iterations; ``extra_info`` has the loop's steps/s and the rollout's share.
"""

from __future__ import annotations

import itertools
import statistics
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import pytest

import integrations
from common import mean_seconds, size
from robustgrad.ppo import preset, rundir
from robustgrad.ppo.train import train

STEPS = size(2000, 50)
ITERATIONS = size(3, 1)
_runs = itertools.count()


def _actions(act_dim: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1.0, 1.0, size=(STEPS, act_dim)).astype(np.float32)


def _gym_stepper(env: gym.Env) -> Callable[[], None]:
    actions = _actions(env.action_space.shape[0])
    env.reset(seed=0)

    def run() -> None:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()

    return run


def _native_dm_control_stepper(domain: str, task: str) -> Callable[[], None]:
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    actions = _actions(env.action_spec().shape[0])
    env.reset()

    def run() -> None:
        for action in actions:
            timestep = env.step(action)
            np.concatenate([np.ravel(value) for value in timestep.observation.values()]).astype(np.float32)
            if timestep.last():
                env.reset()

    return run


def _measure(benchmark, group: str, run: Callable[[], None]) -> None:
    benchmark.group = group
    benchmark.pedantic(run, rounds=10, iterations=1, warmup_rounds=1)
    if mean_seconds(benchmark) is not None:
        benchmark.extra_info["steps_per_s"] = STEPS / mean_seconds(benchmark)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "dm_control/cheetah-run-v0"])
def test_steps_baseline_bare(benchmark, env_id):
    integrations.resolve_env_id(env_id)  # imports Shimmy for the dm_control/ id
    _measure(benchmark, f"steps {env_id}", _gym_stepper(gym.make(env_id)))


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "dm_control/cheetah-run-v0"])
def test_steps_factory_raw(benchmark, env_id):
    env = integrations.make_env(env_id, seed=0, normalize_obs=False, normalize_reward=False)
    _measure(benchmark, f"steps {env_id}", _gym_stepper(env))


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "dm_control/cheetah-run-v0"])
def test_steps_factory_full(benchmark, env_id):
    _measure(benchmark, f"steps {env_id}", _gym_stepper(integrations.make_env(env_id, seed=0)))


def test_steps_native_dm_control(benchmark):
    _measure(benchmark, "steps dm_control/cheetah-run-v0", _native_dm_control_stepper("cheetah", "run"))


def _train(env_id: str, root: Path) -> list[dict]:
    run_dir = train(preset("ppo", env=env_id, total_steps=ITERATIONS * 2048, run_dir=str(root / f"run{next(_runs)}")))
    return rundir.read_jsonl(run_dir / rundir.METRICS)


def _measure_ppo(benchmark, env_id: str, root: Path) -> None:
    benchmark.group = "ppo loop"
    records = benchmark.pedantic(_train, args=(env_id, root), rounds=1, iterations=1)
    benchmark.extra_info["sps"] = records[-1]["global_step"] / sum(r["wall_s"] for r in records)
    benchmark.extra_info["rollout_s_per_iteration"] = statistics.median(r["time/rollout_s"] for r in records)
    benchmark.extra_info["update_s_per_iteration"] = statistics.median(r["time/update_s"] for r in records)
    print(f"\nppo on {env_id}: {benchmark.extra_info}")


def test_ppo_loop_baseline_halfcheetah(benchmark, tmp_path):
    _measure_ppo(benchmark, "HalfCheetah-v5", tmp_path)


def test_ppo_loop_dm_control_cheetah_run(benchmark, tmp_path):
    _measure_ppo(benchmark, "dm_control/cheetah-run-v0", tmp_path)
