"""Fuzzing as a test (issue 17 item 6): a seeded run of bench/fuzz_vehicle.py's fuzzer.

20,000 frames (valid reports of the crossing, mutated, replayed, random with mapped and unmapped
IDs in both formats, error and remote frames) interleaved with ~1,000 control cycles of the real
``VehicleLoop`` and ~5 % clock faults (time back, NaN, +-inf, a fix stamped in the future).
Asserted: no exception escapes, the controller never raised, no NaN/inf or out-of-box command is
sent (nor carried by the command frame), every clock fault stops, and no non-stop command is
computed from messages older than the last fault; and that the run went through every path (so
the assertions are not vacuous). The 1,000,000-frame run is the script itself (docs/vehicle.md).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

SPEC = importlib.util.spec_from_file_location(
    "fuzz_vehicle", Path(__file__).resolve().parents[1] / "bench" / "fuzz_vehicle.py"
)
fuzz_vehicle = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(fuzz_vehicle)


def test_seeded_fuzz_of_the_vehicle_loop():
    res = fuzz_vehicle.fuzz(20_000, seed=1)
    assert res["violations"] == 0, res["first_violations"]
    assert res["frames"] == 20_000 and res["cycles"] > 800
    assert res["command_frames_checked"] == res["cycles"]
    # every path was exercised
    assert set(res["frame_kinds"]) == {"valid", "mutated", "replayed", "random", "error"}
    for reason in ("bad_checksum", "bad_counter", "malformed", "unknown_id", "error_frame"):
        assert res["can_counts"].get(reason, 0) > 50, (reason, res["can_counts"])
    statuses = res["statuses"]
    assert statuses.get("ok", 0) > 500  # the controller drove on the valid stream
    for fault in ("backwards", "future_stamp"):
        assert statuses.get(f"stop:clock:{fault}", 0) > 0, statuses
    assert statuses.get("watchdog", 0) > 0  # the NaN / inf steps (their command time is not sane)
    assert res["clock_faults"] > 30
