"""Which environment ids the factory knows, and a clear error for those it does not.

Gymnasium's registry is the source of truth: every registered id passes straight through. The ids of
DeepMind Control Suite tasks (``dm_control/<domain>-<task>-v0``) are registered by Shimmy, which
Gymnasium 1.x no longer loads on its own, so it is imported here before such an id is looked up.
"""

from __future__ import annotations

import difflib

import gymnasium as gym

__all__ = ["MUJOCO_TASKS", "UnknownEnvError", "list_envs", "resolve_env_id"]

MUJOCO_TASKS: tuple[str, ...] = (
    "HalfCheetah-v5",
    "Hopper-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
    "Swimmer-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Reacher-v5",
)
"""The Gymnasium MuJoCo v5 tasks of the paper's lineage (the paper ran their v2 versions)."""

_DM_CONTROL_PREFIX = "dm_control/"


class UnknownEnvError(ValueError):
    """Raised for an environment id that no registry holds; the message lists close matches."""


def _register_dm_control() -> None:
    """Import Shimmy so that its ``dm_control/...`` ids are in Gymnasium's registry."""
    import shimmy  # noqa: F401  (registers the dm_control/ ids on import)


def list_envs(*, dm_control: bool = False) -> list[str]:
    """All registered environment ids, sorted.

    Args:
        dm_control: also import Shimmy and list the DeepMind Control Suite ids.
    """
    if dm_control:
        _register_dm_control()
    return sorted(gym.registry)


def resolve_env_id(env_id: str) -> str:
    """Return ``env_id`` if it is registered, else raise :class:`UnknownEnvError` with close matches.

    Example:
        >>> resolve_env_id("Hopper-v5")
        'Hopper-v5'
    """
    if env_id.startswith(_DM_CONTROL_PREFIX):
        _register_dm_control()
    if env_id in gym.registry:
        return env_id
    matches = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
    hint = f"; close matches: {', '.join(matches)}" if matches else ""
    raise UnknownEnvError(
        f"unknown environment id {env_id!r}{hint}; list the available ids with `robustgrad-ppo --list-envs`"
    )
