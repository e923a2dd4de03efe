"""The documentation site as a reader gets it: built with `mkdocs build --strict`, its API reference holds no raw
reStructuredText, shows every public class with its constructor signature and only the modules' public names, and
a real browser (headless Chromium) typesets every formula of the API reference and of a guide with KaTeX, which the
site itself serves (no CDN)."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLASSES = ("robustgrad.RobustOptimizer", "robustgrad.GMOMOptimizer", "robustgrad.GradientTailProbe",
           "robustgrad.AdvantageClipping",
           "integrations.sb3.RobustPPO", "integrations.sb3.GradientTailCallback")


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    if not (ROOT / "docs" / "assets" / "katex" / "katex.min.js").exists():
        pytest.fail("docs/assets/katex is missing: scripts/setup.sh copies Debian's libjs-katex there")
    out = tmp_path_factory.mktemp("site")
    result = subprocess.run([str(Path(sys.executable).parent / "mkdocs"), "build", "--strict", "-q", "-d", str(out)],
                            cwd=ROOT, capture_output=True, text=True, timeout=600,
                            env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def text_of(html):
    return re.sub(r"<[^>]+>", "", html)


def test_the_api_reference_holds_no_restructuredtext(site):
    text = text_of((site / "api" / "index.html").read_text(encoding="utf-8"))
    for raw in (":math:`", ".. math::", ":class:`", ":func:`", ":meth:`", ":mod:`", ":data:`", ":attr:`", "``"):
        assert raw not in text, raw


@pytest.mark.parametrize("path", CLASSES)
def test_every_public_class_shows_its_constructor_signature(site, path):
    html = (site / "api" / "index.html").read_text(encoding="utf-8")
    start = html.index(f'id="{path}"')
    signature = re.search(r'<div class="doc-signature[^"]*"[^>]*>(.*?)</div>', html[start:], re.S)
    assert signature, path
    code = text_of(signature.group(1))
    assert code.split("(")[0].strip() == path.split(".")[-1] and code.rstrip().endswith(")"), code


def test_the_reference_shows_public_names_only_and_links_them(site):
    html = (site / "api" / "index.html").read_text(encoding="utf-8")
    ids = set(re.findall(r'id="([\w.]+)"', html))
    for hidden in ("__getstate__", "_middle", "_check_trim", "_check_table", "_options"):
        assert not any(i.endswith(f".{hidden}") for i in ids), hidden
    assert 'href="#robustgrad.RobustOptimizer"' in html  # cross-references are links, to the public paths
    assert 'id="robustgrad.gmom.estimators.huber_mean"' in html  # the table's functions are public


def dom(site, page):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.fail("no headless Chromium: scripts/setup.sh installs Debian's chromium (as root)")
    result = subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
                             "--dump-dom", (site / page).as_uri()], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout


@pytest.mark.parametrize("page", ["api/index.html", "guide/optimizers/index.html"])
def test_a_browser_typesets_every_formula(site, page):
    html = dom(site, page)
    formulas = re.findall(r'<(span|div) class="arithmatex">(.*?)</\1>', html, re.S)
    assert formulas, f"{page} holds no formula"
    untypeset = [body[:80] for _, body in formulas if 'class="katex' not in body]
    assert not untypeset, untypeset
    assert "katex-error" not in html
    assert "$$" not in text_of(html) and "\\(" not in text_of(html)  # no formula left as source
