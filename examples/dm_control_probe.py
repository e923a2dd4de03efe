"""Train the reference PPO on a DeepMind Control Suite task, then probe the gradients of the trained agent.

    MUJOCO_GL=disable python examples/dm_control_probe.py [--env dm_control/cheetah-run-v0] [--iterations 4]

The paper (Garg et al. 2021) studied MuJoCo only; the same analysis runs on dm-control through the
``integrations`` factory (Shimmy underneath: flat float32 observations, the 1000-step limit as a
truncation).

1. Train ``ppo`` for a few iterations with the in-loop on-policy probe (App. E) every iteration:
   the run directory's ``tails.jsonl`` holds one actor and one critic report per iteration.
2. Probe the trained agent yourself: a fresh env with the run's observation statistics restored and
   frozen, one on-policy batch of 2048 steps, GAE advantages (truncations bootstrap from V(final obs)),
   then :class:`robustgrad.GradientTailProbe` on minibatches of 64 (App. E) of the per-sample
   surrogate -ρ·Â (Eq. 1) and value loss (V − V_trg)² (Eq. 3), split by the sign of the advantages.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

import integrations
from robustgrad import GradientTailProbe, gae
from robustgrad.ppo import checkpoints, preset, rundir
from robustgrad.ppo.train import train
from robustgrad.ppo.agent import Actor, Critic, gaussian_log_prob
from robustgrad.ppo.train import env_options

STEPS = 2048
MINIBATCH = 64


def collect(run_dir: Path, seed: int) -> dict[str, Any]:
    """One on-policy batch of the checkpoint's agent: observations, actions, old log-probs, advantages, targets."""
    config = rundir.config_from_dict(rundir.read_config(run_dir))
    checkpoint = checkpoints.load_checkpoint(run_dir / rundir.CHECKPOINT)
    env = integrations.make_env(config.env, seed=seed, **env_options(config))  # the run's wrapper stack
    integrations.set_normalization(env, checkpoints.to_arrays(checkpoint["normalization"][0]))
    integrations.freeze_normalization(env)
    actor = Actor(env.observation_space.shape[0], env.action_space.shape[0])
    critic = Critic(env.observation_space.shape[0])
    actor.load_state_dict(checkpoint["actor"])
    critic.load_state_dict(checkpoint["critic"])

    obs_list, actions, rewards, terminated, truncated, next_obs = [], [], [], [], [], []
    obs, _ = env.reset()
    with torch.no_grad():
        for _ in range(STEPS):
            mean = actor(torch.from_numpy(obs).unsqueeze(0)).squeeze(0)
            action = mean + torch.exp(actor.log_std) * torch.randn_like(mean)
            following, reward, term, trunc, _ = env.step(action.numpy())
            obs_list.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terminated.append(term)
            truncated.append(trunc)
            next_obs.append(following)  # at a truncation: the episode's final observation
            obs = env.reset()[0] if term or trunc else following
        b_obs = torch.from_numpy(np.stack(obs_list))
        b_actions = torch.stack(actions)
        values, next_values = critic(b_obs), critic(torch.from_numpy(np.stack(next_obs)))
        old_log_prob = gaussian_log_prob(b_actions, actor(b_obs), actor.log_std)
    env.close()
    advantages = gae(torch.tensor(rewards), values, next_values, torch.tensor(terminated), torch.tensor(truncated),
                     gamma=config.gamma, lam=config.gae_lambda)
    returns = advantages + values
    normalised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    return {"actor": actor, "critic": critic, "obs": b_obs, "actions": b_actions, "old_log_prob": old_log_prob,
            "advantages": normalised, "returns": returns}


def probe(batch: dict[str, Any], minibatches: int) -> dict[str, list[dict[str, float]]]:
    """Tail reports of actor and critic on ``minibatches`` random minibatches of 64; prints medians, returns them all."""
    actor, critic = batch["actor"], batch["critic"]
    probe_ = GradientTailProbe({"actor": actor, "critic": critic})
    rows: dict[str, list[dict[str, float]]] = {"actor": [], "critic": []}
    for k in torch.randperm(STEPS).split(MINIBATCH)[:minibatches]:
        adv = batch["advantages"][k]
        ratio = torch.exp(gaussian_log_prob(batch["actions"][k], actor(batch["obs"][k]), actor.log_std)
                          - batch["old_log_prob"][k])
        surrogate = -ratio * adv  # Eq. 1, per sample
        value_loss = (critic(batch["obs"][k]) - batch["returns"][k]).square()  # Eq. 3, per sample
        reports = probe_.measure(surrogate + value_loss, scalars={"advantage": adv, "ratio": ratio.detach()})
        for network in rows:
            rows[network].append(reports[network].to_dict())
    probe_.close()
    for network, records in rows.items():
        def median(key: str) -> str:
            values = [r[key] for r in records if key in r]
            return f"{statistics.median(values):5.2f}" if values else "  -  "

        print(f"{network:<6} kurtosis {median('kurtosis')}  alpha {median('alpha')}  gauss "
              f"{median('gaussian_fraction')} | advantage kurtosis {median('advantage/kurtosis')}"
              f" (neg {median('advantage/neg/kurtosis')}, pos {median('advantage/pos/kurtosis')})"
              f"  grad/|Â| {median('advantage/grad_over_scalar_kurtosis')}")
    return rows


def main(argv: Optional[list[str]] = None) -> dict[str, list[dict[str, float]]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dm_control/cheetah-run-v0", help="a dm-control suite task (--list-envs)")
    parser.add_argument("--iterations", type=int, default=4, help="PPO iterations of 2048 steps")
    parser.add_argument("--minibatches", type=int, default=8, help="minibatches of 64 to probe after training")
    parser.add_argument("--run-dir", default="runs/dm_control_probe")
    parser.add_argument("--seed", type=int, default=1)
    options = parser.parse_args(argv)
    torch.manual_seed(options.seed)

    # 1. Train with the in-loop probe (App. E on-policy protocol, here every iteration).
    args = preset("ppo", env=options.env, total_steps=options.iterations * STEPS, seed=options.seed,
                  run_dir=options.run_dir, resume=True, probe=True, probe_every=1)
    run_dir = train(args, progress=lambda r: print(f"iteration {r['iteration']}: return {r['episodic_return']}, "
                                                   f"{r['sps']:.0f} steps/s"))
    for record in rundir.read_jsonl(run_dir / rundir.TAILS):
        print(f"  tails.jsonl iteration {record['iteration']} {record['network']:<6} "
              f"kurtosis {record.get('kurtosis', float('nan')):.2f}  "
              f"advantage/neg {record.get('advantage/neg/kurtosis', float('nan')):.2f}")

    # 2. Probe the trained agent on a fresh on-policy batch.
    print(f"probe of the trained agent, medians over {options.minibatches} minibatches of {MINIBATCH}:")
    return probe(collect(run_dir, seed=options.seed + 1000), options.minibatches)


if __name__ == "__main__":
    main()
