"""Environment factories for robustgrad: Gymnasium MuJoCo v5, the DeepMind Control Suite (through Shimmy),
and any other registered Gymnasium id.

`make_env` / `make_vector_env` build an environment with the project's standard wrapper stack
(episode statistics, action clipping and optional rescaling, observation normalisation, reward
scaling, float32 flat observations); `get_normalization` / `set_normalization` /
`freeze_normalization` save, restore and freeze the running statistics for checkpoints and
evaluation; `list_envs` lists the tested tasks (what `robustgrad-ppo --list-envs` prints).

dm-control and Shimmy are optional: they are imported the first time a `dm_control/` id is used.

Examples:
    >>> import integrations
    >>> env = integrations.make_env("Hopper-v5", seed=0)
    >>> obs, info = env.reset()
    >>> obs.shape
    (11,)
    >>> env = integrations.make_env("dm_control/cartpole-swingup-v0", seed=0)
    >>> obs, info = env.reset()
    >>> obs.dtype, obs.shape
    (dtype('float32'), (5,))
"""

from integrations.factory import (
    freeze_normalization,
    get_normalization,
    make_env,
    make_vector_env,
    set_normalization,
)
from integrations.registry import (
    DM_CONTROL_PREFIX,
    FAMILY_KEYS,
    MUJOCO_TASKS,
    UnknownEnvError,
    dm_control_tasks,
    list_envs,
    resolve_env_id,
)
from integrations.wrappers import ClipObservation, IncrementalRunningMeanStd

__all__ = [
    "ClipObservation",
    "DM_CONTROL_PREFIX",
    "FAMILY_KEYS",
    "IncrementalRunningMeanStd",
    "MUJOCO_TASKS",
    "UnknownEnvError",
    "dm_control_tasks",
    "freeze_normalization",
    "get_normalization",
    "list_envs",
    "make_env",
    "make_vector_env",
    "resolve_env_id",
    "set_normalization",
]
