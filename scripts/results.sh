#!/usr/bin/env bash
# Rebuild docs/RESULTS.md's tables and docs/fig_*.png from the results store alone (docs/results/, committed): no run
# directory needed, a few minutes. STORE=DIR reads another store.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/robustgrad-plot results "${STORE:-docs/results}" --out docs --results docs/RESULTS.md
