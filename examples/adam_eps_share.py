"""Where Adam's ε, not the gradient, sets the step: the share of Adam's coordinates with √v̂ < ε, by layer, over training.

    python examples/adam_eps_share.py RUN_DIR [RUN_DIR ...] --out docs/results/paper/adam-eps.json

Adam's step on a coordinate is lr · m̂ / (√v̂ + ε) (m̂, v̂ its bias-corrected moment estimates): where √v̂ ≫ ε
the step is ~lr whatever the gradient's scale, where √v̂ ≪ ε it is lr · m̂ / ε, far smaller. For each run directory
(runs with snapshots, ``--snapshot-every``) and each snapshot after the first update, this reads the actor's and
the critic's Adam state (the outer Adam of a ``RobustOptimizer``) and records, per layer (a Linear's weight and bias
together; the actor's log-std), the share of coordinates whose √v̂ lies below that group's ε.

The two readings of docs/RESULTS.md's "Which Robust-PPO-NoClip the paper ran" see the same gradients on two scales:
``robust-ppo-noclip --gmom-inner-lr 8e-5`` feeds Adam 8e-5 × the median with ε = 1e-5, ``ppo-noclip --adam-eps
0.125`` feeds it the mean with ε = 0.125; both compare √v̂ of the raw gradient with 0.125. The rows go to ``--out``
as JSON under ``rows``; an existing ``--out`` keeps the rows of the runs not measured again.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Optional, Sequence

import torch

from robustgrad.experiments.records import Run
from robustgrad.ppo import rundir, snapshots


def adam_state(optimizer_state: dict[str, Any]) -> dict[str, Any]:
    """The Adam state_dict inside an optimizer's state_dict (a RobustOptimizer's ``"outer"``, or Adam's own)."""
    return optimizer_state.get("outer", optimizer_state)


def eps_share(optimizer_state: dict[str, Any], names: list[str]) -> dict[str, tuple[int, int]]:
    """Per layer, (coordinates with √v̂ < ε, coordinates) of an Adam state_dict whose parameters, in order, are named
    ``names`` (a module's ``named_parameters``); a layer is a name without its last part (``mean.0``), the log-std
    itself. Parameters that have not stepped yet are left out."""
    state = adam_state(optimizer_state)
    counts: dict[str, tuple[int, int]] = {}
    for group in state["param_groups"]:
        beta2, eps = group["betas"][1], group["eps"]
        for index in group["params"]:
            entry = state["state"].get(index)
            if not entry or float(entry["step"]) == 0:
                continue
            v_hat = entry["exp_avg_sq"].double() / (1 - beta2 ** float(entry["step"]))  # bias-corrected v
            layer = names[index].rsplit(".", 1)[0] if "." in names[index] else names[index]
            below, total = counts.get(layer, (0, 0))
            counts[layer] = (below + int((v_hat.sqrt() < eps).sum()), total + v_hat.numel())
    return counts


def run_key(run_dir: Path) -> tuple[str, str, int]:
    """(env, group, seed) of a run directory: the rows it owns in ``--out``."""
    config = rundir.read_config(run_dir)
    return config["env"], Run(run_dir, config, [], [], {}).group, config["seed"]


def measure(run_dir: Path) -> list[dict[str, Any]]:
    """The rows of one run: per snapshot after the first update, network and layer, the share below ε."""
    env, group, seed = run_key(run_dir)
    rows = []
    for iteration in snapshots.iterations(run_dir):
        snapshot = snapshots.load(run_dir, iteration)
        for network in ("actor", "critic"):
            names = list(snapshot[network])  # a state_dict's order is its module's parameters' (no buffers here)
            for layer, (below, total) in eps_share(snapshot[f"{network}_optimizer"], names).items():
                rows.append({"env": env, "group": group, "seed": seed, "iteration": iteration,
                             "network": network, "layer": layer, "coordinates": total, "below": below / total})
    return rows


def main(argv: Optional[Sequence[str]] = None) -> list[dict[str, Any]]:
    """Measure the runs, merge their rows into ``--out``; returns the rows measured now."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", type=Path, help="runs trained with --snapshot-every")
    parser.add_argument("--out", type=Path, required=True, help="JSON file of the rows (merged into if it exists)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    measured = {run_key(run_dir) for run_dir in args.run_dirs}
    kept = []
    if args.out.exists():
        kept = [row for row in json.loads(args.out.read_text())["rows"]
                if (row["env"], row["group"], row["seed"]) not in measured]
    new = [row for run_dir in args.run_dirs for row in measure(run_dir)]
    rows = kept + new
    rows.sort(key=lambda row: (row["group"], row["env"], row["seed"], row["iteration"], row["network"], row["layer"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": [{k: (round(v, 5) if isinstance(v, float) and math.isfinite(v) else v)
                                              for k, v in row.items()} for row in rows]}, indent=0) + "\n")
    print(f"{len(rows)} rows in {args.out} ({len(new)} measured now)")
    return new


if __name__ == "__main__":
    main()
