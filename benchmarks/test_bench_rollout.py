"""The PPO's rollout per step vs the same vector env stepped alone (1 env, 1 torch thread).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_rollout.py --benchmark-only -q

Group ``rollout <env>``: one iteration of the ``ppo`` preset's rollout (2048 steps, resets included).
``baseline_env_alone`` steps the factory's vector env and wrappers, built exactly as the PPO builds them
(``make_vector_env`` with the run's options), with a fixed array of actions; ``collect_rollout`` is the
PPO's rollout on the same kind of env: policy means, noise, storage, episode bookkeeping. Target: a ratio
≤ 1.5 (the conftest prints it).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import integrations
from common import mean_seconds
from robustgrad.ppo import preset
from robustgrad.ppo.agent import Actor
from robustgrad.ppo.train import Rollout, collect_rollout, env_options

ENVS = ["HalfCheetah-v5", "dm_control/cheetah-run-v0"]
ROUNDS = 10


def _envs(env_id: str):
    args = preset("ppo", env=env_id)
    envs = integrations.make_vector_env(integrations.resolve_env_id(env_id), args.num_envs, args.seed,
                                        **env_options(args))
    obs, _ = envs.reset(seed=args.seed)
    return args, envs, obs


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_baseline_env_alone(benchmark, env_id):
    args, envs, _ = _envs(env_id)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(args.steps_per_iteration, *envs.action_space.shape))
    actions = actions.astype(np.float32)

    def run() -> None:
        for action in actions:
            envs.step(action)

    benchmark.group = f"rollout {env_id}"
    benchmark.pedantic(run, rounds=ROUNDS, iterations=1, warmup_rounds=1)
    if mean_seconds(benchmark) is not None:
        benchmark.extra_info["us_per_step"] = 1e6 * mean_seconds(benchmark) / args.steps_per_iteration
    envs.close()


@pytest.mark.parametrize("env_id", ENVS)
def test_rollout_collect_rollout(benchmark, env_id):
    args, envs, obs = _envs(env_id)
    torch.manual_seed(args.seed)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    actor = Actor(obs_dim, act_dim)
    buf = Rollout(args.steps_per_iteration, args.num_envs, obs_dim, act_dim)
    state = {"obs": obs}

    def run() -> None:
        state["obs"] = collect_rollout(envs, actor, state["obs"], buf)

    benchmark.group = f"rollout {env_id}"
    benchmark.pedantic(run, rounds=ROUNDS, iterations=1, warmup_rounds=1)
    if mean_seconds(benchmark) is not None:
        benchmark.extra_info["us_per_step"] = 1e6 * mean_seconds(benchmark) / args.steps_per_iteration
    envs.close()
