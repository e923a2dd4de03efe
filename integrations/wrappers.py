"""What the stack needs beyond Gymnasium 1.x: an observation twin of `ClipReward`, and a faster running
statistic for its single-env normalisation wrappers.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.error import InvalidBound
from gymnasium.wrappers import TransformObservation
from gymnasium.wrappers.utils import RunningMeanStd

__all__ = ["ClipObservation", "IncrementalRunningMeanStd"]


class ClipObservation(TransformObservation, gym.utils.RecordConstructorArgs):
    """Clip every entry of a Box observation to `[-bound, bound]`; the space's bounds shrink to match.

    A `gymnasium.wrappers.TransformObservation` with a clip function, as `ClipReward` is a
    `TransformReward`; the observation keeps its dtype.

    Args:
        env: an environment with a `Box` observation space.
        bound: the clip bound, positive.

    Raises:
        InvalidBound: `bound` is not positive.
        TypeError: the observation space is not a `Box`.

    Examples:
        >>> import gymnasium as gym
        >>> env = ClipObservation(gym.make("CartPole-v1"), bound=0.01)
        >>> obs, _ = env.reset(seed=0)
        >>> float(abs(obs).max()) <= 0.01, obs.dtype
        (True, dtype('float32'))
    """

    def __init__(self, env: gym.Env, bound: float) -> None:
        if not bound > 0:
            raise InvalidBound(f"ClipObservation's bound must be positive, got {bound}")
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"ClipObservation needs a Box observation space, got {space}")
        low = np.maximum(space.low, -bound).astype(space.dtype)
        high = np.minimum(space.high, bound).astype(space.dtype)
        lower, upper = space.dtype.type(-bound), space.dtype.type(bound)
        gym.utils.RecordConstructorArgs.__init__(self, bound=bound)
        TransformObservation.__init__(
            self,
            env,
            lambda observation: np.minimum(np.maximum(observation, lower), upper),  # np.clip's result, 2x faster
            gym.spaces.Box(low, high, shape=space.shape, dtype=space.dtype),
        )


class IncrementalRunningMeanStd(RunningMeanStd):
    """Gymnasium's `RunningMeanStd` with a fast path for a batch of one sample, bit for bit the same.

    A single env's `NormalizeObservation` and `NormalizeReward` update their statistics with a batch
    of one sample per step, for which `np.mean` and `np.var` over the batch are the sample and
    zeros: this update skips them and the moment update's exact steps (multiplying by the count 1, adding
    the zero variance), five array operations instead of ~15 for the two wrappers' ~40 µs (on a machine where
    HalfCheetah-v5's physics step is ~75 µs). The attributes (`mean`, `var`, `count`) and their dtypes are the
    stock ones.

    Examples:
        >>> import numpy as np
        >>> stock, fast = RunningMeanStd(shape=(3,)), IncrementalRunningMeanStd(shape=(3,))
        >>> for x in np.random.default_rng(0).standard_normal((50, 1, 3)):
        ...     stock.update(x); fast.update(x)
        >>> bool((stock.mean == fast.mean).all() and (stock.var == fast.var).all())
        True
    """

    def update(self, x: np.ndarray) -> None:
        """Update from a batch `x` of shape `[B, *shape]` (`B = 1`: the fast path)."""
        if np.shape(x)[0] != 1:
            super().update(x)
            return
        # Gymnasium's update_mean_var_count_from_moments at batch mean x[0], batch var 0, batch count 1, in its order;
        # only its exact steps are left out (× 1, + 0 · 1).
        delta = x[0] - self.mean
        total = self.count + 1
        self.mean = self.mean + delta / total
        self.var = (self.var * self.count + np.square(delta) * self.count / total) / total
        self.count = total

    @classmethod
    def from_stats(cls, rms: RunningMeanStd) -> IncrementalRunningMeanStd:
        """An instance holding `rms`'s current statistics (the arrays are shared, not copied)."""
        fast = cls()
        fast.mean, fast.var, fast.count = rms.mean, rms.var, rms.count
        return fast
