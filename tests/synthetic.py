"""Synthetic run directories for the figure and report tests: config, metrics, probe records and advantages with
known trends (kurtosis rising with the iteration and the off-policy step, PPO's returns twice the others)."""

import json

import numpy as np

from robustgrad.ppo import preset, rundir
from robustgrad.ppo.rundir import OFFPOLICY

ITERATIONS = 12
STEPS = 64  # off-policy steps per probed iteration in the synthetic runs


def tail_record(rng, iteration, phase, step, network, variant):
    record = {"iteration": iteration, "phase": phase, "step": step, "network": network, "variant": variant, "n": 64,
              "kurtosis": 1.3 + 0.02 * iteration + 0.001 * step + 0.01 * rng.random(), "alpha": 1.8,
              "gaussian_fraction": 0.9, "advantage/kurtosis": 1.4 + 0.03 * iteration,
              "advantage/grad_over_scalar_kurtosis": 1.32, "advantage/neg/kurtosis": 1.6,
              "advantage/pos/kurtosis": 1.2, "advantage/neg/grad_kurtosis": 1.7, "advantage/pos/grad_kurtosis": 1.3}
    if network == "actor":
        record.update({"ratio/kurtosis": 1.3 + 0.004 * step, "ratio/grad_over_scalar_kurtosis": 1.33})
    return record


def fake_run(root, env, algo, seed, stages=False, iterations=ITERATIONS, **overrides):
    """A run directory; with ``stages``, the off-policy records are offpolicy.jsonl's (stages init, half+max)
    instead of in-run ones at iterations 1 and 10."""
    run = preset(algo, env=env, seed=seed, **overrides)
    path = root / f"{env.replace('/', '-')}__{algo}__{run.policy_epochs}__{run.anneal_lr}__{seed}"
    path.mkdir(parents=True)
    (path / rundir.CONFIG).write_text(json.dumps(rundir.config_to_dict(run)))
    rng = np.random.default_rng(seed)
    metrics = [{"iteration": i, "global_step": 2048 * i, "approx_kl": float(rng.uniform(1e-3, 2e-2)), "wall_s": 2.0,
                "episodic_return": None if i == 2 else float(100 * i * (2 if algo == "ppo" else 1) + rng.normal())}
               for i in range(1, iterations + 1)]
    rundir.append_jsonl(path / rundir.METRICS, metrics)
    records = [tail_record(rng, i, "on-policy", 0, network, "update")
               for i in range(1, iterations + 1, 3) for network in ("actor", "critic")]
    variants = {"actor": ["update"], "critic": ["update"]}
    if algo == "ppo-noclip":
        variants = {"actor": ["update", "ratio-clip", "ratio-clip+grad-clip"],
                    "critic": ["update", "value-clip", "value-clip+grad-clip"]}
    offpolicy = [tail_record(rng, i, "off-policy", k, network, variant) for i in (1, 10) for k in range(STEPS)
                 for network, names in variants.items() for variant in names]
    if stages:
        rundir.append_jsonl(path / OFFPOLICY, [{"stage": "init" if r["iteration"] == 1 else "half+max", **r}
                                               for r in offpolicy])
    else:
        records += offpolicy
    rundir.append_jsonl(path / rundir.TAILS, records)
    if algo == "ppo" and env == "Hopper-v5":
        rundir.append_jsonl(path / rundir.ADVANTAGES, [
            {"iteration": i, "advantages": (rng.standard_t(3, 256) * (1 + 0.1 * i)).tolist()}
            for i in range(1, iterations + 1, 3)])
    return path


