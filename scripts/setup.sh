#!/usr/bin/env bash
# Create .venv (if needed) and install robustgrad with its dev, ray, analysis, sb3 and docs extras; torch is pinned first (constraints.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev,ray,analysis,sb3,docs]"
# compile the numba kernels once (~20 s), so that the first GMOM step does not stall
.venv/bin/python -m robustgrad._kernels
