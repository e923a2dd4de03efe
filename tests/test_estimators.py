"""The table of estimators: every entry against an independent oracle (NumPy and scipy on the block means or the
per-sample norms), the table's own checks, and the rule that nothing outside it names an estimator."""

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch

from robustgrad.gmom import estimators
from robustgrad.gmom.estimators import ESTIMATORS, HUBER_K, Option, Spec
from reference import weiszfeld

ROOT = Path(__file__).resolve().parents[1]


def huber_oracle(blocks, huber_k=HUBER_K, delta=1e-11):
    """The root of f(m) = sum_i clip((x_i - m) / s, -k, k) per coordinate, s the normal-consistent MAD (scipy's):
    the middle of the roots of f = +delta and f = -delta (scipy's brentq), each moved back by its offset, so that
    a stretch where f is 0 gives its middle; a coordinate with s = 0 keeps its median."""
    out = []
    for x in blocks.T:
        s = scipy.stats.median_abs_deviation(x, scale="normal")
        if s == 0:
            out.append(np.median(x))
            continue
        f = lambda m: np.clip((x - m) / s, -huber_k, huber_k).sum()  # noqa: E731
        ends = [scipy.optimize.brentq(lambda m: f(m) - d, x.min() - 1, x.max() + 1, xtol=1e-15, rtol=1e-15) + d * s
                for d in (delta, -delta)]
        out.append(np.mean(ends))
    return np.array(out)


BLOCK_ORACLES = {
    "gmom": lambda blocks, max_iter=100, tol=None: weiszfeld(torch.from_numpy(blocks)).numpy(),
    "coordinate-median": lambda blocks: np.median(blocks, axis=0),
    "trimmed-mean": lambda blocks, trim=1: scipy.stats.trim_mean(blocks, trim / len(blocks), axis=0),
    "huber": huber_oracle,
}
"""NumPy/scipy oracles of the block estimators on block means `[b, D]`, with the table's options."""
PER_SAMPLE_ORACLES = {
    "clipped-mean": lambda norms, clip_factor=2.0: np.minimum(1.0, clip_factor * np.median(norms) / norms),
}
"""Oracles of the per-sample estimators' weights from the per-sample norms."""
TOLERANCE = {"gmom": dict(rtol=1e-5, atol=1e-7), "huber": dict(rtol=1e-6, atol=1e-9)}
"""The iterative estimators stop at a tolerance; the others are exact in float64."""


def test_every_estimator_has_an_oracle_and_a_kind():
    kinds = {"block": BLOCK_ORACLES, "per-sample": PER_SAMPLE_ORACLES}
    for name, spec in ESTIMATORS.items():
        assert spec.kind == "mean" or name in kinds[spec.kind], name


@pytest.mark.parametrize("name", [name for name, spec in ESTIMATORS.items() if spec.kind == "block"])
@pytest.mark.parametrize("b", [8, 7])
def test_each_block_estimators_function_equals_its_oracle(name, b):
    rng = np.random.default_rng(b)
    blocks = rng.standard_t(1.5, size=(b, 40)) * rng.uniform(0.1, 10.0, size=40)
    got = ESTIMATORS[name].function(torch.from_numpy(blocks)).numpy()
    np.testing.assert_allclose(got, BLOCK_ORACLES[name](blocks), **TOLERANCE.get(name, dict(rtol=1e-10, atol=1e-12)))


def test_the_huber_mean_sits_between_the_median_and_the_mean_and_moves_with_k():
    blocks = np.array([[0.0], [0.1], [0.15], [0.3], [0.4], [0.5], [0.9], [50.0]])
    median, mean = np.median(blocks), blocks.mean()
    for k in (1.0, HUBER_K, 3.0):
        got = float(estimators.huber_mean(torch.from_numpy(blocks), huber_k=k))
        assert got == pytest.approx(float(huber_oracle(blocks, k)[0]), abs=1e-9)
        assert median < got < mean
    small, large = (float(estimators.huber_mean(torch.from_numpy(blocks), huber_k=k)) for k in (1.0, 3.0))
    assert small < large  # a wider bound lets the outlier pull more
    tied = np.array([[1.0], [1.0], [1.0], [1.0], [1.0], [2.0], [3.0], [90.0]])  # MAD 0: the median
    assert float(estimators.huber_mean(torch.from_numpy(tied))) == 1.0
    assert float(estimators.huber_mean(torch.from_numpy(blocks), huber_k=1e6)) == pytest.approx(mean)


def test_clip_weights_equal_their_oracle_and_a_zero_norm_keeps_weight_one():
    norms = np.array([1.0, 2.0, 3.0, 10.0, 0.5, 4.0, 30.0])
    got = estimators.clip_weights(torch.from_numpy(norms), 1.5).numpy()
    np.testing.assert_allclose(got, PER_SAMPLE_ORACLES["clipped-mean"](norms, 1.5), rtol=1e-12)
    zero = estimators.clip_weights(torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64), 1.0)
    assert zero.tolist() == [1.0, 1.0, 0.5]


def test_labels_and_options_come_from_the_table():
    assert estimators.label("trimmed-mean", {"trim": 2}) == "trimmed-mean t=2"
    assert estimators.label("clipped-mean", {}) == "clipped-mean c=2"
    assert estimators.label("huber", {"huber_k": 1.0}) == "huber k=1"
    assert estimators.label("gmom", {"max_iter": 5}) == "gmom"
    assert estimators.options_of("trimmed-mean", {"trim": 2, "lr": 0.1}, 8) == {"trim": 2}
    with pytest.raises(ValueError, match=r"trim must be an integer .*num_blocks=4: at most 1\), got 2"):
        estimators.options_of("trimmed-mean", {"trim": 2}, 4)
    with pytest.raises(ValueError, match="huber_k must be a finite number > 0"):
        estimators.options_of("huber", {"huber_k": -1.0}, 8)
    with pytest.raises(ValueError, match="estimator must be one of 'mean', 'gmom'"):
        estimators.check_estimator("median")


@pytest.mark.parametrize("bad, message", [
    (Spec("odd", "other", lambda x: x), "unknown kind 'other'"),
    (Spec("nofunction", "block", None), "of kind 'block' needs a function"),
    (Spec("medianlike", "per-sample", lambda x: x, geometric=True), "only a block estimator"),
    (Spec("twice", "block", lambda x, trim=3: x, {"trim": Option(3, lambda v, b: v, "t")}), "defined twice"),
])
def test_a_bad_entry_fails_at_import(bad, message, monkeypatch):
    module = importlib.import_module("robustgrad.gmom.estimators")
    table = {**module.ESTIMATORS, bad.name: bad}
    options = {**module.OPTIONS, **{k: v for k, v in bad.options.items() if k not in module.OPTIONS}}
    monkeypatch.setattr(module, "ESTIMATORS", table)
    monkeypatch.setattr(module, "OPTIONS", options)
    with pytest.raises(TypeError, match=message):
        module._check_table()


def _string_literals(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                  if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                  and node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)}
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings]


def test_no_library_code_outside_the_table_names_an_estimator():
    table = ROOT / "robustgrad" / "gmom" / "estimators.py"
    names = set(ESTIMATORS) - {"mean"}  # "mean" is also a word of other APIs (tail centres, normalisation stats)
    found = [(str(path.relative_to(ROOT)), line, value)
             for folder in ("robustgrad", "integrations") for path in sorted((ROOT / folder).rglob("*.py"))
             if path != table for line, value in _string_literals(path)
             if value in names or any(value.startswith(f"{name} ") or f"[{name}" in value for name in names)]
    assert found == []


def test_importing_the_table_imports_no_torch():
    code = "import sys, robustgrad.gmom.estimators; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"
