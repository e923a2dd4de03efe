"""The off-policy protocol (App. E) at stages chosen after the run, from its snapshots.

The paper measures the per-sample gradients at every value and policy step of one iteration at three
stages of training: initialisation, the iteration where the agent reaches ~50 % of its maximum return,
and its maximum return. The last two are known only once the run is over, so a run trained with
`--snapshot-every P` keeps the state its updates start from (`robustgrad.ppo.snapshots`), and

- `stages` picks the three iterations from the run's returns (below);
- `replay` replays a snapshot's value and policy phases with the probe on. The records equal,
  bit for bit, those that `--probe-offpolicy-at K` writes during the run: same networks, optimizer
  states, batch and minibatch permutations, and the probe's seeded directions;
- `measure_stages` does both and writes `RUN_DIR/offpolicy.jsonl` (`robustgrad-offpolicy`).

**Stages.** R_t is the mean episodic return of iteration t (carried forward over iterations that finish no
episode), smoothed by a centred moving mean over `SMOOTH` iterations. `init` is iteration 1;
`max` is the iteration of the largest smoothed return; `half` is the first iteration whose smoothed
return has covered half the way from the start to that maximum, R_t ≥ R_1 + ½ (R_max − R_1) (the paper's
"50 % of maximum reward", measured from where the run starts, since MuJoCo returns can be negative).
Each is then moved to the nearest iteration that has a snapshot (the earlier on a tie).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch

from robustgrad.ppo import rundir, snapshots
from robustgrad.ppo.agent import Actor, Critic
from robustgrad.ppo.analysis import TailProtocol
from robustgrad.ppo.rundir import OFFPOLICY
from robustgrad.ppo.train import Batch, make_optimizer, policy_phase, value_phase

__all__ = ["SMOOTH", "measure_stages", "replay", "stages"]

SMOOTH = 9
"""Width in iterations of the centred moving mean of the returns that the stages are read from."""


def _smoothed(returns: Sequence[Optional[float]]) -> np.ndarray:
    """Carry the last return forward over None (the first one back), then a centred moving mean (shorter at the
    ends)."""
    carried, last = np.empty(len(returns)), np.nan
    for i, value in enumerate(returns):
        last = last if value is None else float(value)
        carried[i] = last
    finite = np.flatnonzero(np.isfinite(carried))
    if len(finite):  # before the first finished episode: that episode's return
        carried[: finite[0]] = carried[finite[0]]
    else:  # no episode finished at all: a flat curve
        carried[:] = 0.0
    kernel = np.ones(SMOOTH)
    return np.convolve(carried, kernel, "same") / np.convolve(np.ones(len(carried)), kernel, "same")


def stages(returns: Sequence[Optional[float]], available: Sequence[int]) -> dict[str, int]:
    """The iterations of the three stages (module docstring) for per-iteration `returns` (iteration 1 first).

    Examples:
        >>> stages([0.0] * 10 + [10.0] * 10 + [20.0] * 30, available=range(1, 51, 4))
        {'init': 1, 'half': 13, 'max': 25}

    Raises:
        ValueError: no returns, or no available iteration.
    """
    if not len(returns) or not len(available):
        raise ValueError("stages need the run's returns and at least one snapshot iteration")
    smooth = _smoothed(returns)
    best = int(np.argmax(smooth))
    half = int(np.flatnonzero(smooth >= smooth[0] + 0.5 * (smooth[best] - smooth[0]))[0])
    have = np.asarray(sorted(available))

    def nearest(iteration: int) -> int:
        return int(have[np.argmin(np.abs(have - iteration))])

    return {"init": nearest(1), "half": nearest(half + 1), "max": nearest(best + 1)}


def replay(run_dir: str | Path, iteration: int) -> list[dict[str, Any]]:
    """Replay the update of `iteration` from its snapshot with the off-policy probe on; return the records.

    Runs in the calling process's torch settings (the run's `torch_threads`, 1 by default, gives the
    run's numbers). The run directory is only read.

    Raises:
        SnapshotError: the iteration has no snapshot. RunDirError: no run in `run_dir`.
    """
    run_dir = Path(run_dir)
    args = rundir.config_from_dict(rundir.read_config(run_dir))
    state = snapshots.load(run_dir, iteration)
    batch = Batch(**state["batch"])
    actor, critic = Actor(batch.obs.shape[1], batch.actions.shape[1]), Critic(batch.obs.shape[1])
    actor.load_state_dict(state["actor"])
    critic.load_state_dict(state["critic"])
    actor_opt, critic_opt = make_optimizer(args, actor), make_optimizer(args, critic)
    actor_opt.load_state_dict(state["actor_optimizer"])
    critic_opt.load_state_dict(state["critic_optimizer"])
    prober = TailProtocol(args, actor, critic)
    rng = torch.get_rng_state()
    torch.set_rng_state(state["torch_rng"])
    prober.begin(iteration, on_policy=False, off_policy=True)
    try:
        value_phase(args, critic, critic_opt, batch, prober)
        policy_phase(args, actor, actor_opt, batch, prober)
    finally:
        tails = prober.end()
        torch.set_rng_state(rng)
    return tails


def measure_stages(run_dir: str | Path, chosen: Optional[dict[str, int]] = None) -> dict[str, int]:
    """Probe the stages of a finished run and write their records to `offpolicy.jsonl` (replacing it).

    Args:
        run_dir: a run trained with `--snapshot-every`.
        chosen: `{stage name: iteration}`; default `stages` of the run's returns.

    Returns `chosen`. An iteration that serves two stages (a run whose best return comes early) is
    probed once; its records' `stage` names both (`"half+max"`).

    Raises:
        SnapshotError: the run kept no snapshots, or none of a chosen iteration. RunDirError: no run.
    """
    run_dir = Path(run_dir)
    available = snapshots.iterations(run_dir)
    if not available:
        raise snapshots.SnapshotError(f"{run_dir} has no snapshots: train it with --snapshot-every P")
    if chosen is None:
        returns = [record.get("episodic_return") for record in rundir.read_jsonl(run_dir / rundir.METRICS)]
        chosen = stages(returns, available)
    records = []
    for iteration in sorted(set(chosen.values())):
        names = "+".join(name for name in chosen if chosen[name] == iteration)
        records += [{"stage": names, **record} for record in replay(run_dir, iteration)]
    rundir.write_jsonl(run_dir / OFFPOLICY, records)
    return chosen
