"""One factory for every task: the project's standard stack of stock Gymnasium wrappers.

Innermost first, each wrapper with one job:

1. `FlattenObservation` when the observations are not already a flat vector (dm-control's Dict
   of float64 arrays, scalars included, becomes one float64 vector in key order);
2. `RecordEpisodeStatistics`: undiscounted return and length of each finished episode, read from
   `info["episode"]` (before any reward scaling, so they are the task's own returns);
3. `RescaleAction` to `[-1, 1]` (option, off by default: the paper's lineage acts in each task's
   own bounds), then `ClipAction`: the Gaussian policy's actions are unbounded, the task's are not
   (both for `Box` action spaces only; other spaces pass unchanged);
4. `NormalizeObservation` (running mean/std, float32 output) then `ClipObservation`
   to `±obs_clip`; without normalisation, a `TransformObservation` that casts to float32 where
   needed (its space's bounds cast first: Gymnasium's `DtypeObservation` warns on every float64 space);
5. `NormalizeReward` (divides by the running std of the discounted return, `gamma`) then
   `ClipReward` to `±reward_clip`.

Both normalisation wrappers keep their statistics in an
`IncrementalRunningMeanStd` (the stock update, faster for one sample
per step, bit for bit the same).

Seeding: `make_env(env_id, seed)` resets the bare task once with `seed` (so every later
`reset()` without a seed is reproducible) and seeds the wrapped env's action and observation
spaces; for dm-control, Shimmy's `reset(seed=...)` reseeds the task's `RandomState`. The time
limit is the task's: Gymnasium's `TimeLimit` (1000 steps; Reacher 50) or dm-control's own (1000
steps for the suite), which Shimmy reports as `truncated=True`, never as a termination.

The vector counterpart steps its copies with `SyncVectorEnv` (on 2 cores `AsyncVectorEnv` is 2–5×
slower) in autoreset mode `SAME_STEP`: an episode's last observation arrives in
`infos["final_obs"]` (already normalised by that copy's wrappers) and the returned observation is
the next episode's first, so every step of a rollout is a real transition and a truncated episode
can be bootstrapped from V(final obs). Each copy keeps its own normalisation statistics.
"""

from __future__ import annotations

import functools
import logging
import warnings
from typing import Any, Optional, cast

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import (
    ClipAction,
    ClipReward,
    FlattenObservation,
    NormalizeObservation,
    NormalizeReward,
    RecordEpisodeStatistics,
    RescaleAction,
    TransformObservation,
)

from integrations.registry import resolve_env_id
from integrations.wrappers import ClipObservation, IncrementalRunningMeanStd

__all__ = [
    "freeze_normalization",
    "get_normalization",
    "make_env",
    "make_vector_env",
    "set_normalization",
]


MUJOCO_DEPRECATION = "compiler attribute 'settotalmass' is deprecated"
"""A MuJoCo ≥ 4 warning that Gymnasium's HalfCheetah and dm-control's cheetah print when their models compile (their
XML sets `settotalmass`); harmless here, and printed once per env made (every run, every evaluation)."""


def mujoco_warning(message: str) -> None:
    """MuJoCo's warning handler while robustgrad makes envs: `MUJOCO_DEPRECATION` is dropped, any other
    warning becomes a Python `RuntimeWarning` (which `warnings` filters can then silence or raise)."""
    if MUJOCO_DEPRECATION not in message:
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def _install_mujoco_warning() -> None:
    """Route MuJoCo's warnings through `mujoco_warning` (unless the program has a handler of its own), and drop
    `MUJOCO_DEPRECATION` from the `absl` log, where dm-control's own handler sends MuJoCo's warnings."""
    if not any(isinstance(f, _DropDeprecation) for f in logging.getLogger("absl").filters):
        logging.getLogger("absl").addFilter(_DropDeprecation())
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(mujoco_warning)


class _DropDeprecation(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return MUJOCO_DEPRECATION not in record.getMessage()


def _check_options(gamma: float, obs_clip: Optional[float], reward_clip: Optional[float]) -> None:
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    for name, value in (("obs_clip", obs_clip), ("reward_clip", reward_clip)):
        if value is not None and not value > 0:
            raise ValueError(f"{name} must be positive or None, got {value}")


def _to_float32(observation: np.ndarray) -> np.ndarray:
    return np.asarray(observation, dtype=np.float32)


def _float32_box(space: gym.spaces.Box) -> gym.spaces.Box:
    return gym.spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)


def _wrap_actions(env: gym.Env, env_id: str, clip_actions: bool, rescale_actions: bool) -> gym.Env:
    """Step 3 of the stack: rescale to [-1, 1] (option), then clip to the (rescaled) bounds."""
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        if rescale_actions:
            raise ValueError(f"rescale_actions needs a Box action space; {env_id} has {space}")
        return env
    if rescale_actions:
        if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"rescale_actions needs finite action bounds; {env_id} has {space}")
        env = RescaleAction(env, np.full(space.shape, -1, space.dtype), np.full(space.shape, 1, space.dtype))
    if clip_actions:
        env = ClipAction(env)
    return env


def make_env(
    env_id: str,
    seed: Optional[int] = None,
    *,
    normalize_obs: bool = True,
    normalize_reward: bool = True,
    gamma: float = 0.99,
    obs_clip: Optional[float] = 10.0,
    reward_clip: Optional[float] = 10.0,
    clip_actions: bool = True,
    rescale_actions: bool = False,
) -> gym.Env:
    """Make one environment with the standard wrapper stack (module docstring).

    Args:
        env_id: a Gymnasium MuJoCo task (`"HalfCheetah-v5"`), a dm-control suite task
            (`"dm_control/cheetah-run-v0"`) or any other registered Gymnasium id.
        seed: seeds the task's random generator and the action and observation spaces, so that the
            first `reset()` (without a seed) and every later one are reproducible; `None` leaves
            them unseeded.
        normalize_obs: running mean/std normalisation of observations.
        normalize_reward: scale rewards by the running std of the discounted return.
        gamma: discount of that return (use the agent's), in `[0, 1]`.
        obs_clip: clip normalised observations to `±obs_clip` (positive); `None` does not clip;
            no effect without `normalize_obs`.
        reward_clip: clip scaled rewards to `±reward_clip` (positive); `None` does not clip; no
            effect without `normalize_reward`.
        clip_actions: clip actions to the action space's bounds.
        rescale_actions: map `[-1, 1]` affinely onto the task's action bounds first, so that the
            policy acts in `[-1, 1]` on every task (e.g. Humanoid's ±0.4, InvertedPendulum's ±3).

    Returns:
        The wrapped environment: flat float32 observations; `info["episode"]` at episode ends.

    Raises:
        UnknownEnvError: `env_id` cannot be made (the message lists close matches).
        ValueError: an option out of range (the message names it, its range and its value).

    Examples:
        >>> env = make_env("InvertedPendulum-v5", seed=0)
        >>> obs, info = env.reset()
        >>> obs.dtype, obs.shape
        (dtype('float32'), (4,))
    """
    _check_options(gamma, obs_clip, reward_clip)
    _install_mujoco_warning()
    env = gym.make(resolve_env_id(env_id))
    if seed is not None:
        env.reset(seed=seed)
    space = env.observation_space
    if not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1):
        env = FlattenObservation(env)
    env = RecordEpisodeStatistics(env)
    env = _wrap_actions(env, env_id, clip_actions, rescale_actions)
    if normalize_obs:
        obs_normalizer = NormalizeObservation(env)
        obs_normalizer.obs_rms = IncrementalRunningMeanStd.from_stats(obs_normalizer.obs_rms)
        env = obs_normalizer
        if obs_clip is not None:
            env = ClipObservation(env, obs_clip)
    elif env.observation_space.dtype != np.float32:
        box = cast(gym.spaces.Box, env.observation_space)  # a Box: flattened above otherwise
        env = TransformObservation(env, _to_float32, _float32_box(box))
    if normalize_reward:
        reward_normalizer = NormalizeReward(env, gamma=gamma)
        reward_normalizer.return_rms = IncrementalRunningMeanStd.from_stats(reward_normalizer.return_rms)
        env = reward_normalizer
        if reward_clip is not None:
            env = ClipReward(env, -reward_clip, reward_clip)
    if seed is not None:
        env.action_space.seed(seed)
        env.observation_space.seed(seed)
    return env


def make_vector_env(env_id: str, num_envs: int, seed: Optional[int] = None, **options: Any) -> gym.vector.SyncVectorEnv:
    """`num_envs` copies of `make_env` (copy `i` seeded `seed + i`) in a `SyncVectorEnv`.

    Autoreset mode is `SAME_STEP` (module docstring). `options` are `make_env`'s.

    Raises:
        UnknownEnvError: `env_id` cannot be made. ValueError: `num_envs` < 1 or a bad option.

    Examples:
        >>> envs = make_vector_env("InvertedPendulum-v5", num_envs=2, seed=0)
        >>> obs, infos = envs.reset()
        >>> obs.shape
        (2, 4)
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    resolve_env_id(env_id)
    env_fns = [
        functools.partial(make_env, env_id, None if seed is None else seed + i, **options) for i in range(num_envs)
    ]
    envs = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    if seed is not None:
        envs.action_space.seed(seed)
    return envs


def _find(env: gym.Env, wrapper_type: type) -> Any:
    if isinstance(env, gym.vector.VectorEnv):
        raise TypeError(f"pass one environment, not a {type(env).__name__}: call it on each of envs.envs")
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper_type):
            return env
        env = env.env
    return None


def _rms_state(rms: Any) -> dict[str, Any]:
    return {"mean": np.array(rms.mean), "var": np.array(rms.var), "count": float(rms.count)}


def _restore_rms(rms: Any, saved: dict[str, Any], key: str) -> None:
    mean, var = np.array(saved["mean"]), np.array(saved["var"])
    if mean.shape != np.shape(rms.mean) or var.shape != np.shape(rms.var):
        raise ValueError(
            f"saved {key} has shape {mean.shape}, the environment's {np.shape(rms.mean)}: statistics of another task?"
        )
    rms.mean, rms.var, rms.count = mean, var, float(saved["count"])


def _check_matches(state: dict[str, Any], key: str, wrapper: Any, option: str) -> None:
    if (key in state) != (wrapper is not None):
        saved = "hold" if key in state else "lack"
        built = "without" if wrapper is None else "with"
        raise ValueError(
            f"the saved normalisation statistics {saved} {key}, the environment was made {built} "
            f"{option}: make it with the run's options"
        )


def get_normalization(env: gym.Env) -> dict[str, Any]:
    """The normalisation statistics of one wrapped environment, as numpy arrays and floats.

    Keys (present only where that wrapper is in the stack): `"obs_rms"` and `"return_rms"`,
    each `{"mean", "var", "count"}`, and `"discounted_reward"` (`NormalizeReward`'s running
    discounted return). For a vector env, call it on each of `envs.envs`.

    Raises:
        TypeError: `env` is a vector env.

    Examples:
        >>> env = make_env("InvertedPendulum-v5", seed=0)
        >>> _ = env.reset()
        >>> state = get_normalization(env)
        >>> sorted(state), state["obs_rms"]["count"] > 1
        (['discounted_reward', 'obs_rms', 'return_rms'], True)
    """
    state: dict[str, Any] = {}
    obs_wrapper = _find(env, NormalizeObservation)
    if obs_wrapper is not None:
        state["obs_rms"] = _rms_state(obs_wrapper.obs_rms)
    reward_wrapper = _find(env, NormalizeReward)
    if reward_wrapper is not None:
        state["return_rms"] = _rms_state(reward_wrapper.return_rms)
        state["discounted_reward"] = float(np.asarray(reward_wrapper.discounted_reward).reshape(-1)[0])
    return state


def set_normalization(env: gym.Env, state: dict[str, Any]) -> None:
    """Restore statistics saved by `get_normalization` into the same wrapper stack.

    Exactly: copies keep the saved dtype, so a resumed run normalises bit for bit as the saved one did.

    Raises:
        ValueError: the stack lacks a wrapper whose statistics were saved (or the reverse), or the
            saved shapes are another task's.
        TypeError: `env` is a vector env.
    """
    obs_wrapper = _find(env, NormalizeObservation)
    reward_wrapper = _find(env, NormalizeReward)
    _check_matches(state, "obs_rms", obs_wrapper, "normalize_obs")
    _check_matches(state, "return_rms", reward_wrapper, "normalize_reward")
    if obs_wrapper is not None:
        _restore_rms(obs_wrapper.obs_rms, state["obs_rms"], "obs_rms")
    if reward_wrapper is not None:
        _restore_rms(reward_wrapper.return_rms, state["return_rms"], "return_rms")
        reward_wrapper.discounted_reward = np.array([float(state["discounted_reward"])])


def freeze_normalization(env: gym.Env, frozen: bool = True) -> None:
    """Stop (or, with `frozen=False`, resume) updating the running statistics, e.g. for evaluation.

    Raises:
        TypeError: `env` is a vector env (freeze each of `envs.envs`).
    """
    for wrapper_type in (NormalizeObservation, NormalizeReward):
        wrapper = _find(env, wrapper_type)
        if wrapper is not None:
            wrapper.update_running_mean = not frozen
