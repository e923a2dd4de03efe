"""Benchmarks report ratios against a baseline measured in the same run.

In every pytest-benchmark group, the test whose name contains ``baseline`` is the reference: after
the run a table prints each benchmark's median and minimum time divided by the baseline's, and the
ratios that interleaved comparisons measured inside one test. The median is the typical cost; the
minimum is the least disturbed by other work on the machine (this 2-core machine's speed drifts by
tens of percent between tests), so both are shown.
"""

import gc

import pytest
import torch

import common

torch.set_num_threads(1)


def pytest_configure(config):
    """``--benchmark-disable`` (CI) runs every benchmark once at a tiny size: see ``common.size``."""
    common.SMOKE = bool(config.getoption("benchmark_disable", False))


@pytest.fixture(autouse=True)
def _collect_garbage():
    """Collect the previous tests' objects first: an engine left open (GMOMOptimizer, probe) keeps the global
    module forward hook installed, which would slow every later test's forward, baselines included."""
    gc.collect()


@pytest.fixture(params=[64, 256], ids=["H64", "H256"])
def hidden(request):
    """Hidden width of the PPO actor (the issues' targets are for 64; 256 is reported too)."""
    return request.param


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    session = getattr(config, "_benchmarksession", None)
    if session is None or not session.benchmarks or common.SMOKE:
        return
    groups: dict[str, list] = {}
    for bench in session.benchmarks:
        groups.setdefault(bench.group or "", []).append(bench)
    lines = []
    for group, benches in sorted(groups.items()):
        for b in benches:  # comparisons timed inside one test (interleaved_ratios)
            if "ratio_median" in b.extra_info:
                lines.append(f"{group:<32} {b.name:<56} median {b.extra_info['ratio_median']:6.2f}x"
                             f"   min {b.extra_info['ratio_min']:6.2f}x")
        baselines = [b for b in benches if "baseline" in b.name]
        if not baselines:
            continue
        base = baselines[0].stats
        for b in benches:
            lines.append(
                f"{group:<32} {b.name:<56} median {b.stats.median * 1e3:8.3f} ms {b.stats.median / base.median:6.2f}x"
                f"   min {b.stats.min * 1e3:8.3f} ms {b.stats.min / base.min:6.2f}x"
            )
    if lines:
        terminalreporter.write_sep("-", "ratios against each group's baseline (same run)")
        for line in lines:
            terminalreporter.write_line(line)
