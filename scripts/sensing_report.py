"""The README's "Realistic sensing" tables, printed as markdown from the runs' own files.

Reads whichever of these exist (the commands that write them are in the README) and prints one
markdown table per source, so that no figure in the README is typed by hand; ``--copy DIR``
also copies the small result files and figures there (``docs/figures``)::

    out/reproduce10k_iid/summary.csv, out/reproduce10k_realistic{,_lc}/summary.csv
    out/sweep/latency_tau/results.parquet (+ sr_mdp_vs_latency_v2x.png)
    out/figures/risk_calibration.csv (+ .png)
    out/crossval_realistic/*/crossval.json
    out/bench/reproduce_compare.json

    .venv/bin/python scripts/sensing_report.py [--out-dir out] [--copy docs/figures]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import pandas as pd


def _pct(x: float, digits: int = 2) -> str:
    return "—" if pd.isna(x) else f"{100 * x:.{digits}f}%"


def _ci(row, lo: str, hi: str) -> str:
    return f"{_pct(row[lo])}–{_pct(row[hi])}"


def study_table(iid: pd.DataFrame | None, real: pd.DataFrame | None) -> str:
    """i.i.d. and realistic studies, one row per (scenario, method, sensing)."""
    parts = []
    for name, frame in (("iid", iid), ("realistic", real)):
        if frame is not None:
            parts.append(frame.assign(sensing=name))
    table = pd.concat(parts, ignore_index=True)
    order = {m: i for i, m in enumerate(dict.fromkeys(table["method"]))}
    table = table.sort_values(
        ["scenario", "method", "sensing"], key=lambda c: c.map(order) if c.name == "method" else c
    )
    lines = [
        "| scen. | method | sensing | SR (95% CI) | MDP (m) | inside D = 5.8 m (95% CI) | "
        "min dist. p01 / p05 (m) | true CBC viol. (active steps) | infeas. steps / run |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        if r["method"] == "none":
            continue
        lines.append(
            f"| {r['scenario']} | {r['method']} | {r['sensing']} | {_pct(r['success_rate'])} "
            f"({_ci(r, 'sr_ci_low', 'sr_ci_high')}) | {r['mdp_m']:.3f} ± {r['mdp_std_m']:.3f} | "
            f"{_pct(r['margin_violation_rate'])} ({_ci(r, 'mv_ci_low', 'mv_ci_high')}) | "
            f"{r['min_distance_p01_m']:.3f} / {r['min_distance_p05_m']:.3f} | "
            f"{_pct(r['true_cbc_violation_rate'])} | {r['infeasible_steps']:.4f} |"
        )
    return "\n".join(lines)


def latency_table(results: pd.DataFrame) -> str:
    """The latency/tau sweep: per (gps_tau, latency_v2x) and method, the share of runs inside
    the margin (95% CI) and the 1% quantile of the minimum distance."""
    runs = int(results["runs"].iloc[0])
    methods = list(dict.fromkeys(results["method"]))
    sr = results["success_rate"]
    lines = [
        f"{runs} runs per cell; success rate {_pct(sr.min(), 1)} to {_pct(sr.max(), 1)} over "
        "all cells. Each entry: runs inside the margin D = 5.8 m (95% Wilson interval); the 1% "
        "quantile of the minimum distance (m).",
        "",
        "| GPS tau (s) | V2X latency (s) | " + " | ".join(methods) + " |",
        "|---|---|" + "---|" * len(methods),
    ]
    for (t, x), g in results.groupby(["gps_tau", "latency_v2x"], sort=True):
        by = {r["method"]: r for _, r in g.iterrows()}
        vals = [
            f"{_pct(by[m]['margin_violation_rate'], 1)} ({_pct(by[m]['mv_ci_low'], 1)}–"
            f"{_pct(by[m]['mv_ci_high'], 1)}); {by[m]['min_distance_p01_m']:.2f}"
            for m in methods
        ]
        lines.append(f"| {t:g} | {x:g} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def calibration_table(table: pd.DataFrame) -> str:
    """True CBC violation rate against eps, per scenario, method and sensing."""
    eps = sorted(table["eps"].unique())
    lines = [
        "| scen. | method | sensing | " + " | ".join(f"eps {e:g}" for e in eps) + " |",
        "|---|---|---|" + "---|" * len(eps),
    ]
    for (k, m, s), g in table.groupby(["scenario", "method", "sensing"], sort=False):
        by = dict(zip(g["eps"], g["true_cbc_violation_rate"], strict=True))
        mv = dict(zip(g["eps"], g["margin_violation_rate"], strict=True))
        vals = [f"{_pct(by[e], 1)} ({_pct(mv[e], 1)})" for e in eps]
        lines.append(f"| {k} | {m} | {s} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def crossval_table(paths: list[Path]) -> str:
    lines = [
        "| scenario / method | runs within 1e-3 | worst per-step \\|du_safe\\| (median) | "
        "diverged | same verdict | MDP JAX / IPOPT (m) | largest \\|d min distance\\| |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in paths:
        info = json.loads(p.read_text())
        if not info.get("complete"):  # still running (the manifest is written first)
            continue
        for r in info["summary"]:
            lines.append(
                f"| {r['scenario']} {r['method']} | {r['agree']}/{r['runs']} | "
                f"{r['worst_du_safe']:.1e} ({r['median_du_safe']:.1e}) | {r['diverged']} | "
                f"{_pct(r['same_success'], 0)} | {r['jax_mdp']:.4f} / {r['ref_mdp']:.4f} | "
                f"{r['max_d_min_distance']:.1e} m |"
            )
    return "\n".join(lines)


def bench_lines(info: dict) -> str:
    """Every child of ``bench/reproduce.py --compare`` (alternating), then the ratios of the
    fastest of each."""
    allruns = info["all"]
    n = len(allruns["rev"])
    out = [
        f"REV {info['rev']} ({info['rev_commit'][:10]}) against this tree "
        f"({info['this_commit'][:10]}{', dirty' if info['this_tree_dirty'] else ''}), "
        f"{info['runs_per_cell']} runs x {allruns['rev'][0]['cells']} cells per child, the "
        f"children alternating, {n} rounds. Run time excludes the first chunk's compilation.",
        "",
        "| round | code | sensing | run time (s) | compile (s) | load average at start |",
        "|---|---|---|---|---|---|",
    ]
    for i in range(n):
        for label, runs in allruns.items():
            r = runs[i]
            code, sensing = (info["rev"], "iid") if label == "rev" else ("this tree", label)
            out.append(
                f"| {i + 1} | {code} | {sensing} | {r['run_s']:.2f} | "
                f"{r['compile_s_estimate']:.0f} | {r['load_average_start'][0]:.1f} |"
            )
    out.append("")
    for s, r in info["ratios"].items():
        ratio, pct = r["run_s_ratio_to_rev"], r["cost_change_percent"]
        out.append(f"- fastest {s} / fastest {info['rev']}: x{ratio:.3f} ({pct:+.1f}% per run)")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out-dir", type=Path, default=Path("out"), help="where the runs wrote")
    p.add_argument("--copy", type=Path, default=None, help="copy result files here")
    args = p.parse_args(argv)
    o = args.out_dir
    found = []
    sums = {}
    for name, dirs in (("iid", ["iid"]), ("realistic", ["realistic", "realistic_lc"])):
        for d in dirs:  # the realistic study ran in two parts (README)
            f = o / f"reproduce10k_{d}" / "summary.csv"
            if f.is_file():
                frame = pd.read_csv(f)
                if not (f.parent / "runs.parquet").is_file():  # written once all cells are in
                    print(f"note: {f.parent} is not complete ({len(frame)} cells so far)")
                sums[name] = pd.concat([sums[name], frame]) if name in sums else frame
                found.append((f, f"reproduce10k_{d}_summary.csv"))
    if sums:
        print("### studies\n")
        print(study_table(sums.get("iid"), sums.get("realistic")), "\n")
    f = o / "sweep" / "latency_tau" / "results.parquet"
    if f.is_file():
        res = pd.read_parquet(f)
        print("### latency / tau\n")
        print(latency_table(res), "\n")
        csv = o / "sweep" / "latency_tau" / "results.csv"
        res.to_csv(csv, index=False)
        found.append((csv, "latency_tau_results.csv"))
        for png in (o / "sweep" / "latency_tau").glob("sr_mdp_vs_*.png"):
            found.append((png, f"latency_tau_{png.name}"))
    f = o / "figures" / "risk_calibration.csv"
    if f.is_file():
        print("### calibration: true CBC violation rate (runs inside D)\n")
        print(calibration_table(pd.read_csv(f)), "\n")
        found += [(f, f.name), (f.with_suffix(".png"), "risk_calibration.png")]
    cv = sorted((o / "crossval_realistic").glob("*/crossval.json"))
    cv = [c for c in cv if json.loads(c.read_text()).get("complete")]
    if cv:
        print("### crossval (realistic)\n")
        print(crossval_table(cv), "\n")
        for c in cv:
            found.append((c.with_name("crossval.csv"), f"crossval_realistic_{c.parent.name}.csv"))
    f = o / "bench" / "reproduce_compare.json"
    if f.is_file():
        print("### bench\n")
        print(bench_lines(json.loads(f.read_text())), "\n")
    if args.copy is not None:
        args.copy.mkdir(parents=True, exist_ok=True)
        for src, name in found:
            if src.is_file():
                shutil.copyfile(src, args.copy / name)
                print(f"copied {src} -> {args.copy / name}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
