"""Console scripts: ``robustgrad-ppo`` (train), ``robustgrad-eval`` (evaluate a run), ``robustgrad-plot`` (figures),
``robustgrad-probe`` (the off-policy protocol from a run's snapshots).

Bad input (unknown env id or algo, non-positive steps, a run directory that holds another run, a
corrupt checkpoint, ...) ends with a one-line ``<prog>: error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import errno
import dataclasses
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any, NoReturn, Optional

import tyro

from robustgrad.ppo import rundir
from robustgrad.ppo.config import ALGOS, Args, ConfigError, preset

__all__ = ["eval_main", "parse_train_args", "plot_main", "probe_main", "train_main"]


def _user_errors() -> tuple[type[Exception], ...]:
    """The errors that end in one line: a bad config, env id, run directory or checkpoint (imported when one is
    raised, so that ``--help`` answers without importing torch or the env factories)."""
    from integrations import UnknownEnvError
    from robustgrad.ppo.checkpoints import CheckpointError

    return ConfigError, UnknownEnvError, rundir.RunDirError, CheckpointError


_WRITE_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR})
"""OSErrors of a run directory that cannot be written (full disk, permissions, a file in the way)."""


def _fail(prog: str, exc: BaseException) -> NoReturn:
    message = " ".join(str(exc).split())
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_train_args(argv: list[str]) -> Args:
    """Args from a command line: ``--algo`` picks the preset whose values are the defaults.

    With ``--resume`` and a run directory that holds a run, the stored config is the default
    instead, so ``--run-dir DIR --resume`` alone continues the run; a flag that contradicts the
    stored config is reported by :func:`~robustgrad.ppo.rundir.prepare_run_dir`.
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
    the first run of a fresh install that skipped ``scripts/setup.sh``'s warm-up, or a machine with no writable
    cache."""
    from robustgrad import _kernels

    notice = threading.Timer(
        COMPILE_NOTICE_S, lambda: print("compiling the geometric-median kernels (numba, once per installation, ~20 s)", flush=True)
    )
    notice.start()
    try:
        _kernels.warm_up()
    finally:
        notice.cancel()


def train_main(argv: Optional[list[str]] = None) -> None:
    """``robustgrad-ppo``: train a preset (``--help``: every option; ``--list-envs``: MuJoCo and dm-control tasks)."""
    argv = sys.argv[1:] if argv is None else argv
    if "--list-envs" in argv:
        from integrations import list_envs

        print("\n".join(list_envs()))
        return
    try:  # before torch is imported: --help answers at once
        args = parse_train_args(argv)
    except (ConfigError, rundir.RunDirError) as exc:
        _fail("robustgrad-ppo", exc)
    try:
        from robustgrad.ppo.train import train

        if args.aggregator == "gmom":
            _warm_up_kernels()

        run_dir = train(args, progress=_print_progress(args.total_steps // args.steps_per_iteration))
    except _user_errors() as exc:
        _fail("robustgrad-ppo", exc)
    except OSError as exc:
        if exc.errno not in _WRITE_ERRORS:
            raise
        _fail("robustgrad-ppo", f"cannot write {exc.filename or 'the run directory'}: {exc.strerror}. The last "
                                f"checkpoint is intact: free space (or fix the permissions) and rerun with --resume")
    print(f"run directory: {run_dir}", flush=True)


def eval_main(argv: Optional[list[str]] = None) -> None:
    """``robustgrad-eval RUN_DIR [--episodes N] [--seed S]``: prints one line per episode, then the JSON summary."""
    parser = argparse.ArgumentParser(prog="robustgrad-eval", description=eval_main.__doc__)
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
    except (*_user_errors(), ValueError) as exc:
        _fail("robustgrad-eval", exc)
    print(json.dumps(result), flush=True)


def probe_main(argv: Optional[list[str]] = None) -> None:
    """``robustgrad-probe RUN_DIR [--iteration K ...]``: the off-policy protocol (App. E) replayed from the run's
    snapshots, at the stages chosen from its returns (init, ~50 % and max return) or at the given iterations,
    written to RUN_DIR/offpolicy.jsonl; prints the stages."""
    parser = argparse.ArgumentParser(prog="robustgrad-probe", description=probe_main.__doc__)
    parser.add_argument("run_dir", help="run directory trained with --snapshot-every P")
    parser.add_argument("--iteration", type=int, nargs="+", default=None,
                        help="probe these snapshot iterations instead of the stages")
    options = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import torch

        from robustgrad.ppo import offpolicy, snapshots

        config = rundir.config_from_dict(rundir.read_config(Path(options.run_dir)))
        torch.set_num_threads(config.torch_threads)
        chosen = None if options.iteration is None else {f"iteration-{k}": k for k in options.iteration}
        chosen = offpolicy.probe_stages(options.run_dir, chosen)
    except (*_user_errors(), snapshots.SnapshotError) as exc:
        _fail("robustgrad-probe", exc)
    for name, iteration in chosen.items():
        print(f"{name}: iteration {iteration}", flush=True)
    print(f"records: {Path(options.run_dir) / rundir.OFFPOLICY}", flush=True)


def _paper_main(argv: list[str]) -> None:
    """``robustgrad-plot paper RUN_DIR... --out DIR``: the paper's figures (robustgrad.ppo.figures)."""
    parser = argparse.ArgumentParser(prog="robustgrad-plot paper", description=_paper_main.__doc__)
    parser.add_argument("run_dirs", nargs="+", help="run directories written by robustgrad-ppo or robustgrad-sweep")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    parser.add_argument("--random-returns", default=None,
                        help="JSON {env: random-agent return} (robustgrad-plot random-returns): adds Fig. 3 and Fig. 5")
    parser.add_argument("--summary", default=None, help="also write the RESULTS.md numbers as JSON to this file")
    parser.add_argument("--dpi", type=int, default=80, help="PNG resolution (default 80)")
    parser.add_argument("--aggregate", default=None, metavar="NAME",
                        help="one set of figures over all the runs (mean over tasks), named fig_*_NAME.png")
    options = parser.parse_args(argv)
    from robustgrad.ppo import figures

    random = json.loads(open(options.random_returns).read()) if options.random_returns else None
    paths = figures.paper_figures(options.run_dirs, options.out, random, dpi=options.dpi, aggregate=options.aggregate)
    if options.summary:
        summary = figures.summarise(figures.load_runs(options.run_dirs), random or {})
        with open(options.summary, "w") as file:
            file.write(json.dumps(summary, indent=1, sort_keys=True) + "\n")
        paths.append(options.summary)
    print("\n".join(str(path) for path in paths), flush=True)


def _results_main(argv: list[str]) -> None:
    """``robustgrad-plot results STORE --out DIR [--results FILE]``: docs/RESULTS.md's figures and tables from the
    results store alone (robustgrad.ppo.report)."""
    parser = argparse.ArgumentParser(prog="robustgrad-plot results", description=_results_main.__doc__)
    parser.add_argument("store", help="results store (docs/results): *.json.gz records and random_returns.json")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    parser.add_argument("--results", default=None,
                        help="Markdown file whose <!-- begin NAME --> ... <!-- end NAME --> tables are rewritten")
    parser.add_argument("--dpi", type=int, default=110, help="PNG resolution (default 110)")
    options = parser.parse_args(argv)
    from robustgrad.ppo import report

    paths = report.build(options.store, options.out, options.results, dpi=options.dpi)
    print("\n".join(str(path) for path in paths), flush=True)


def _random_returns_main(argv: list[str]) -> None:
    """``robustgrad-plot random-returns --envs ENV... --out FILE``: random-agent returns for normalised rewards."""
    parser = argparse.ArgumentParser(prog="robustgrad-plot random-returns", description=_random_returns_main.__doc__)
    parser.add_argument("--envs", nargs="+", required=True, help="environment ids")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per env (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the envs and the actions (default 0)")
    parser.add_argument("--out", required=True, help="JSON file to write {env: mean return}")
    options = parser.parse_args(argv)
    from robustgrad.ppo.figures import random_returns

    result = {}
    for env in options.envs:
        result[env] = random_returns(env, options.episodes, options.seed)
        print(f"{env}: random-agent return {result[env]:.1f} over {options.episodes} episodes", flush=True)
    with open(options.out, "w") as file:
        file.write(json.dumps(result, indent=1, sort_keys=True) + "\n")


def plot_main(argv: Optional[list[str]] = None) -> None:
    """``robustgrad-plot RUN_DIR... --out DIR``: reward, KL and kurtosis figures (PNG).

    Sub-commands: ``robustgrad-plot paper RUN_DIR... --out DIR`` (the paper's figures),
    ``robustgrad-plot results STORE --out DIR --results FILE`` (docs/RESULTS.md from the results store) and
    ``robustgrad-plot random-returns --envs ENV... --out FILE`` (random-agent returns).
    """
    argv = sys.argv[1:] if argv is None else argv
    commands = {"paper": ("robustgrad-plot paper", _paper_main),
                "results": ("robustgrad-plot results", _results_main),
                "random-returns": ("robustgrad-plot random-returns", _random_returns_main)}
    if argv and argv[0] in commands:
        prog, command = commands[argv[0]]
        try:
            command(argv[1:])
        except (*_user_errors(), ValueError, OSError) as exc:
            _fail(prog, exc)
        return
    parser = argparse.ArgumentParser(prog="robustgrad-plot", description=plot_main.__doc__)
    parser.add_argument("run_dirs", nargs="+", help="run directories written by robustgrad-ppo")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    options = parser.parse_args(argv)
    try:
        from robustgrad.ppo.plot import plot_runs

        paths = plot_runs(options.run_dirs, options.out)
    except (*_user_errors(), ValueError) as exc:
        _fail("robustgrad-plot", exc)
    print("\n".join(str(path) for path in paths), flush=True)
