#!/usr/bin/env bash
# Mutation testing (mutmut, configured in pyproject.toml [tool.mutmut]) of the modules whose bugs would corrupt
# results; prints the score per module and the survivors. Incremental: a rerun checks only mutants whose code or
# tests changed. WORKERS=N parallel mutants (default 2). ~1-2 h on 2 cores from scratch.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-disable}
.venv/bin/python scripts/mutmut_run.py run --max-children "${WORKERS:-2}" "$@"
.venv/bin/python scripts/mutation_score.py
