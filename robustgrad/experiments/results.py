"""docs/RESULTS.md's figures and tables, rebuilt from the results store alone.

::

    robustgrad-plot results docs/results --out docs --results docs/RESULTS.md

reads every record under the store (`robustgrad.experiments.records`; `main/`, `anneal/`, `tamed/`,
`paper/`) and
its `random_returns.json`, draws the paper's figures for each family of tasks (MuJoCo, dm-control: the mean over
the family's tasks, as the paper aggregates) into `--out`, and rewrites each generated table of the results
file in place: a table sits between `<!-- begin NAME -->` and `<!-- end NAME -->` lines, and the prose
around it is left as it is. `TABLES` lists the names.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

from robustgrad.experiments import claims, figures, paper, records, tamed
from robustgrad.experiments import tables as run_tables
from robustgrad.experiments.records import Run
from robustgrad.experiments.tables import Runs, load_rows
from robustgrad.families import TITLES, family_of

__all__ = ["ROW_FILES", "TABLES", "build", "load_store", "tables", "update_results"]

TABLES: dict[str, Callable[[Runs], str]] = {**run_tables.TABLES, **claims.TABLES, **tamed.TABLES, **paper.TABLES}
"""The generated tables of RESULTS.md, by block name."""
_BLOCK = re.compile(r"(<!-- begin (?P<name>[a-z0-9-]+) -->\n).*?(<!-- end (?P=name) -->)", re.S)


def load_store(store: str | Path) -> list[Run]:
    """Every record under `store` (recursively), in name order."""
    return records.load_records(sorted(Path(store).rglob("*.json.gz")))


ROW_FILES = (tamed.MECHANISM, tamed.REPLAYS, paper.ADAM_EPS)
"""The store's files of rows (outputs of the examples that measure snapshots) that tables read."""


def tables(
    runs: Sequence[Run], random: dict[str, float], rows: Optional[Mapping[str, Sequence[dict[str, Any]]]] = None
) -> dict[str, str]:
    """Every table of `TABLES` as Markdown (`rows`: the store's `ROW_FILES`, name → rows)."""
    data = Runs(runs, random, rows)
    return {name: make(data) for name, make in TABLES.items()}


def update_results(path: str | Path, generated: dict[str, str]) -> list[str]:
    """Rewrite the generated blocks of the Markdown file at `path`; return the names of the blocks replaced.

    Raises:
        ValueError: a block names a table that does not exist.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    replaced = []

    def fill(match: re.Match) -> str:
        name = match["name"]
        if name not in generated:
            raise ValueError(f"{path} has a block {name!r}; the tables are {', '.join(generated)}")
        replaced.append(name)
        return f"{match.group(1)}{generated[name]}\n{match.group(3)}"

    path.write_text(_BLOCK.sub(fill, text), encoding="utf-8")
    return replaced


def build(store: str | Path, out_dir: str | Path, results: Optional[str | Path] = None, dpi: int = 110) -> list[Path]:
    """Figures per family into `out_dir` and, with `results`, its tables rewritten; returns the files written.

    Raises:
        ValueError: the store holds no record.
    """
    store, out_dir = Path(store), Path(out_dir)
    runs = load_store(store)
    if not runs:
        raise ValueError(f"{store} holds no results record (*.json.gz)")
    random_file = store / "random_returns.json"
    random = json.loads(random_file.read_text()) if random_file.exists() else {}
    presets = [run for run in runs if not run.custom]  # the paper's variants, as their presets run them
    main = [run for run in presets if not run.config.get("anneal_lr")]
    written = []
    for family in TITLES:
        members = [run for run in main if family_of(run.env) == family]
        if members:
            written += figures.write_figures(members, out_dir, random, dpi=dpi, family=family)
    annealed_envs = {run.env for run in runs if run.config.get("anneal_lr")}
    if annealed_envs:
        members = [run for run in presets if run.env in annealed_envs and run.config["algo"] != "a2c"]
        written.append(figures.save(figures.kl_curves(members), out_dir / "fig_kl_annealed_lr.png", dpi))
    rows = {name: load_rows(store, name) for name in ROW_FILES}
    if rows[tamed.MECHANISM]:
        written.append(
            figures.save(tamed.mechanism_figure(rows[tamed.MECHANISM]), out_dir / "fig_tamed_mechanism.png", dpi)
        )
    if results is not None:
        update_results(results, tables(runs, random, rows))
        written.append(Path(results))
    return written
