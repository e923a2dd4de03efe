"""One factory for every task: the project's standard stack of stock Gymnasium wrappers.

Innermost first, each wrapper with one job:

1. ``FlattenObservation`` when the observations are not already a flat vector (dm-control's Dict);
2. ``RecordEpisodeStatistics``: undiscounted return and length of each finished episode, read from
   ``info["episode"]`` (before any reward scaling, so they are the task's own returns);
3. ``ClipAction``: the Gaussian policy's actions are unbounded, the task's are not;
4. ``NormalizeObservation`` (running mean/std) then ``TransformObservation`` clipping to ``±obs_clip``;
   without normalisation, a ``TransformObservation`` that casts to float32;
5. ``NormalizeReward`` (divides by the running std of the discounted return, ``gamma``) then
   ``TransformReward`` clipping to ``±reward_clip``.

The vector counterpart steps its copies with ``SyncVectorEnv`` (on 2 cores ``AsyncVectorEnv`` is 2–5×
slower) in autoreset mode ``SAME_STEP``: an episode's last observation arrives in
``infos["final_obs"]`` (already normalised by that copy's wrappers) and the returned observation is
the next episode's first, so every step of a rollout is a real transition and a truncated episode
can be bootstrapped from V(final obs). Each copy keeps its own normalisation statistics.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import (
    ClipAction,
    FlattenObservation,
    NormalizeObservation,
    NormalizeReward,
    RecordEpisodeStatistics,
    TransformObservation,
    TransformReward,
)

from integrations.registry import resolve_env_id

__all__ = [
    "freeze_normalization",
    "get_normalization",
    "make_env",
    "make_vector_env",
    "set_normalization",
]


def _clip_observation(observation: np.ndarray, bound: float) -> np.ndarray:
    return np.clip(observation, -bound, bound)


def _to_float32(observation: np.ndarray) -> np.ndarray:
    return np.asarray(observation, dtype=np.float32)


def _clip_reward(reward: float, bound: float) -> float:
    return float(np.clip(reward, -bound, bound))


def make_env(
    env_id: str,
    seed: int | None = None,
    *,
    normalize_obs: bool = True,
    normalize_reward: bool = True,
    gamma: float = 0.99,
    obs_clip: float | None = 10.0,
    reward_clip: float | None = 10.0,
    clip_actions: bool = True,
) -> gym.Env:
    """Make one environment with the standard wrapper stack (module docstring).

    Args:
        env_id: any registered Gymnasium id, e.g. ``"HalfCheetah-v5"`` or ``"dm_control/cheetah-run-v0"``.
        seed: seeds the task's random generator and the action space, so that the first ``reset()``
            (without a seed) and every later one are reproducible; ``None`` leaves them unseeded.
        normalize_obs: running mean/std normalisation of observations.
        normalize_reward: scale rewards by the running std of the discounted return.
        gamma: discount of that return (use the agent's).
        obs_clip: clip normalised observations to ``±obs_clip``; ``None`` does not clip.
        reward_clip: clip scaled rewards to ``±reward_clip``; ``None`` does not clip.
        clip_actions: clip actions to the action space's bounds.

    Raises:
        UnknownEnvError: ``env_id`` is not registered (the message lists close matches).

    Example:
        >>> env = make_env("InvertedPendulum-v5", seed=0)
        >>> obs, info = env.reset()
        >>> obs.dtype, obs.shape
        (dtype('float32'), (4,))
    """
    env = gym.make(resolve_env_id(env_id))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    space = env.observation_space
    if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
        env = FlattenObservation(env)
    env = RecordEpisodeStatistics(env)
    if clip_actions:
        env = ClipAction(env)
    if normalize_obs:
        env = NormalizeObservation(env)
        if obs_clip is not None:
            env = TransformObservation(
                env, functools.partial(_clip_observation, bound=obs_clip), env.observation_space
            )
    else:
        low, high = env.observation_space.low, env.observation_space.high
        float_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        env = TransformObservation(env, _to_float32, float_space)
    if normalize_reward:
        env = NormalizeReward(env, gamma=gamma)
        if reward_clip is not None:
            env = TransformReward(env, functools.partial(_clip_reward, bound=reward_clip))
    return env


def make_vector_env(
    env_id: str, num_envs: int, seed: int | None = None, **options: Any
) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies of :func:`make_env` (copy ``i`` seeded ``seed + i``) in a ``SyncVectorEnv``.

    Autoreset mode is ``SAME_STEP`` (module docstring). ``options`` are :func:`make_env`'s.

    Example:
        >>> envs = make_vector_env("InvertedPendulum-v5", num_envs=2, seed=0)
        >>> obs, infos = envs.reset()
        >>> obs.shape
        (2, 4)
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    resolve_env_id(env_id)
    env_fns = [
        functools.partial(make_env, env_id, None if seed is None else seed + i, **options)
        for i in range(num_envs)
    ]
    return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def _find(env: gym.Env, wrapper_type: type) -> Any:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper_type):
            return env
        env = env.env
    return None


def get_normalization(env: gym.Env) -> dict[str, Any]:
    """The normalisation statistics of one wrapped environment, as numpy arrays and floats.

    Keys (present only where that wrapper is in the stack): ``"obs_rms"`` and ``"return_rms"``,
    each ``{"mean", "var", "count"}``, and ``"discounted_reward"`` (``NormalizeReward``'s running
    discounted return). For a vector env, call it on each of ``envs.envs``.
    """
    state: dict[str, Any] = {}
    obs_wrapper = _find(env, NormalizeObservation)
    if obs_wrapper is not None:
        rms = obs_wrapper.obs_rms
        state["obs_rms"] = {"mean": np.array(rms.mean), "var": np.array(rms.var), "count": float(rms.count)}
    reward_wrapper = _find(env, NormalizeReward)
    if reward_wrapper is not None:
        rms = reward_wrapper.return_rms
        state["return_rms"] = {"mean": np.array(rms.mean), "var": np.array(rms.var), "count": float(rms.count)}
        state["discounted_reward"] = float(np.asarray(reward_wrapper.discounted_reward).reshape(-1)[0])
    return state


def set_normalization(env: gym.Env, state: dict[str, Any]) -> None:
    """Restore statistics saved by :func:`get_normalization` into the same wrapper stack (exactly: copies
    keep the saved dtype, so a resumed run normalises bit for bit as the saved one did)."""
    obs_wrapper = _find(env, NormalizeObservation)
    if ("obs_rms" in state) != (obs_wrapper is not None):
        raise ValueError("saved normalisation statistics do not match the environment's wrappers (obs_rms)")
    if obs_wrapper is not None:
        rms = obs_wrapper.obs_rms
        rms.mean = np.array(state["obs_rms"]["mean"])
        rms.var = np.array(state["obs_rms"]["var"])
        rms.count = float(state["obs_rms"]["count"])
    reward_wrapper = _find(env, NormalizeReward)
    if ("return_rms" in state) != (reward_wrapper is not None):
        raise ValueError("saved normalisation statistics do not match the environment's wrappers (return_rms)")
    if reward_wrapper is not None:
        rms = reward_wrapper.return_rms
        rms.mean = np.array(state["return_rms"]["mean"])
        rms.var = np.array(state["return_rms"]["var"])
        rms.count = float(state["return_rms"]["count"])
        reward_wrapper.discounted_reward = np.array([float(state["discounted_reward"])])


def freeze_normalization(env: gym.Env, frozen: bool = True) -> None:
    """Stop (or, with ``frozen=False``, resume) updating the running statistics, e.g. for evaluation."""
    for wrapper_type in (NormalizeObservation, NormalizeReward):
        wrapper = _find(env, wrapper_type)
        if wrapper is not None:
            wrapper.update_running_mean = not frozen
