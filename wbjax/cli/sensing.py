"""The sensing flags shared by ``reproduce``, ``sil``, ``crossval`` and ``tune``: a preset
(``--sensing``) and its overrides (``--gps-tau``, ``--rates``, ``--latencies``,
``--relative-frame``), turned into one ``wbjax.rt.sensors.SensingSpec`` (README, "Realistic
sensing"). Not a sub-command: a flag group the sub-command modules add.
"""

from __future__ import annotations

import argparse

from wbjax.cli import flags

__all__ = ["PRESETS", "add_arguments", "spec", "SensingFlagError"]

PRESETS = ("iid", "realistic")
"""The ``--sensing`` presets (``wbjax.rt.sensors.SENSING_PRESETS``, equal in the tests; named
here so that parsing the flags imports nothing heavy)."""

_HELP = (
    "the sensor processes (README, 'Realistic sensing'): iid (the paper's model: i.i.d. GPS, a "
    "reading per sensor at every control step, no latency) or realistic (Gauss-Markov GPS, "
    "LiDAR/camera/V2X rates and latencies from published figures, LiDAR and camera in the car's "
    "frame); --gps-tau, --rates, --latencies and --relative-frame override its values; "
    "default: iid"
)


class SensingFlagError(ValueError):
    """The sensing flags together describe no valid run (the message names the flag)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--sensing``, ``--gps-tau``, ``--rates``, ``--latencies``, ``--relative-frame``."""
    p.add_argument("--sensing", choices=PRESETS, default="iid", help=_HELP)
    p.add_argument(
        "--gps-tau",
        type=flags.gps_tau,
        default=None,
        metavar="S",
        help="GPS error correlation time in seconds (first-order Gauss-Markov, stationary, std "
        "sigma_gps); 0: i.i.d. per step; inf: a constant error per run; default: the "
        "--sensing preset's (iid: 0)",
    )
    p.add_argument(
        "--rates",
        type=flags.sensor_rates,
        default=None,
        metavar="lidar=HZ,camera=HZ,v2x=HZ",
        help="obstacle sensors' update rates, any subset, each > 0 (inf: a reading every "
        "control step); default: the --sensing preset's (iid: inf)",
    )
    p.add_argument(
        "--latencies",
        type=flags.sensor_latencies,
        default=None,
        metavar="lidar=S,camera=S,v2x=S",
        help="obstacle sensors' latencies in seconds, any subset, each >= 0 and shorter than "
        "the run; default: the --sensing preset's (iid: 0)",
    )
    p.add_argument(
        "--relative-frame",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="LiDAR and camera measure the obstacle relative to the car, so their absolute "
        "reading carries the GPS error; default: the --sensing preset's (iid: off)",
    )


def spec(args: argparse.Namespace, n_steps: int = 120, dt: float = 0.05):
    """The ``wbjax.rt.sensors.SensingSpec`` of the flags (the preset, then the values given),
    checked against a run of ``n_steps`` steps of ``dt`` seconds.

    Raises:
        SensingFlagError: a latency at or beyond the run's length (the message names
            ``--latencies``).
    """
    from wbjax.rt.sensors import OBSTACLE_SENSORS, SENSING_PRESETS, SensingError

    out = SENSING_PRESETS[args.sensing]
    changes = {}
    if args.gps_tau is not None:
        changes["gps_tau"] = args.gps_tau
    for field in ("rates", "latencies"):
        given = getattr(args, field)
        if given:
            old = dict(zip(OBSTACLE_SENSORS, getattr(out, field), strict=True))
            changes[field] = tuple({**old, **given}[s] for s in OBSTACLE_SENSORS)
    if args.relative_frame is not None:
        changes["relative_frame"] = bool(args.relative_frame)
    try:
        out = out.replace(**changes) if changes else out
        out.check_run(n_steps, dt)
    except SensingError as e:
        raise SensingFlagError(f"--latencies: {e}") from None
    return out
