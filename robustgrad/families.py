"""The task families, defined once: what `integrations` lists and makes, and what the results tables pool.

A family is a name (the key), a display name for tables, and its members: the Gymnasium MuJoCo v5 tasks of the
paper's lineage by id, the DeepMind Control Suite by its id prefix (Shimmy's `dm_control/<domain>-<task>-v0`).
Dependency-free: importing it imports neither Gymnasium nor torch.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DM_CONTROL_PREFIX", "FAMILIES", "MUJOCO_TASKS", "OTHER", "TITLES", "Family", "family_of"]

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
DM_CONTROL_PREFIX = "dm_control/"
"""Namespace of the ids that Shimmy registers for dm-control."""


@dataclass(frozen=True)
class Family:
    """A task family: its display name, and its members by id (`tasks`) or by id prefix (`prefix`)."""

    title: str
    tasks: tuple[str, ...] = ()
    prefix: str = ""

    def holds(self, env_id: str) -> bool:
        """Whether `env_id` is one of the family's tasks."""
        return env_id in self.tasks or bool(self.prefix) and env_id.startswith(self.prefix)


FAMILIES: dict[str, Family] = {
    "mujoco": Family("MuJoCo", tasks=MUJOCO_TASKS),
    "dm_control": Family("dm-control", prefix=DM_CONTROL_PREFIX),
}
"""The families, by key, in the order tables print them."""
TITLES: dict[str, str] = {key: family.title for key, family in FAMILIES.items()}
"""The families' display names, by key."""
OTHER = "other"
"""The family of an id that no family holds (any other registered Gymnasium id): pooled with none."""


def family_of(env_id: str) -> str:
    """The key of the family that holds `env_id`, else `OTHER`.

    Examples:
        >>> family_of("Hopper-v5"), family_of("dm_control/cheetah-run-v0"), family_of("CartPole-v1")
        ('mujoco', 'dm_control', 'other')
    """
    return next((key for key, family in FAMILIES.items() if family.holds(env_id)), OTHER)
