"""Environment factories for robustgrad: Gymnasium MuJoCo, any registered Gymnasium id, dm-control via Shimmy.

``make_env`` / ``make_vector_env`` build an environment with the project's standard wrapper stack
(episode statistics, action clipping, observation normalisation, reward scaling, float32 flat
observations); ``get_normalization`` / ``set_normalization`` / ``freeze_normalization`` save,
restore and freeze the running statistics for checkpoints and evaluation.

Example:
    >>> import integrations
    >>> env = integrations.make_env("Hopper-v5", seed=0)
    >>> obs, info = env.reset()
    >>> obs.shape
    (11,)
"""

from integrations.factory import (
    freeze_normalization,
    get_normalization,
    make_env,
    make_vector_env,
    set_normalization,
)
from integrations.registry import MUJOCO_TASKS, UnknownEnvError, list_envs, resolve_env_id

__all__ = [
    "MUJOCO_TASKS",
    "UnknownEnvError",
    "freeze_normalization",
    "get_normalization",
    "list_envs",
    "make_env",
    "make_vector_env",
    "resolve_env_id",
    "set_normalization",
]
