"""``wbjax tune``: gradient-based tuning of the sensor weights, risk level and barrier gains.

The closed loop is differentiable end to end (reparameterised noise, implicit gradients through
the CVaR-CBF filter, a fixed-iteration MPC), so a smooth surrogate of its outcome can be
minimised by gradient descent over six unconstrained coordinates (:class:`Raw`):

* the sensor weights on the simplex, ``w = softmax(logits)`` (lidar, camera, v2x);
* the risk level ``eps = lo + (hi - lo) sigmoid(z)`` with ``(lo, hi) = EPS_RANGE``;
* the class-K gains ``alpha_i = softplus(z_i)`` (positive; the clearance D stays fixed).

**Objective** (minimised). Per run, over its control steps ``k = 0..T-1``, with the true centre
distance ``d_k``, the cross-track error ``e_k``, the speed ``v_k`` against the lane's
``v_ref``, and the applied input ``u_k = (a_k, delta_k)``::

    J = c_clear mean_k s(2.8 - d_k)^2 + c_margin mean_k s(D - d_k)^2
      + c_lateral mean_k e_k^2 + c_speed mean_k (v_k - v_ref)^2
      + c_accel mean_k a_k^2 + c_steer mean_k delta_k^2,

with the smooth hinge ``s(x) = tau softplus(x / tau)`` (tau = 0.1 m) and D the barrier's margin
(5.8 m). The distance terms penalise coming closer than the success clearance and the margin,
the tracking terms make swerving far and braking to a stop costly, the input terms reward
comfort. The batch objective is the mean of J over the runs.

**K obstacles** (a scenario file, ``TuneSpec.scenario_file``, in the K-obstacle form): the
distance terms are summed over the obstacles, ``sum_k mean_t s(R_v + R_o,k - d_tk)^2`` and
``sum_k mean_t s(D_k - d_tk)^2``, with obstacle k's contact distance and margin.

**Gradient.** Forward mode: one ``jax.jvp`` per coordinate, vmapped over the six basis
directions with the primal run shared (``jacfwd``'s layout). For 6 parameters and a 120-step
``lax.scan`` it is as fast as reverse mode here, stores no residuals, and compiles in about half
the time. Frozen groups (not in ``--tune``) keep their value (``optax.set_to_zero``); their
gradient is still computed and recorded.

**Keys.** Optimiser step s uses the training runs ``TRAIN_OFFSET + s R + r`` (r < R) of the seed:
fresh runs every step, shared by the value and the gradient (common random numbers within a
step). The held-out runs are ``0 .. H - 1`` of the same seed: disjoint from every training run,
and the same for the ``before``, ``after`` and ``paper`` evaluations (a paired comparison).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd
from jax.flatten_util import ravel_pytree

from wbjax import (
    config_types,
    methods,
    metrics,
    outputs,
    rollout,
    scenario_build,
    scenarios,
    sensors,
)
from wbjax import scenario_file as scenario_file_lib
from wbjax.figures.tune import plot_tuning
from wbjax.metrics import Z95
from wbjax.mpc import cross_track_error
from wbjax.precision import x64_scope
from wbjax.rollout import simulate
from wbjax.rt.sensors import DEFAULT_SENSING, SensingSpec
from wbjax.scenarios import CLEARANCE_SUCCESS

__all__ = [
    "EPS_RANGE",
    "TRAIN_OFFSET",
    "GROUPS",
    "TERMS",
    "Knobs",
    "Raw",
    "LossWeights",
    "to_raw",
    "from_raw",
    "apply_knobs",
    "run_terms",
    "run_figures",
    "objective_and_grad",
    "TuneSpec",
    "setup",
    "held_out",
    "tune",
    "run_and_report",
]

EPS_RANGE = (0.01, 0.5)
"""The interval eps is mapped into: at N = 100 samples, eps N >= 1 keeps a sample in the tail."""

TRAIN_OFFSET = 1_000_000
"""Training runs have keys ``fold_in(PRNGKey(seed), TRAIN_OFFSET + i)``; held-out ``0..H-1``."""

GROUPS = ("weights", "eps", "gains")
"""The parameter groups ``--tune`` may name."""

TERMS = ("clear", "margin", "lateral", "speed", "accel", "steer")
"""The objective's terms, in :func:`run_terms`' order."""

SMOOTH_M = 0.1
"""tau of the smooth hinge ``tau softplus(x / tau)``, metres."""

PAPER_EPS = 0.05
PAPER_GAINS = (1.0, 1.0)

Array = jax.Array


class Knobs(NamedTuple):
    """The tuned quantities in their own units.

    Attributes:
        weights: (3,) sensor weights (lidar, camera, v2x), positive, summing to 1.
        eps: CVaR risk level in ``EPS_RANGE``.
        gains: (2,) class-K gains (alpha1, alpha2), 1/s.
    """

    weights: Array
    eps: Array
    gains: Array


class Raw(NamedTuple):
    """Unconstrained coordinates of :class:`Knobs` (what the optimiser moves)."""

    logits: Array  # (3,)  weights = softmax(logits)
    eps: Array  # ()  eps = lo + (hi - lo) sigmoid(eps)
    gains: Array  # (2,)  gains = softplus(gains)


class LossWeights(NamedTuple):
    """Coefficients of the objective's terms (traced; see the module docstring).

    Units: ``clear``, ``margin`` per m^2 of hinge; ``lateral`` per m^2; ``speed`` per (m/s)^2;
    ``accel`` per (m/s^2)^2; ``steer`` per rad^2.
    """

    clear: float = 1000.0
    margin: float = 100.0
    lateral: float = 0.1
    speed: float = 0.5
    accel: float = 0.05
    steer: float = 1.0


DEFAULT_LOSS = LossWeights()


def to_raw(knobs: Knobs, dtype=None) -> Raw:
    """The inverse of :func:`from_raw` (logits centred: ``log w - mean(log w)``)."""

    lo, hi = EPS_RANGE
    logw = jnp.log(jnp.asarray(knobs.weights, dtype))
    p = (jnp.asarray(knobs.eps, dtype) - lo) / (hi - lo)
    g = jnp.asarray(knobs.gains, dtype)
    return Raw(
        logits=logw - jnp.mean(logw),
        eps=jnp.log(p) - jnp.log1p(-p),
        gains=g + jnp.log(-jnp.expm1(-g)),  # softplus^-1(g) = log(e^g - 1)
    )


def from_raw(raw: Raw) -> Knobs:
    """``weights = softmax(logits)``, ``eps = lo + (hi - lo) sigmoid(z)``, ``gains = softplus``."""

    lo, hi = EPS_RANGE
    return Knobs(
        weights=jax.nn.softmax(raw.logits),
        eps=lo + (hi - lo) * jax.nn.sigmoid(raw.eps),
        gains=jax.nn.softplus(raw.gains),
    )


def apply_knobs(scenario, method, knobs: Knobs):
    """``(scenario, method)`` with the knobs' gains, weights and eps (all traced leaves)."""
    barrier = scenario.barrier._replace(alpha1=knobs.gains[0], alpha2=knobs.gains[1])
    return scenario._replace(barrier=barrier), method._replace(weights=knobs.weights, eps=knobs.eps)


def run_terms(scenario, traj, timing, loss: LossWeights) -> Array:
    """The objective's terms (6,) of one recorded run (``rollout.Trajectory``); J is their sum."""

    def hinge(x):
        return SMOOTH_M * jax.nn.softplus(x / SMOOTH_M)

    d = traj.distance
    plan = jnp.arange(timing.n_steps) // timing.replan_every  # as the rollout indexes it
    ref = scenario.reference
    x, y, v = traj.state[:, 0], traj.state[:, 1], traj.state[:, 3]
    e = cross_track_error(x, y, ref.x[plan], ref.y[plan], ref.psi[plan])
    a, delta = traj.u_safe[:, 0], traj.u_safe[:, 1]
    if d.ndim == 2:  # K obstacles (T, K): each obstacle's mean over the steps, summed
        contact = CLEARANCE_SUCCESS if scenario.contact is None else scenario.contact
        clear = loss.clear * hinge(contact - d) ** 2
        margin = loss.margin * hinge(scenario.barrier.clearance - d) ** 2
        near = [jnp.sum(jnp.mean(t, axis=0)) for t in (clear, margin)]
        rest = (loss.lateral * e**2, loss.speed * (v - ref.v[plan]) ** 2, loss.accel * a**2,
                loss.steer * delta**2)  # fmt: skip
        return jnp.stack([*near, *(jnp.mean(t) for t in rest)])
    terms = (
        loss.clear * hinge(CLEARANCE_SUCCESS - d) ** 2,
        loss.margin * hinge(scenario.barrier.clearance - d) ** 2,
        loss.lateral * e**2,
        loss.speed * (v - ref.v[plan]) ** 2,
        loss.accel * a**2,
        loss.steer * delta**2,
    )
    return jnp.stack([jnp.mean(t) for t in terms])


def _figures(raw, scenario, method, keys, controller, loss, *, config):
    """Per-run terms (B, 6) and ``rollout.RunMetrics`` (B,) of the runs with ``keys``."""

    sc, me = apply_knobs(scenario, method, from_raw(raw))

    def one(key):
        metrics, traj = simulate(sc, me, key, config, controller)
        if isinstance(metrics, rollout.KRunMetrics):  # K obstacles: the run-level figures
            metrics = metrics.run
        return run_terms(sc, traj, config.timing, loss), metrics

    return jax.vmap(one)(keys)


@functools.cache
def run_figures(config) -> Callable:
    """Jitted ``(raw, scenario, method, keys (B,), controller, loss) -> (terms (B, 6), metrics)``.

    ``config``: the ``rollout.RolloutConfig`` (``record`` is forced on; cached per config).
    """

    return jax.jit(functools.partial(_figures, config=config._replace(record=True)))


@functools.cache
def objective_and_grad(config) -> Callable:
    """Jitted ``(raw, scenario, method, keys, controller, loss) -> (J, terms (6,), metrics, dJ)``.

    ``J`` is the batch mean of the per-run objective, ``terms`` its parts, ``dJ`` (a
    :class:`Raw`) its gradient in all six coordinates by forward mode (see the module docstring).
    """

    config = config._replace(record=True)

    def value_and_grad(raw, scenario, method, keys, controller, loss):
        theta, unravel = ravel_pytree(raw)

        def objective(th):
            terms, metrics = _figures(
                unravel(th), scenario, method, keys, controller, loss, config=config
            )
            terms = jnp.mean(terms, axis=0)
            return jnp.sum(terms), (terms, metrics)

        def directional(t):
            return jax.jvp(objective, (theta,), (t,))

        basis = jnp.eye(theta.size, dtype=theta.dtype)
        (J, (terms, metrics)), (dJ, _) = jax.vmap(directional, out_axes=((None, None), 0))(basis)
        return J, terms, metrics, unravel(dJ)

    return jax.jit(value_and_grad)


# ----------------------------------------------------------------------------- the study

OPTIMIZERS = ("adam", "sgd")
"""The optax optimisers ``--optimizer`` offers."""

TUNE_METHODS = ("WB-CVaR-CBF", "WB-CBF", "WB-CVaR-CBF-lc")
"""The methods ``wbjax tune`` tunes."""


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """What ``wbjax tune`` runs (validated at construction).

    Attributes:
        scenario: the paper's scenario 1, 2 or 3.
        method: ``WB-CVaR-CBF`` (weights, eps and gains act), ``WB-CVaR-CBF-lc`` (the same with
            latency compensation) or ``WB-CBF`` (eps does not act).
        init: starting sensor weights (lidar, camera, v2x), positive; normalised to sum 1.
        eps: starting risk level, inside ``EPS_RANGE``.
        gains: starting class-K gains (alpha1, alpha2), positive, 1/s.
        tune: the groups that move (a subset of :data:`GROUPS`); the others stay fixed.
        steps: optimiser steps.
        runs_per_step: training runs per step (fresh keys each step).
        held_out: held-out runs for the before/after/paper evaluations.
        learning_rate: the optimiser's step size in the raw coordinates.
        optimizer: ``adam`` or ``sgd`` (optax).
        seed: the key seed of training and held-out runs.
        n_steps: control steps per run (0.05 s each).
        detect_range: late detection: the sensors see the obstacle only within this range, m.
        dtype: ``float32`` or ``float64``.
        chunk_size: held-out runs per compiled call.
        sensing: the sensor processes (``wbjax.rt.sensors.SensingSpec``; default: i.i.d.).
        scenario_file: a scenario file (``wbjax.scenario_file``) to tune on instead of the
            paper's ``scenario`` (then unused): its road, K obstacles, sensing (the processes of
            ``sensing`` on top) and dt; its ``steps``, at most ``n_steps``; ``detect_range``
            replaces the file's when finite. None (the default): the paper's scenario.
        fast_mpc: the cheaper MPC settings (``rollout.FAST_MPC``) in the training and held-out
            runs (its early exit is a ``lax.while_loop``: the forward-mode gradient goes through
            it); default off (the default MPC, bit for bit as before).
    """

    scenario: int = 3
    method: str = "WB-CVaR-CBF"
    init: tuple[float, float, float] = (0.4, 0.4, 0.2)
    eps: float = PAPER_EPS
    gains: tuple[float, float] = PAPER_GAINS
    tune: tuple[str, ...] = ("weights",)
    steps: int = 30
    runs_per_step: int = 32
    held_out: int = 1000
    learning_rate: float = 0.1
    optimizer: str = "adam"
    seed: int = 0
    n_steps: int = 120
    detect_range: float = math.inf
    dtype: str = "float32"
    chunk_size: int = 500
    sensing: SensingSpec = DEFAULT_SENSING
    scenario_file: str | None = None
    fast_mpc: bool = False

    def __post_init__(self):
        try:
            init = config_types.sensor_weights(list(np.ravel(self.init)), normalize=True)
            if np.shape(self.init) != (3,):
                raise config_types.ConfigError("not 3 numbers")
        except config_types.ConfigError as e:
            raise ValueError(
                f"init must be 3 positive numbers (lidar, camera, v2x), got {self.init}: {e}"
            ) from None
        object.__setattr__(self, "init", init)
        lo, hi = EPS_RANGE
        if not lo < self.eps < hi:
            raise ValueError(f"eps must lie in ({lo}, {hi}), got {self.eps}")
        g = np.asarray(self.gains, float)
        if g.shape != (2,) or not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ValueError(f"gains must be 2 positive numbers (alpha1, alpha2), got {self.gains}")
        bad = [t for t in self.tune if t not in GROUPS]
        if bad or not self.tune or len(set(self.tune)) != len(self.tune):
            raise ValueError(f"tune must name some of {list(GROUPS)} once each, got {self.tune}")
        if self.scenario not in (1, 2, 3):
            raise ValueError(f"scenario must be 1, 2 or 3, got {self.scenario}")
        if self.method not in TUNE_METHODS:
            raise ValueError(f"method must be one of {list(TUNE_METHODS)}, got {self.method!r}")
        for name in ("steps", "runs_per_step", "held_out", "n_steps", "chunk_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.held_out > TRAIN_OFFSET:
            raise ValueError(f"held_out must be <= {TRAIN_OFFSET} (disjoint from training runs)")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {list(OPTIMIZERS)}, got {self.optimizer!r}")
        if not self.detect_range > 0:
            raise ValueError(f"detect_range must be > 0 m, got {self.detect_range}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be float32 or float64, got {self.dtype!r}")
        if not isinstance(self.sensing, SensingSpec):
            raise ValueError(f"sensing must be a SensingSpec, got {self.sensing!r}")
        if not isinstance(self.fast_mpc, bool):
            raise ValueError(f"fast_mpc must be True or False, got {self.fast_mpc!r}")
        if self.scenario_file is None:
            self.sensing.check_run(self.n_steps, 0.05)
            return
        file = scenario_file_lib.load(self.scenario_file)  # ScenarioFileError names file, key
        try:
            self.sensing.check_run(min(self.n_steps, file.steps), file.dt)
        except ValueError as e:
            raise scenario_file_lib.ScenarioFileError(f"{file.path}: steps: {e}") from None

    @property
    def initial(self) -> Knobs:
        return Knobs(np.asarray(self.init), self.eps, np.asarray(self.gains))


def _optimizer(spec: TuneSpec):
    """optax's ``spec.optimizer`` on the tuned groups, ``set_to_zero`` on the frozen ones."""

    base = {"adam": optax.adam, "sgd": optax.sgd}[spec.optimizer](spec.learning_rate)
    label = lambda group: "train" if group in spec.tune else "freeze"  # noqa: E731
    labels = Raw(logits=label("weights"), eps=label("eps"), gains=label("gains"))
    return optax.multi_transform({"train": base, "freeze": optax.set_to_zero()}, labels)


def setup(spec: TuneSpec):
    """``(scenario, method, config)`` of the spec, in its dtype (and the cheaper MPC,
    ``rollout.FAST_MPC``, with ``spec.fast_mpc``). The loop compiles only the tuned method's
    filter (``RolloutConfig.filters``): the same bits as the full loop, the forward and the
    gradient pass compiled in about half the time."""

    dtype = jnp.float64 if spec.dtype == "float64" else jnp.float32
    if spec.scenario_file is not None:
        scenario, method, config = _setup_file(spec, dtype)
    else:
        scenario, method, config = _setup_paper(spec, dtype)
    config = config._replace(filters=rollout.filters_of((spec.method,)))
    return scenario, method, rollout.with_fast_mpc(config, spec.fast_mpc)


def _setup_paper(spec: TuneSpec, dtype):
    """:func:`setup` of the paper's ``spec.scenario``."""
    config = rollout.RolloutConfig(timing=scenarios.Timing(n_steps=spec.n_steps))
    suite = None
    if not spec.sensing.is_default:
        suite = sensors.with_sensing(sensors.preset(spec.scenario, dtype), spec.sensing)
    scenario = scenarios.paper_scenario(
        spec.scenario, timing=config.timing, detect_range=spec.detect_range, dtype=dtype,
        suite=suite,
    )  # fmt: skip
    return scenario, rollout.method(spec.method, dtype=dtype), config


def _setup_file(spec: TuneSpec, dtype):
    """:func:`setup` of ``spec.scenario_file``: ``scenario_build.to_scenario`` of the file cut
    to ``min(steps, n_steps)`` steps, the sensing processes and ``detect_range`` on top."""
    file = scenario_file_lib.load(spec.scenario_file)
    file = dataclasses.replace(file, steps=min(file.steps, spec.n_steps))
    scenario, timing = scenario_build.to_scenario(file, dtype=dtype)
    if not spec.sensing.is_default:
        scenario = scenario._replace(suite=sensors.with_sensing(scenario.suite, spec.sensing))
    if math.isfinite(spec.detect_range):
        scenario = scenario._replace(detect_range=jnp.asarray(spec.detect_range, dtype))
    config = rollout.RolloutConfig(timing=timing)
    return scenario, rollout.method(spec.method, dtype=dtype), config


def knobs_record(knobs: Knobs) -> dict:
    """Plain-JSON form of :class:`Knobs`."""
    w, g = np.asarray(knobs.weights, float), np.asarray(knobs.gains, float)
    return {
        "weights": dict(zip(("lidar", "camera", "v2x"), map(float, w), strict=True)),
        "eps": float(knobs.eps),
        "gains": {"alpha1": float(g[0]), "alpha2": float(g[1])},
    }


def _mean_ci(x: np.ndarray, z: float) -> tuple[float, float, float]:
    """Mean and its normal-approximation interval ``mean -/+ z sd / sqrt(n)`` (nan if n < 2)."""
    x = np.asarray(x, float)
    m = float(x.mean()) if x.size else math.nan
    if x.size < 2:
        return m, math.nan, math.nan
    half = z * float(x.std(ddof=1)) / math.sqrt(x.size)
    return m, m - half, m + half


def held_out(
    raw: Raw, scenario, method, config, spec: TuneSpec, loss: LossWeights, controller=None
) -> tuple[dict, dict]:
    """Runs ``0 .. spec.held_out - 1`` with the knobs of ``raw``: (summary, per-run arrays).

    The summary holds ``success_rate, sr_ci_low, sr_ci_high`` (95% Wilson), ``mdp_m`` with its
    95% interval (normal approximation over the successful runs), the objective's mean with its
    95% interval and its terms, and ``metrics.summarize``'s other figures.
    """

    controller = rollout.DEFAULT_CONTROLLER_PARAMS if controller is None else controller
    fn = run_figures(config)
    chunk = min(spec.chunk_size, spec.held_out)
    terms, runs = [], []
    for start in range(0, spec.held_out, chunk):
        count = min(chunk, spec.held_out - start)
        keys = rollout.run_keys(spec.seed, chunk, start)  # full chunk: one compiled shape
        t, m = jax.device_get(fn(raw, scenario, method, keys, controller, loss))
        terms.append(np.asarray(t)[:count])
        runs.append(pd.DataFrame({f: np.asarray(v)[:count] for f, v in m._asdict().items()}))
    terms = np.concatenate(terms)
    frame = pd.concat(runs, ignore_index=True).assign(set="held_out")
    row = metrics.summarize(frame, by=("set",)).iloc[0].to_dict()
    objective = terms.sum(axis=1)
    ok = frame["success"].to_numpy(bool)
    _, mdp_lo, mdp_hi = _mean_ci(frame["min_distance"].to_numpy()[ok], metrics.Z95)
    mdp = float(row["mdp_m"])  # metrics.summarize's MDP (the mean over successful runs)
    j, j_lo, j_hi = _mean_ci(objective, metrics.Z95)
    keep = ("success_rate", "sr_ci_low", "sr_ci_high", "mdp_std_m", "min_distance_all_m")
    keep += ("infeasible_steps", "infeasible_runs", "filter_active_steps", "max_decel_mps2")
    keep += ("max_lateral_m", "progress_m")
    summary = {"runs": int(spec.held_out), **{k: float(row[k]) for k in keep}}
    summary.update(mdp_m=mdp, mdp_ci_low=mdp_lo, mdp_ci_high=mdp_hi)
    summary.update(objective=j, objective_ci_low=j_lo, objective_ci_high=j_hi)
    summary["terms"] = dict(zip(TERMS, map(float, terms.mean(axis=0)), strict=True))
    summary["min_distance_min_m"] = float(frame["min_distance"].min())
    per_run = {"objective": objective, "min_distance": frame["min_distance"].to_numpy()}
    return summary, per_run


def _paired(after: dict, before: dict) -> dict:
    """After minus before on the same held-out runs: mean differences with 95% intervals."""

    out = {}
    for name in ("objective", "min_distance"):
        m, lo, hi = _mean_ci(after[name] - before[name], Z95)
        out[name] = {"mean": m, "ci_low": lo, "ci_high": hi}
    return out


def _knobs_line(k: Knobs) -> str:
    w, g = np.asarray(k.weights, float), np.asarray(k.gains, float)
    return (
        f"w ({w[0]:.3f}, {w[1]:.3f}, {w[2]:.3f}) eps {float(k.eps):.4f} "
        f"gains ({g[0]:.3f}, {g[1]:.3f})"
    )


def _held_line(name: str, s: dict) -> str:
    return (
        f"held-out {name}: SR {100 * s['success_rate']:.2f}% "
        f"({100 * s['sr_ci_low']:.2f}-{100 * s['sr_ci_high']:.2f}%), "
        f"MDP {s['mdp_m']:.3f} m ({s['mdp_ci_low']:.3f}-{s['mdp_ci_high']:.3f}), "
        f"objective {s['objective']:.4f} ({s['objective_ci_low']:.4f}-{s['objective_ci_high']:.4f})"
    )


def _write_json(path: Path, record: dict) -> None:
    outputs.atomic_write_json(path, record)  # a crash never leaves a half-written tune.json


CHECKPOINT = "tune_state.npz"
"""The resume state of an unfinished tuning in its ``out``: the record so far, the raw knobs, the
optimiser state and the held-out per-run figures (deleted when the tuning completes)."""


def _spec_record(spec: TuneSpec) -> dict:
    """The JSON form of ``spec`` in ``tune.json`` (tuples as lists: what reading it gives)."""
    record = {
        **dataclasses.asdict(spec),
        "detect_range": str(spec.detect_range),
        "sensing": spec.sensing.to_json(),
    }
    if spec.scenario_file is None:  # the record of a paper tuning, as before scenario files
        del record["scenario_file"]
    if not spec.fast_mpc:  # the record as before the option (old tunings resume)
        del record["fast_mpc"]
    return json.loads(json.dumps(record))


def check_out(
    spec: TuneSpec, out: str | Path, *, resume: bool = False, force: bool = False
) -> dict | None:
    """Whether :func:`tune` may write into ``out``: empty or missing, this tuning with
    ``resume``, or anything with ``force``; returns the manifest to resume, or None.

    Raises:
        ConfigError: ``out`` holds another tuning (or this one, without ``resume``/``force``).
    """
    return outputs.claim(out, "tune.json", _spec_record(spec), resume=resume, force=force,
                         what="tuning", config_key="spec")  # fmt: skip


def tune(
    spec: TuneSpec,
    out: Path,
    *,
    loss: LossWeights = DEFAULT_LOSS,
    log: Callable[[str], None] = print,
    argv: Sequence[str] | None = None,
    resume: bool = False,
    force: bool = False,
) -> dict:
    """Tunes the spec's groups by ``spec.steps`` optimiser steps; writes ``out/tune.json``
    (first, then rewritten atomically after every step and evaluation, ``complete`` at the end)
    and ``out/tune.png``; returns the record.

    ``out`` must be empty or missing, or hold this tuning with ``resume`` (it continues from
    the last finished step or evaluation, :data:`CHECKPOINT`: the same record bit for bit as an
    uninterrupted tuning, timings aside), or anything with ``force`` (its old contents are
    swapped out in one step when the tuning starts).

    Order: held-out evaluation of the initial knobs and of the paper's (0.4, 0.4, 0.2, eps 0.05,
    gains 1), the training steps, the held-out evaluation of the final knobs.

    Raises:
        ConfigError: ``out`` holds another tuning, or this one without ``resume`` or ``force``.
    """
    old = check_out(spec, out, resume=resume, force=force)
    with x64_scope(True if spec.dtype == "float64" else None):
        return _tune(spec, Path(out), loss=loss, log=log, argv=argv, force=force, old=old)


def _save_checkpoint(out: Path, record: dict, raw: Raw, state, per_run: dict) -> None:
    arrays = {"record": np.array(json.dumps(record))}
    for name, tree in (("raw", raw), ("state", state)):
        for i, leaf in enumerate(jax.tree_util.tree_leaves(tree)):
            arrays[f"{name}{i}"] = np.asarray(leaf)
    for name, figures in per_run.items():
        for key, values in figures.items():
            arrays[f"per_run/{name}/{key}"] = np.asarray(values)

    def write(tmp: Path) -> None:
        with tmp.open("wb") as f:
            np.savez(f, **arrays)

    outputs.atomic_write(out / CHECKPOINT, write)


def _load_checkpoint(out: Path, raw: Raw, state):
    """(record, raw, state, per_run) of :data:`CHECKPOINT`, the pytrees in the shapes given."""
    with np.load(out / CHECKPOINT) as data:
        files = {k: data[k] for k in data.files}
    record = json.loads(str(files["record"]))

    def tree(name, like):
        leaves, treedef = jax.tree_util.tree_flatten(like)
        loaded = [jnp.asarray(files[f"{name}{i}"], dtype=jnp.asarray(leaf).dtype)
                  for i, leaf in enumerate(leaves)]  # fmt: skip
        return jax.tree_util.tree_unflatten(treedef, loaded)

    per_run: dict = {}
    for key, values in files.items():
        if key.startswith("per_run/"):
            _, name, field = key.split("/")
            per_run.setdefault(name, {})[field] = values
    return record, tree("raw", raw), tree("state", state), per_run


def _tune(spec, out, *, loss, log, argv, force, old) -> dict:
    path = out / "tune.json"
    scenario, method, config = setup(spec)
    dtype = scenario.obstacle.dtype
    controller = rollout.DEFAULT_CONTROLLER_PARAMS
    raw = to_raw(spec.initial, dtype)
    paper = to_raw(
        Knobs(np.asarray(methods.PAPER_WEIGHTS), PAPER_EPS, np.asarray(PAPER_GAINS)), dtype
    )
    step_fn = objective_and_grad(config)
    opt = _optimizer(spec)
    state = opt.init(raw)
    t_start = time.perf_counter()
    per_run: dict = {}
    if old is not None and old.get("complete"):
        log(f"resume: {out} holds this tuning, complete")
        if not (out / "tune.png").exists():
            plot_tuning(old, out / "tune.png")
        return old
    if old is not None and (out / CHECKPOINT).exists():
        record, raw, state, per_run = _load_checkpoint(out, raw, state)
        t_start -= record.get("seconds", 0.0)
        log(f"resume: {len(record['history'])} of {spec.steps} steps already done in {out}")
    else:
        record = {
            "command": list(argv) if argv is not None else None,
            "spec": _spec_record(spec),
            "loss_weights": loss._asdict(),
            "initial": knobs_record(from_raw(raw)),
            "final": None,
            "objective": [],
            "history": [],
            "held_out": {"runs": spec.held_out, "run_indices": [0, spec.held_out]},
            "training_runs": f"{TRAIN_OFFSET} + step * {spec.runs_per_step} + r",
            "complete": False,
            "versions": {"jax": jax.__version__, "optax": optax.__version__},
            "seconds": 0.0,
        }
        outputs.start(out, "tune.json", record, force=force)

    def save():
        record["seconds"] = time.perf_counter() - t_start
        _save_checkpoint(out, record, raw, state, per_run)  # first: the resume state
        _write_json(path, record)
        outputs.kill_point("tune-save")

    for name, r in (("before", raw), ("paper", paper)):
        if name in per_run:
            continue
        t0 = time.perf_counter()
        log(f"held-out {name}: {spec.held_out} runs ({_knobs_line(from_raw(r))}) ...")
        record["held_out"][name], per_run[name] = held_out(
            r, scenario, method, config, spec, loss, controller
        )
        record["held_out"][name]["seconds"] = time.perf_counter() - t0
        log(_held_line(name, record["held_out"][name]))
        save()
    eval_seconds = record["held_out"]["paper"]["seconds"]  # compiled by then

    R = spec.runs_per_step
    for s in range(len(record["history"]), spec.steps):
        t0 = time.perf_counter()
        keys = rollout.run_keys(spec.seed, R, TRAIN_OFFSET + s * R)
        J, terms, m, grad = jax.device_get(step_fn(raw, scenario, method, keys, controller, loss))
        knobs = from_raw(raw)
        updates, state = opt.update(grad, state, raw)
        raw = optax.apply_updates(raw, updates)
        dt_step = time.perf_counter() - t0
        record["objective"].append(float(J))
        record["history"].append(
            {
                "step": s,
                "objective": float(J),
                "terms": dict(zip(TERMS, map(float, np.asarray(terms)), strict=True)),
                "knobs": knobs_record(knobs),
                "grad": {k: np.asarray(v, float).tolist() for k, v in grad._asdict().items()},
                "train_sr": float(np.mean(m.success)),
                "train_min_distance_m": float(np.min(m.min_distance)),
                "seconds": dt_step,
            }
        )
        record["final"] = knobs_record(from_raw(raw))
        save()
        done = s + 1
        # the first step includes compiling the gradient: project from the later ones
        later = [h["seconds"] for h in record["history"][1:]]
        left = np.mean(later) * (spec.steps - done) + eval_seconds if later else None
        log(
            f"step {done:>3}/{spec.steps}  objective {float(J):.5f}  {_knobs_line(knobs)}  "
            f"{dt_step:.1f} s  "
            + (f"~{_duration(left)} left" if later else "(compiled the gradient; time left next)")
        )

    final = from_raw(raw)
    record["final"] = knobs_record(final)
    t0 = time.perf_counter()
    log(f"held-out after: {spec.held_out} runs ({_knobs_line(final)}) ...")
    record["held_out"]["after"], per_run["after"] = held_out(
        raw, scenario, method, config, spec, loss, controller
    )
    record["held_out"]["after"]["seconds"] = time.perf_counter() - t0
    log(_held_line("after", record["held_out"]["after"]))
    record["held_out"]["after_minus_before"] = _paired(per_run["after"], per_run["before"])
    record["held_out"]["after_minus_paper"] = _paired(per_run["after"], per_run["paper"])
    plot_tuning(record, out / "tune.png")
    record["complete"] = True
    record["seconds"] = time.perf_counter() - t_start
    _write_json(path, record)
    (out / CHECKPOINT).unlink(missing_ok=True)
    return record


def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


# ----------------------------------------------------------------------------- the command


def run_and_report(
    spec: TuneSpec,
    out: str | Path,
    *,
    argv: Sequence[str] | None = None,
    resume: bool = False,
    force: bool = False,
) -> dict:
    """``wbjax tune``: :func:`tune` with its progress printed, then where it wrote."""
    out = Path(out)
    what = f"scenario {spec.scenario}"
    if spec.scenario_file is not None:
        file = scenario_file_lib.load(spec.scenario_file)
        steps = min(file.steps, spec.n_steps)
        what = f"scenario file {file.path} ({file.name}, K = {file.n_obstacles}, {steps} steps)"
    print(
        f"tune: {what}, {spec.method}, tuning {','.join(spec.tune)}; "
        f"{spec.steps} steps x {spec.runs_per_step} runs, {spec.held_out} held-out runs, "
        f"{spec.optimizer} lr {spec.learning_rate:g}, {spec.dtype}; compiling the closed loop "
        "and its gradient first (a few minutes on 2 cores)",
        flush=True,
    )
    record = tune(
        spec, out, log=lambda line: print(line, flush=True), argv=argv, resume=resume, force=force
    )
    print(f"wrote {out / 'tune.json'}")
    print(f"wrote {out / 'tune.png'}")
    return record
