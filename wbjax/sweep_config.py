"""A sweep's configuration: the TOML format of ``wbjax sweep``, its validation and its cells
(no JAX: the command line checks a sweep file before anything heavy is imported).

A sweep is a TOML file (documented with examples in ``sweeps/README.md``)::

    [sweep]
    scenarios = [2, 3]                   # the paper's scenarios (sensor presets)
    methods = ["WB-CVaR-CBF", "WB-Gauss-CBF"]
    runs = 1000                          # runs per cell
    seed = 0                             # optional (0); run r's key is fold_in(PRNGKey(seed), r)
    # optional: chunk_size = 2048 (runs per compiled call), n_steps = 120 (control steps per run),
    # fast_mpc = true (the cheaper MPC, rollout.FAST_MPC; default false: the default MPC)

    [grid]                               # any of GRID_KEYS; the grid is the Cartesian product
    eps = [0.01, 0.05, 0.1]
    weights = [[0.4, 0.4, 0.2], [0.6, 0.3, 0.1]]

**Scenario files** (``[sweep] scenario_files = ["two.toml", ...]``, paths relative to the sweep
file; ``scenarios`` may then be left out): each file's scenario (``wbjax.scenario_file``: its
road, K obstacles, run length) is a scenario of the sweep after the paper's, labelled by its
``name`` (the paper's by ``"1"``, ``"2"``, ``"3"`` then, so that the ``scenario`` column has one
type; ``scenario_file`` the file's path). A grid axis it leaves out keeps the file's value (its
sensor noise, V2X dropout, detection range, barrier gains); ``vru_speed`` is the paper
scenarios' and is refused with files.

The cells are ``scenarios x methods x grid`` (in that nesting order, grid axes in
:data:`GRID_KEYS` order). A parameter the grid leaves out keeps its default (:data:`DEFAULTS`, or
the scenario preset's value for the sensor noise). Values are checked with
``wbjax.config_types`` (the flags' rules), and must be float32 numbers (the closed loop's dtype).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tomllib
from pathlib import Path
from typing import Any

from wbjax import config_types, outputs, scenario_file
from wbjax.config_types import ConfigError, read_text
from wbjax.methods import METHODS

__all__ = [
    "GRID_KEYS",
    "DEFAULTS",
    "PARAM_COLUMNS",
    "SENSING_COLUMNS",
    "SweepSpec",
    "parse_config",
    "load_config",
    "cells",
    "scenario_columns",
    "varied_axes",
    "check_out",
]

GRID_KEYS = (
    "eps",
    "weights",
    "sigma_gps",
    "sigma_lidar",
    "sigma_camera",
    "sigma_v2x",
    "mu_v2x",
    "samples",
    "vru_speed",
    "detect_range",
    "cbf_gains",
    "v2x_dropout",
    "gps_tau",
    "rate_lidar",
    "rate_camera",
    "rate_v2x",
    "latency_lidar",
    "latency_camera",
    "latency_v2x",
    "relative_frame",
)
"""The ``[grid]`` keys, in the order the cells nest. The sensor-process axes (issue 14,
``wbjax.rt.sensors``): ``gps_tau`` (s, >= 0; TOML's ``inf`` for a constant error),
``rate_*`` (Hz, > 0; ``inf``, one reading per control step, is the default),
``latency_*`` (s, >= 0, shorter than the run), ``relative_frame`` (true/false)."""

DEFAULTS: dict[str, Any] = {
    "eps": 0.05,
    "weights": (0.4, 0.4, 0.2),
    "samples": (10, 10),
    "vru_speed": 4.5,
    "detect_range": math.inf,
    "cbf_gains": (1.0, 1.0),
    "v2x_dropout": 0.0,
    "gps_tau": 0.0,
    "rate_lidar": math.inf,
    "rate_camera": math.inf,
    "rate_v2x": math.inf,
    "latency_lidar": 0.0,
    "latency_camera": 0.0,
    "latency_v2x": 0.0,
    "relative_frame": False,
}
"""Values of the axes a grid leaves out; the sensor axes default to the scenario's preset."""

_SWEEP_KEYS = {
    "scenarios", "methods", "runs", "seed", "chunk_size", "n_steps", "scenario_files", "fast_mpc"
}  # fmt: skip

PARAM_COLUMNS = (
    "cell",
    "scenario",
    "method",
    "eps",
    "w_lidar",
    "w_camera",
    "w_v2x",
    "sigma_gps",
    "sigma_lidar",
    "sigma_camera",
    "sigma_v2x",
    "mu_v2x",
    "samples_i",
    "samples_j",
    "vru_speed",
    "detect_range",
    "alpha1",
    "alpha2",
    "v2x_dropout",
    "gps_tau",
    "rate_lidar",
    "rate_camera",
    "rate_v2x",
    "latency_lidar",
    "latency_camera",
    "latency_v2x",
    "relative_frame",
)
"""The parameter columns of ``results.parquet`` (every cell's full parameter set)."""

CONTROL_DT = 0.05
"""The control period of a sweep's runs (``wbjax.scenarios.Timing().dt``, equal in the tests;
written here so that checking a sweep file imports no JAX), s."""

SENSING_COLUMNS = PARAM_COLUMNS[-8:]
"""The sensor-process columns (the grid keys of the same names)."""

# the presets' sensor values (mirrors wbjax.sensors' presets; checked against them in the tests)
_PRESET_SENSORS = {
    1: dict(sigma_gps=0.1, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=0.0),
    2: dict(sigma_gps=0.5, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=0.0),
    3: dict(sigma_gps=0.5, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=-1.0),
}


# ----------------------------------------------------------------------------- validation


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _number(key: str, x, *, lo=None, hi=None, lo_open=True, hi_open=True, finite=True) -> float:
    """A grid value: ``config_types.number`` within the bounds, and a float32 number."""
    if not _is_number(x):  # (TOML: a string "0.1" is not a number here)
        raise ConfigError(f"[grid] {key}: expected a number, got {x!r}")
    try:
        v = config_types.number(x, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                                allow_inf=not finite)  # fmt: skip
        return config_types.float32(v)
    except ConfigError as e:
        raise ConfigError(f"[grid] {key}: {e}") from None


def _value(key: str, x):
    """One validated grid value (a float, or a tuple for the list-valued axes)."""
    if key == "eps":
        return _number(key, x, lo=0.0, hi=1.0)
    if key in ("sigma_gps", "sigma_lidar", "sigma_camera", "sigma_v2x", "vru_speed"):
        return _number(key, x, lo=0.0)
    if key == "mu_v2x":
        return _number(key, x)
    if key == "detect_range":
        return _number(key, x, lo=0.0, finite=False)
    if key == "v2x_dropout":
        return _number(key, x, lo=0.0, hi=1.0, lo_open=False)
    if key == "gps_tau":
        return _number(key, x, lo=0.0, lo_open=False, finite=False)
    if key.startswith("rate_"):
        return _number(key, x, lo=0.0, finite=False)
    if key.startswith("latency_"):
        return _number(key, x, lo=0.0, lo_open=False)
    if key == "relative_frame":
        if not isinstance(x, bool):
            raise ConfigError(f"[grid] relative_frame: expected true or false, got {x!r}")
        return x
    if key == "weights":
        if not isinstance(x, list):
            raise ConfigError(f"[grid] weights: each entry must be a list [lidar, camera, v2x], "
                              f"got {x!r}")  # fmt: skip
        try:
            return config_types.sensor_weights(x)
        except ConfigError as e:
            raise ConfigError(f"[grid] weights: {e}") from None
    if key == "samples":
        ok = isinstance(x, list) and len(x) == 2
        if not ok or not all(isinstance(n, int) and not isinstance(n, bool) for n in x):
            raise ConfigError(f"[grid] samples: each entry must be 2 integers [I, J], got {x!r}")
        if min(x) < 1:
            raise ConfigError(f"[grid] samples: {x!r} must be >= 1")
        return (int(x[0]), int(x[1]))
    if key == "cbf_gains":
        if not isinstance(x, list) or len(x) != 2 or not all(_is_number(a) for a in x):
            raise ConfigError(
                f"[grid] cbf_gains: each entry must be 2 numbers [alpha1, alpha2] (1/s), got {x!r}"
            )
        return (_number("cbf_gains", x[0], lo=0.0), _number("cbf_gains", x[1], lo=0.0))
    raise AssertionError(key)


def _int(table: str, key: str, x, lo: int) -> int:
    if not isinstance(x, int) or isinstance(x, bool):
        raise ConfigError(f"[{table}] {key}: expected an integer, got {x!r}")
    if x < lo:
        raise ConfigError(f"[{table}] {key}: must be >= {lo}, got {x}")
    return x


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep (see the module docstring); build it with :func:`parse_config`.

    Attributes:
        scenarios: paper scenarios.
        methods: ``wbjax.methods.METHODS`` names.
        runs: runs per cell.
        seed: sweep seed.
        grid: ``((key, values), ...)`` in :data:`GRID_KEYS` order, only the keys given.
        chunk_size: runs per compiled call (the batch layout; keep it to compare runs).
        n_steps: control steps per run of the paper scenarios (120: their 6 s).
        scenario_files: scenario files (paths, as resolved against the sweep file's folder),
            each a scenario of the sweep after the paper's (module docstring).
        fast_mpc: the cheaper MPC settings (``rollout.FAST_MPC``) in every cell; default off
            (the default MPC, bit for bit as before). ``wbjax sweep --fast-mpc`` turns it on
            whatever the file says.
    """

    scenarios: tuple[int, ...]
    methods: tuple[str, ...]
    runs: int
    seed: int = 0
    grid: tuple[tuple[str, tuple], ...] = ()
    chunk_size: int = 2048
    n_steps: int = 120
    scenario_files: tuple[str, ...] = ()
    fast_mpc: bool = False

    def to_json(self) -> dict:
        """A JSON-able dict (inf as the string "inf"), for sweep.json and resume checks."""

        def enc(v):
            if isinstance(v, tuple):
                return [enc(x) for x in v]
            return "inf" if isinstance(v, float) and math.isinf(v) else v

        d = dataclasses.asdict(self)
        if not self.scenario_files:  # a paper sweep's manifest, as before scenario files
            del d["scenario_files"]
        if not self.fast_mpc:  # the manifest as before the option (old sweeps resume)
            del d["fast_mpc"]
        d["grid"] = {k: enc(vs) for k, vs in self.grid}
        return {k: enc(v) if k != "grid" else v for k, v in d.items()}


def _scenario_files(sw: dict, base: Path | None) -> tuple[tuple[str, ...], list]:
    """``[sweep] scenario_files``: the paths resolved against ``base`` and the loaded files."""
    paths = sw.get("scenario_files", [])
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise ConfigError(f"[sweep] scenario_files: expected a list of paths, got {paths!r}")
    resolved = tuple(str(Path(p) if base is None else base / p) for p in paths)
    try:  # each error names the file and its key
        files = scenario_file.load_files(resolved, taken=("1", "2", "3"))
    except scenario_file.ScenarioFileError as e:
        raise ConfigError(f"[sweep] scenario_files: {e}") from None
    return resolved, files


def parse_config(data: dict, base: str | Path | None = None) -> SweepSpec:
    """Validates a parsed TOML document (see the module docstring); ``base``: the folder the
    ``scenario_files`` paths are relative to (the sweep file's; None: the working directory).

    Raises:
        ConfigError: naming the table and key at fault (unknown key, wrong type, value out of
            range, empty list, duplicate value).
    """
    unknown = sorted(set(data) - {"sweep", "grid"})
    if unknown:
        raise ConfigError(f"unknown table(s) {unknown}; a sweep has [sweep] and [grid]")
    if "sweep" not in data or not isinstance(data["sweep"], dict):
        raise ConfigError("missing the [sweep] table (scenarios, methods, runs)")
    sw = data["sweep"]
    bad = sorted(set(sw) - _SWEEP_KEYS)
    if bad:
        raise ConfigError(f"[sweep]: unknown key(s) {bad}; allowed: {sorted(_SWEEP_KEYS)}")
    files, specs = _scenario_files(sw, None if base is None else Path(base))
    for key in ("scenarios", "methods", "runs"):
        if key not in sw and not (key == "scenarios" and files):
            raise ConfigError(f"[sweep]: missing {key!r}")
    scen = sw.get("scenarios", [])
    if (not isinstance(scen, list) or not scen) and not (files and scen == []):
        raise ConfigError(f"[sweep] scenarios: expected a non-empty list of 1, 2, 3, got {scen!r}")
    if any(s not in (1, 2, 3) or isinstance(s, bool) for s in scen) or len(set(scen)) < len(scen):
        raise ConfigError(f"[sweep] scenarios: 1, 2 and/or 3 without repeats, got {scen!r}")
    meth = sw["methods"]
    if not isinstance(meth, list) or not meth or not all(isinstance(m, str) for m in meth):
        raise ConfigError(f"[sweep] methods: expected a non-empty list of names, got {meth!r}")
    wrong = [m for m in meth if m not in METHODS]
    if wrong:
        raise ConfigError(f"[sweep] methods: unknown {wrong}; choose from {list(METHODS)}")
    if len(set(meth)) < len(meth):
        raise ConfigError(f"[sweep] methods: repeated names in {meth}")
    seed = sw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f"[sweep] seed: expected an integer in [0, 2^32), got {seed!r}")
    try:
        seed = config_types.seed(seed)
    except ConfigError as e:
        raise ConfigError(f"[sweep] seed: {e}") from None
    grid_in = data.get("grid", {})
    if not isinstance(grid_in, dict):
        raise ConfigError("[grid] must be a table")
    bad = sorted(set(grid_in) - set(GRID_KEYS))
    if bad:
        raise ConfigError(f"[grid]: unknown key(s) {bad}; allowed: {list(GRID_KEYS)}")
    grid = []
    for key in GRID_KEYS:
        if key not in grid_in:
            continue
        values = grid_in[key]
        if not isinstance(values, list) or not values:
            raise ConfigError(f"[grid] {key}: expected a non-empty list of values, got {values!r}")
        if key in ("weights", "samples", "cbf_gains") and not isinstance(values[0], list):
            raise ConfigError(f"[grid] {key}: expected a list of lists, e.g. {key} = [[...], ...]")
        parsed = tuple(_value(key, v) for v in values)
        if len(set(parsed)) < len(parsed):
            raise ConfigError(f"[grid] {key}: repeated values in {values}")
        grid.append((key, parsed))
    n_steps = _int("sweep", "n_steps", sw.get("n_steps", 120), 2)
    fast_mpc = sw.get("fast_mpc", False)
    if not isinstance(fast_mpc, bool):
        raise ConfigError(f"[sweep] fast_mpc: expected true or false, got {fast_mpc!r}")
    length = n_steps * CONTROL_DT
    for key, values in grid:
        if key.startswith("latency_") and scen and max(values) >= length:
            raise ConfigError(
                f"[grid] {key}: {max(values)!r} s must be shorter than the run ({length:g} s)"
            )
        if key == "vru_speed" and files:
            raise ConfigError(
                "[grid] vru_speed: the paper scenarios' VRU speed; a sweep with "
                "[sweep] scenario_files takes its obstacles from the files"
            )
        for path, f in zip(files, specs, strict=True):
            if key.startswith("latency_") and max(values) >= f.steps * f.dt:
                raise ConfigError(
                    f"[grid] {key}: {max(values)!r} s must be shorter than the run of "
                    f"{path} ({f.steps * f.dt:g} s)"
                )
    return SweepSpec(
        scenarios=tuple(scen),
        methods=tuple(meth),
        runs=_int("sweep", "runs", sw["runs"], 1),
        seed=seed,
        grid=tuple(grid),
        chunk_size=_int("sweep", "chunk_size", sw.get("chunk_size", 2048), 1),
        n_steps=n_steps,
        scenario_files=files,
        fast_mpc=fast_mpc,
    )


def load_config(path: str | Path) -> SweepSpec:
    """Reads and validates a sweep TOML file.

    Raises:
        ConfigError: on a missing or non-UTF-8 file, a TOML syntax error or an invalid config.
    """
    path = Path(path)
    text = read_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    try:
        return parse_config(data, base=path.parent)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


# ----------------------------------------------------------------------------- cells


def _file_defaults(spec) -> dict:
    """A scenario file's values of the grid axes it sets (its sensing, detection range, gains)."""
    preset, over = (spec.sensing, {}) if isinstance(spec.sensing, str) else (
        spec.sensing.get("preset", "scenario1"), spec.sensing)  # fmt: skip
    k = scenario_file.SENSING_PRESETS[preset]
    out = {key: over.get(key, v) for key, v in _PRESET_SENSORS[k].items()}
    drop = over.get("dropout", 0.0)
    out["v2x_dropout"] = float(drop[2] if isinstance(drop, list | tuple) else drop)
    out["detect_range"] = float(spec.detect_range)
    out["cbf_gains"] = tuple(float(g) for g in spec.gains)
    out["vru_speed"] = math.nan  # the obstacles are the file's tracks
    return out


def scenario_columns(spec: SweepSpec) -> tuple[str, ...]:
    """:data:`PARAM_COLUMNS` and, in a sweep with scenario files, ``scenario_file``."""
    return PARAM_COLUMNS + (("scenario_file",) if spec.scenario_files else ())


def cells(spec: SweepSpec) -> list[dict]:
    """Every cell's full parameter set (:func:`scenario_columns`), in cell order."""
    axes = [vs for _, vs in spec.grid]
    names = [k for k, _ in spec.grid]
    out = []
    cases: list[tuple] = [(k, _PRESET_SENSORS[k], None) for k in spec.scenarios]
    for path in spec.scenario_files:
        f = scenario_file.load(path)
        cases.append((f.name, _file_defaults(f), path))
    for (k, base, path), name in itertools.product(cases, spec.methods):
        for combo in itertools.product(*axes):
            p = {**DEFAULTS, **base, **dict(zip(names, combo, strict=True))}
            w, (i, j), (a1, a2) = p["weights"], p["samples"], p["cbf_gains"]
            extra = {}
            if spec.scenario_files:  # one type for the scenario column; the file's path
                k = str(k)
                extra["scenario_file"] = "" if path is None else path
            out.append(
                {
                    "cell": len(out),
                    "scenario": k,
                    "method": name,
                    "eps": p["eps"],
                    "w_lidar": w[0],
                    "w_camera": w[1],
                    "w_v2x": w[2],
                    "sigma_gps": p["sigma_gps"],
                    "sigma_lidar": p["sigma_lidar"],
                    "sigma_camera": p["sigma_camera"],
                    "sigma_v2x": p["sigma_v2x"],
                    "mu_v2x": p["mu_v2x"],
                    "samples_i": i,
                    "samples_j": j,
                    "vru_speed": p["vru_speed"],
                    "detect_range": p["detect_range"],
                    "alpha1": a1,
                    "alpha2": a2,
                    "v2x_dropout": p["v2x_dropout"],
                    **{c: p[c] for c in SENSING_COLUMNS},
                    **extra,
                }
            )
    return out


def varied_axes(results) -> list[str]:
    """The swept parameters of a results frame (:data:`PARAM_COLUMNS`): those that take several
    values within a scenario (the presets' differences between scenarios are not axes)."""
    cols = [c for c in PARAM_COLUMNS if c not in ("cell", "scenario", "method")]
    counts = results.groupby("scenario", sort=False)[cols].nunique().max()
    return [c for c in cols if counts[c] > 1]


def check_out(spec: SweepSpec, out: str | Path, *, resume: bool = False, force: bool = False):
    """Whether :func:`run_sweep` may write ``spec`` into ``out`` (``wbjax.outputs.claim``).

    Raises:
        ConfigError: ``out`` holds another sweep, files without ``sweep.json`` (stray cells of
            some other run: never reused), an unreadable ``sweep.json``, or this sweep without
            ``resume``.
    """
    return outputs.claim(out, "sweep.json", spec.to_json(), resume=resume, force=force,
                         what="sweep")  # fmt: skip
