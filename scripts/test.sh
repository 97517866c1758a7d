#!/usr/bin/env bash
# Set up (scripts/setup.sh), lint, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check .
# one worker per core; each test module stays on one worker, so its module-scoped fixtures (the
# shared compilations) are built once; the workers share JAX's compilation cache (tests/conftest.py)
.venv/bin/python -m pytest -q -n auto --dist loadfile "$@"
# the vehicle path in a separate virtual environment without JAX (issue 8)
bash scripts/check_rt_nojax.sh
