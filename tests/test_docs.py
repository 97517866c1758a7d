"""docs/vehicle.md shows complete mappings: each block marked ``<!-- mapping: PATH -->`` must be
the file at PATH (so the documented mappings are the tested ones), and each loads."""

from __future__ import annotations

import re
from pathlib import Path

from wbjax.rt.can import load_mapping

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- mapping: (\S+) -->\n```toml\n(.*?)```", re.S)


def test_documented_mappings_are_the_files_and_load(monkeypatch):
    text = (ROOT / "docs" / "vehicle.md").read_text()
    blocks = BLOCK.findall(text)
    assert {p for p, _ in blocks} >= {
        "wbjax/rt/can/data/pacmod3_example.toml",
        "tests/data/opendbc/tesla_model3.toml",
    }
    monkeypatch.syspath_prepend(str(ROOT / "tests" / "data" / "opendbc"))
    for path, body in blocks:
        assert body == (ROOT / path).read_text(), path
        assert load_mapping(ROOT / path).commands


def test_shipped_wbjax_mapping_is_documented():
    text = (ROOT / "docs" / "vehicle.md").read_text()
    assert (ROOT / "wbjax/rt/can/data/wbjax.toml").read_text() in text
