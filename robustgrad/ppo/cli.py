"""Console scripts of the reference PPO: `robustgrad-ppo` (train), `robustgrad-eval` (evaluate a run),
`robustgrad-offpolicy` (the off-policy protocol from a run's snapshots). `robustgrad-plot` and `robustgrad-sweep`
are the experiments layer's (`robustgrad.experiments.cli`, `robustgrad.experiments.sweep`).

Bad input (unknown env id or algo, non-positive steps, a run directory that holds another run, a
corrupt checkpoint, ...) ends with a one-line `<prog>: error: ...` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn, Optional

import tyro

from robustgrad.gmom.estimators import ESTIMATORS
from robustgrad.ppo import rundir
from robustgrad.ppo.config import ALGOS, Args, ConfigError, preset

__all__ = ["eval_main", "fail", "parse_train_args", "offpolicy_main", "train_main"]


def _user_errors() -> tuple[type[Exception], ...]:
    """The errors that end in one line: a bad config, env id, run directory or checkpoint (imported when one is
    raised, so that `--help` answers without importing torch or the env factories)."""
    from integrations import UnknownEnvError
    from robustgrad.ppo.checkpoints import CheckpointError

    return ConfigError, UnknownEnvError, rundir.RunDirError, CheckpointError


_WRITE_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR})
"""OSErrors of a run directory that cannot be written (full disk, permissions, a file in the way)."""


def help_text(doc: Optional[str]) -> str:
    """A docstring as `--help` shows it: without reStructuredText's double backticks."""
    return (doc or "").replace("``", "")


def fail(prog: str, exc: BaseException | str) -> NoReturn:
    """End the command with one line `<prog>: error: ...` on stderr and exit status 2."""
    message = " ".join(str(exc).split())
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_train_args(argv: list[str]) -> Args:
    """Args from a command line: `--algo` picks the preset whose values are the defaults.

    With `--resume` and a run directory that holds a run, the stored config is the default
    instead, so `--run-dir DIR --resume` alone continues the run; a flag that contradicts the
    stored config is reported by `prepare_run_dir`.
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", default="ppo")
    known, _ = pre.parse_known_args(argv)
    if known.algo not in ALGOS:
        raise ConfigError(f"unknown algo {known.algo!r}; choose one of {', '.join(ALGOS)}")
    args = tyro.cli(Args, default=preset(known.algo), args=argv, prog="robustgrad-ppo")
    run_dir = rundir.resolve_run_dir(args)
    if args.resume and (run_dir / rundir.CONFIG).exists():
        stored = rundir.config_from_dict(rundir.read_config(run_dir))
        args = tyro.cli(Args, default=dataclasses.replace(stored, resume=True), args=argv, prog="robustgrad-ppo")
    return args


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}"


def _print_progress(total: int) -> Any:
    """The CLI's line per iteration: progress, return, KL, speed, time elapsed in this process and the ETA (from
    this process's mean time per iteration)."""
    started, first = time.monotonic(), None

    def show(record: dict[str, Any]) -> None:
        nonlocal first
        first = record["iteration"] if first is None else first
        elapsed = time.monotonic() - started
        eta = elapsed / (record["iteration"] - first + 1) * (total - record["iteration"])
        episodic_return = record["episodic_return"]
        shown = "     n/a" if episodic_return is None else f"{episodic_return:8.1f}"
        print(
            f"[{record['iteration']:>{len(str(total))}}/{total}] step {record['global_step']:>9} | "
            f"return {shown} | kl {record['approx_kl']:.4f} | {record['sps']:6.0f} sps | "
            f"{_clock(elapsed)} elapsed, ETA {_clock(eta)}",
            flush=True,
        )

    return show


COMPILE_NOTICE_S = 3.0
"""A warm-up of the kernels longer than this is a compilation (loading them from the cache takes ~1 s)."""


def _warm_up_kernels() -> None:
    """Compile (or load from numba's cache) the median kernels before training, saying so when that takes a while:
    the first run of a fresh install that skipped `scripts/setup.sh`'s warm-up, or a machine with no writable
    cache."""
    from robustgrad import _kernels

    notice = threading.Timer(
        COMPILE_NOTICE_S,
        lambda: print("compiling the geometric-median kernels (numba, once per installation, ~20 s)", flush=True),
    )
    notice.start()
    try:
        _kernels.warm_up()
    finally:
        notice.cancel()


def _check_resumable(run_dir: Path) -> None:
    """`--resume` needs a run to continue: a missing or empty directory (a typo, most often) is an error here, where a
    fresh run with every default would otherwise start in silence (`robustgrad-sweep` passes `--resume` to start
    or continue each point, through `parse_train_args`, and is not affected)."""
    if not (run_dir / rundir.CONFIG).exists():
        state = "does not exist" if not run_dir.exists() else "holds no run"
        raise rundir.RunDirError(
            f"--resume: {run_dir} {state}; give the --run-dir of an existing run, or drop --resume to start a new one"
        )


def _finished(args: Args) -> bool:
    """Whether the run's checkpoint holds exactly its planned iterations (more: `train` says the total is too
    small)."""
    from robustgrad.ppo.checkpoints import load_checkpoint

    state = load_checkpoint(rundir.resolve_run_dir(args) / rundir.CHECKPOINT)
    return state is not None and int(state["iteration"]) == args.total_steps // args.steps_per_iteration


def train_main(argv: Optional[list[str]] = None) -> None:
    """`robustgrad-ppo`: train a preset (`--help`: every option; `--list-envs`: MuJoCo and dm-control tasks)."""
    argv = sys.argv[1:] if argv is None else argv
    if "--list-envs" in argv:
        from integrations import list_envs

        print("\n".join(list_envs()))
        return
    try:  # before torch is imported: --help answers at once
        args = parse_train_args(argv)
        if args.resume:
            _check_resumable(rundir.resolve_run_dir(args))
            rundir.prepare_run_dir(args)  # a resumed run's config must match the stored one (it writes nothing)
    except (ConfigError, rundir.RunDirError) as exc:
        fail("robustgrad-ppo", exc)
    try:
        from robustgrad.ppo.train import train

        if args.resume and _finished(args):
            print(
                f"{rundir.resolve_run_dir(args)} is already complete ({args.total_steps // args.steps_per_iteration} "
                f"iterations): nothing to resume; give a larger --total-steps to continue it",
                flush=True,
            )
            return

        if ESTIMATORS[args.aggregator].geometric:
            _warm_up_kernels()

        run_dir = train(args, progress=_print_progress(args.total_steps // args.steps_per_iteration))
    except _user_errors() as exc:
        fail("robustgrad-ppo", exc)
    except OSError as exc:
        if exc.errno not in _WRITE_ERRORS:
            raise
        fail(
            "robustgrad-ppo",
            f"cannot write {exc.filename or 'the run directory'}: {exc.strerror}. The last "
            f"checkpoint is intact: free space (or fix the permissions) and rerun with --resume",
        )
    print(f"run directory: {run_dir}", flush=True)


def eval_main(argv: Optional[list[str]] = None) -> None:
    """`robustgrad-eval RUN_DIR [--episodes N] [--seed S]`: prints one line per episode, then the JSON summary."""
    parser = argparse.ArgumentParser(prog="robustgrad-eval", description=help_text(eval_main.__doc__))
    parser.add_argument("run_dir", help="run directory written by robustgrad-ppo")
    parser.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    parser.add_argument("--seed", type=int, default=None, help="evaluation env seed (default: the run's seed)")
    options = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        from robustgrad.ppo.evaluate import evaluate

        result = evaluate(
            options.run_dir,
            options.episodes,
            seed=options.seed,
            progress=lambda i, ret, length: print(f"episode {i + 1}: return {ret:.1f}, length {length}", flush=True),
        )
    except _user_errors() + (ValueError,) as exc:
        fail("robustgrad-eval", exc)
    print(json.dumps(result), flush=True)


def offpolicy_main(argv: Optional[list[str]] = None) -> None:
    """`robustgrad-offpolicy RUN_DIR [--iteration K ...]`: the off-policy protocol (App. E) replayed from the run's
    snapshots, at the stages chosen from its returns (init, ~50 % and max return) or at the given iterations,
    written to RUN_DIR/offpolicy.jsonl; prints the stages."""
    parser = argparse.ArgumentParser(prog="robustgrad-offpolicy", description=help_text(offpolicy_main.__doc__))
    parser.add_argument("run_dir", help="run directory trained with --snapshot-every P")
    parser.add_argument(
        "--iteration", type=int, nargs="+", default=None, help="probe these snapshot iterations instead of the stages"
    )
    options = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import torch

        from robustgrad.ppo import offpolicy, snapshots

        config = rundir.config_from_dict(rundir.read_config(Path(options.run_dir)))
        torch.set_num_threads(config.torch_threads)
        chosen = None if options.iteration is None else {f"iteration-{k}": k for k in options.iteration}
        chosen = offpolicy.measure_stages(options.run_dir, chosen)
    except _user_errors() + (snapshots.SnapshotError,) as exc:
        fail("robustgrad-offpolicy", exc)
    for name, iteration in chosen.items():
        print(f"{name}: iteration {iteration}", flush=True)
    print(f"records: {Path(options.run_dir) / rundir.OFFPOLICY}", flush=True)
