"""Success-rate interval and the study summary, against scipy and hand-computed values."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from wbjax import metrics


@pytest.mark.parametrize("s,n", [(0, 10), (10, 10), (67, 100), (9_731, 10_000), (1, 3)])
def test_wilson_matches_scipy(s, n):
    lo, hi = metrics.wilson_interval(s, n)
    ci = stats.binomtest(s, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert lo == pytest.approx(ci.low, abs=1e-12)
    assert hi == pytest.approx(ci.high, abs=1e-12)


def test_wilson_closed_form_at_zero():
    # s = 0: [0, z^2 / (n + z^2)]
    z = metrics.Z95
    lo, hi = metrics.wilson_interval(0, 100)
    assert lo == pytest.approx(0.0, abs=1e-15) and hi == pytest.approx(z * z / (100 + z * z))


@pytest.mark.parametrize("s,n", [(1, 0), (-1, 5), (6, 5)])
def test_wilson_rejects_bad_counts(s, n):
    with pytest.raises(ValueError):
        metrics.wilson_interval(s, n)


def _runs():
    rng = np.random.default_rng(0)
    d = np.array([6.0, 7.0, 2.0, 8.0, 1.0])
    return pd.DataFrame(
        {
            "scenario": [1] * 5,
            "method": ["CBF"] * 5,
            "success": d > 2.8,
            "min_distance": d,
            "infeasible_steps": [0, 0, 3, 0, 5],
            "active_steps": rng.integers(0, 10, 5),
            "max_decel": rng.uniform(0, 6, 5),
            "max_lateral": rng.uniform(0, 3, 5),
            "progress": rng.uniform(30, 50, 5),
        }
    )


def test_summary_mdp_over_successful_runs_only():
    s = metrics.summarize(_runs()).iloc[0]
    assert s["runs"] == 5 and s["success_rate"] == pytest.approx(0.6)
    assert s["mdp_m"] == pytest.approx(7.0)  # mean of 6, 7, 8: failures excluded
    assert s["mdp_std_m"] == pytest.approx(1.0)  # sample std of 6, 7, 8
    assert s["infeasible_steps"] == pytest.approx(1.6)
    assert s["infeasible_runs"] == pytest.approx(0.4)
    assert s["min_distance_all_m"] == pytest.approx(4.8)
    assert list(metrics.summarize(_runs()).columns[:9]) == list(metrics.SUMMARY_COLUMNS[:9])


def test_summary_no_success_gives_nan_mdp():
    runs = _runs().assign(success=False)
    s = metrics.summarize(runs).iloc[0]
    assert s["success_rate"] == 0.0 and math.isnan(s["mdp_m"])


def test_summary_errors():
    with pytest.raises(ValueError, match="lack the columns"):
        metrics.summarize(_runs().drop(columns="progress"))
    with pytest.raises(ValueError, match="no runs"):
        metrics.summarize(_runs().iloc[:0])


def test_paper_frame_puts_the_paper_beside_ours():
    t = metrics.paper_frame(metrics.summarize(_runs()))
    assert t["paper_sr"].iloc[0] == 1.0 and t["paper_mdp_m"].iloc[0] == 6.15


def _cell_runs(n=10, filter_steps=100, infeasible=0, min_distance=6.0):
    return pd.DataFrame(
        {
            "min_distance": np.full(n, min_distance),
            "max_decel": np.zeros(n),
            "max_lateral": np.zeros(n),
            "progress": np.full(n, 40.0),
            "filter_steps": np.full(n, filter_steps),
            "infeasible_steps": np.full(n, infeasible),
        }
    )


def test_degenerate_flags_an_infeasible_filter_and_overflows():
    assert metrics.degenerate(_cell_runs(infeasible=2)) is None  # late detection: a few steps
    assert metrics.degenerate(_cell_runs(filter_steps=0)) is None  # MPC only: no filter steps
    why = metrics.degenerate(_cell_runs(infeasible=100))  # eps ~ 0: every step infeasible
    assert why is not None and "infeasible at 100.0% of its steps" in why
    assert metrics.degenerate(_cell_runs(infeasible=49)) is None
    assert "50.0%" in metrics.degenerate(_cell_runs(infeasible=50))
    runs = _cell_runs()
    runs.loc[3, "min_distance"] = np.nan  # an overflow somewhere in the run
    assert "1 of 10 runs have non-finite figures" in metrics.degenerate(runs)
