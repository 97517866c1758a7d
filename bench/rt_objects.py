"""Cost of the vehicle controller's step against the number of obstacles (issue 15 item 3).

K pedestrians crossing from alternate sides 0.3 s apart, every sensor seeing every one of them
(K seen objects, K CVaR constraints of I x J = 100 rows), 120 closed-loop steps at 20 Hz from
``tests/rt_world.py``'s crossing; the step's own timer (``StepRecord.timings_ms["step_ms"]``,
wall clock) over steps 10-119. Prints one line per K and the load average; no JAX.

Usage: ``python bench/rt_objects.py [K ...]`` (default 1 2 4 8 16).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from rt_world import STDS, World  # noqa: E402

from wbjax.rt.controller import Controller, ControllerConfig, StepInputs  # noqa: E402
from wbjax.rt.dynamics import collision_course, obstacle_position  # noqa: E402
from wbjax.rt.messages import Detection  # noqa: E402


def step_times(k_objects: int, steps: int = 120) -> tuple[np.ndarray, int]:
    """Step times (ms) of a closed loop with ``k_objects`` crossing pedestrians, and the number
    of objects seen in its last step."""
    ctl = Controller(ControllerConfig(max_tracks=max(16, k_objects)))
    w, steer, ms = World(seed=0), 0.0, []
    tracks = [collision_course(8.0, 4.5, 3.0 + 0.3 * i, side=(-1.0) ** i) for i in range(k_objects)]
    for _ in range(steps):
        dets = []
        for i, tr in enumerate(tracks):
            o = obstacle_position(tr, w.t)
            for s in ("lidar", "camera", "v2x"):
                z = o + STDS[s] * w.rng.standard_normal(2)
                dets.append(Detection.isotropic(s, w.t, z, STDS[s], object_id=i))
        cmd = ctl.step(StepInputs(w.t, tuple(dets), w.gnss(), w.feedback(steer)))
        ms.append(ctl.last.timings_ms["step_ms"])
        w.advance((cmd.accel, cmd.steer))
        steer = cmd.steer
    return np.array(ms[10:]), len(ctl.last.objects)


def main(argv: list[str]) -> None:
    ks = [int(a) for a in argv] or [1, 2, 4, 8, 16]
    print(f"load average at start: {os.getloadavg()}")
    for k in ks:
        ms, seen = step_times(k)
        print(
            f"K={k:2d} ({seen} seen): step p50 {np.median(ms):.2f} ms, "
            f"p99 {np.percentile(ms, 99):.2f} ms"
        )
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main(sys.argv[1:])
