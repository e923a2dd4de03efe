#!/usr/bin/env bash
# Create .venv (if needed) and install robustgrad with its dev, ray, analysis, sb3 and docs extras; torch is pinned first (constraints.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev,ray,analysis,sb3,docs]"
# the documentation site's maths renderer (KaTeX, served from the site itself) and the headless browser that checks it
# typesets (tests/test_docs_site.py): Debian's packages, installed when missing and this runs as root
if { [ ! -f /usr/share/javascript/katex/katex.min.js ] || ! command -v chromium >/dev/null; } \
    && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libjs-katex chromium
fi
if [ -f /usr/share/javascript/katex/katex.min.js ]; then
  mkdir -p docs/assets && rm -rf docs/assets/katex && cp -rL /usr/share/javascript/katex docs/assets/katex
fi
# compile the numba kernels once (~20 s), so that the first GMOM step does not stall
.venv/bin/python -m robustgrad._kernels
