"""Compare two trees of outputs made by ``make.sh``: every result bit for bit, timings aside.

Usage: ``python tests/data/golden/compare.py EXPECTED_DIR ACTUAL_DIR`` (exit status 0: identical).

CSV and parquet files are compared as frames with ``check_exact=True`` (NaN equal to NaN), JSON
and JSON Lines record by record with ``==``; keys that hold wall-clock times, paths or the
command line are left out (:data:`VOLATILE`). Figures (PNG) are not compared.

Two kinds of addition are allowed and listed as notes, not differences: keys a JSON record
gained (every old key must keep its value), and a footer line ending a vehicle log that had
none (``wbjax sil``'s logs end with one since issue 19).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd

VOLATILE = {
    "seconds",
    "seconds_per_cell",
    "wall_s",
    "cell_finish_s",
    "cells_per_minute",
    "jax_batch_seconds",
    "ref_seconds",
    "jax_seconds",
    "sil_seconds",
    "timings_ms",
    "overrun",
    "argv",
    "command",
    "log",
    "mapping",
    "channel",
    "devices",
}
"""Keys and columns that vary from run to run (times, paths, the command line)."""


NOTES: list[str] = []
"""The allowed additions met by the last comparisons."""


def _same(old, new, where: str) -> bool:
    """``new`` holds ``old`` (dicts may have gained keys: noted)."""
    if isinstance(old, dict) and isinstance(new, dict):
        added = sorted(set(new) - set(old))
        if added:
            NOTES.append(f"{where}: added keys {added}")
        return all(k in new and _same(old[k], new[k], f"{where}.{k}") for k in old)
    if isinstance(old, list) and isinstance(new, list):
        return len(old) == len(new) and all(
            _same(a, b, f"{where}[{i}]") for i, (a, b) in enumerate(zip(old, new, strict=True))
        )
    return old == new


def _strip(x):
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if k not in VOLATILE}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def _frame(path: Path) -> pd.DataFrame:
    frame = pd.read_csv(path) if path.suffix == ".csv" else pd.read_parquet(path)
    return frame.drop(columns=[c for c in frame.columns if c in VOLATILE])


def compare_file(expected: Path, actual: Path) -> str | None:
    """None when ``actual`` holds the results of ``expected``, else what differs."""
    if not actual.exists():
        return f"{actual}: missing"
    if expected.suffix in (".csv", ".parquet"):
        try:
            pd.testing.assert_frame_equal(_frame(expected), _frame(actual), check_exact=True)
        except AssertionError as e:
            return f"{actual}: {e}"
        return None
    if expected.suffix == ".json":
        a, b = (_strip(json.loads(p.read_text())) for p in (expected, actual))
        return None if _same(a, b, str(actual)) else f"{actual}: JSON differs"
    if expected.suffix == ".jsonl":
        a, b = ([_strip(json.loads(line)) for line in p.read_text().splitlines() if line.strip()]
                for p in (expected, actual))  # fmt: skip
        if len(b) == len(a) + 1 and b[-1].get("type") == "footer" and a[-1].get("type") != "footer":
            NOTES.append(f"{actual}: a footer line added")
            b = b[:-1]
        if len(a) != len(b):
            return f"{actual}: {len(b)} records, expected {len(a)}"
        bad = [i for i, (x, y) in enumerate(zip(a, b, strict=True)) if not _same(x, y, str(actual))]
        return f"{actual}: records {bad[:5]} differ" if bad else None
    return None  # figures and other files: not results


def compare_tree(expected: Path, actual: Path) -> list[str]:
    """Every difference between two output trees (the files of ``expected`` are the list)."""
    problems = []
    for path in sorted(expected.rglob("*")):
        if path.is_file() and path.suffix in (".csv", ".parquet", ".json", ".jsonl"):
            found = compare_file(path, actual / path.relative_to(expected))
            if found:
                problems.append(found)
    return problems


if __name__ == "__main__":
    expected, actual = map(Path, sys.argv[1:3])
    n = sum(1 for p in expected.rglob("*") if p.suffix in (".csv", ".parquet", ".json", ".jsonl"))
    problems = compare_tree(expected, actual)
    for p in problems:
        print(p)
    for note in sorted(set(NOTES)):
        print(f"note: {note}")
    print(f"{n} result files compared, {len(problems)} differ")
    sys.exit(1 if problems else 0)
