"""The figure of ``wbjax tune``, drawn from its record (``tune.json``'s content)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from wbjax.outputs import atomic_write  # noqa: E402

__all__ = ["plot_tuning"]


def plot_tuning(record: dict, path: Path) -> None:
    """``path``: the training objective, the weights, and eps and the gains against the step,
    with the held-out objectives (mean and 95% interval) before (step 0) and after (step S)."""
    hist = record["history"]
    steps = np.arange(len(hist))
    S = len(hist)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    ax.plot(steps, record["objective"], color="tab:blue", lw=1.2, label="training batch")
    held = record["held_out"]
    paper = held.get("paper")
    if paper:
        ax.axhline(
            paper["objective"],
            color="0.4",
            ls="--",
            lw=1.0,
            label=f"held-out, paper's weights ({paper['runs']} runs)",
        )
        ax.axhspan(paper["objective_ci_low"], paper["objective_ci_high"], color="0.4", alpha=0.15)
    for name, x, color in (("before", 0, "tab:red"), ("after", S, "tab:green")):
        h = held.get(name)
        if h:
            err = [
                [h["objective"] - h["objective_ci_low"]],
                [h["objective_ci_high"] - h["objective"]],
            ]
            ax.errorbar(
                [x],
                [h["objective"]],
                yerr=err,
                fmt="o",
                color=color,
                capsize=3,
                label=f"held-out {name} ({h['runs']} runs, 95% CI)",
            )
    ax.set_xlabel("step")
    ax.set_ylabel("objective J")
    ax.set_title("objective")
    ax.legend(fontsize=8)
    ax = axes[1]
    knobs = [h["knobs"] for h in hist] + ([record["final"]] if record["final"] else [])
    xs = np.arange(len(knobs))
    for s in ("lidar", "camera", "v2x"):
        ax.plot(xs, [k["weights"][s] for k in knobs], label=s)
    ax.set_ylim(0, 1)
    ax.set_xlabel("step")
    ax.set_title("sensor weights")
    ax.legend(fontsize=8)
    ax = axes[2]
    ax.plot(xs, [k["eps"] for k in knobs], color="tab:purple", label="eps")
    ax.set_ylabel("eps", color="tab:purple")
    ax.set_xlabel("step")
    ax2 = ax.twinx()
    for g, ls in (("alpha1", "-"), ("alpha2", "--")):
        ax2.plot(xs, [k["gains"][g] for k in knobs], color="tab:brown", ls=ls, label=g)
    ax2.set_ylabel("class-K gains (1/s)", color="tab:brown")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8)
    ax.set_title("risk level and barrier gains")
    spec = record["spec"]
    tuned = ",".join(spec["tune"])
    fig.suptitle(f"wbjax tune: scenario {spec['scenario']}, {spec['method']}, tuning {tuned}")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)
