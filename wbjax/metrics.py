"""Monte Carlo figures: success rate with its Wilson interval, MDP, and the other per-run figures.

Definitions (the paper's, section "Metrics"): a run succeeds when the true centre distance stays
above 2.8 m for the whole run; ``SR = N_s / N_t``; ``MDP`` is the mean over the successful runs
of each run's minimum distance. The 95% interval of SR is Wilson's score interval, which, unlike
the normal approximation, stays inside [0, 1] and is not degenerate at SR = 0 or 1::

    centre = (p + z^2 / 2n) / (1 + z^2 / n),
    half   = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n),      z = 1.959964.

Figures that discriminate between filters when every run succeeds (issue 14):

* ``margin_violation_rate``: the share of runs whose minimum true centre distance falls below
  the barrier margin ``D`` (5.8 m; ``RunMetrics.margin_violation``), with its 95% Wilson
  interval ``mv_ci_low``, ``mv_ci_high``;
* ``min_distance_p01_m``, ``min_distance_p05_m``: the 1% and 5% quantiles of the runs' minimum
  distances (``numpy.quantile``, linear interpolation), the tail a CVaR filter protects;
* ``true_cbc_violation_rate``: over the steps at which the filter was active (changed ``u_nom``,
  ``RunMetrics.active_steps``), pooled over the cell's runs, the share at which the filter's
  barrier condition evaluated at the *true* positions and obstacle velocity is negative
  (``RunMetrics.true_cbc_violations``; the row is the filter's own, ``tan delta`` linearised at
  the nominal steering, so that the figure measures the position and velocity uncertainty the
  risk level speaks of): the empirical counterpart of the risk level eps.

Criticality figures (issue 16; only where the runs have ``ttc_min_s`` and ``pet_s``, the
scenario files' runs, ``wbjax.criticality``), order statistics over the cell's runs (numpy's
``inverted_cdf`` quantile: an observed value, so an infinite TTC stays infinite):

* ``ttc_min_median_s``, ``ttc_min_p05_s``: the median and 5% quantile of the runs' smallest
  constant-velocity time to collision (``inf``: never on a collision course);
* ``pet_median_s``, ``pet_p05_s``: the same of the post-encroachment time over the runs whose
  path crosses an obstacle's (``pet_s`` not NaN), and ``pet_runs``: the share of such runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

__all__ = [
    "Z95",
    "wilson_interval",
    "summarize",
    "degenerate",
    "DEGENERATE_SHARE",
    "SUMMARY_COLUMNS",
    "MARGIN_COLUMNS",
    "CRITICALITY_COLUMNS",
    "PAPER_TABLE",
    "paper_frame",
]

Z95 = 1.959963984540054
"""The two-sided 95% standard-normal quantile."""

SUMMARY_COLUMNS = (
    "scenario",
    "method",
    "runs",
    "success_rate",
    "sr_ci_low",
    "sr_ci_high",
    "mdp_m",
    "mdp_std_m",
    "infeasible_steps",
    "infeasible_runs",
    "min_distance_all_m",
    "filter_active_steps",
    "max_decel_mps2",
    "max_lateral_m",
    "progress_m",
    "margin_violation_rate",
    "mv_ci_low",
    "mv_ci_high",
    "min_distance_p01_m",
    "min_distance_p05_m",
    "true_cbc_violation_rate",
)
"""Columns of :func:`summarize`; the first nine are the contract of ``wbjax reproduce``."""

MARGIN_COLUMNS = (
    "margin_violation_rate",
    "mv_ci_low",
    "mv_ci_high",
    "min_distance_p01_m",
    "min_distance_p05_m",
    "true_cbc_violation_rate",
)
"""The discriminating figures (module docstring); NaN for per-run files written before them."""

CRITICALITY_COLUMNS = (
    "ttc_min_median_s",
    "ttc_min_p05_s",
    "pet_median_s",
    "pet_p05_s",
    "pet_runs",
)
"""The criticality figures (module docstring): in a summary only when the runs have them."""

PAPER_TABLE: dict[tuple[int, str], tuple[float, float]] = {
    (1, "CBF"): (1.00, 6.15),
    (1, "WB-CBF"): (0.90, 5.64),
    (1, "WB-CVaR-CBF"): (1.00, 7.03),
    (2, "CBF"): (0.67, 6.43),
    (2, "WB-CBF"): (0.75, 5.07),
    (2, "WB-CVaR-CBF"): (0.97, 6.93),
    (3, "CBF"): (0.92, 6.535),
    (3, "WB-CBF"): (0.90, 5.56),
    (3, "WB-CVaR-CBF"): (1.00, 7.168),
}
"""The paper's results (100 runs per scenario): (scenario, method) -> (SR, MDP in m)."""


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n`` (see the module doc).

    Raises:
        ValueError: if ``n < 1`` or ``successes`` is outside [0, n].
    """
    if n < 1:
        raise ValueError(f"need at least one run, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, {n}], got {successes}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _cell(runs: pd.DataFrame) -> dict[str, float]:
    n = len(runs)
    ok = runs["success"].to_numpy(bool)
    s = int(ok.sum())
    lo, hi = wilson_interval(s, n)
    d_all = runs["min_distance"].to_numpy(float)
    d_ok = d_all[ok]
    return {
        "runs": n,
        "success_rate": s / n,
        "sr_ci_low": lo,
        "sr_ci_high": hi,
        "mdp_m": float(d_ok.mean()) if s else math.nan,
        "mdp_std_m": float(d_ok.std(ddof=1)) if s > 1 else math.nan,
        "infeasible_steps": float(runs["infeasible_steps"].mean()),
        "infeasible_runs": float((runs["infeasible_steps"] > 0).mean()),
        "min_distance_all_m": float(runs["min_distance"].mean()),
        "filter_active_steps": float(runs["active_steps"].mean()),
        "max_decel_mps2": float(runs["max_decel"].mean()),
        "max_lateral_m": float(runs["max_lateral"].mean()),
        "progress_m": float(runs["progress"].mean()),
        **_margin_figures(runs, d_all),
        **(_criticality_figures(runs) if "ttc_min_s" in runs else {}),
    }


def _order_statistic(x: np.ndarray, q: float) -> float:
    return float(np.quantile(x, q, method="inverted_cdf")) if x.size else math.nan


def _criticality_figures(runs: pd.DataFrame) -> dict[str, float]:
    """The criticality figures of a cell (module docstring); NaN for runs without them (a paper
    scenario's cell beside scenario files in one frame)."""
    ttc = runs["ttc_min_s"].to_numpy(float)
    gap = runs["pet_s"].to_numpy(float)
    have = ~np.isnan(ttc)
    ttc, gap = ttc[have], gap[have]
    crossed = gap[~np.isnan(gap)]
    return {
        "ttc_min_median_s": _order_statistic(ttc, 0.5),
        "ttc_min_p05_s": _order_statistic(ttc, 0.05),
        "pet_median_s": _order_statistic(crossed, 0.5),
        "pet_p05_s": _order_statistic(crossed, 0.05),
        "pet_runs": crossed.size / ttc.size if ttc.size else math.nan,
    }


def _margin_figures(runs: pd.DataFrame, d_all: np.ndarray) -> dict[str, float]:
    """The discriminating figures of a cell (module docstring)."""
    out = dict.fromkeys(MARGIN_COLUMNS, math.nan)
    n = len(runs)
    out["min_distance_p01_m"] = float(np.quantile(d_all, 0.01))
    out["min_distance_p05_m"] = float(np.quantile(d_all, 0.05))
    if "margin_violation" in runs:
        v = int(runs["margin_violation"].to_numpy(bool).sum())
        lo, hi = wilson_interval(v, n)
        out.update(margin_violation_rate=v / n, mv_ci_low=lo, mv_ci_high=hi)
    if "true_cbc_violations" in runs:
        active = int(runs["active_steps"].sum())
        bad = int(runs["true_cbc_violations"].sum())
        out["true_cbc_violation_rate"] = bad / active if active else math.nan
    return out


def summarize(runs: pd.DataFrame, by: Sequence[str] = ("scenario", "method")) -> pd.DataFrame:
    """One row per group of per-run figures (``wbjax reproduce``'s ``runs.parquet`` layout).

    ``infeasible_steps`` is the mean number of infeasible filter steps per run and
    ``infeasible_runs`` the fraction of runs with at least one; the ``*_m``/``*_mps2`` figures
    other than MDP and the quantiles are means over all runs; the margin figures are in the
    module docstring (NaN where ``runs`` lacks ``margin_violation`` or ``true_cbc_violations``,
    files written before them). Groups keep their first-appearance order.

    Raises:
        ValueError: if a needed column is missing or ``runs`` is empty.
    """
    need = {"success", "min_distance", "infeasible_steps", "active_steps", "max_decel"}
    need |= {"max_lateral", "progress", *by}
    missing = sorted(need - set(runs.columns))
    if missing:
        raise ValueError(f"runs lack the columns {missing}")
    if runs.empty:
        raise ValueError("no runs to summarize")
    rows = []
    for key, group in runs.groupby(list(by), sort=False):
        key = key if isinstance(key, tuple) else (key,)
        rows.append({**dict(zip(by, key, strict=True)), **_cell(group)})
    frame = pd.DataFrame(rows)
    order = [c for c in SUMMARY_COLUMNS if c in frame.columns]
    return frame[order + [c for c in frame.columns if c not in order]]


DEGENERATE_SHARE = 0.5
"""A cell whose filter was infeasible at this share of its steps or more is degenerate."""


def degenerate(runs: pd.DataFrame) -> str | None:
    """Why a cell's success rate says nothing about its filter, or None.

    A cell is degenerate when its per-run figures are not finite (an overflow: a sensor bias
    of 1e30 m in float32), or when the filter was infeasible at :data:`DEGENERATE_SHARE` or
    more of the steps it ran (``infeasible_steps / filter_steps`` over all runs): then every
    command was the least-violation fallback, not the filter's solution (eps = 1e-300), and an
    SR of 100% is the fallback's.

    Args:
        runs: per-run figures of one cell (``study.evaluate``'s columns).
    """
    figures = runs[["min_distance", "max_decel", "max_lateral", "progress"]].to_numpy(float)
    bad = int((~np.isfinite(figures)).any(axis=1).sum())
    if bad:
        return f"{bad} of {len(runs)} runs have non-finite figures (an overflow)"
    steps = float(runs["filter_steps"].sum()) if "filter_steps" in runs else 0.0
    share = float(runs["infeasible_steps"].sum()) / steps if steps > 0 else 0.0
    if share >= DEGENERATE_SHARE:
        return (
            f"the filter was infeasible at {100 * share:.1f}% of its steps (least-violation "
            "fallback): the success rate is the fallback's, not the filter's"
        )
    return None


def _paper_number(scenario) -> int | None:
    """The paper scenario number of a ``scenario`` label (``2`` or ``"2"``), None for a name."""
    try:
        return int(scenario)
    except ValueError:
        return None


def paper_frame(summary: pd.DataFrame) -> pd.DataFrame:
    """``summary`` with the paper's SR and MDP beside ours (NaN where the paper has no entry)."""
    paper = [
        PAPER_TABLE.get((_paper_number(s), m), (math.nan, math.nan))
        for s, m in zip(summary["scenario"], summary["method"], strict=True)
    ]
    out = summary[
        [
            "scenario",
            "method",
            "runs",
            "success_rate",
            "sr_ci_low",
            "sr_ci_high",
            "mdp_m",
            "infeasible_steps",
        ]
    ].copy()
    out["paper_sr"] = np.array([p[0] for p in paper])
    out["paper_mdp_m"] = np.array([p[1] for p in paper])
    return out
