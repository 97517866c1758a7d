#!/usr/bin/env bash
# Set up (scripts/setup.sh), then run wbjax's main job on its defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/wbjax demo --out out/demo "$@"
