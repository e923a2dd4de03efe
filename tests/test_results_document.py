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
    lines = BLOCKS["compute"].splitlines()
    header = [cell.strip() for cell in lines[0].split("|")[1:-1]]
    rows = [dict(zip(header, (cell.strip() for cell in line.split("|")[1:-1]))) for line in lines[2:]]
    total = rows.pop()
    assert total["sweep"] == "all" and (runs, hours) == (int(total["runs"]), total["core-hours"].strip("*"))
    per_sweep = {}
    for row in rows:
        per_sweep[row["sweep"]] = per_sweep.get(row["sweep"], 0) + int(row["runs"])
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


def test_every_example_has_its_entry_on_the_examples_page():
    page = (DOCS / "examples.md").read_text(encoding="utf-8")
    examples = sorted(path.name for path in (DOCS.parent / "examples").glob("*.py"))
    assert examples and [name for name in examples if f"`examples/{name}" not in page] == []


def test_the_install_path_is_the_checkout_with_its_extras_everywhere():
    pages = {name: (DOCS.parent / name).read_text(encoding="utf-8")
             for name in ("README.md", "docs/index.md", "docs/sb3.md", "docs/getting-started.md")}
    for name, text in pages.items():
        assert "pip install robustgrad[" not in text and "pip install 'robustgrad[" not in text, name
        assert './robustgrad[sb3]' in text, name  # no index serves robustgrad: the checkout with its extras


def test_the_guides_explain_the_numbers_a_user_sees():
    probe = (DOCS / "guide" / "probe.md").read_text(encoding="utf-8")
    for needle in ("3^¼ = 1.316", "alpha", "gaussian_fraction", "attach", "observe", "to_jsonl", "max_grad_norm"):
        assert needle in probe, needle
    advantages = (DOCS / "guide" / "advantages.md").read_text(encoding="utf-8")
    for needle in ("1.4826", "last_clip_fraction", "clip_advantages", "MAD = 0"):
        assert needle in advantages, needle
