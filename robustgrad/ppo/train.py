"""The reference PPO loop (Garg et al. 2021, Sec. 2 and App. A, E), top to bottom.

One iteration:

1. **rollout** of `steps_per_iteration` steps with the sampling policy π₀ (Gymnasium 1.x vector
   API, autoreset `SAME_STEP`: an episode's final observation is in `infos["final_obs"]`, so
   every stored step is a real transition), after the learning rate's annealing (`--anneal-lr`);
2. **advantages**: V(s_t) for the whole batch in one critic pass, V(s_{t+1}) from the next stored
   step, V(final obs) at truncations (termination is not bootstrapped), GAE(γ, λ), value targets
   `V_trg = Â + V`, optional advantage clipping (Sec. 4.1), batch normalisation of Â; at
   `--snapshot-every` iterations, a snapshot of the state the update starts from (snapshots.py);
3. **probe** (`--probe`, every `probe_every` iterations; App. E): tail reports on the first
   minibatch with both networks frozen;
4. **value phase**: `value_epochs` × `num_minibatches` critic steps (Eq. 3 or Eq. 4);
5. **policy phase**: `policy_epochs` × `num_minibatches` actor steps (Eq. 1, Eq. 2 or A2C);
6. **KL** between π₀ and the updated policy on the batch's states (App. F);
7. **log and checkpoint**: metrics.jsonl, tails.jsonl (and, at probed iterations, the batch's
   advantages in advantages.jsonl), TensorBoard, checkpoint.pt (rundir.py).

Each network has its own optimizer; each step turns a per-sample loss `[64]` into an update
through `update`: the mean (optionally with gradient-norm clipping) or a robust estimator (Block-GMOM
or another of [`RobustOptimizer`][robustgrad.gmom.optimizer.RobustOptimizer]'s). The plain mean's step is
written out in NumPy (explicit.py: the same numbers, without autograd's per-operator overhead).
"""

from __future__ import annotations

import functools
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Optional, cast

import gymnasium as gym
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter

import integrations
from robustgrad.advantages import AdvantageClipping, gae
from robustgrad.gmom.estimators import REFERENCE
from robustgrad.ppo import checkpoints, explicit, rundir, snapshots
from robustgrad.ppo.agent import Actor, Critic, gaussian_entropy, gaussian_kl, gaussian_log_prob, numpy_mean
from robustgrad.ppo.analysis import TailProtocol
from robustgrad.ppo.config import Args, ConfigError, estimator_options, validate
from robustgrad.ppo.losses import policy_loss, value_loss

if TYPE_CHECKING:
    from robustgrad.gmom import RobustOptimizer

__all__ = [
    "Batch",
    "Rollout",
    "actor_step",
    "anneal_learning_rate",
    "bootstrap_values",
    "collect_rollout",
    "critic_step",
    "make_batch",
    "minibatches",
    "policy_phase",
    "resume_seed",
    "train",
    "value_phase",
]

ADV_NORM_EPS = 1e-8
"""Added to the advantages' standard deviation when normalising them."""

TIMING_KEYS = ("wall_s", "sps", "time/rollout_s", "time/update_s")
"""Metrics that measure time, the only ones that differ between two runs with the same seed."""


# ------------------------------------------------------------------------------------------------
# Plumbing: environments, optimizers, checkpoint state
# ------------------------------------------------------------------------------------------------


def env_options(args: Args) -> dict[str, Any]:
    """The options of `integrations.make_env` that the run's config sets."""
    return dict(
        normalize_obs=args.normalize_obs,
        normalize_reward=args.normalize_reward,
        gamma=args.gamma,
        obs_clip=args.obs_clip,
        reward_clip=args.reward_clip,
    )


def make_optimizer(args: Args, network: torch.nn.Module) -> torch.optim.Optimizer:
    """Adam on `network`'s parameters; for a robust `--aggregator`, wrapped in a RobustOptimizer (SGD per block,
    Alg. 1) that watches that network's layers only. `--log-std-aggregator mean` puts the actor's log-std in a
    parameter group of its own that takes the plain mean.

    Adam is torch's fused CPU kernel: ~10% faster on these small networks than the per-tensor loop.
    """
    params: list[dict[str, Any]] = [{"params": list(network.parameters())}]
    if args.log_std_aggregator == "mean" and isinstance(network, Actor):
        params = [{"params": list(network.mean.parameters())}, {"params": [network.log_std], "estimator": REFERENCE}]
    adam = torch.optim.Adam(params, lr=args.learning_rate, eps=args.adam_eps, fused=True)
    if args.aggregator == REFERENCE:
        return adam
    from robustgrad.gmom import RobustOptimizer  # here: the estimators' engine costs ~0.6 s to import

    return RobustOptimizer(
        adam,
        estimator=args.aggregator,
        num_blocks=args.gmom_blocks,
        inner=functools.partial(torch.optim.SGD, lr=args.gmom_inner_lr),
        modules=network,
        **estimator_options(args),
    )


def update(
    args: Args, optimizer: torch.optim.Optimizer, params: list[torch.nn.Parameter], per_sample_loss: torch.Tensor
) -> None:
    """One optimizer step on a per-sample loss `[N]`: the mean (+ grad-norm clip) or a robust estimate."""
    optimizer.zero_grad()
    if args.aggregator != REFERENCE:
        cast("RobustOptimizer", optimizer).backward(per_sample_loss)  # make_optimizer's for a robust aggregator
    else:
        per_sample_loss.mean().backward()
        if args.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(params, args.max_grad_norm)
    optimizer.step()


def minibatches(
    permutation: torch.Tensor, num_minibatches: int, *tensors: torch.Tensor
) -> Iterator[tuple[torch.Tensor, ...]]:
    """One epoch: gather each tensor once in the order of `permutation`, then yield contiguous slices."""
    shuffled = [tensor[permutation] for tensor in tensors]
    size = permutation.shape[0] // num_minibatches
    for k in range(num_minibatches):
        yield tuple(tensor[k * size : (k + 1) * size] for tensor in shuffled)


def resume_seed(seed: int, iteration: int) -> int:
    """Seed of the environments' reset when a run resumes after `iteration`.

    Environment state (MuJoCo's simulator, the time limit, in-flight episode statistics) is not in
    the checkpoint, so a resumed run starts new episodes, from a seed derived from the run's seed and
    the iteration: resuming is reproducible, though not identical to the uninterrupted run.
    """
    return int(np.random.SeedSequence((seed, iteration)).generate_state(1)[0])


# ------------------------------------------------------------------------------------------------
# Rollout storage
# ------------------------------------------------------------------------------------------------


class Rollout:
    """Pre-allocated, time-major storage of one iteration: `[T, E, ...]`.

    `final_obs` lists `(t, env, observation)` for episodes truncated at step t (time limit):
    their bootstrap value is V(final obs), not V of the next stored (reset) observation.
    """

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, act_dim: int) -> None:
        self.obs = torch.zeros(num_steps, num_envs, obs_dim)
        self.actions = torch.zeros(num_steps, num_envs, act_dim)
        self.rewards = np.zeros((num_steps, num_envs), dtype=np.float32)
        self.terminated = np.zeros((num_steps, num_envs), dtype=bool)
        self.truncated = np.zeros((num_steps, num_envs), dtype=bool)
        self.final_obs: list[tuple[int, int, np.ndarray]] = []
        self.episode_returns: list[float] = []
        self.episode_lengths: list[int] = []


def collect_rollout(envs: gym.vector.SyncVectorEnv, actor: Actor, obs: np.ndarray, buf: Rollout) -> np.ndarray:
    """Fill `buf` with `T` steps of the sampling policy from observation `obs`; return the next observation.

    π₀ is frozen for the whole rollout, so it runs without torch: the means come from
    `numpy_mean` (weights copied once), and the Gaussian noise of all T
    steps is one `torch.randn` draw at the start (torch's RNG, so the run stays reproducible from its
    seed and checkpoint). The log-probabilities of the actions are computed afterwards on the whole
    batch, by the torch actor.

    The copies `envs.envs` are stepped here, as `SyncVectorEnv.step` steps them in autoreset mode `SAME_STEP` (an
    episode's last observation kept, the copy reset at once), without its batching of every info key of every step
    into arrays (~30% of the rollout's time besides the physics): the rollout reads only the episode statistics.
    """
    buf.final_obs.clear()
    buf.episode_returns.clear()
    buf.episode_lengths.clear()
    mean = numpy_mean(actor)
    noise = (torch.randn(buf.actions.shape) * torch.exp(actor.log_std.detach())).numpy()
    observations, actions = buf.obs.numpy(), buf.actions.numpy()
    for t in range(observations.shape[0]):
        observations[t] = obs
        actions[t] = mean(obs) + noise[t]
        obs = np.empty_like(obs)
        for i, env in enumerate(envs.envs):
            obs[i], reward, terminated, truncated, info = env.step(actions[t, i])
            buf.rewards[t, i], buf.terminated[t, i], buf.truncated[t, i] = reward, terminated, truncated
            if terminated or truncated:
                if truncated and not terminated:
                    buf.final_obs.append((t, i, obs[i].copy()))
                buf.episode_returns.append(float(info["episode"]["r"]))
                buf.episode_lengths.append(int(info["episode"]["l"]))
                obs[i], _ = env.reset()
    return obs


def bootstrap_values(
    critic: Callable[[torch.Tensor], torch.Tensor], buf: Rollout, next_obs: np.ndarray
) -> tuple[torch.Tensor, torch.Tensor]:
    """V(s_t) and V(s_{t+1}) `[T, E]` for GAE, from one critic pass over the batch.

    V(s_{t+1}) is the next stored step's value, V(`next_obs`) after the last step, and
    V(final obs) where the episode was truncated at step t; at terminations it is not used by GAE.
    """
    num_steps, num_envs, obs_dim = buf.obs.shape
    values = critic(buf.obs.reshape(num_steps * num_envs, obs_dim)).reshape(num_steps, num_envs)
    next_values = torch.empty_like(values)
    next_values[:-1] = values[1:]
    next_values[-1] = critic(torch.from_numpy(next_obs))
    if buf.final_obs:
        steps, env_ids, final_obs = zip(*buf.final_obs)
        next_values[list(steps), list(env_ids)] = critic(torch.from_numpy(np.stack(final_obs)))
    return values, next_values


@dataclass
class Batch:
    """One iteration's training data (step 2), flat over time and envs: N = steps_per_iteration.

    Attributes:
        obs: `[N, obs_dim]` states s.
        actions: `[N, act_dim]` actions a ~ π₀(·|s).
        old_log_prob: `[N]` log π₀(a|s).
        advantages: `[N]` Â (GAE; clipped and normalised as configured).
        values: `[N]` V_old(s), the critic's values at sampling time.
        returns: `[N]` value targets V_trg = A + V_old (unclipped advantages).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    old_log_prob: torch.Tensor
    advantages: torch.Tensor
    values: torch.Tensor
    returns: torch.Tensor


def make_batch(
    args: Args,
    actor: Actor,
    critic: Critic,
    buf: Rollout,
    next_obs: np.ndarray,
    advantage_clipping: Optional[AdvantageClipping],
) -> tuple[Batch, torch.Tensor]:
    """Step 2: values, GAE advantages (optionally clipped, Sec. 4.1), value targets and log π₀ of the rollout;
    returns the batch and π₀'s means `[N, act_dim]` (for the KL of step 6)."""
    num_steps, num_envs, obs_dim = buf.obs.shape
    batch_size = num_steps * num_envs
    b_obs = buf.obs.reshape(batch_size, obs_dim)
    b_actions = buf.actions.reshape(batch_size, -1)
    rewards = torch.from_numpy(buf.rewards)
    terminated, truncated = torch.from_numpy(buf.terminated), torch.from_numpy(buf.truncated)
    with torch.no_grad():
        values, next_values = bootstrap_values(critic, buf, next_obs)
        # π₀'s means again, batched like the training forwards: the first step's ratios are exactly 1.
        b_means = actor(b_obs)
        b_old_log_prob = gaussian_log_prob(b_actions, b_means, actor.log_std)
    advantages = gae(rewards, values, next_values, terminated, truncated, gamma=args.gamma, lam=args.gae_lambda)
    b_returns = (advantages + values).reshape(batch_size)
    if advantage_clipping is not None:
        advantages = advantage_clipping(
            rewards, values, next_values, terminated, truncated, gamma=args.gamma, lam=args.gae_lambda
        )
    b_advantages = advantages.reshape(batch_size)
    if args.norm_adv:
        b_advantages = (b_advantages - b_advantages.mean()) / (b_advantages.std() + ADV_NORM_EPS)
    batch = Batch(b_obs, b_actions, b_old_log_prob, b_advantages, values.reshape(batch_size), b_returns)
    return batch, b_means


def anneal_learning_rate(
    args: Args, optimizers: Iterable[torch.optim.Optimizer], iteration: int, num_iterations: int
) -> None:
    """`--anneal-lr`: lr·(1 − (iteration − 1)/iterations) in every parameter group, set before the rollout."""
    lr = args.learning_rate * (1.0 - (iteration - 1.0) / num_iterations)
    for optimizer in optimizers:
        for group in optimizer.param_groups:
            group["lr"] = lr


def critic_step(args: Args, critic: Critic, optimizer: torch.optim.Optimizer) -> explicit.ValueStep:
    """Step 4's minibatch step `(obs, old values, targets) → mean loss`: Eq. 3 or Eq. 4 and an update, written out
    in NumPy where `explicit.supports` it (the plain mean), else through autograd and `update`."""
    if explicit.supports(args, optimizer):
        return explicit.value_step(args, critic, optimizer)
    params = list(critic.parameters())

    def step(obs: torch.Tensor, old_values: torch.Tensor, targets: torch.Tensor) -> float:
        loss = value_loss(args, critic(obs), old_values, targets)
        update(args, optimizer, params, loss)
        return float(loss.detach().mean())

    return step


def actor_step(args: Args, actor: Actor, optimizer: torch.optim.Optimizer) -> explicit.PolicyStep:
    """Step 5's minibatch step `(obs, actions, old log-probs, advantages) → (mean loss, ratio-clip fraction or None)`:
    Eq. 1, Eq. 2 or the A2C objective and an update, written out in NumPy where `explicit.supports` it, else
    through autograd and `update`."""
    if explicit.supports(args, optimizer):
        return explicit.policy_step(args, actor, optimizer)
    params = list(actor.parameters())

    def step(
        obs: torch.Tensor, actions: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor
    ) -> tuple[float, Optional[float]]:
        means = actor(obs)
        log_prob = gaussian_log_prob(actions, means, actor.log_std)
        loss, ratio = policy_loss(
            args, log_prob, old_log_prob, advantages, gaussian_entropy(actor.log_std.expand_as(means))
        )
        update(args, optimizer, params, loss)
        if args.ratio_clip is None:
            return float(loss.detach().mean()), None
        return float(loss.detach().mean()), float(((ratio.detach() - 1.0).abs() > args.ratio_clip).float().mean())

    return step


def value_phase(
    args: Args, critic: Critic, optimizer: torch.optim.Optimizer, batch: Batch, prober: TailProtocol
) -> list[float]:
    """Steps 3 and 4: `value_epochs × num_minibatches` critic steps, Eq. 3 (or Eq. 4 with value clipping).

    The prober's hooks run before epoch 0 (the on-policy probe, App. E: the first minibatch, both networks still
    frozen) and before every step (the off-policy probe); they measure only when due. Returns the steps' mean
    losses.
    """
    step = critic_step(args, critic, optimizer)
    size = batch.obs.shape[0] // args.num_minibatches
    losses: list[float] = []
    for epoch in range(args.value_epochs):
        permutation = torch.randperm(batch.obs.shape[0])
        prober.before_value_epoch(epoch, permutation[:size], batch)
        for k, (mb_obs, mb_values, mb_returns) in enumerate(
            minibatches(permutation, args.num_minibatches, batch.obs, batch.values, batch.returns)
        ):
            prober.before_critic_step(epoch * args.num_minibatches + k, mb_obs, mb_values, mb_returns)
            losses.append(step(mb_obs, mb_values, mb_returns))
    return losses


def policy_phase(
    args: Args, actor: Actor, optimizer: torch.optim.Optimizer, batch: Batch, prober: TailProtocol
) -> tuple[list[float], list[float]]:
    """Step 5: `policy_epochs × num_minibatches` actor steps, Eq. 1, Eq. 2 or the A2C objective.

    The prober's hook runs before every step (the off-policy probe, App. E, when due). Returns the steps' mean
    losses and their ratio-clip fractions (PPO only).
    """
    step = actor_step(args, actor, optimizer)
    losses: list[float] = []
    clip_fractions: list[float] = []
    for epoch in range(args.policy_epochs):
        permutation = torch.randperm(batch.obs.shape[0])
        for k, (mb_obs, mb_actions, mb_old_log_prob, mb_advantages) in enumerate(
            minibatches(
                permutation, args.num_minibatches, batch.obs, batch.actions, batch.old_log_prob, batch.advantages
            )
        ):
            prober.before_actor_step(
                epoch * args.num_minibatches + k, mb_obs, mb_actions, mb_old_log_prob, mb_advantages
            )
            loss, clip_fraction = step(mb_obs, mb_actions, mb_old_log_prob, mb_advantages)
            losses.append(loss)
            if clip_fraction is not None:
                clip_fractions.append(clip_fraction)
    return losses, clip_fractions


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def train(args: Args, *, progress: Optional[Callable[[dict[str, Any]], None]] = None) -> Path:
    """Train `args` into its run directory and return that directory.

    One function on purpose, like CleanRL's single file: it reads top to bottom as the module docstring's seven
    steps, each a call or a few lines (restore and checkpoint in `rundir`, the probes
    behind the prober's hooks).

    Args:
        args: the configuration (a preset of `Args`).
        progress: called with each iteration's metrics record (the CLI prints a line); the library
            itself writes nothing to stdout.

    Raises:
        ConfigError: a configuration that cannot run. UnknownEnvError: an unknown env id.
        RunDirError: a run directory that holds another run, or a run already past `total_steps`.
        CheckpointError: a corrupt checkpoint. (All four are `ValueError`s with a one-line message.)
    """
    validate(args)
    env_id = integrations.resolve_env_id(args.env)
    torch.set_num_threads(args.torch_threads)
    run_dir = rundir.prepare_run_dir(args)
    checkpoint = checkpoints.load_checkpoint(run_dir / rundir.CHECKPOINT)
    num_iterations = args.total_steps // args.steps_per_iteration
    if checkpoint is not None and checkpoint["iteration"] > num_iterations:
        raise rundir.RunDirError(
            f"{run_dir} already holds {checkpoint['global_step']} steps; --total-steps {args.total_steps} is fewer: "
            f"pass a larger total to continue it"
        )
    rundir.record_total(run_dir, args)

    # --- seeding, environments, networks, optimizers ---
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    envs = make_envs(args, env_id)
    # Box spaces: the factory flattens observations, and the trainer takes continuous actions
    obs_space, act_space = (
        cast(gym.spaces.Box, envs.single_observation_space),
        cast(gym.spaces.Box, envs.single_action_space),
    )
    obs_dim, act_dim = obs_space.shape[0], act_space.shape[0]
    actor, critic = Actor(obs_dim, act_dim), Critic(obs_dim)
    actor_opt, critic_opt = make_optimizer(args, actor), make_optimizer(args, critic)
    networks, optimizers = (
        {"actor": actor, "critic": critic},
        {"actor_optimizer": actor_opt, "critic_optimizer": critic_opt},
    )
    advantage_clipping = None
    if args.adv_clip_lower is not None:
        advantage_clipping = AdvantageClipping(gae, lower=args.adv_clip_lower)

    # --- resume: networks, optimizers (GMOM inner state included), normalisation, RNG, progress ---
    start_iteration, global_step = 0, 0
    if checkpoint is not None:
        start_iteration, global_step = checkpoints.restore_run_state(checkpoint, networks, optimizers, envs)
    for log in (rundir.METRICS, rundir.TAILS, rundir.ADVANTAGES):
        rundir.truncate_jsonl(run_dir / log, start_iteration)
    reset_seed = args.seed if checkpoint is None else resume_seed(args.seed, start_iteration)
    next_obs, _ = envs.reset(seed=reset_seed)

    writer = SummaryWriter(str(run_dir / rundir.TENSORBOARD), purge_step=global_step + 1 if checkpoint else None)
    prober = TailProtocol(args, actor, critic)
    buf = Rollout(args.steps_per_iteration // args.num_envs, args.num_envs, obs_dim, act_dim)

    try:
        for iteration in range(start_iteration + 1, num_iterations + 1):
            start = time.perf_counter()
            if args.anneal_lr:
                anneal_learning_rate(args, (actor_opt, critic_opt), iteration, num_iterations)

            # ---- 1. rollout with the sampling policy π₀ ----
            next_obs = collect_rollout(envs, actor, next_obs, buf)
            global_step += args.steps_per_iteration
            rollout_s = time.perf_counter() - start

            # ---- 2. values, GAE advantages, value targets ----
            old_log_std = actor.log_std.detach().clone()
            batch, b_means = make_batch(args, actor, critic, buf, next_obs, advantage_clipping)
            if args.snapshot_every and (iteration - 1) % args.snapshot_every == 0:
                snapshots.save(run_dir, iteration, args, actor, critic, actor_opt, critic_opt, batch)

            # ---- 3. probe on-policy (the prober's hooks, when due), 4. value phase, 5. policy phase ----
            prober.begin(iteration)
            value_losses = value_phase(args, critic, critic_opt, batch, prober)
            policy_losses, clip_fractions = policy_phase(args, actor, actor_opt, batch, prober)
            tails = prober.end()
            update_s = time.perf_counter() - start - rollout_s

            # ---- 6. mean KL(π₀ ‖ π_new) on the batch's states (App. F) ----
            with torch.no_grad():
                approx_kl = gaussian_kl(b_means, old_log_std, actor(batch.obs), actor.log_std).mean()
                explained_variance = 1.0 - torch.var(batch.returns - batch.values) / torch.var(batch.returns)

            # ---- 7. log, checkpoint ----
            wall_s = time.perf_counter() - start
            record = {
                "iteration": iteration,
                "global_step": global_step,
                **episode_statistics(buf),
                "wall_s": wall_s,
                "sps": args.steps_per_iteration / wall_s,
                "approx_kl": float(approx_kl),
                "learning_rate": actor_opt.param_groups[0]["lr"],
                "clip_fraction": float(np.mean(clip_fractions)) if clip_fractions else None,
                "losses/policy_loss": float(np.mean(policy_losses)),
                "losses/value_loss": float(np.mean(value_losses)),
                "losses/entropy": float(gaussian_entropy(actor.log_std.detach())),
                "losses/explained_variance": float(explained_variance),
                "policy/action_std": float(torch.exp(actor.log_std.detach()).mean()),
                "time/rollout_s": rollout_s,
                "time/update_s": update_s,
            }
            if advantage_clipping is not None:
                record["advantages/clip_lower"] = advantage_clipping.last_lower
                record["advantages/clip_fraction"] = advantage_clipping.last_clip_fraction
            log_iteration(run_dir, writer, record, tails, batch.advantages if prober.on_policy_due else None)
            checkpoints.save_checkpoint(
                run_dir / rundir.CHECKPOINT,
                checkpoints.run_state(args, iteration, global_step, networks, optimizers, envs),
            )
            if progress is not None:
                progress(record)
    finally:
        writer.close()
        envs.close()
    return run_dir


def make_envs(args: Args, env_id: str) -> gym.vector.SyncVectorEnv:
    """The run's vector env (integrations.make_vector_env); ConfigError unless its actions are continuous."""
    envs = integrations.make_vector_env(env_id, args.num_envs, args.seed, **env_options(args))
    if not isinstance(envs.single_action_space, gym.spaces.Box):
        envs.close()
        raise ConfigError(
            f"{args.env} has a {type(envs.single_action_space).__name__} action space; "
            "the Gaussian policy needs a continuous (Box) one"
        )
    return envs


def episode_statistics(buf: Rollout) -> dict[str, Any]:
    """Mean return and length of the episodes that ended in the rollout (None if none did), and their number."""
    returns, lengths = buf.episode_returns, buf.episode_lengths
    return {
        "episodic_return": float(np.mean(returns)) if returns else None,
        "episodic_length": float(np.mean(lengths)) if lengths else None,
        "episodes": len(returns),
    }


def log_iteration(
    run_dir: Path,
    writer: SummaryWriter,
    record: dict[str, Any],
    tails: list[dict[str, Any]],
    advantages: Optional[torch.Tensor],
) -> None:
    """Step 7's logs: the metrics line, the tail records, at probed iterations the batch's (normalised)
    advantages (App. G: histograms of log|Â| by sign), and TensorBoard scalars."""
    rundir.append_jsonl(run_dir / rundir.METRICS, [record])
    rundir.append_jsonl(run_dir / rundir.TAILS, tails)
    if advantages is not None:
        rundir.append_jsonl(
            run_dir / rundir.ADVANTAGES,
            [{"iteration": record["iteration"], "advantages": [round(a, 4) for a in advantages.tolist()]}],
        )
    for key, value in record.items():
        if value is not None and key != "iteration":
            writer.add_scalar(key if "/" in key else f"charts/{key}", value, record["global_step"])
