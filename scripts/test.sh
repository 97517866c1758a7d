#!/usr/bin/env bash
# Set up (scripts/setup.sh), lint, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
.venv/bin/python -m pytest -q "$@"
# the vehicle path in a separate virtual environment without JAX (issue 8)
bash scripts/check_rt_nojax.sh
