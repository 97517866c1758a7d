"""Write the shipped scenario files of wbjax/data/scenarios (issue 15).

The paper's three scenarios are written out literally; the beyond-the-paper ones are generated
here because their geometry (an arc of road, a cyclist following its lane round the arc) is
easier to compute than to type. Run from the repository root::

    .venv/bin/python scripts/make_scenarios.py

Every file is loaded and validated (``wbjax.scenario_file.load``) after it is written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wbjax import scenario_file

OUT = Path(__file__).resolve().parents[1] / "wbjax" / "data" / "scenarios"

PAPER = '''\
# The paper's scenario {k} ({what}), as in `wbjax reproduce`: the AV starts on the lane y = 0
# heading east at 8 m/s; a VRU of radius 1 m crosses from the north at 4.5 m/s on a collision
# course, at the crossing point (32, 0) when the unperturbed AV is, 4 s after the start. The
# same Scenario, bit for bit, as wbjax.scenarios.paper_scenario({k}).
name = "paper{k}"
description = "the paper's scenario {k}: {what}"
dt = 0.05
steps = 120
sensing = "scenario{k}"

[ego]
start = [0.0, 0.0, 0.0, 8.0]

[road]
centerline = [[0.0, 0.0], [100.0, 0.0]]
speed = 8.0

[[obstacle]]
name = "vru"
radius = 1.0
waypoints = [[0.0, 32.0, 18.0], [10.0, 32.0, -27.0]]
'''

PAPER_WHAT = {
    1: "low GPS noise, low obstacle-sensor noise",
    2: "high GPS noise, low obstacle-sensor noise",
    3: "high GPS noise, biased V2X",
}

TWO_CROSSING = '''\
# Two pedestrians crossing from opposite sides a second apart. Tests two CVaR constraints that
# pull the steering opposite ways: the first (from the north) reaches the AV's path at x = 32 m
# when the unperturbed AV would, 4 s in; the second (from the south) at x = 40 m, 5 s in. Both
# walk briskly at 1.8 m/s, so each is inside the AV's path band for about 3 s: swerving round
# one runs into the other, and the filter has to brake.
name = "two-crossing"
description = "two pedestrians crossing from opposite sides a second apart"
dt = 0.05
steps = 140
sensing = "scenario2"

[ego]
start = [0.0, 0.0, 0.0, 8.0]

[road]
centerline = [[0.0, 0.0], [120.0, 0.0]]
speed = 8.0

[[obstacle]]
name = "ped-north"
radius = 0.5
waypoints = [[0.0, 32.0, 7.2], [12.0, 32.0, -14.4]]

[[obstacle]]
name = "ped-south"
radius = 0.5
waypoints = [[0.0, 40.0, -9.0], [12.0, 40.0, 12.6]]
'''

PED_STOPS = '''\
# A pedestrian who walks into the lane and stops in it. Tests a constraint whose obstacle stops
# moving (the tracker's velocity must go to zero) and that occlusion can hide at first: the
# pedestrian steps out from behind a parked van (not seen before t = 1 s) at x = 36 m, walks
# south at 1.5 m/s and stands still at y = 0.5 m from t = 3.4 s on. The AV must stop behind
# the pedestrian or go round within its actuator box.
name = "ped-stops"
description = "a pedestrian who stops in the lane, seen from t = 1 s"
dt = 0.05
steps = 160
sensing = "scenario2"
detect_range = 40.0

[ego]
start = [0.0, 0.0, 0.0, 8.0]

[road]
centerline = [[0.0, 0.0], [120.0, 0.0]]
speed = 8.0

[[obstacle]]
name = "ped"
radius = 0.5
waypoints = [[0.0, 36.0, 5.6], [3.4, 36.0, 0.5], [8.0, 36.0, 0.5]]
visible = [[1.0, 8.0]]
'''

GROUP = '''\
# A group of three pedestrians crossing together from the north, 0.8-1.2 m apart, walking at
# 1.4 m/s: three constraints that are active together with nearly parallel rows (the same side,
# the same motion). Tests that K constraints of one group cost and behave like one wider
# obstacle. The sensing table shows the format: the scenario-2 preset with a V2X link that drops
# out 20% of the time.
name = "group-of-three"
description = "a group of three pedestrians crossing together"
dt = 0.05
steps = 140

[sensing]
preset = "scenario2"
dropout = [0.0, 0.0, 0.2]

[ego]
start = [0.0, 0.0, 0.0, 8.0]

[road]
centerline = [[0.0, 0.0], [120.0, 0.0]]
speed = 8.0

[[obstacle]]
name = "ped-a"
radius = 0.5
waypoints = [[0.0, 32.0, 5.6], [12.0, 32.0, -11.2]]

[[obstacle]]
name = "ped-b"
radius = 0.5
waypoints = [[0.0, 33.0, 6.3], [12.0, 33.0, -10.5]]

[[obstacle]]
name = "ped-c"
radius = 0.5
waypoints = [[0.0, 31.2, 6.6], [12.0, 31.2, -10.2]]
'''


def _fmt(points: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.3f}" for v in p) + "]" for p in points) + "]"


def curve_file() -> str:
    """A road that runs straight for 20 m, then bends left on a 60 m radius through 75 degrees;
    a pedestrian crosses it in the bend, a cyclist comes the other way in the oncoming lane."""
    radius, straight, turn = 60.0, 20.0, np.deg2rad(75.0)
    s = np.arange(0.0, straight + radius * turn + 1e-9, 2.0)
    s = np.unique(np.concatenate([s, [straight + radius * turn]]))

    def on_road(s, offset=0.0):
        """Point at arc length s, shifted ``offset`` to the left of the centerline."""
        s = np.asarray(s, float)
        inside = s <= straight
        phi = np.clip(s - straight, 0.0, None) / radius
        x = np.where(inside, s, straight + radius * np.sin(phi))
        y = np.where(inside, 0.0, radius * (1 - np.cos(phi)))
        heading = np.where(inside, 0.0, phi)
        return np.stack([x - offset * np.sin(heading), y + offset * np.cos(heading)], axis=-1)

    centerline = on_road(s)
    # the pedestrian: crosses the AV's lane at s = 44 m (the unperturbed AV passes at 5.5 s),
    # walking from the right edge to the left at 1.5 m/s along the road's normal there
    s_ped, t_cross, speed = 44.0, 5.5, 1.5
    heading = (s_ped - straight) / radius
    normal = np.array([-np.sin(heading), np.cos(heading)])
    centre = on_road(s_ped)
    ped = [[t, *(centre + (t - t_cross) * speed * normal)] for t in (0.0, 12.0)]
    # the cyclist: oncoming in the left lane (3.5 m left of the centerline) at 5 m/s, from
    # s = 90 m at t = 0, so it passes the AV's position around t = 5-6 s
    times = np.arange(0.0, 12.01, 0.5)
    cyc_s = np.clip(90.0 - 5.0 * times, 0.0, None)
    cyclist = np.column_stack([times, on_road(cyc_s, 3.5)])
    return f'''\
# A pedestrian and an oncoming cyclist on a curved road. Tests the curved reference (a 60 m
# radius left bend after 20 m of straight, points every 2 m: arc-length resampling, unwrapped
# heading, curvature 1/60 1/m) and two constraints of different kinds: a pedestrian crossing the
# AV's lane in the bend (at s = 44 m, when the unperturbed AV passes, 5.5 s in) and a cyclist
# (radius 0.8 m) coming the other way in the oncoming lane 3.5 m to the left, whose barrier
# margin (1.8 + 0.8 + 3.0 = 5.6 m) is wider than the lane offset, so passing it engages the
# filter. Generated by scripts/make_scenarios.py.
name = "ped-cyclist-curve"
description = "a pedestrian crossing and an oncoming cyclist on a left bend"
dt = 0.05
steps = 160
sensing = "scenario2"

[ego]
start = [0.0, 0.0, 0.0, 8.0]

[road]
centerline = {_fmt(centerline)}
speed = 8.0

[[obstacle]]
name = "ped"
radius = 0.5
waypoints = {_fmt(np.array(ped))}

[[obstacle]]
name = "cyclist"
radius = 0.8
waypoints = {_fmt(cyclist)}
'''


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    files = {f"paper{k}": PAPER.format(k=k, what=what) for k, what in PAPER_WHAT.items()}
    files |= {"two-crossing": TWO_CROSSING, "ped-cyclist-curve": curve_file(),
              "ped-stops": PED_STOPS, "group-of-three": GROUP}  # fmt: skip
    for name, text in files.items():
        path = OUT / f"{name}.toml"
        path.write_text(text)
        spec = scenario_file.load(path)
        print(f"wrote {path}\n{scenario_file.describe(spec)}")


if __name__ == "__main__":
    main()
