#!/usr/bin/env bash
# The vehicle path without JAX: a fresh venv with only numpy, scipy, osqp, python-can and
# cantools, wbjax installed from a wheel with --no-deps, then a short loop on the `virtual`
# interface (sensors and odometry sent as CAN frames by a feeder thread) and a replay of its log.
# Usage: bash scripts/check_rt_nojax.sh [VENV_DIR]   (default /tmp/wbjax-rt-venv, recreated)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-/tmp/wbjax-rt-venv}
PY=${PYTHON:-python3}
rm -rf "$VENV"
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet numpy scipy osqp python-can cantools
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
"$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation . 2>/dev/null \
  || "$VENV/bin/python" -m pip install --quiet --no-deps .
cd "$WORK"  # away from the source tree: the installed package is what runs
"$VENV/bin/python" - <<'PY'
import importlib.util, json, subprocess, sys, threading, time

assert importlib.util.find_spec("jax") is None, "jax is installed in the no-JAX venv"
import can
import wbjax.rt, wbjax.rt.loop, wbjax.rt.sil_bus, wbjax.cli  # noqa: F401
from wbjax.rt.can import load_mapping
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML
assert "jax" not in sys.modules

text = DEFAULT_VEHICLE_TOML.read_text().replace('channel = "wbjax"', 'channel = "nojax-check"')
open("vehicle.toml", "w").write(text)
db = load_mapping("wbjax").db
stop = threading.Event()

def crc8(data):  # CRC-8 SAE J1850, written out here as an independent check of the adapter's
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF

def frame(name, values, check):  # a wbjax.dbc frame with its counter and checksum
    fid = db.get_message_by_name(name).frame_id
    raw = bytearray(db.encode_message(name, {**values, "CHECKSUM": 0}))
    raw[7] = check(bytes(raw[:7]), fid)
    return can.Message(arbitration_id=fid, is_extended_id=False, data=bytes(raw))

crc8_id = lambda d, fid: crc8(fid.to_bytes(4, "little") + d)  # the sensor frames' CRC

def feeder():  # the crossing VRU and the car, as frames on the bus
    bus = can.Bus(interface="virtual", channel="nojax-check")
    t0, x, n = time.monotonic(), 0.0, 0
    while not stop.is_set():
        t = time.monotonic() - t0
        c = n % 16
        for i in range(3):
            bus.send(frame("WBJAX_DETECTION", {"SENSOR": i, "POS_X": 24.0,
                "POS_Y": 13.5 - 4.5 * t, "STD": (0.1, 0.2, 1.0)[i], "COUNTER": c}, crc8_id))
        bus.send(frame("WBJAX_GNSS", {"POS_X": x, "POS_Y": 0.0, "STD": 0.5, "COUNTER": c},
            crc8_id))
        bus.send(frame("WBJAX_FEEDBACK", {"SPEED": 8.0, "STEER_ANGLE": 0.0, "HEADING": 0.0,
            "COUNTER": c}, lambda d, fid: sum(d) % 256))
        x, n = x + 0.4, n + 1
        time.sleep(0.05)
    bus.shutdown()

th = threading.Thread(target=feeder)
th.start()
try:
    rc = wbjax.cli.main(["vehicle", "--config", "vehicle.toml", "--duration", "2",
                                 "--log", "vehicle.jsonl"])
finally:
    stop.set()
    th.join()
assert rc == 0, f"wbjax vehicle exited {rc}"
cycles = [json.loads(l) for l in open("vehicle.jsonl") if '"type": "cycle"' in l]
computed = [c for c in cycles if c["record"] and not c["record"]["status"].startswith("stop")]
assert len(cycles) >= 20 and len(computed) >= 10, (len(cycles), len(computed))
footer = [json.loads(l) for l in open("vehicle.jsonl") if '"type": "footer"' in l][0]
bad = {k: v for k, v in footer["can_counts"].items() if k.startswith("bad_")}
assert not bad, f"frames with a good counter and checksum were rejected: {bad}"
rc = wbjax.cli.main(["replay", "vehicle.jsonl", "--out", "replay"])
assert rc == 0, "replay did not reproduce the commands"
assert "jax" not in sys.modules
# without the ros2 extra (issue 18): --mcap is a clear error (exit 2), nothing written
import os
assert importlib.util.find_spec("rosbags") is None, "rosbags is installed in the no-JAX venv"
rc = wbjax.cli.main(["vehicle", "--config", "vehicle.toml", "--duration", "0.1",
                     "--mcap", "vehicle.mcap"])
assert rc == 2 and not os.path.exists("vehicle.mcap"), rc
print(f"no-JAX check ok: {len(cycles)} cycles ({len(computed)} through the filter), replay exact"
      ", --mcap without wbjax[ros2] refused")
PY
