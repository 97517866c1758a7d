"""What ``--mcap`` costs a vehicle-loop cycle (issue 18), beside the controller step itself.

The paper's crossing (``tests/rt_world.py``, closed loop, WB-CVaR-CBF, 100 samples) in episodes
of 120 steps; per cycle, timed with ``time.perf_counter`` and ``time.thread_time``:

* the controller step (``Controller.step``), as the reference;
* ``McapLog.on_cycle``: the cycle's ROS 2 messages (command, diagnostics, ego, obstacle,
  velocity, three detections, two pose arrays of 10 samples, the plan path) built, serialised
  to CDR by rosbags and added to the MCAP writer (zstd chunks of 256 KiB);
* the same messages as Cyclone DDS samples (``wbjax ros2-node`` with ``visualisation``), built
  and serialised, and only the command and diagnostics (the node's default).

Python's collector as in the loop (``rt.loop.CycleGC``, a collection between cycles, untimed).
Prints p50 / p99 / max (ms) and writes ``bench/results/mcap_log.json`` with the load average.

    .venv/bin/python bench/mcap_log.py [--cycles 2400] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # rt_world


def _stats(x) -> dict:
    a = 1e3 * np.asarray(x)
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=2400)
    p.add_argument("--out", type=Path, default=HERE / "results" / "mcap_log.json")
    a = p.parse_args(argv)
    from rt_world import World

    from wbjax.rt.controller import Controller, StepInputs
    from wbjax.rt.loop import CycleGC, CycleInfo
    from wbjax.rt.ros2.dds import dds_factory
    from wbjax.rt.ros2.mcap_log import McapLog
    from wbjax.rt.ros2.outputs import Cycle, cycle_messages

    load0 = os.getloadavg()
    t_step, t_mcap, t_dds_all, t_dds_min = [], [], [], []
    c_step, c_mcap = [], []
    f = dds_factory()
    with tempfile.TemporaryDirectory() as d, McapLog(Path(d) / "b.mcap") as log, CycleGC() as gc_:
        n, ep = 0, 0
        while n < a.cycles:
            world, ctl = World(seed=ep), Controller()
            ep += 1
            for _ in range(120):
                inputs = StepInputs(world.t, world.detections(), world.gnss(), world.feedback())
                w0, c0 = time.perf_counter(), time.thread_time()
                cmd = ctl.step(inputs)
                w1, c1 = time.perf_counter(), time.thread_time()
                log.on_cycle(CycleInfo(n, world.t, inputs, ctl.last, cmd, ctl))
                w2, c2 = time.perf_counter(), time.thread_time()
                cyc = Cycle(
                    round(world.t * 1e9), inputs, ctl.last, cmd, ctl.state, ctl.config, 20.0
                )
                for _, _, m in cycle_messages(f, cyc):
                    m.serialize()
                w3 = time.perf_counter()
                for _, _, m in cycle_messages(f, cyc, visualisation=False):
                    m.serialize()
                w4 = time.perf_counter()
                t_step.append(w1 - w0)
                t_mcap.append(w2 - w1)
                t_dds_all.append(w3 - w2)
                t_dds_min.append(w4 - w3)
                c_step.append(c1 - c0)
                c_mcap.append(c2 - c1)
                world.advance((cmd.accel, cmd.steer))
                gc_.collect()
                n += 1
    res = {
        "cycles": n,
        "controller_step_wall": _stats(t_step),
        "controller_step_cpu": _stats(c_step),
        "mcap_on_cycle_wall": _stats(t_mcap),
        "mcap_on_cycle_cpu": _stats(c_mcap),
        "dds_all_topics_build_serialise_wall": _stats(t_dds_all),
        "dds_cmd_and_diagnostics_build_serialise_wall": _stats(t_dds_min),
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "command": "python bench/mcap_log.py --cycles " + str(a.cycles),
    }
    for k, v in res.items():
        if isinstance(v, dict):
            print(f"{k:46s} p50 {v['p50_ms']:.3f}  p99 {v['p99_ms']:.3f}  max {v['max_ms']:.2f} ms")
    print(f"load average start {load0}, end {res['loadavg_end']}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
