"""Where the closed loop's compilation goes: Python tracing, lowering to StableHLO, XLA.

The batch simulator of the paper's study (``rollout.batch_simulator()``, float32, the default
``RolloutConfig``, a batch of ``--batch`` runs) is staged by hand, each stage timed:

* ``trace``: ``jit(...).trace(...)`` (Python runs the loop's code once, building the jaxpr);
* ``lower``: ``.lower()`` (jaxpr -> StableHLO);
* ``compile``: ``.compile()`` (XLA).

**Per stage of the control step.** While the loop is traced, each stage function that
``wbjax.rollout`` calls (sensors, fusion, tracker, MPC, the four filters, the plant, ...) is
wrapped: the wrapper times its Python call (the stage's share of the trace, nested calls
included) and records the abstract shapes of its traced arguments. Each stage is then traced,
lowered and compiled **alone**, vmapped over the batch on those shapes (every traced argument
batched: an upper bound on what the loop batches), which tells where the XLA time goes.
Stage compile times do not add up to the loop's: XLA optimises the loop as one program.

    python bench/compile_time.py                    # -> bench/results/compile_time.json
    python bench/compile_time.py --batch 100 --no-stages
    python bench/compile_time.py --no-stages --filters none,point,cvar   # the paper study's loop

``--trace-only`` stops after lowering (no XLA): with ``PYTHONPATH`` pointing at another
checkout (a ``git worktree`` of an older commit; run from outside this tree), the trace of two
versions of the code side by side, as in the README::

    cd /tmp && PYTHONPATH=OLD_TREE python NEW_TREE/bench/compile_time.py --trace-only --out old.json

Run in a fresh process (nothing compiled before); the load average is recorded.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from _results import write

from wbjax import fusion as fusion_lib
from wbjax import rollout, scenarios
from wbjax import tracker as tracker_lib

HERE = Path(__file__).resolve().parent

STAGES = {
    # name in wbjax.rollout's namespace (or module.attr) -> label
    "step_noise": "step_noise (the step's normals)",
    "sense": "sense (sensor processes)",
    "fusion_lib.fuse": "fusion (W2 barycenter + the method's rule)",
    "tracker_lib.predict": "tracker predict",
    "tracker_lib.prior": "tracker prior",
    "tracker_lib.compensate": "tracker compensate (latency)",
    "tracker_lib.update": "tracker update",
    "solve_mpc": "MPC (solve_mpc, 4 iLQR iterations)",
    "shift_policy": "MPC warm start (shift_policy)",
    "reference_window": "MPC reference window",
    "barrier_row": "barrier row (point filter, true CBC)",
    "barrier_rows": "barrier rows (cvar filter, I*J samples)",
    "solve": "CVaR-CBF QP (cvar_qp.solve)",
    "solve_halfspace": "one-row CBF-QP (solve_halfspace)",
    "barrier_moments": "Gaussian moments (gauss filter)",
    "solve_gaussian_cvar": "Gaussian-CVaR QP (gauss filter)",
    "bicycle_step": "plant (bicycle_step, RK4)",
}


def _owner(name: str):
    if name.startswith("fusion_lib."):
        return fusion_lib, name.split(".", 1)[1]
    if name.startswith("tracker_lib."):
        return tracker_lib, name.split(".", 1)[1]
    return rollout, name


@contextlib.contextmanager
def _instrumented(records: dict):
    """Wraps every STAGES function: cumulative trace seconds, calls and the first call's args."""
    saved = []
    for name in STAGES:
        owner, attr = _owner(name)
        f = getattr(owner, attr)
        saved.append((owner, attr, f))
        rec = records.setdefault(name, {"trace_s": 0.0, "calls": 0, "example": None})

        @functools.wraps(f)
        def wrapper(*args, _f=f, _rec=rec, **kwargs):
            t0 = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                _rec["trace_s"] += time.perf_counter() - t0
                _rec["calls"] += 1
                if _rec["example"] is None:
                    _rec["example"] = (_f, args, kwargs)

        setattr(owner, attr, wrapper)
    try:
        yield
    finally:
        for owner, attr, f in saved:
            setattr(owner, attr, f)


def _stage_alone(f, args, kwargs, batch: int) -> dict:
    """Traces, lowers and compiles ``f`` alone, vmapped over ``batch`` (traced args batched)."""
    leaves, tree = jax.tree_util.tree_flatten((args, kwargs))
    dynamic = [i for i, x in enumerate(leaves) if isinstance(x, jax.core.Tracer)]
    consts = list(leaves)

    def alone(*dyn):
        full = list(consts)
        for i, x in zip(dynamic, dyn, strict=True):
            full[i] = x
        a, kw = jax.tree_util.tree_unflatten(tree, full)
        return f(*a, **kw)

    shapes = [
        jax.ShapeDtypeStruct((batch, *leaves[i].aval.shape), leaves[i].aval.dtype) for i in dynamic
    ]
    for i in dynamic:  # no tracer of the loop's trace may leak into the new one
        consts[i] = None
    fn = jax.jit(jax.vmap(alone))
    t0 = time.perf_counter()
    traced = fn.trace(*shapes)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    return {
        "trace_s": t1 - t0,
        "lower_s": t2 - t1,
        "compile_s": t3 - t2,
        "jaxpr_eqns": _count_eqns(traced.jaxpr.jaxpr),
        "hlo_chars": len(lowered.as_text()),
    }


def _count_eqns(jaxpr) -> int:
    """Equations of a jaxpr, the sub-jaxprs of its control flow included."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    n += _count_eqns(getattr(inner, "jaxpr", inner))
    return n


def measure(batch: int, stages: bool, trace_only: bool = False, filters=None) -> dict:
    scenario = scenarios.paper_scenario(2)
    method = rollout.method("WB-CVaR-CBF")
    keys = rollout.run_keys(0, batch)
    controller = rollout.DEFAULT_CONTROLLER_PARAMS
    jax.block_until_ready(keys)
    fn = rollout.batch_simulator(rollout.DEFAULT_ROLLOUT._replace(filters=filters))
    records: dict = {}
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    with _instrumented(records) if stages else contextlib.nullcontext():
        traced = fn.trace(scenario, method, keys, controller)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    if trace_only:
        t3 = t4 = t2
    else:
        compiled = lowered.compile()
        t3 = time.perf_counter()
        jax.block_until_ready(compiled(scenario, method, keys, controller))
        t4 = time.perf_counter()
    result = {
        "batch": batch,
        "loop": {
            "trace_s": t1 - t0,
            "lower_s": t2 - t1,
            "compile_s": t3 - t2,
            "first_call_s": t4 - t3,
            "jaxpr_eqns": _count_eqns(traced.jaxpr.jaxpr),
            "hlo_chars": len(lowered.as_text()),
        },
        "load_average_start": load0,
    }
    if stages:
        rows = {}
        for name, rec in records.items():
            row = {"label": STAGES[name], "calls_while_tracing": rec["calls"]}
            row["share_of_loop_trace_s"] = rec["trace_s"]
            if rec["example"] is not None:
                row["alone"] = _stage_alone(*rec["example"], batch=batch)
            rows[name] = row
        result["stages"] = rows
    result["load_average_end"] = os.getloadavg()
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=100, help="runs per batch; default: 100")
    ap.add_argument("--no-stages", action="store_true", help="the whole loop only")
    ap.add_argument("--trace-only", action="store_true", help="trace and lower, no XLA, no stages")
    ap.add_argument(
        "--filters", default=None, metavar="NAME,...",
        help="RolloutConfig.filters, the filters compiled (e.g. none,point,cvar: the paper "
        "study's); default: all",
    )  # fmt: skip
    ap.add_argument("--out", type=Path, default=HERE / "results" / "compile_time.json")
    args = ap.parse_args()
    filters = None if args.filters is None else tuple(args.filters.split(","))
    if filters is not None:
        try:
            rollout.check_filters(filters)
        except ValueError as e:
            ap.error(f"--filters: {e}")
    result = measure(args.batch, not (args.no_stages or args.trace_only), args.trace_only, filters)
    result["filters"] = filters
    result["wbjax_imported_from"] = str(Path(rollout.__file__).resolve().parent)
    result.update(
        machine=platform.machine(),
        cpu_count=os.cpu_count(),
        jax=jax.__version__,
        devices=[str(d) for d in jax.local_devices()],
        dtype=str(jnp.zeros(()).dtype),
    )
    loop = result["loop"]
    print(
        f"closed loop, batch {args.batch}: trace {loop['trace_s']:.2f} s, lower "
        f"{loop['lower_s']:.2f} s, XLA compile {loop['compile_s']:.2f} s; "
        f"{loop['jaxpr_eqns']} jaxpr equations; load {result['load_average_start'][0]:.1f}"
    )
    for row in result.get("stages", {}).values():
        a = row.get("alone", {})
        print(
            f"  {row['label']:<45} calls {row['calls_while_tracing']:>2}  trace in loop "
            f"{row['share_of_loop_trace_s']:6.3f} s | alone: trace {a.get('trace_s', 0):6.3f} "
            f"lower {a.get('lower_s', 0):6.3f} compile {a.get('compile_s', 0):6.3f} s, "
            f"{a.get('jaxpr_eqns', 0)} eqns"
        )
    write(args.out, result)


if __name__ == "__main__":
    main()
