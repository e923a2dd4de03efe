"""Patch a copy of CleanRL's `ppo_continuous_action.py` with the gradient-tail probe and Block-GMOM (docs/cleanrl.md).

::

    python -m integrations.cleanrl ppo_continuous_action.py --probe -o ppo_probe.py
    python -m integrations.cleanrl ppo_continuous_action.py --gmom -o ppo_gmom.py              # GMOM, PPO's clips kept
    python -m integrations.cleanrl ppo_continuous_action.py --gmom --no-clip -o ppo_robust.py  # Robust-PPO-NoClip

The edits are anchored on the lines of CleanRL's file as it is at `CLEANRL_COMMIT`; each anchor must occur
exactly once, so a file that has drifted from it is refused, naming the line that is missing, rather than patched
wrongly. Every patched file gets `GYMNASIUM_1_EDITS` (the three changes that CleanRL's file needs to run on
Gymnasium 1.x) and keeps the update *per sample* before its means (`PER_SAMPLE_EDITS`, which also makes
`--no-clip-vloss` work: the per-sample value loss of both branches). Then:

- `--probe`: a [`GradientTailProbe`][robustgrad.probe.probe.GradientTailProbe] of actor and critic, measured on the
  first minibatch of the first epoch of iterations 1, 11, 21, ... (App. E; `--probe-every`), before the step (its
  statistics to TensorBoard, `tails/`);
- `--gmom`: the optimizer becomes a [`GMOMOptimizer`][robustgrad.gmom.optimizer.GMOMOptimizer] (actor and critic in
  their own groups: two medians; per-block SGD with lr 1, Adam outside), every group's lr annealed (CleanRL sets group
  0's only), and the step takes the per-sample loss; CleanRL's gradient-norm clip stays, on the median, before Adam's
  step;
- `--no-clip` (with `--gmom`): Robust-PPO-NoClip (Sec. 5): no ratio clip, no value clip, no gradient-norm clip,
  and Table 1's learning rate 8e-5, as the patched script's defaults (its `--help` says so).

The probe's period and GMOM's number of blocks are options of the patched script (`--probe-every`,
`--gmom-blocks`), beside CleanRL's own.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

__all__ = [
    "CLEANRL_COMMIT",
    "GMOM_EDITS",
    "GYMNASIUM_1_EDITS",
    "NO_CLIP_EDITS",
    "PER_SAMPLE_EDITS",
    "PROBE_EDITS",
    "PatchError",
    "main",
    "patch",
]

CLEANRL_COMMIT = "fe8d8a03c41a7ef5b523e2e354bd01c363e786bb"
"""The commit of CleanRL's `cleanrl/ppo_continuous_action.py` that the edits were written against and run on."""

Edit = tuple[str, str]  # (the exact text that occurs once in the file, what replaces it)

GYMNASIUM_1_EDITS: tuple[Edit, ...] = (
    # 1. a single env's TransformObservation takes the transformed observation space
    (
        "env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10))",
        "env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10), env.observation_space)",
    ),
    # 2. the vector env resets an env in the step that ends its episode (1.x defaults to the next step)
    (
        "        [make_env(args.env_id, i, args.capture_video, run_name, args.gamma) for i in range(args.num_envs)]\n"
        "    )",
        "        [make_env(args.env_id, i, args.capture_video, run_name, args.gamma) for i in range(args.num_envs)],\n"
        "        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,\n    )",
    ),
    # 3. the episode statistics of that mode: arrays under infos["final_info"], masked by "_episode"
    (
        """            if "final_info" in infos:
                for info in infos["final_info"]:
                    if info and "episode" in info:
                        print(f"global_step={global_step}, episodic_return={info['episode']['r']}")
                        writer.add_scalar("charts/episodic_return", info["episode"]["r"], global_step)
                        writer.add_scalar("charts/episodic_length", info["episode"]["l"], global_step)""",
        """            if "final_info" in infos and "episode" in infos["final_info"]:
                episode = infos["final_info"]["episode"]
                for i in np.flatnonzero(infos["final_info"]["_episode"]):
                    print(f"global_step={global_step}, episodic_return={episode['r'][i]}")
                    writer.add_scalar("charts/episodic_return", episode["r"][i], global_step)
                    writer.add_scalar("charts/episodic_length", episode["l"][i], global_step)""",
    ),
)
"""The three edits CleanRL's file needs on Gymnasium 1.x (docs/cleanrl.md lists them)."""

PER_SAMPLE_EDITS: tuple[Edit, ...] = (
    (
        "                pg_loss = torch.max(pg_loss1, pg_loss2).mean()",
        "                pg_per_sample = torch.max(pg_loss1, pg_loss2)\n                pg_loss = pg_per_sample.mean()",
    ),
    (
        "                    v_loss = 0.5 * v_loss_max.mean()",
        "                    v_per_sample = 0.5 * v_loss_max\n                    v_loss = v_per_sample.mean()",
    ),
    (
        "                    v_loss = 0.5 * ((newvalue - b_returns[mb_inds]) ** 2).mean()",
        "                    v_per_sample = 0.5 * (newvalue - b_returns[mb_inds]) ** 2\n"
        "                    v_loss = v_per_sample.mean()",
    ),
    (
        "                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef",
        "                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef\n"
        "                per_sample_loss = pg_per_sample - args.ent_coef * entropy + v_per_sample * args.vf_coef"
        "  # its mean is `loss`",
    ),
)
"""The minibatch loss kept per sample (`per_sample_loss`, whose mean is CleanRL's `loss`), in both value-loss
branches."""

PROBE_EDITS: tuple[Edit, ...] = (
    (
        '    vf_coef: float = 0.5\n    """coefficient of the value function"""\n',
        '    vf_coef: float = 0.5\n    """coefficient of the value function"""\n'
        "    probe_every: int = 10\n"
        '    """the probe measures the first minibatch of iterations 1, 1 + probe_every, ... (App. E: 10)"""\n',
    ),
    (
        "    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)\n",
        "    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)\n"
        "    from robustgrad import GradientTailProbe\n\n"
        '    probe = GradientTailProbe({"actor": [*agent.actor_mean.parameters(), agent.actor_logstd],\n'
        '                               "critic": agent.critic})\n',
    ),
    (
        "                optimizer.zero_grad()\n                loss.backward()",
        "                if (iteration - 1) % args.probe_every == 0 and epoch == 0 and start == 0:  # App. E\n"
        '                    reports = probe.measure(per_sample_loss, scalars={"advantage": mb_advantages})\n'
        "                    for network, report in reports.items():\n"
        "                        for key, value in report.to_dict().items():\n"
        '                            writer.add_scalar(f"tails/{network}/{key}", value, global_step)\n'
        "                optimizer.zero_grad()\n                loss.backward()",
    ),
)
"""The probe (`--probe`)."""

GMOM_EDITS: tuple[Edit, ...] = (
    (
        '    vf_coef: float = 0.5\n    """coefficient of the value function"""\n',
        '    vf_coef: float = 0.5\n    """coefficient of the value function"""\n'
        "    gmom_blocks: int = 8\n"
        '    """the number of blocks of Block-GMOM (Sec. 5, Table 1: 8); a minibatch needs at least that many"""\n',
    ),
    (
        "    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)\n",
        "    import functools\n\n"
        "    from robustgrad import GMOMOptimizer\n\n"
        "    optimizer = GMOMOptimizer(  # Block-GMOM (Sec. 5, Alg. 1): "
        "a median of the actor's and one of the critic's\n"
        '        optim.Adam([{"params": [*agent.actor_mean.parameters(), agent.actor_logstd]},\n'
        '                    {"params": agent.critic.parameters()}], lr=args.learning_rate, eps=1e-5),\n'
        "        num_blocks=args.gmom_blocks, inner=functools.partial(optim.SGD, lr=1.0), modules=agent,\n"
        "    )\n"
        "\n"
        "    def clip_grad_norm(*_):  # CleanRL's gradient-norm clip, on the median, before Adam's step\n"
        "        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)\n\n"
        "    optimizer.optimizer.register_step_pre_hook(clip_grad_norm)\n",
    ),
    (
        '            optimizer.param_groups[0]["lr"] = lrnow',
        "            for group in optimizer.param_groups:  # every group: actor and critic\n"
        '                group["lr"] = lrnow',
    ),
    (
        "                optimizer.zero_grad()\n"
        "                loss.backward()\n"
        "                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)\n"
        "                optimizer.step()",
        "                optimizer.zero_grad()\n"
        "                optimizer.backward(per_sample_loss)  # 8 block-mean gradients from one backward\n"
        "                optimizer.step()  # per-block SGD -> geometric median per group -> grad-norm clip -> Adam",
    ),
)
"""Block-GMOM with PPO's clips kept (`--gmom`)."""

NO_CLIP_EDITS: tuple[Edit, ...] = (
    (
        '    learning_rate: float = 3e-4\n    """the learning rate of the optimizer"""\n',
        "    learning_rate: float = 8e-5\n"
        '    """the learning rate of the optimizer (Robust-PPO-NoClip: Table 1\'s 8e-5)"""\n',
    ),
    (
        '    clip_coef: float = 0.2\n    """the surrogate clipping coefficient"""\n',
        "    clip_coef: float = 0.2\n"
        '    """the value clip\'s range with --clip-vloss (Robust-PPO-NoClip clips no ratio)"""\n',
    ),
    ("    clip_vloss: bool = True\n", "    clip_vloss: bool = False  # Robust-PPO-NoClip: no value clip (Eq. 3)\n"),
    ('    max_grad_norm: float = 0.5\n    """the maximum norm for the gradient clipping"""\n', ""),
    (
        "                pg_per_sample = torch.max(pg_loss1, pg_loss2)",
        "                pg_per_sample = pg_loss1  # no ratio clip",
    ),
    (
        "\n"
        "    def clip_grad_norm(*_):  # CleanRL's gradient-norm clip, on the median, before Adam's step\n"
        "        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)\n\n"
        "    optimizer.optimizer.register_step_pre_hook(clip_grad_norm)\n",
        "",
    ),
    (
        "                optimizer.step()  # per-block SGD -> geometric median per group -> grad-norm clip -> Adam",
        "                optimizer.step()  # per-block SGD -> geometric median per group -> Adam",
    ),
)
"""Robust-PPO-NoClip (`--gmom --no-clip`): no ratio clip, no gradient-norm clip (its `--max-grad-norm` is gone),
no value clip by default (`--clip-vloss` brings it back), and Table 1's learning rate 8e-5 by default."""


class PatchError(ValueError):
    """A file the recipe cannot patch: an anchor is missing or occurs more than once (the message quotes it)."""


def patch(source: str, *, probe: bool = False, gmom: bool = False, no_clip: bool = False) -> str:
    """`source` (CleanRL's `ppo_continuous_action.py`) with the edits of the module docstring applied.

    Raises:
        PatchError: an anchor is missing or not unique, the file is already patched, or `no_clip` without
            `gmom`.
    """
    if no_clip and not gmom:
        raise PatchError("--no-clip removes PPO's clips for Block-GMOM (Robust-PPO-NoClip): pass it with --gmom")
    edits = [*GYMNASIUM_1_EDITS, *PER_SAMPLE_EDITS]
    if gmom:
        edits += GMOM_EDITS
    if probe:  # after GMOM's: its anchors are the step's first two lines, whichever step it is
        setup = PROBE_EDITS[1] if not gmom else _after_gmom(PROBE_EDITS[1])
        edits += (PROBE_EDITS[0], setup, _probe_step(gmom))
    if no_clip:
        edits += NO_CLIP_EDITS
    if "from robustgrad import" in source:
        raise PatchError(
            "the file is already patched (it imports robustgrad): patch a fresh copy of CleanRL's "
            "ppo_continuous_action.py"
        )
    for old, new in edits:
        count = source.count(old)
        if count != 1:
            first = old.strip().splitlines()[0]
            raise PatchError(
                f"the file has {count} copies of the line {first!r} where the recipe expects one: it differs from "
                f"CleanRL's ppo_continuous_action.py at {CLEANRL_COMMIT[:7]}; apply docs/cleanrl.md's changes by hand"
            )
        source = source.replace(old, new)
    return source


def _after_gmom(edit: Edit) -> Edit:
    """The probe's set-up anchored after GMOM's optimizer (whose first line replaced CleanRL's)."""
    anchor = "        num_blocks=args.gmom_blocks, inner=functools.partial(optim.SGD, lr=1.0), modules=agent,\n    )\n"
    return anchor, anchor + edit[1].split("\n", 1)[1]


def _probe_step(gmom: bool) -> Edit:
    """The probe's measurement, before whichever step the file takes."""
    old, new = PROBE_EDITS[2]
    if not gmom:
        return old, new
    step = "                optimizer.zero_grad()\n                optimizer.backward(per_sample_loss)"
    return step, new.replace(old, step)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """`python -m integrations.cleanrl FILE [--probe] [--gmom [--no-clip]] [-o OUT]`."""
    parser = argparse.ArgumentParser(prog="python -m integrations.cleanrl", description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path, help="a copy of CleanRL's ppo_continuous_action.py")
    parser.add_argument("--probe", action="store_true", help="add the gradient-tail probe (App. E)")
    parser.add_argument("--gmom", action="store_true", help="train with Block-GMOM (Sec. 5)")
    parser.add_argument("--no-clip", action="store_true", help="with --gmom: no ratio and gradient-norm clip")
    parser.add_argument("-o", "--out", type=Path, default=None, help="write here (default: stdout)")
    options = parser.parse_args(argv)
    try:
        source = options.file.read_text(encoding="utf-8")
        patched = patch(source, probe=options.probe, gmom=options.gmom, no_clip=options.no_clip)
    except UnicodeDecodeError as exc:
        print(
            f"python -m integrations.cleanrl: error: {options.file} is not UTF-8 text "
            f"(byte {exc.object[exc.start]:#04x} "
            f"at offset {exc.start}): give a copy of CleanRL's ppo_continuous_action.py",
            file=sys.stderr,
        )
        sys.exit(2)
    except (OSError, PatchError) as exc:
        print(f"python -m integrations.cleanrl: error: {exc}", file=sys.stderr)
        sys.exit(2)
    if options.out is None:
        sys.stdout.write(patched)
    else:
        options.out.write_text(patched)


if __name__ == "__main__":
    main()
