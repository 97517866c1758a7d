"""Risk calibration: the true barrier-condition violation rate against eps, two sweeps side by side.

Reads the ``results.parquet`` of a sweep over eps under the paper's i.i.d. sensing
(``calibration_iid.toml``) and of its realistic twin (``calibration_realistic.toml``) and plots, per
scenario, ``true_cbc_violation_rate`` (the share of the filter's active steps at which the barrier
condition at the true positions and obstacle velocity is negative, ``wbjax.metrics``) against eps
for each method, i.i.d. solid and realistic dashed, with the line ``rate = eps``. Also writes the
plotted numbers as CSV beside the figure::

    .venv/bin/python sweeps/calibration.py out/sweep/calibration_iid \\
        out/sweep/calibration_realistic --out docs/figures/risk_calibration.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COLUMNS = ["scenario", "method", "eps", "runs", "true_cbc_violation_rate", "margin_violation_rate"]


def calibration_table(iid, realistic):
    """The two sweeps' calibration columns, one frame with a ``sensing`` column."""
    import pandas as pd

    parts = []
    for name, frame in (("iid", iid), ("realistic", realistic)):
        missing = [c for c in COLUMNS if c not in frame.columns]
        if missing:
            raise ValueError(f"the {name} results lack the columns {missing}")
        parts.append(frame[COLUMNS].assign(sensing=name))
    return pd.concat(parts, ignore_index=True)


def plot(table, path: Path) -> None:
    """The figure (module docstring) of :func:`calibration_table`'s frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scen = list(dict.fromkeys(table["scenario"]))
    methods = list(dict.fromkeys(table["method"]))
    colors = {m: f"C{i}" for i, m in enumerate(methods)}
    fig, axes = plt.subplots(1, len(scen), figsize=(6.0 * len(scen), 4.8), squeeze=False)
    for j, k in enumerate(scen):
        ax = axes[0, j]
        sub = table[table["scenario"] == k]
        eps = np.sort(sub["eps"].unique())
        ax.plot(eps, eps, color="0.5", lw=1, ls=":", label="rate = eps")
        for (method, sensing), g in sub.groupby(["method", "sensing"], sort=False):
            g = g.sort_values("eps")
            ax.plot(
                g["eps"], g["true_cbc_violation_rate"], marker="o", ms=3, color=colors[method],
                ls="-" if sensing == "iid" else "--", label=f"{method}, {sensing}",
            )  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("risk level eps")
        ax.set_ylabel("true barrier-condition violation rate (active steps)")
        ax.set_title(f"scenario {k}, {int(sub['runs'].iloc[0])} runs per point")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    import pandas as pd

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("iid", type=Path, help="the i.i.d. sweep's output directory")
    p.add_argument("realistic", type=Path, help="the realistic sweep's output directory")
    p.add_argument("--out", type=Path, default=Path("risk_calibration.png"), help="figure path")
    args = p.parse_args(argv)
    frames = []
    for d in (args.iid, args.realistic):
        f = d / "results.parquet"
        if not f.is_file():
            print(f"calibration.py: no {f}", file=sys.stderr)
            return 2
        frames.append(pd.read_parquet(f))
    try:
        table = calibration_table(*frames)
    except ValueError as e:
        print(f"calibration.py: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot(table, args.out)
    csv = args.out.with_suffix(".csv")
    table.to_csv(csv, index=False)
    print(f"wrote {args.out}\nwrote {csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
