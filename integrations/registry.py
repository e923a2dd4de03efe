"""Which environment ids the factory makes, and a clear error for those it cannot.

Gymnasium's registry is the source of truth: every registered id passes straight through. Two
families are tested here and listed by `list_envs` (`robustgrad-ppo --list-envs`):

- the Gymnasium MuJoCo **v5** tasks of the paper's lineage (`MUJOCO_TASKS`; the paper ran v2);
- the DeepMind Control Suite, `dm_control/<domain>-<task>-v0`: Shimmy registers these ids when it
  is imported, which Gymnasium 1.x no longer does on its own, so it is imported here, lazily, the
  first time such an id is looked up (dm-control and Shimmy are optional dependencies).

The paper's own versions (`HalfCheetah-v2` ...) are still registered by Gymnasium, as placeholders
that need mujoco-py; they are refused with a pointer to their v5 counterparts.
"""

from __future__ import annotations

import difflib
from typing import Literal, Optional

import gymnasium as gym

from robustgrad.families import DM_CONTROL_PREFIX, FAMILIES, MUJOCO_TASKS

__all__ = [
    "DM_CONTROL_PREFIX",
    "FAMILY_KEYS",
    "MUJOCO_TASKS",
    "UnknownEnvError",
    "dm_control_tasks",
    "list_envs",
    "resolve_env_id",
]

FAMILY_KEYS: tuple[str, ...] = tuple(FAMILIES)
"""The task families `list_envs` knows (`robustgrad.families`)."""

_MUJOCO_PY_VERSIONS = (2, 3)
_MAX_MATCHES = 5
_MATCH_CUTOFF = 0.6
_INSTALL_DM_CONTROL = "pip install 'dm-control==1.0.52' 'shimmy>=2,<3' (not Shimmy's gym-v21/v26 extras)"
_LIST_HINT = (
    "list the MuJoCo and dm-control tasks with `robustgrad-ppo --list-envs` "
    "(any other registered Gymnasium id works too)"
)


class UnknownEnvError(ValueError):
    """An environment id the factory cannot make: not registered (the message lists close matches), one
    of the paper's mujoco-py versions (v2/v3), or a `dm_control/` id without dm-control and Shimmy."""


def _import_shimmy() -> None:
    """Import Shimmy, which registers the `dm_control/...` ids in Gymnasium's registry.

    Raises:
        UnknownEnvError: Shimmy or dm-control is not installed (the message says how to install them).
    """
    try:
        # shimmy first: with neither installed, the message names shimmy
        # isort: off
        import shimmy  # noqa: F401  (registers the dm_control/ ids on import)
        import dm_control.suite  # noqa: F401  (Shimmy registers nothing without it)
        # isort: on
    except ImportError as exc:
        raise UnknownEnvError(
            f"dm-control tasks need the optional packages dm-control and shimmy ({exc}); {_INSTALL_DM_CONTROL}"
        ) from exc


def dm_control_tasks() -> list[str]:
    """The DeepMind Control Suite tasks (`dm_control.suite.ALL_TASKS`) as Shimmy's ids, sorted.

    Raises:
        UnknownEnvError: dm-control or Shimmy is not installed.

    Examples:
        >>> "dm_control/cheetah-run-v0" in dm_control_tasks()
        True
    """
    _import_shimmy()
    from dm_control import suite

    ids = (f"{DM_CONTROL_PREFIX}{domain}-{task}-v0" for domain, task in suite.ALL_TASKS)
    return sorted(env_id for env_id in ids if env_id in gym.registry)


def list_envs(family: Optional[Literal["mujoco", "dm_control"]] = None) -> list[str]:
    """The ids of the tasks the factory is tested on: `MUJOCO_TASKS`, then `dm_control_tasks`.

    Args:
        family: `"mujoco"` or `"dm_control"` for one family only; `None` for both.

    Raises:
        ValueError: an unknown `family`.
        UnknownEnvError: dm-control tasks asked for, and dm-control or Shimmy is not installed.

    Examples:
        >>> list_envs("mujoco")[:2]
        ['HalfCheetah-v5', 'Hopper-v5']
    """
    if family is not None and family not in FAMILY_KEYS:
        raise ValueError(f"family must be one of {', '.join(FAMILY_KEYS)} or None, got {family!r}")
    ids: list[str] = []
    if family in (None, "mujoco"):
        ids += MUJOCO_TASKS
    if family in (None, "dm_control"):
        ids += dm_control_tasks()
    return ids


def _is_mujoco_py_placeholder(spec: gym.envs.registration.EnvSpec) -> bool:
    """Gymnasium keeps the mujoco-py ids (`Hopper-v2`, `Hopper-v3`) registered with an entry point
    that only raises; gymnasium-robotics, if installed, replaces it with a real one (a string)."""
    return (
        spec.namespace is None
        and spec.version in _MUJOCO_PY_VERSIONS
        and f"{spec.name}-v5" in gym.registry
        and not isinstance(spec.entry_point, str)
    )


def _close_matches(env_id: str) -> list[str]:
    """Registered ids that look like `env_id` (case-insensitive), dm-control ones included if installed."""
    try:
        _import_shimmy()
    except UnknownEnvError:
        pass  # no dm-control: suggest from the ids there are
    candidates = {key.lower(): key for key, spec in gym.registry.items() if not _is_mujoco_py_placeholder(spec)}
    matches = difflib.get_close_matches(env_id.lower(), list(candidates), n=_MAX_MATCHES, cutoff=_MATCH_CUTOFF)
    return [candidates[match] for match in matches]


def resolve_env_id(env_id: str) -> str:
    """Return `env_id` if the factory can make it, else raise `UnknownEnvError`.

    A `dm_control/` id imports Shimmy first (its ids are registered on import).

    Raises:
        UnknownEnvError: `env_id` is not registered (the message lists close matches and how to list
            the tasks), is one of the paper's mujoco-py versions (the message names the v5 id), or
            is a `dm_control/` id and dm-control or Shimmy is not installed.

    Examples:
        >>> resolve_env_id("Hopper-v5")
        'Hopper-v5'
        >>> resolve_env_id("Hopper-v2")
        Traceback (most recent call last):
        ...
        integrations.registry.UnknownEnvError: 'Hopper-v2' is a mujoco-py version ...
    """
    if env_id.startswith(DM_CONTROL_PREFIX):
        _import_shimmy()
    spec = gym.registry.get(env_id)
    if spec is not None and _is_mujoco_py_placeholder(spec):
        raise UnknownEnvError(
            f"{env_id!r} is a mujoco-py version (the paper ran v2), which Gymnasium no longer ships; "
            f'use {spec.name}-v5 (docs/guide/ppo.md, "MuJoCo versions", lists how v5 differs from v2)'
        )
    if spec is not None:
        return env_id
    matches = _close_matches(env_id)
    hint = f"; close matches: {', '.join(matches)}" if matches else ""
    raise UnknownEnvError(f"unknown environment id {env_id!r}{hint}; {_LIST_HINT}")
