"""`robustgrad-plot`: figures and tables from run directories or the results store (the experiments layer's
console script; `robustgrad-sweep` is `robustgrad.experiments.sweep`'s). Nothing here imports torch:
reading results needs numpy and matplotlib only.

Bad input ends with a one-line `<prog>: error: ...` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Optional

from robustgrad.ppo.cli import fail, help_text

__all__ = ["plot_main"]


def _paper_main(argv: list[str]) -> None:
    """`robustgrad-plot paper RUN_DIR... --out DIR`: the paper's figures (robustgrad.experiments.figures)."""
    parser = argparse.ArgumentParser(prog="robustgrad-plot paper", description=help_text(_paper_main.__doc__))
    parser.add_argument("run_dirs", nargs="+", help="run directories written by robustgrad-ppo or robustgrad-sweep")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    parser.add_argument(
        "--random-returns",
        default=None,
        help="JSON {env: random-agent return} (robustgrad-plot random-returns): adds Fig. 3 and Fig. 5",
    )
    parser.add_argument("--summary", default=None, help="also write the RESULTS.md numbers as JSON to this file")
    parser.add_argument("--dpi", type=int, default=80, help="PNG resolution (default 80)")
    parser.add_argument(
        "--family",
        default=None,
        metavar="NAME",
        help="one set of figures over all the runs (mean over tasks), named fig_*_NAME.png",
    )
    options = parser.parse_args(argv)
    from robustgrad.experiments import figures, records

    random = json.loads(open(options.random_returns).read()) if options.random_returns else None
    paths = figures.paper_figures(options.run_dirs, options.out, random, dpi=options.dpi, family=options.family)
    if options.summary:
        summary = figures.summarise(records.load_runs(options.run_dirs), random or {})
        with open(options.summary, "w") as file:
            file.write(json.dumps(summary, indent=1, sort_keys=True) + "\n")
        paths.append(options.summary)
    print("\n".join(str(path) for path in paths), flush=True)


def _results_main(argv: list[str]) -> None:
    """`robustgrad-plot results STORE --out DIR [--results FILE]`: docs/RESULTS.md's figures and tables from the
    results store alone (robustgrad.experiments.tables)."""
    parser = argparse.ArgumentParser(prog="robustgrad-plot results", description=help_text(_results_main.__doc__))
    parser.add_argument("store", help="results store (docs/results): *.json.gz records and random_returns.json")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    parser.add_argument(
        "--results",
        default=None,
        help="Markdown file whose <!-- begin NAME --> ... <!-- end NAME --> tables are rewritten",
    )
    parser.add_argument("--dpi", type=int, default=110, help="PNG resolution (default 110)")
    options = parser.parse_args(argv)
    from robustgrad.experiments import results

    paths = results.build(options.store, options.out, options.results, dpi=options.dpi)
    print("\n".join(str(path) for path in paths), flush=True)


def _random_returns_main(argv: list[str]) -> None:
    """`robustgrad-plot random-returns --envs ENV... --out FILE`: random-agent returns for normalised rewards."""
    parser = argparse.ArgumentParser(
        prog="robustgrad-plot random-returns", description=help_text(_random_returns_main.__doc__)
    )
    parser.add_argument("--envs", nargs="+", required=True, help="environment ids")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per env (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the envs and the actions (default 0)")
    parser.add_argument("--out", required=True, help="JSON file to write {env: mean return}")
    options = parser.parse_args(argv)
    from robustgrad.experiments.figures import random_returns

    result = {}
    for env in options.envs:
        result[env] = random_returns(env, options.episodes, options.seed)
        print(f"{env}: random-agent return {result[env]:.1f} over {options.episodes} episodes", flush=True)
    with open(options.out, "w") as file:
        file.write(json.dumps(result, indent=1, sort_keys=True) + "\n")


def plot_main(argv: Optional[list[str]] = None) -> None:
    """`robustgrad-plot RUN_DIR... --out DIR`: reward, KL and kurtosis figures (PNG).

    Sub-commands: `robustgrad-plot paper RUN_DIR... --out DIR` (the paper's figures),
    `robustgrad-plot results STORE --out DIR --results FILE` (docs/RESULTS.md from the results store) and
    `robustgrad-plot random-returns --envs ENV... --out FILE` (random-agent returns).
    """
    argv = sys.argv[1:] if argv is None else argv
    commands = {
        "paper": ("robustgrad-plot paper", _paper_main),
        "results": ("robustgrad-plot results", _results_main),
        "random-returns": ("robustgrad-plot random-returns", _random_returns_main),
    }
    if argv and argv[0] in commands:
        prog, command = commands[argv[0]]
        try:
            command(argv[1:])
        except (ValueError, OSError) as exc:  # bad store or run directory, records, files
            fail(prog, exc)
        return
    parser = argparse.ArgumentParser(prog="robustgrad-plot", description=help_text(plot_main.__doc__))
    parser.add_argument("run_dirs", nargs="+", help="run directories written by robustgrad-ppo")
    parser.add_argument("--out", required=True, help="directory for the PNG files")
    options = parser.parse_args(argv)
    try:
        from robustgrad.experiments.plot import plot_runs

        paths = plot_runs(options.run_dirs, options.out)
    except ValueError as exc:  # a directory that holds no run
        fail("robustgrad-plot", exc)
    print("\n".join(str(path) for path in paths), flush=True)
