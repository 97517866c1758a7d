#!/usr/bin/env bash
# Small runs of every sub-command whose outputs must stay bit-identical across refactors (issue 19).
# Usage: bash tests/data/golden/make.sh OUT_DIR [PYTHON]   (PYTHON default .venv/bin/python)
# The stored outputs beside this script were made from main's code at the commit in COMMIT.
# tests/test_golden.py re-runs the cheap ones and compares; tests/data/golden/compare.py compares all.
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=$1
PY=${2:-.venv/bin/python}
W="$PY -m wbjax"
rm -rf "$OUT" && mkdir -p "$OUT"
$W demo --scenario 3 --seed 7 --steps 20 --weights 0.5,0.3,0.2 --out "$OUT/demo" > /dev/null
$W reproduce --runs 4 --scenarios 2,3 --methods none,CBF,WB-CVaR-CBF --trajectories 0 \
  --no-progress --out "$OUT/reproduce" > /dev/null
$W reproduce --runs 4 --scenarios 3 --methods WB-CBF --detect-range 10 --nominal-fallback \
  --trajectories 0 --no-progress --seed 3 --out "$OUT/reproduce_late" > /dev/null
$W sweep tests/data/golden/sweep_small.toml --no-plots --no-progress --out "$OUT/sweep" > /dev/null
$W tune --steps 2 --runs-per-step 4 --held-out 4 --horizon 30 --chunk-size 4 --tune weights,eps \
  --out "$OUT/tune" > /dev/null
$W crossval --runs 1 --scenario 1 --method WB-CBF --steps 20 --no-progress \
  --out "$OUT/crossval" > /dev/null
$W sil --scenario 2 --runs 2 --transport inprocess --logs --no-progress --out "$OUT/sil" > /dev/null
$W replay "$OUT/sil/logs/run_0001.jsonl" --out "$OUT/replay" > "$OUT/replay_stdout.json"
echo "golden outputs in $OUT"
