"""Cycle latency of the whole vehicle loop (issue 8): CAN in, controller, CAN out.

The loop (``wbjax.rt.loop.VehicleLoop``, WB-CVaR-CBF, N = n_av x n_obs = 10 x 10 = 100
samples, the MPC replanning every other cycle with its warm budget, each warm replan begun in
the cycle before from the predicted state: ``mpc_plan_ahead``) runs on python-can's
``virtual`` interface against an in-process simulator (``wbjax.rt.sil_bus.SimPeer``) that plays
the paper's crossing (``tests/rt_world.py``: AV at 8 m/s, VRU at 4.5 m/s, GPS std 0.5 m) and
sends the three detections, the GNSS fix and the odometry as ``wbjax.dbc`` frames each cycle.
Episodes of 120 cycles (6 s, the scenario's length), each with a fresh world (new seed) and a
fresh loop, until ``--cycles`` cycles; the first cycle of an episode is a cold MPC start.

Timed per cycle, around ``VehicleLoop.cycle`` (drain and decode the bus, ``Controller.step``:
checks, fusion, tracker, MPC, samples, rows, filter; watchdog; encode and send):

* wall clock (``time.perf_counter``): what the loop sees, preemption by other processes on a
  shared machine included; the headline ``p50_ms, p99_ms, max_ms``;
* CPU time of the thread (``time.thread_time``): the loop's own cost, also split into the
  cycles that finish an MPC replan (every other one; ``cycle_cpu_replan``) and the others, which
  hold the plan and begin the next replan (``cycle_cpu_hold``);
* the stages (the controller's ``timings_ms`` and the loop's encode/send), wall clock;
* beside it, the IPOPT CVaR filter (``wbjax.reference.cvar_qp.solve_ipopt``, the paper's NLP)
  on the first ``--ipopt`` cycles' filter problems (the same rows, u_nom and eps).

The JSON log is off (``--log`` times it too). Python's garbage collector is handled as in
``wbjax vehicle`` (``rt.loop.CycleGC``: frozen after set-up, no automatic collection inside a
cycle, a collection after each cycle, outside the timed region as the loop runs it in the slack;
its time is reported, and any collection that still runs inside a cycle is counted);
``--python-gc`` leaves Python's own collector on instead. The load average is recorded at the
start and the end. Prints the figures and writes ``bench/results/vehicle_loop.json``.

    .venv/bin/python bench/vehicle_loop.py [--cycles 10000] [--ipopt 200] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import os
import platform
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can
import numpy as np
from _results import write

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from rt_world import World  # noqa: E402

from wbjax.rt import cbf  # noqa: E402
from wbjax.rt.can import load_mapping  # noqa: E402
from wbjax.rt.loop import (  # noqa: E402
    DEFAULT_VEHICLE_TOML,
    CycleGC,
    VehicleLoop,
    load_vehicle_config,
)
from wbjax.rt.sil_bus import SimPeer  # noqa: E402

EPISODE = 120
TARGET_P99_MS = 2.0


def _stats(x) -> dict:
    a = np.asarray(x, float)
    return {
        "n": int(a.size),
        "p50_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=10_000)
    p.add_argument("--ipopt", type=int, default=200, help="IPOPT filter solves (0: none)")
    p.add_argument("--log", action="store_true", help="write the JSON Lines log as well")
    p.add_argument(
        "--python-gc", action="store_true", help="Python's own GC instead of rt.loop.CycleGC"
    )
    p.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "vehicle_loop.json"
    )
    args = p.parse_args()

    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    cfg = cfg._replace(can=cfg.can._replace(channel=f"bench-{uuid.uuid4().hex}"))
    c = cfg.controller
    peer = SimPeer(load_mapping(cfg.can.mapping))
    sim = can.Bus(interface="virtual", channel=cfg.can.channel)
    car = can.Bus(interface="virtual", channel=cfg.can.channel)
    period = 1.0 / cfg.loop.rate_hz
    logdir = tempfile.TemporaryDirectory(dir="/tmp") if args.log else None

    load_start = os.getloadavg()
    wall, cpu, cold, replan, ahead, gc_ms = [], [], [], [], [], []
    in_cycle_gc = {"collections": 0, "max_ms": 0.0}
    timing = [False]

    def gc_watch(phase, info):  # a collection inside a timed cycle
        if not timing[0]:
            return
        if phase == "start":
            gc_watch.t0 = time.perf_counter()
        else:
            in_cycle_gc["collections"] += 1
            ms = 1e3 * (time.perf_counter() - gc_watch.t0)
            in_cycle_gc["max_ms"] = max(in_cycle_gc["max_ms"], ms)

    gc.callbacks.append(gc_watch)
    gc_policy = collector = None
    stages: dict[str, list[float]] = {}
    problems = []
    loop = None
    statuses: dict[str, int] = {}
    k = 0
    while k < args.cycles:
        if k % EPISODE == 0:
            if loop is not None:
                loop.close()
                gc_policy.__exit__(None, None, None)
            world, steer = World(seed=k // EPISODE), 0.0
            log = None if logdir is None else Path(logdir.name) / f"e{k // EPISODE}.jsonl"
            loop = VehicleLoop(cfg, bus=car, log_path=log, simulated=True)
            # as VehicleLoop.run, once per episode: after the loop's set-up
            gc_policy = contextlib.nullcontext() if args.python_gc else CycleGC()
            collector = gc_policy.__enter__()
        fb = world.feedback(steer)
        for f in peer.report_frames(world.detections(), world.gnss(), fb):
            sim.send(f)
        timing[0] = True
        w0, c0 = time.perf_counter(), time.thread_time()
        loop.cycle(now=world.t)
        c1, w1 = time.thread_time(), time.perf_counter()
        timing[0] = False
        if collector is not None:  # as VehicleLoop.run: after the send, before the next tick
            g0 = time.perf_counter()
            collector.collect()
            gc_ms.append(1e3 * (time.perf_counter() - g0))
        wall.append(1e3 * (w1 - w0))
        cpu.append(1e3 * (c1 - c0))
        cold.append(k % EPISODE == 0)
        rec = loop.controller.last
        replan.append(rec.mpc_iters > 0)
        ahead.append(rec.mpc_planned_ahead)
        statuses[rec.status] = statuses.get(rec.status, 0) + 1
        for name, v in {**rec.timings_ms, **loop.last_timings}.items():
            stages.setdefault(name, []).append(v)
        if len(problems) < args.ipopt and rec.av_samples is not None:
            A, b = cbf.barrier_rows(
                rec.av_samples,
                rec.obstacle_samples,
                fb.heading,
                fb.speed,
                rec.obstacle_velocity,
                c.barrier,
                c.vehicle.wheelbase,
                delta_lin=float(rec.u_nom[1]),
            )
            problems.append((A, b, rec.u_nom, rec.u_safe))
        frames = []
        while (f := sim.recv(timeout=0.0)) is not None:
            if f.arbitration_id in peer.command_ids:
                frames.append(f)
        accel, steer, _ = peer.decode_commands(frames)
        world.advance([accel, steer], period)
        k += 1
    loop.close()
    sim.shutdown()
    car.shutdown()
    gc_policy.__exit__(None, None, None)
    gc.callbacks.remove(gc_watch)

    warm = ~np.asarray(cold)
    out = {
        "command": " ".join(["bench/vehicle_loop.py", *sys.argv[1:]]),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg": os.getloadavg(),
            "load_avg_start": load_start,
        },
        "samples": c.n_av * c.n_obs,
        "method": c.method,
        "mpc_warm_iterations": c.mpc_warm_iterations,
        "mpc_plan_ahead": c.mpc_plan_ahead,
        "replans_planned_ahead": int(np.sum(ahead)),
        "replans": int(np.sum(replan)),
        "gc": "python" if args.python_gc else "CycleGC",
        "gc_collections_inside_cycles": in_cycle_gc,
        "log": bool(args.log),
        "target_p99_ms": TARGET_P99_MS,
        **_stats(wall),
        "cycle_wall": _stats(wall),
        "cycle_wall_warm": _stats(np.asarray(wall)[warm]),
        "cycle_cpu": _stats(cpu),
        "cycle_cpu_replan": _stats(np.asarray(cpu)[np.asarray(replan)]),
        "cycle_cpu_hold": _stats(np.asarray(cpu)[~np.asarray(replan)]),
        "stages_wall": {k: _stats(v) for k, v in stages.items()},
        **({"gc_between_cycles_wall": _stats(gc_ms)} if gc_ms else {}),
        "statuses": statuses,
    }
    if problems:
        from wbjax.reference.cvar_qp import solve_ipopt

        t_ip, du = [], []
        for A, b, u_nom, u_safe in problems:
            t0 = time.perf_counter()
            sol = solve_ipopt(A, b, u_nom, c.eps, loop.controller.u_min, loop.controller.u_max)
            t_ip.append(1e3 * (time.perf_counter() - t0))
            du.append(float(np.abs(np.asarray(sol.u) - u_safe).max()))
        out["ipopt_filter"] = {**_stats(t_ip), "max_abs_du_vs_vehicle_filter": max(du)}
    out["meets_target"] = out["p99_ms"] <= TARGET_P99_MS

    def line(name, s):
        extra = f"  (n={s['n']})"
        if "max_abs_du_vs_vehicle_filter" in s:
            extra += f"  max |u - u_vehicle| {s['max_abs_du_vs_vehicle_filter']:.1e}"
        print(
            f"{name:24s} p50 {s['p50_ms']:7.3f} ms  p99 {s['p99_ms']:7.3f} ms  "
            f"max {s['max_ms']:7.3f} ms{extra}"
        )

    line("cycle (wall)", out["cycle_wall"])
    line("cycle (wall, warm MPC)", out["cycle_wall_warm"])
    line("cycle (thread CPU)", out["cycle_cpu"])
    line("  finishing a replan", out["cycle_cpu_replan"])
    line("  holding (begin next)", out["cycle_cpu_hold"])
    for name, s in out["stages_wall"].items():
        line(f"  {name}", s)
    if gc_ms:
        line("GC between cycles", out["gc_between_cycles_wall"])
    print(
        f"replans {out['replans']} ({out['replans_planned_ahead']} planned ahead); GC "
        f"{out['gc']}: {in_cycle_gc['collections']} collections inside cycles "
        f"(max {in_cycle_gc['max_ms']:.2f} ms)"
    )
    if "ipopt_filter" in out:
        line("IPOPT filter", out["ipopt_filter"])
    print(
        f"target p99 <= {TARGET_P99_MS} ms: {'met' if out['meets_target'] else 'MISSED'} "
        f"(load average {load_start[0]:.2f} at the start, {out['machine']['load_avg'][0]:.2f} "
        f"at the end, on {os.cpu_count()} CPUs)"
    )
    write(args.out, out)
    if logdir is not None:
        logdir.cleanup()


if __name__ == "__main__":
    main()
