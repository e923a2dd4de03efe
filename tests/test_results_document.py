"""docs/RESULTS.md as committed: its status line agrees with its compute table, every registered table has its
block, every table is well formed, and every figure it draws is linked from the documentation (and every link
points to a figure that exists)."""

import re
from pathlib import Path

import pytest

from robustgrad.experiments import results

DOCS = Path(__file__).resolve().parents[1] / "docs"
TEXT = (DOCS / "RESULTS.md").read_text(encoding="utf-8")
BLOCKS = dict(re.findall(r"<!-- begin ([a-z0-9-]+) -->\n(.*?)<!-- end \1 -->", TEXT, re.S))


def test_the_status_line_counts_the_runs_and_core_hours_of_the_compute_table():
    status = re.fullmatch(r"\*\*The store holds (\d+) runs\*\* \(\d+M environment steps, ([\d.]+) core-hours, "
                          r'table "compute"; by sweep: (.*)\), and every table below is generated from them\.\n',
                          BLOCKS["status"])
    assert status, BLOCKS["status"]
    runs, hours, sweeps = int(status[1]), status[2], status[3]
    total = re.search(r"^\| all \|  \| (\d+) \|  \| \*\*([\d.]+)\*\* \|$", BLOCKS["compute"], re.M)
    assert (runs, hours) == (int(total[1]), total[2])
    per_sweep = {}
    for line in BLOCKS["compute"].splitlines()[2:-1]:
        sweep, _, count = (cell.strip() for cell in line.split("|")[1:4])
        per_sweep[sweep] = per_sweep.get(sweep, 0) + int(count)
    assert sweeps == ", ".join(f"{sweep} {count}" for sweep, count in per_sweep.items())
    assert sum(per_sweep.values()) == runs


def test_every_registered_table_has_its_block_and_every_block_a_table():
    assert set(BLOCKS) == set(results.TABLES)


@pytest.mark.parametrize("name", sorted(set(BLOCKS) - {"status"}))
def test_every_table_row_has_the_headers_cells(name):
    lines = BLOCKS[name].splitlines()
    assert lines and lines[1].startswith("|---")
    widths = {line.count("|") for line in lines}
    assert widths == {lines[0].count("|")}, f"{name}: a cell holds a '|' or a row lacks a cell"


def test_every_figure_is_linked_and_every_linked_figure_exists():
    linked = {(page.parent / link).resolve() for page in DOCS.rglob("*.md")
              for link in re.findall(r"\(((?:[\w.-]+/)*fig[\w.-]*\.png)\)", page.read_text(encoding="utf-8"))}
    drawn = {path.resolve() for path in DOCS.glob("fig*.png")}
    assert not drawn - linked, f"drawn, never linked: {sorted(path.name for path in drawn - linked)}"
    assert all(path.exists() for path in linked), f"linked, not drawn: {sorted(p for p in linked if not p.exists())}"
