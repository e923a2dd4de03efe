"""Evaluate a trained run: deterministic (mean-action) episodes with frozen normalisation statistics."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional, cast

import numpy as np
import torch

import integrations
from robustgrad.ppo import checkpoints, rundir
from robustgrad.ppo.agent import Actor
from robustgrad.ppo.train import env_options

if TYPE_CHECKING:
    import gymnasium as gym

__all__ = ["evaluate"]


def evaluate(
    run_dir: str | Path,
    episodes: int = 10,
    *,
    seed: Optional[int] = None,
    progress: Optional[Callable[[int, float, int], None]] = None,
) -> dict[str, Any]:
    """Run `episodes` episodes of the checkpoint's policy mean μ(s) and return their returns.

    The environment has the run's wrapper stack, with the observation statistics of the first
    training copy loaded from the checkpoint and frozen; returns are the task's own
    (`RecordEpisodeStatistics`, before reward scaling).

    Args:
        run_dir: a run directory with config.json and checkpoint.pt.
        episodes: number of episodes (positive).
        seed: seed of the evaluation environment; default the run's seed.
        progress: called with (episode index, return, length) after each episode.

    Returns:
        `{"mean_return", "std_return", "episodes", "returns"}`.

    Raises:
        RunDirError: `run_dir` holds no run. CheckpointError: no or a corrupt checkpoint.
        ValueError: `episodes` is not positive.
    """
    if episodes < 1:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    run_dir = Path(run_dir)
    args = rundir.config_from_dict(rundir.read_config(run_dir))
    checkpoint = checkpoints.load_checkpoint(run_dir / rundir.CHECKPOINT)
    if checkpoint is None:
        raise checkpoints.CheckpointError(f"{run_dir} has no {rundir.CHECKPOINT} yet (no iteration finished)")
    env = integrations.make_env(args.env, seed=args.seed if seed is None else seed, **env_options(args))
    integrations.set_normalization(env, checkpoints.to_arrays(checkpoint["normalization"][0]))
    integrations.freeze_normalization(env)
    obs_space, act_space = cast("gym.spaces.Box", env.observation_space), cast("gym.spaces.Box", env.action_space)
    actor = Actor(obs_space.shape[0], act_space.shape[0])  # Box spaces, as in training
    actor.load_state_dict(checkpoint["actor"])
    returns: list[float] = []
    try:
        for episode in range(episodes):
            obs, _ = env.reset()
            while True:
                with torch.inference_mode():
                    action = actor(torch.from_numpy(obs).unsqueeze(0)).squeeze(0).numpy()
                obs, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    returns.append(float(info["episode"]["r"]))
                    if progress is not None:
                        progress(episode, returns[-1], int(info["episode"]["l"]))
                    break
    finally:
        env.close()
    return {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": episodes,
        "returns": returns,
    }
