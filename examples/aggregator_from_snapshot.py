"""Replay one iteration's policy phase from a snapshot twice: with the minibatch mean, then with Block-GMOM.

    python examples/aggregator_from_snapshot.py RUN_DIR [RUN_DIR ...] [--iterations 1 241 481] [--out FILE]

The two replays start from the same actor and the same batch, take the same minibatches in the same order
(the snapshot's RNG state, advanced by the value phase as in the run) and a fresh Adam each; only the aggregator
of each step's per-sample gradients differs (Sec. 5, Alg. 1: 8 blocks, SGD per block, Adam outside). For each
replay it prints the mean KL(π₀ ‖ π) on the batch's states after the phase, the change of the policy's mean
log-std, the squared step of the action mean E‖Δμ(s)‖² and of the mean network's parameters ‖Δθ‖², and per
snapshot the squared sensitivity E‖∂μ(s)/∂θ‖²_F: for Gaussians with one σ, KL ≈ E‖Δμ‖² / 2σ², and
E‖Δμ‖² = ‖Δθ‖² · (E‖Δμ‖² / ‖Δθ‖²) tells a larger parameter step from a policy that moves more per parameter
step. ``--out`` also writes them as JSON rows (``run``, ``iteration``, ``kl/<aggregator>``,
``dlog_std/<aggregator>``, ``mean_step/<aggregator>``, ``param_step/<aggregator>``, ``jacobian``, and the run's
own ``logged_kl`` and ``action_std`` after that iteration's update).

RESULTS.md uses it twice. Under C6, from the sweep's PPO-NoClip snapshots: Block-GMOM's phase ends at a
smaller KL than the mean's but with the log-std lower. In "Which aggregator tames PPO-NoClip" ("The step or the
state?"), from a PPO-NoClip and a Robust-PPO-NoClip run's snapshots at the same iterations: the mean's own phase
takes the large steps from the robust run's states, and the squared steps say whether through a larger parameter
step or a policy more sensitive to its parameters.

The run directories need snapshots (``robustgrad-ppo ... --snapshot-every P``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import NamedTuple, Optional

import torch
from torch.func import functional_call, jacrev, vmap

from robustgrad.ppo import Args, rundir, snapshots
from robustgrad.ppo.agent import Actor, Critic, gaussian_kl
from robustgrad.ppo.analysis import TailProtocol
from robustgrad.ppo.train import Batch, make_optimizer, policy_phase, value_phase

AGGREGATORS = ("mean", "gmom")


class Replay(NamedTuple):
    """One replayed policy phase, measured on the batch's states."""

    kl: float  # mean KL(π₀ ‖ π)
    dlog_std: float  # change of the mean log-std
    mean_step: float  # E‖μ(s) − μ₀(s)‖², the squared step of the action mean
    param_step: float  # ‖θ − θ₀‖² over the mean network's parameters


def replay(run_args: Args, state: dict, aggregator: str) -> Replay:
    """The policy phase of a snapshot ``state`` (:func:`robustgrad.ppo.snapshots.load`) of a run with config
    ``run_args``, with ``aggregator`` ("mean" or "gmom") and a fresh Adam. The value phase runs first, as the run's
    own, only for the minibatch permutations it draws; at iteration 1 (a fresh Adam in the run too) the run's
    aggregator reproduces its ``approx_kl`` and its next snapshot's actor."""
    args = dataclasses.replace(run_args, aggregator=aggregator)
    batch = Batch(**state["batch"])
    actor, critic = load_actor(state), Critic(batch.obs.shape[1])
    critic.load_state_dict(state["critic"])
    with torch.no_grad():
        means, log_std = actor(batch.obs), actor.log_std.clone()
        weights = [p.clone() for p in actor.mean.parameters()]
    off = TailProtocol(args, actor, critic)
    off.begin(state["iteration"], on_policy=False, off_policy=False)  # the phases' probe hooks, measuring nothing
    rng = torch.get_rng_state()
    torch.set_rng_state(state["torch_rng"])
    try:
        value_phase(run_args, critic, make_optimizer(run_args, critic), batch, off)
        policy_phase(args, actor, make_optimizer(args, actor), batch, off)
    finally:
        torch.set_rng_state(rng)
    with torch.no_grad():
        new_means = actor(batch.obs)
        return Replay(kl=float(gaussian_kl(means, log_std, new_means, actor.log_std).mean()),
                      dlog_std=float((actor.log_std - log_std).mean()),
                      mean_step=float((new_means - means).pow(2).sum(1).mean()),
                      param_step=float(sum((p - w).pow(2).sum() for p, w in zip(actor.mean.parameters(), weights))))


def load_actor(state: dict) -> Actor:
    """The snapshot's actor."""
    batch = state["batch"]
    actor = Actor(batch["obs"].shape[1], batch["actions"].shape[1])
    actor.load_state_dict(state["actor"])
    return actor


def mean_jacobian(actor: Actor, obs: torch.Tensor) -> float:
    """E‖∂μ(s)/∂θ‖²_F over ``obs``: how far the action mean moves per unit step of the mean network's parameters
    θ, in every direction at once (the Jacobian's squared Frobenius norm, averaged over the states)."""
    params = {name: p.detach() for name, p in actor.mean.named_parameters()}

    def mu(theta: dict[str, torch.Tensor], s: torch.Tensor) -> torch.Tensor:
        return functional_call(actor.mean, theta, (s.unsqueeze(0),)).squeeze(0)

    jacobians = vmap(jacrev(mu), in_dims=(None, 0))(params, obs)
    return float(sum(j.pow(2).flatten(1).sum(1) for j in jacobians.values()).mean())


def main(argv: Optional[list[str]] = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories with snapshots")
    parser.add_argument("--iterations", nargs="+", type=int, default=None,
                        help="snapshots to replay (default: the first, middle and last)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    columns = [f"{field}/{aggregator}" for field in Replay._fields for aggregator in AGGREGATORS]
    print(f"{'run':44s} {'iter':>5s} " + " ".join(f"{c:>17s}" for c in columns + ["jacobian"]))
    for run_dir in args.runs:
        run_args = rundir.config_from_dict(rundir.read_config(run_dir))
        have = snapshots.iterations(run_dir)
        logged = {m["iteration"]: m for m in rundir.read_jsonl(run_dir / rundir.METRICS)}
        chosen = args.iterations or sorted({have[0], have[len(have) // 2], have[-1]})
        for iteration in chosen:
            state = snapshots.load(run_dir, iteration)
            row = {"run": run_dir.name, "iteration": iteration, "logged_kl": logged[iteration]["approx_kl"],
                   "action_std": logged[iteration]["policy/action_std"]}
            for aggregator in AGGREGATORS:
                row.update({f"{field}/{aggregator}": value
                            for field, value in replay(run_args, state, aggregator)._asdict().items()})
            row["jacobian"] = mean_jacobian(load_actor(state), state["batch"]["obs"])
            rows.append(row)
            print(f"{run_dir.name:44s} {iteration:5d} " + " ".join(f"{row[c]:17.4g}" for c in columns + ["jacobian"]))
    if args.out is not None:
        args.out.write_text(json.dumps({"format": 1, "rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
