"""The mechanism behind C6, sample by sample: how each robust estimator departs from the mean, and where.

    python examples/estimators_on_snapshots.py RUN_DIR [RUN_DIR ...] --out docs/results/tamed/mechanism.json

For each run directory (PPO-NoClip runs with snapshots, ``--snapshot-every``) and each of its first, middle and
last snapshots, the batch of 2048 samples is split into 32 minibatches of 64 (a fixed permutation), and on each
minibatch, at the sampling policy π₀ (the on-policy step: ρ = 1), the actor's per-sample gradients of the
surrogate −ρ·Â are taken (:class:`~robustgrad.grad_sample.GroupGradients`, one group per sample) together with
the gradient that each estimator of :class:`~robustgrad.RobustOptimizer` hands to Adam, as the reference PPO
builds it (one parameter group, 8 blocks, SGD per block). Per coordinate group, the mean network's weights and
the log-std, it records:

- ``skew``: the skewness of the per-sample update directions −g_n (the log-std's: the mean over its coordinates,
  signed; the network's: the median of |skewness| over its coordinates, whose signs are arbitrary);
- ``gap/<estimator>``: the estimator's update minus the mean's, in units of the mean's standard error
  sd(g_n)/√64, per coordinate: for the log-std the mean over its coordinates, signed (below 0: the estimator
  lowers σ relative to the mean), for the network the median of |gap|.

The log-std's per-sample update is ρ·Â·(z² − 1) per action dimension (z the standardised action): the mechanism
of docs/RESULTS.md (C6) says its rare large values carry the "widen σ" signal, which a median of block means
discounts.

Per snapshot, Adam's view of each estimator (the mean's included): over the 32 minibatches, a stream of estimates
ĝ_k at one policy, Adam's step per unit lr settles at |E ĝ| / √E ĝ² per coordinate (its first moment averages
the noise out, its second moment keeps it). ``adam/<estimator>/<part>`` is that step relative to the mean's (the
median over the network's coordinates, the mean over the log-std's): above 1, Adam turns the estimator's less
noisy estimates into larger steps than the mean's; ``rms/<estimator>/<part>`` is √E ĝ² relative to the mean's.

The minibatch rows go to ``--out`` as JSON under ``rows`` (docs/RESULTS.md's "Which aggregator" tables read them),
the snapshot rows under ``snapshots``; an existing ``--out`` keeps the rows of the snapshots not measured again.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
import scipy.stats
import torch

from robustgrad import RobustOptimizer
from robustgrad.grad_sample import GroupGradients, SampleGroups
from robustgrad.ppo import rundir, snapshots
from robustgrad.ppo.agent import Actor, gaussian_entropy, gaussian_log_prob
from robustgrad.ppo.losses import policy_loss

ESTIMATES = {"gmom": {}, "coordinate-median": {}, "trimmed-mean": {"trim": 1}, "clipped-mean c=1": {"clip_factor": 1.0},
             "clipped-mean c=2": {"clip_factor": 2.0}}
"""The estimators compared with the mean, as ``name: RobustOptimizer options`` (the name before a space is the
estimator)."""
MINIBATCH, BLOCKS = 64, 8


def _flat(grads: dict[torch.Tensor, torch.Tensor], params: list[torch.Tensor]) -> np.ndarray:
    return torch.cat([grads[p].reshape(grads[p].shape[0], -1) for p in params], 1).double().numpy()


def adam_steps(estimates: dict[str, dict[str, list[np.ndarray]]]) -> dict[str, float]:
    """Adam's settled step |E ĝ| / √E ĝ² per coordinate over a snapshot's minibatch estimates, and √E ĝ², each
    estimator's relative to the mean's (module docstring; ``estimates[name][part]``: one vector per minibatch)."""
    def settled(stream: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        g = np.stack(stream)
        rms = np.sqrt(np.mean(g ** 2, axis=0))
        return np.abs(g.mean(0)) / rms, rms

    out = {}
    for name in ESTIMATES:
        for part in ("net", "log_std"):
            (step, rms), (step_0, rms_0) = settled(estimates[name][part]), settled(estimates["mean"][part])
            keep = (rms_0 > 0) & (step_0 > 0)
            summary = np.mean if part == "log_std" else np.median
            out[f"adam/{name}/{part}"] = float(summary(step[keep] / step_0[keep]))
            out[f"rms/{name}/{part}"] = float(summary(rms[keep] / rms_0[keep]))
    return out


def measure(run_dir: Path, iteration: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The rows of one snapshot, one per minibatch, and its snapshot row (:func:`adam_steps`)."""
    args = rundir.config_from_dict(rundir.read_config(run_dir))
    state = snapshots.load(run_dir, iteration)
    batch = state["batch"]
    actor = Actor(batch["obs"].shape[1], batch["actions"].shape[1])
    actor.load_state_dict(state["actor"])
    net, log_std = list(actor.mean.parameters()), [actor.log_std]
    params = net + log_std
    engine = GroupGradients(params, modules=actor)
    optimizers = {name: RobustOptimizer(torch.optim.SGD(params, lr=0.0), estimator=name.split()[0], num_blocks=BLOCKS,
                                        inner=functools.partial(torch.optim.SGD, lr=1.0), modules=actor, **options)
                  for name, options in ESTIMATES.items()}
    permutation = torch.randperm(batch["obs"].shape[0], generator=torch.Generator().manual_seed(iteration))
    rows = []
    estimates: dict[str, dict[str, list[np.ndarray]]] = {name: {"net": [], "log_std": []}
                                                        for name in ["mean", *ESTIMATES]}
    for k, index in enumerate(permutation.split(MINIBATCH)):

        def loss() -> torch.Tensor:
            means = actor(batch["obs"][index])
            log_prob = gaussian_log_prob(batch["actions"][index], means, actor.log_std)
            return policy_loss(args, log_prob, batch["old_log_prob"][index], batch["advantages"][index],
                               gaussian_entropy(actor.log_std.expand_as(means)))[0]

        per_sample = engine.group_gradients(loss(), SampleGroups(MINIBATCH, MINIBATCH))
        updates = {"net": -_flat(per_sample, net), "log_std": -_flat(per_sample, log_std)}  # -g_n: update directions
        means = {part: u.mean(0) for part, u in updates.items()}
        for part, mean in means.items():
            estimates["mean"][part].append(mean)
        row: dict[str, Any] = {"env": args.env, "seed": args.seed, "iteration": iteration, "minibatch": k,
                               "skew/log_std": float(np.mean(scipy.stats.skew(updates["log_std"], axis=0))),
                               "skew/net": float(np.nanmedian(np.abs(scipy.stats.skew(updates["net"], axis=0))))}
        for name, opt in optimizers.items():
            opt.zero_grad()
            opt.backward(loss())
            opt.step()
            estimate = {"net": -torch.cat([p.grad.flatten() for p in net]).double().numpy(),
                        "log_std": -actor.log_std.grad.double().numpy()}
            for part, u in updates.items():
                estimates[name][part].append(estimate[part])
                se = u.std(0, ddof=1) / np.sqrt(MINIBATCH)
                keep = se > 0
                gap = (estimate[part][keep] - means[part][keep]) / se[keep]
                row[f"gap/{name}/{part}"] = float(gap.mean() if part == "log_std" else np.median(np.abs(gap)))
        rows.append(_rounded(row))
    return rows, _rounded({"env": args.env, "seed": args.seed, "iteration": iteration, **adam_steps(estimates)})


def _rounded(row: dict[str, Any]) -> dict[str, Any]:
    return {key: round(value, 4) if isinstance(value, float) else value for key, value in row.items()}


def main(argv: Optional[list[str]] = None) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="PPO-NoClip run directories with snapshots")
    parser.add_argument("--iterations", nargs="+", type=int, default=None,
                        help="snapshots to measure (default: the first, middle and last)")
    parser.add_argument("--out", type=Path, default=None,
                        help="write the rows here (JSON; merged into an existing file)")
    options = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows, snapshot_rows = [], []
    for run_dir in options.runs:
        have = snapshots.iterations(run_dir)
        chosen = options.iterations or sorted({have[0], have[len(have) // 2], have[-1]})
        for iteration in chosen:
            mine, snapshot = measure(run_dir, iteration)
            rows += mine
            snapshot_rows.append(snapshot)
            gaps = {name: np.median([r[f"gap/{name}/log_std"] for r in mine]) for name in ESTIMATES}
            print(f"{run_dir.name} iteration {iteration}: log-std skew "
                  f"{np.median([r['skew/log_std'] for r in mine]):+.2f}, log-std gap (SE) "
                  + ", ".join(f"{name} {gap:+.2f}" for name, gap in gaps.items())
                  + "; Adam's step / the mean's (network, log-std) "
                  + ", ".join(f"{name} {snapshot[f'adam/{name}/net']:.2f} {snapshot[f'adam/{name}/log_std']:.2f}"
                              for name in ESTIMATES), flush=True)
    if options.out is not None:
        write_merged(options.out, rows, snapshot_rows)
    return rows, snapshot_rows


def write_merged(out: Path, rows: list[dict[str, Any]], snapshot_rows: list[dict[str, Any]]) -> None:
    """Write the rows to ``out``, keeping those of an existing file that belong to other snapshots: a snapshot
    (env, seed, iteration) measured again replaces its old rows, so runs measured on different days add up."""
    def key(row: dict[str, Any]) -> tuple:
        return row["env"], row["seed"], row["iteration"]

    measured = {key(row) for row in snapshot_rows}
    old = json.loads(out.read_text()) if out.exists() else {}
    merged = {name: [row for row in old.get(name, []) if key(row) not in measured] + new
              for name, new in (("rows", rows), ("snapshots", snapshot_rows))}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"format": 1, **merged}, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main()
