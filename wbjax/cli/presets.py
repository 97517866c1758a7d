"""``wbjax presets``: the paper's sensor presets (``wbjax.demo.preset_table``)."""

from __future__ import annotations

import argparse
import json

NAME = "presets"
HELP = "print the paper's three sensor presets (biases and stds)"
DESCRIPTION = (
    "Print the paper's three scenario presets: per sensor (GPS, lidar, camera, V2X) the "
    "bias and the per-axis standard deviation, in metres. Readings are "
    "N(truth + bias, diag(std^2))."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="print JSON records instead of a table; default: off")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from wbjax import demo

    table = demo.preset_table()
    if args.json:
        print(json.dumps(table.to_dict("records"), indent=2))
    else:
        print(table.to_string(index=False, float_format=lambda x: f"{x:g}"))
    return 0
