#!/usr/bin/env bash
# Set up (scripts/setup.sh), then run wbjax's main job on its defaults: the paper's Monte Carlo
# study, 1,000 runs per (scenario, method) cell, into out/reproduce (about 2-3 minutes on 2 cores).
# Extra flags go to `wbjax reproduce`, e.g. `bash scripts/main.sh --runs 10000 --out out/reproduce10k`.
# --resume: an interrupted run continues where it stopped; a finished one is re-read, not re-run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/wbjax reproduce --resume --out out/reproduce "$@"
