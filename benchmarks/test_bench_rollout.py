"""The PPO's rollout per step vs the bare task's step (1 env, 1 torch thread).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_rollout.py --benchmark-only -q -s

Group ``rollout <env>``, one iteration of the ``ppo`` preset's rollout (2048 steps, resets included) in three costs:
``baseline_bare_env`` steps the task itself (``gym.make(env).unwrapped``: no wrappers, no time limit) with a fixed
array of actions; ``env_stack`` steps the PPO's vector env alone (``train.make_envs``: the wrappers, the
normalisation, ``SyncVectorEnv``); ``collect_rollout`` is the PPO's rollout on that env: policy means, noise,
storage, episode bookkeeping. ``test_rollout_interleaved`` times the rollout against the bare step in alternating
blocks of 8 × 256 steps (thread CPU time, so a busy machine moves both alike). Target: rollout ≤ 2.5× the bare step.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import integrations
from common import interleaved_benchmark, mean_seconds, size
from robustgrad.ppo import preset
from robustgrad.ppo.agent import Actor
from robustgrad.ppo.train import Rollout, collect_rollout, make_envs

ENVS = ["HalfCheetah-v5", "dm_control/cheetah-run-v0"]
ROUNDS = 10
BLOCK = 256


def _bare(env_id: str, steps: int):
    """The bare task, reset with seed 1, and a function stepping it through `steps` fixed actions."""
    env = gym.make(integrations.resolve_env_id(env_id)).unwrapped
    env.reset(seed=1)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(steps, *env.action_space.shape)).astype(np.float32)

    def run() -> None:
        for action in actions:
            if env.step(action)[2]:
                env.reset()

    return env, run


def _rollout(env_id: str, steps: int):
    """The PPO's vector env and actor, and a function collecting a rollout of `steps` steps."""
    args = preset("ppo", env=env_id)
    envs = make_envs(args, integrations.resolve_env_id(env_id))
    state = {"obs": envs.reset(seed=args.seed)[0]}
    torch.manual_seed(args.seed)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    actor, buf = Actor(obs_dim, act_dim), Rollout(steps, args.num_envs, obs_dim, act_dim)

    def run() -> None:
        state["obs"] = collect_rollout(envs, actor, state["obs"], buf)

    return envs, run


def _stack(env_id: str, steps: int):
    """The PPO's vector env alone, and a function stepping it through `steps` fixed actions."""
    args = preset("ppo", env=env_id)
    envs = make_envs(args, integrations.resolve_env_id(env_id))
    envs.reset(seed=args.seed)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(steps, *envs.action_space.shape)).astype(np.float32)

    def run() -> None:
        for action in actions:
            envs.step(action)

    return envs, run


def _time_rounds(benchmark, env_id: str, make) -> None:
    """Time ROUNDS rounds of one 2048-step iteration of `make(env_id, steps)`'s function, then close its env."""
    steps = size(2048, 8)
    env, run = make(env_id, steps)
    benchmark.group = f"rollout {env_id}"
    benchmark.pedantic(run, rounds=size(ROUNDS, 1), iterations=1, warmup_rounds=1)
    if mean_seconds(benchmark) is not None:
        benchmark.extra_info["us_per_step"] = 1e6 * mean_seconds(benchmark) / steps
    env.close()


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_baseline_bare_env(benchmark, env_id):
    _time_rounds(benchmark, env_id, _bare)


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_env_stack(benchmark, env_id):
    _time_rounds(benchmark, env_id, _stack)


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_collect_rollout(benchmark, env_id):
    _time_rounds(benchmark, env_id, _rollout)


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_interleaved(benchmark, env_id):
    steps = size(BLOCK, 8)
    env, bare = _bare(env_id, steps)
    envs, rollout = _rollout(env_id, steps)
    benchmark.group = f"rollout {env_id} interleaved"
    interleaved_benchmark(benchmark, rollout, bare, f"rollout / bare step, {env_id}", warmup=size(4, 1),
                          blocks=10, calls=8, skip=1)
    env.close()
    envs.close()
