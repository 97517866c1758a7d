"""Fuzzing the vehicle loop (issue 17 item 6): random CAN frames, controller steps, clock faults.

A seeded stream of frames goes onto python-can's ``virtual`` bus in front of the real
``VehicleLoop`` (shipped ``wbjax`` mapping, WB-CVaR-CBF, simulated clock), interleaved with its
control cycles; the simulator (``tests/rt_world.py``: the paper's crossing) plays the car and
the VRU, so that besides the junk there is a valid stream the controller drives on. Per frame
one of (probabilities in ``MIX``):

* ``valid``: a report of the world (detections, GNSS, odometry) through ``SimPeer``: counter and
  checksum right;
* ``mutated``: a valid report with one to three bits flipped, truncated or extended, its ID
  moved by one, or sent as a 29-bit frame;
* ``replayed``: an earlier valid frame again (a stale counter);
* ``random``: random ID (a mapped one, or any 11- or 29-bit ID) and random bytes, 0-8 of them;
* ``error``: an error or remote frame.

Every ``cycle_every`` frames (on average) a control cycle runs at the next time step; with
probability ``p_clock`` that step's time is faulty instead: back by 0.05-5 s, NaN, +inf, -inf,
or sane but with a GNSS fix posted in-process with a stamp 0.1-10 s in the future.

Checked at every cycle (a violation is counted and the first few described):

* no exception escapes ``VehicleLoop.cycle`` and the controller never raised;
* the command sent is finite and inside the box ``a in [-6, 3]``, ``delta in [-0.5, 0.5]``, and
  so is what the command frame carries (decoded back, to its resolution);
* at a clock fault the command sent is a stop (``brake``), and a command that is not a stop
  (``ok`` or ``infeasible``) is computed only from messages stamped after the last fault (the
  stop holds until time is sane again and fresh messages arrived).

``fuzz(n_frames, seed)`` returns the figures; as a script it prints them and writes
``bench/results/fuzz_vehicle.json``:

    .venv/bin/python bench/fuzz_vehicle.py --frames 1000000 --seed 0
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from rt_world import World  # noqa: E402

from wbjax.rt.can import CanAdapter, load_mapping  # noqa: E402
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, VehicleLoop, load_vehicle_config  # noqa: E402
from wbjax.rt.messages import GnssFix  # noqa: E402
from wbjax.rt.sil_bus import SimPeer  # noqa: E402

MIX = {"valid": 0.45, "mutated": 0.2, "replayed": 0.05, "random": 0.25, "error": 0.05}
BOX = ((-6.0, -0.5), (3.0, 0.5))
EPISODE_STEPS = 160  # a fresh world (and loop) after this many control steps


def _mutate(rng: np.random.Generator, f: can.Message) -> can.Message:
    data = bytearray(f.data)
    kind = rng.integers(5)
    fid, ext = f.arbitration_id, f.is_extended_id
    if kind == 2 and len(data) >= 8:
        kind = 0  # (a classic frame holds 8 bytes: flip bits instead)
    if kind == 0 and data:  # 1-3 distinct bits (the same bit twice would be no change)
        n_bits = 8 * len(data)
        for bit in rng.choice(n_bits, size=min(int(rng.integers(1, 4)), n_bits), replace=False):
            data[bit // 8] ^= 1 << (bit % 8)
    elif kind == 1:
        data = data[: rng.integers(len(data))]
    elif kind == 2:
        data = (data + bytes(rng.integers(0, 256, rng.integers(1, 3)).tolist()))[:8]
    elif kind == 3:
        fid = int(fid + rng.choice((-1, 1))) & 0x7FF
    else:
        ext = True
    return can.Message(arbitration_id=fid, data=bytes(data), is_extended_id=ext)


def _random(rng: np.random.Generator, ids: list[int]) -> can.Message:
    ext = bool(rng.random() < 0.3)
    if rng.random() < 0.5:
        fid = int(rng.choice(ids))
    else:
        fid = int(rng.integers(1 << 29 if ext else 1 << 11))
    n = int(rng.integers(9))
    return can.Message(
        arbitration_id=fid, data=bytes(rng.integers(0, 256, n).tolist()), is_extended_id=ext
    )


def _in_box(a: float, d: float, tol: float = 0.0) -> bool:
    (a0, d0), (a1, d1) = BOX
    return (
        math.isfinite(a)
        and math.isfinite(d)
        and a0 - tol <= a <= a1 + tol
        and d0 - tol <= d <= d1 + tol
    )


def fuzz(
    n_frames: int,
    seed: int = 0,
    *,
    cycle_every: int = 20,
    p_clock: float = 0.05,
    max_reports: int = 5,
) -> dict:
    """Run the fuzzer (module docstring); returns its figures and violations."""
    rng = np.random.default_rng(seed)
    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    cfg = cfg._replace(can=cfg.can._replace(channel=f"fuzz-{uuid.uuid4().hex}"))
    mapping = load_mapping("wbjax")
    ids = [m.frame_id for m in (*mapping.reports, *mapping.commands)]
    cmd_msg = mapping.commands[0].dbc
    sim = can.Bus(interface="virtual", channel=cfg.can.channel)
    car = can.Bus(interface="virtual", channel=cfg.can.channel)
    kinds = list(MIX)
    probs = np.array([MIX[k] for k in kinds])
    counts = dict.fromkeys(kinds, 0)
    statuses: dict[str, int] = {}
    can_counts: dict[str, int] = {}
    rejected: dict[str, int] = {}
    violations: list[str] = []
    n_violations = 0
    cycles = faults = episodes = 0
    sent_frames = 0
    loop = world = peer = None
    t = 0.0
    last_fault = -math.inf
    history: list[can.Message] = []
    queue: list[can.Message] = []
    accepted = dict.fromkeys(kinds, 0)  # frames a shadow adapter (same frames, same order) took
    shadow = None
    t_sane = -math.inf  # the last finite time given to a cycle

    def violate(what: str) -> None:
        nonlocal n_violations
        n_violations += 1
        if len(violations) < 20:
            violations.append(what)

    def new_episode() -> None:
        nonlocal loop, world, peer, t, last_fault, episodes, shadow, t_sane
        if loop is not None:
            _merge(can_counts, loop.adapter.counts)
            _merge(rejected, loop.controller.state.rejected)
            loop.close()
        world = World(seed=int(rng.integers(1 << 31)))
        peer = SimPeer(mapping)
        loop = VehicleLoop(cfg, bus=car, simulated=True)
        shadow = CanAdapter(mapping)
        t, last_fault, t_sane = 0.0, -math.inf, -math.inf
        history.clear()
        episodes += 1

    new_episode()
    t_start = time.perf_counter()
    steps = 0
    for i in range(n_frames):
        if not queue:
            world.t = t
            queue.extend(peer.report_frames(world.detections(), world.gnss(), world.feedback(0.0)))
        kind = kinds[int(rng.choice(len(kinds), p=probs))]
        counts[kind] += 1
        if kind == "valid":
            f = queue.pop(0)
            history.append(f)
            del history[:-50]
        elif kind == "mutated":
            f = _mutate(rng, queue[0] if queue else history[-1])
        elif kind == "replayed" and history:
            f = history[int(rng.integers(len(history)))]
        elif kind == "error":
            f = can.Message(
                arbitration_id=int(rng.integers(1 << 11)),
                is_error_frame=bool(rng.random() < 0.5),
                is_remote_frame=True,
                is_extended_id=False,
            )
        else:
            f = _random(rng, ids)
        sim.send(f)
        accepted[kind] += shadow.decode(f, t) not in (None, "status")
        if rng.random() * cycle_every >= 1.0 and i != n_frames - 1:
            continue
        # a control cycle, at a sane time or a faulty one
        t += 0.05
        now = t
        fault = None
        if rng.random() < p_clock:
            fault = ["back", "nan", "inf", "-inf", "future"][int(rng.integers(5))]
            if fault == "back":
                now = t - float(rng.uniform(0.05, 5.0))
                t = now  # the clock was reset: it goes on from there
            elif fault == "nan":
                now = math.nan
            elif fault in ("inf", "-inf"):
                now = math.inf if fault == "inf" else -math.inf
            else:
                fix = world.gnss()
                loop.post(GnssFix(t + float(rng.uniform(0.1, 10.0)), fix.position, fix.std))
        try:
            sent = loop.cycle(now=now)
        except Exception as e:  # noqa: BLE001 (what the fuzzer is looking for)
            violate(f"cycle {cycles}: {type(e).__name__}: {e}")
            new_episode()
            continue
        cycles += 1
        steps += 1
        rec = loop.controller.last
        status = sent.status if sent is not None else "none"
        statuses[status] = statuses.get(status, 0) + 1
        if loop.stats["controller_errors"]:
            violate(f"cycle {cycles}: the controller raised")
            loop.stats["controller_errors"] = 0
        if sent is None or not _in_box(sent.accel, sent.steer):
            violate(f"cycle {cycles}: command {sent}")
        for fr in iter(lambda: sim.recv(timeout=0.0), None):
            if fr.arbitration_id == cmd_msg.frame_id and not fr.is_extended_id:
                sent_frames += 1
                v = cmd_msg.decode(fr.data)
                if not _in_box(v["ACCEL_CMD"], v["STEER_CMD"], 1e-3):
                    violate(f"cycle {cycles}: frame {v}")
        is_fault = rec is not None and rec.status.startswith("stop:clock")
        if is_fault:
            faults += 1
            last_fault = rec.time if math.isfinite(rec.time) else last_fault
            if not sent.brake:
                violate(f"cycle {cycles}: {sent.status} sent at a clock fault")
        # (a step "back" is a fault when it is earlier than the last finite step time: after a
        # NaN step the fuzzer's clock ran on, so a small step back may still be later)
        expected = fault is not None and (fault != "back" or now < t_sane)
        if expected and not is_fault:
            violate(f"cycle {cycles}: the clock fault {fault} was not detected ({status})")
        if math.isfinite(now):
            t_sane = now
        if sent is not None and not sent.brake:  # computed: only from after the last fault
            s = loop.controller.state
            used = [s.gnss, s.feedback]
            used += [d for o in s.objects.values() for d in o.detections.values()]
            if any(m is not None and m.stamp < last_fault for m in used if m is not None):
                violate(f"cycle {cycles}: {sent.status} from messages older than the fault")
        world.advance((sent.accel, sent.steer) if sent is not None else (0.0, 0.0))
        if steps >= EPISODE_STEPS:
            steps = 0
            new_episode()
    elapsed = time.perf_counter() - t_start
    _merge(can_counts, loop.adapter.counts)
    _merge(rejected, loop.controller.state.rejected)
    loop.close()
    sim.shutdown()
    car.shutdown()
    return {
        "frames": n_frames,
        "seed": seed,
        "frame_kinds": counts,
        "frames_accepted_by_kind": accepted,
        "cycles": cycles,
        "episodes": episodes,
        "clock_faults": faults,
        "command_frames_checked": sent_frames,
        "statuses": dict(sorted(statuses.items())),
        "can_counts": dict(sorted(can_counts.items())),
        "controller_rejected": dict(sorted(rejected.items())),
        "violations": n_violations,
        "first_violations": violations,
        "seconds": elapsed,
        "frames_per_s": n_frames / elapsed if elapsed > 0 else math.nan,
    }


def _merge(into: dict, more: dict) -> None:
    for k, v in more.items():
        into[k] = into.get(k, 0) + v


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "fuzz_vehicle.json"
    )
    args = p.parse_args()
    load0 = os.getloadavg()
    res = fuzz(args.frames, args.seed)
    from _results import stamp, write  # (bench/ is on the path when run as a script)

    res.update(stamp(load0))
    write(args.out, res)
    print(
        f"{res['frames']:,} frames ({res['frames_per_s']:,.0f} frames/s, {res['seconds']:.0f} s), "
        f"{res['cycles']:,} control cycles in {res['episodes']} episodes, "
        f"{res['clock_faults']:,} clock faults: {res['violations']} violations"
    )
    print("frames by kind:", res["frame_kinds"])
    print("  of which decoded into a message:", res["frames_accepted_by_kind"])
    print("commands by status:", res["statuses"])
    print("frames rejected by the adapter:", res["can_counts"])
    print("messages rejected by the controller:", res["controller_rejected"])
    for v in res["first_violations"]:
        print("VIOLATION", v)
    print(f"wrote {args.out}")
    sys.exit(1 if res["violations"] else 0)


if __name__ == "__main__":
    main()
