"""RobustPPO's update vs SB3's PPO update on the same rollout (Stable-Baselines3, 1 torch thread).

    MUJOCO_GL=disable .venv/bin/python -m pytest benchmarks/test_bench_sb3.py --benchmark-only -q

Group ``sb3 update``: one ``train()`` call (10 epochs of 32 minibatches of 64 on a 2048-step rollout of
HalfCheetah-v5), SB3's PPO as the baseline, RobustPPO (Block-GMOM, 8 blocks) as the candidate. Both train from the
same weights on the same buffer each round (restored before each call), so only the update is timed.
"""

from __future__ import annotations

import copy

import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402

from common import mean_seconds, size  # noqa: E402
from integrations.sb3 import RobustPPO  # noqa: E402


def _trained_once(algo):
    torch.set_num_threads(1)
    n_steps = size(2048, 128)
    model = algo("MlpPolicy", "HalfCheetah-v5", n_steps=n_steps, batch_size=64, n_epochs=size(10, 1), seed=0,
                 device="cpu")
    model.learn(n_steps)  # one rollout in the buffer
    return model


@pytest.mark.parametrize("algo", [PPO, RobustPPO], ids=["baseline_sb3_ppo", "robust_ppo"])
def test_sb3_update(benchmark, algo, tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path))  # SB3's default logger folder, else one per run in /tmp
    model = _trained_once(algo)
    weights = copy.deepcopy(model.policy.state_dict())
    optimizer = copy.deepcopy(model.policy.optimizer.state_dict())

    def setup():
        model.policy.load_state_dict(weights)
        model.policy.optimizer.load_state_dict(optimizer)

    benchmark.group = "sb3 update"
    benchmark.pedantic(model.train, setup=setup, rounds=size(5, 1), iterations=1, warmup_rounds=size(1, 0))
    if mean_seconds(benchmark) is not None:
        benchmark.extra_info["ms_per_minibatch_step"] = 1e3 * mean_seconds(benchmark) / (10 * 32)
    model.get_env().close()
