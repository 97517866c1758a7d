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
import wbjax.rt, wbjax.rt.loop, wbjax.rt.sil_bus, wbjax.vehicle_cli  # noqa: F401
from wbjax.rt.can import load_mapping
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML
assert "jax" not in sys.modules

text = DEFAULT_VEHICLE_TOML.read_text().replace('channel = "wbjax"', 'channel = "nojax-check"')
open("vehicle.toml", "w").write(text)
db = load_mapping("wbjax").db
stop = threading.Event()

def feeder():  # the crossing VRU and the car, as frames on the bus
    bus = can.Bus(interface="virtual", channel="nojax-check")
    t0, x = time.monotonic(), 0.0
    while not stop.is_set():
        t = time.monotonic() - t0
        for i in range(3):
            bus.send(can.Message(arbitration_id=0x300, is_extended_id=False,
                data=db.encode_message("WBJAX_DETECTION", {"SENSOR": i, "POS_X": 24.0,
                    "POS_Y": 13.5 - 4.5 * t, "STD": (0.1, 0.2, 1.0)[i]})))
        bus.send(can.Message(arbitration_id=0x301, is_extended_id=False,
            data=db.encode_message("WBJAX_GNSS", {"POS_X": x, "POS_Y": 0.0, "STD": 0.5})))
        raw = bytearray(db.encode_message("WBJAX_FEEDBACK", {"SPEED": 8.0, "STEER_ANGLE": 0.0,
            "HEADING": 0.0, "COUNTER": 0, "CHECKSUM": 0}))
        raw[7] = sum(raw[:7]) % 256
        bus.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(raw)))
        x += 0.4
        time.sleep(0.05)
    bus.shutdown()

th = threading.Thread(target=feeder)
th.start()
try:
    rc = wbjax.vehicle_cli.main(["vehicle", "--config", "vehicle.toml", "--duration", "2",
                                 "--log", "vehicle.jsonl"])
finally:
    stop.set()
    th.join()
assert rc == 0, f"wbjax vehicle exited {rc}"
cycles = [json.loads(l) for l in open("vehicle.jsonl") if '"type": "cycle"' in l]
computed = [c for c in cycles if c["record"] and not c["record"]["status"].startswith("stop")]
assert len(cycles) >= 20 and len(computed) >= 10, (len(cycles), len(computed))
rc = wbjax.vehicle_cli.main(["replay", "vehicle.jsonl", "--out", "replay"])
assert rc == 0, "replay did not reproduce the commands"
assert "jax" not in sys.modules
# without the ros2 extra (issue 18): --mcap is a clear error (exit 2), nothing written
import os
assert importlib.util.find_spec("rosbags") is None, "rosbags is installed in the no-JAX venv"
rc = wbjax.vehicle_cli.main(["vehicle", "--config", "vehicle.toml", "--duration", "0.1",
                             "--mcap", "vehicle.mcap"])
assert rc == 2 and not os.path.exists("vehicle.mcap"), rc
print(f"no-JAX check ok: {len(cycles)} cycles ({len(computed)} through the filter), replay exact"
      ", --mcap without wbjax[ros2] refused")
PY
