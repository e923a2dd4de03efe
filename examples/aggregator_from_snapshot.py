"""Replay one iteration's policy phase from a snapshot twice: with the minibatch mean, then with Block-GMOM.

    python examples/aggregator_from_snapshot.py RUN_DIR [RUN_DIR ...] [--iterations 1 241 481] [--out FILE]

The two replays start from the same actor and the same batch, take the same minibatches in the same order
(the snapshot's RNG state, advanced by the value phase as in the run) and a fresh Adam each; only the aggregator
of each step's per-sample gradients differs (Sec. 5, Alg. 1: 8 blocks, SGD per block, Adam outside). For each
replay it prints the mean KL(π₀ ‖ π) on the batch's states after the phase, and the change of the policy's mean
log-std; ``--out`` also writes them as JSON rows (``run``, ``iteration``, ``kl/<aggregator>``,
``dlog_std/<aggregator>``).

A median of block means is not the mean when the per-sample gradients are skewed, and the log-std's are: the
per-sample surrogate -ρ·Â has log-std gradient -ρ·Â·(z² − 1) per action dimension (z the standardised action),
a chi-square-like tail. RESULTS.md (C6) uses this replay on the sweep's PPO-NoClip runs: Block-GMOM moves the
log-std down relative to the mean (the wide, rewarded actions are the tail the median discounts), so
Robust-PPO-NoClip's action std shrinks as PPO's does, without PPO's ratio clipping to keep the KL small.
The run directories need snapshots (``robustgrad-ppo ... --snapshot-every P``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Optional

import torch

from robustgrad.ppo import rundir, snapshots
from robustgrad.ppo.agent import Actor, Critic, gaussian_kl
from robustgrad.ppo.analysis import TailProtocol
from robustgrad.ppo.train import Batch, make_optimizer, policy_phase, value_phase


def replay(run_dir: Path, iteration: int, aggregator: str) -> tuple[float, float]:
    """The policy phase of ``iteration`` from its snapshot with ``aggregator`` ("mean" or "gmom") and a fresh
    Adam: (mean KL(π₀ ‖ π) on the batch's states, change of the mean log-std). The value phase runs first, as
    the run's own, only for the minibatch permutations it draws; at iteration 1 (a fresh Adam in the run too)
    the run's aggregator reproduces its ``approx_kl``."""
    run_args = rundir.config_from_dict(rundir.read_config(run_dir))
    args = dataclasses.replace(run_args, aggregator=aggregator)
    state = snapshots.load(run_dir, iteration)
    batch = Batch(**state["batch"])
    actor, critic = Actor(batch.obs.shape[1], batch.actions.shape[1]), Critic(batch.obs.shape[1])
    actor.load_state_dict(state["actor"])
    critic.load_state_dict(state["critic"])
    with torch.no_grad():
        means, log_std = actor(batch.obs), actor.log_std.clone()
    off = TailProtocol(args, actor, critic)
    off.begin(iteration, on_policy=False, off_policy=False)  # the phases' probe hooks, measuring nothing
    rng = torch.get_rng_state()
    torch.set_rng_state(state["torch_rng"])
    try:
        value_phase(run_args, critic, make_optimizer(run_args, critic), batch, off)
        policy_phase(args, actor, make_optimizer(args, actor), batch, off)
    finally:
        torch.set_rng_state(rng)
    with torch.no_grad():
        kl = gaussian_kl(means, log_std, actor(batch.obs), actor.log_std).mean()
        return float(kl), float((actor.log_std - log_std).mean())


def main(argv: Optional[list[str]] = None) -> dict[tuple[str, int], dict[str, tuple[float, float]]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories with snapshots")
    parser.add_argument("--iterations", nargs="+", type=int, default=None,
                        help="snapshots to replay (default: the first, middle and last)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {}
    print(f"{'run':44s} {'iter':>5s}  {'KL mean':>8s} {'KL gmom':>8s}  {'Δlogσ mean':>10s} {'Δlogσ gmom':>10s}")
    for run_dir in args.runs:
        have = snapshots.iterations(run_dir)
        chosen = args.iterations or sorted({have[0], have[len(have) // 2], have[-1]})
        for iteration in chosen:
            out = {aggregator: replay(run_dir, iteration, aggregator) for aggregator in ("mean", "gmom")}
            results[(run_dir.name, iteration)] = out
            (kl_mean, ds_mean), (kl_gmom, ds_gmom) = out["mean"], out["gmom"]
            print(f"{run_dir.name:44s} {iteration:5d}  {kl_mean:8.4f} {kl_gmom:8.4f}  {ds_mean:+10.4f} {ds_gmom:+10.4f}")
    if args.out is not None:
        rows = [{"run": run, "iteration": iteration, **{f"kl/{name}": kl for name, (kl, _) in out.items()},
                 **{f"dlog_std/{name}": change for name, (_, change) in out.items()}}
                for (run, iteration), out in results.items()]
        args.out.write_text(json.dumps({"format": 1, "rows": rows}, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()
