#!/usr/bin/env bash
# The README's test command: set-up, then the linters on the library (robustgrad/ and integrations/: ruff check, ruff
# format --check and mypy, configured in pyproject.toml; any finding fails the command), the default suite, the slow
# learning runs (-m slow), the doctests of every public module, every benchmark once at a tiny size
# (--benchmark-disable: a benchmark that breaks fails here; nothing is timed) and the documentation site (mkdocs build
# --strict: a broken link or docstring fails). With arguments, set-up and then pytest with exactly those arguments (no
# linters). pytest's exit 5 ("no tests ran") fails like any other.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-disable}
if [ "$#" -gt 0 ]; then
  exec .venv/bin/python -m pytest "$@"
fi
.venv/bin/ruff check robustgrad integrations
.venv/bin/ruff format --check robustgrad integrations
.venv/bin/mypy
.venv/bin/python -m pytest -q
.venv/bin/python -m pytest -q -m slow
.venv/bin/python -m pytest -q -p no:cacheprovider --doctest-modules robustgrad integrations
.venv/bin/python -m pytest -q benchmarks --benchmark-disable
NO_MKDOCS_2_WARNING=1 .venv/bin/mkdocs build --strict -q -d "$(mktemp -d)"
