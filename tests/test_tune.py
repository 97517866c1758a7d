"""Gradient-based tuning (wbjax.tune): the gradient against finite differences, the gradient
through an active CVaR-CBF filter, and ``wbjax tune`` end to end on a tiny setting.

Everything runs in float64 on one short setting (30 control steps, 4 runs per call), so the
module compiles the gradient and the forward closed loop once each, and the CLI tests reuse both
(same config and shapes; the scenario's values are traced).

The FD setting: scenario 3 with the AV 2.5 s from the crossing (20 m), so the filter acts from
the first steps; the poor start (0.1, 0.1, 0.8); eps = 0.0625 and gains (1, 1.5). eps is kept
off the values where N eps is an integer (N = 100 samples; the paper's 0.05 is one): there the
CVaR gains a tail sample and is only one-sided differentiable in eps (a kink: the two one-sided
derivatives differ, and central differences average them). The step h = 1e-5 in the raw
coordinates: truncation ~h^2 |J'''| ~ 1e-10 and rounding ~1e-16 |J| / h ~ 1e-11, both far below
the 1e-3 bar; the objective is piecewise smooth (tail patterns, active sets and the MPC's line
search switch at isolated parameter values), and a kink within h of the point would show.
"""

import contextlib
import dataclasses
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from wbjax import cli, rollout, scenarios, tune
from wbjax.config_types import ConfigError

N_STEPS = 30
RUNS = 4
# the loop tune.setup compiles for WB-CVaR-CBF: its filter only (test_only_the_tuned_filter_...)
CONFIG = rollout.RolloutConfig(
    timing=scenarios.Timing(n_steps=N_STEPS), filters=rollout.filters_of(("WB-CVaR-CBF",))
)
POOR = (0.1, 0.1, 0.8)
H_FD = 1e-5
TINY = ["--horizon", str(N_STEPS), "--runs-per-step", str(RUNS), "--held-out", str(RUNS)]
TINY += ["--dtype", "float64", "--steps", "2"]


def _scenario(**kw):
    return scenarios.paper_scenario(3, timing=CONFIG.timing, dtype=jnp.float64, **kw)


@pytest.fixture(scope="module")
def problem():
    """(raw, scenario, method, keys) of the FD setting (see the module docstring)."""
    knobs = tune.Knobs(jnp.asarray(POOR), 0.0625, jnp.asarray([1.0, 1.5]))
    raw = tune.to_raw(knobs, jnp.float64)
    method = rollout.method("WB-CVaR-CBF", dtype=jnp.float64)
    keys = rollout.run_keys(0, RUNS, tune.TRAIN_OFFSET)
    return raw, _scenario(time_to_collision=2.5), method, keys


def _grad(raw, scenario, method, keys):
    fn = tune.objective_and_grad(CONFIG)
    return jax.device_get(
        fn(raw, scenario, method, keys, rollout.DEFAULT_CONTROLLER_PARAMS, tune.DEFAULT_LOSS)
    )


@pytest.fixture(scope="module")
def gradient(problem):
    return _grad(*problem)


def _objective(raw, scenario, method, keys) -> float:
    fn = tune.run_figures(CONFIG)
    terms, _ = fn(raw, scenario, method, keys, rollout.DEFAULT_CONTROLLER_PARAMS, tune.DEFAULT_LOSS)
    return float(np.sum(np.mean(np.asarray(terms), axis=0)))


def test_only_the_tuned_filter_is_compiled_with_the_full_loops_bits(problem, gradient):
    """``tune.setup`` compiles only the tuned method's filter (``RolloutConfig.filters``, issue
    20): the forward and the gradient pass give the full loop's bits in every leaf (golden
    outputs of the full loop, ``tests/data/make_tune_golden.py``, main at 209d0f9)."""
    spec = tune.TuneSpec(n_steps=N_STEPS, dtype="float64")
    assert tune.setup(spec)[2] == CONFIG and CONFIG.filters == ("none", "cvar")
    assert tune.setup(dataclasses.replace(spec, method="WB-CBF"))[2].filters == ("none", "point")
    golden = np.load(Path(__file__).parent / "data" / "tune_golden.npz")
    fn = tune.run_figures(CONFIG)
    forward = fn(*problem, rollout.DEFAULT_CONTROLLER_PARAMS, tune.DEFAULT_LOSS)
    for part, out in (("grad", gradient), ("fwd", jax.device_get(forward))):
        leaves = jax.tree.leaves(out)
        assert len(leaves) == len([k for k in golden.files if k.startswith(part + "/")])
        for i, x in enumerate(leaves):
            np.testing.assert_array_equal(np.asarray(x), golden[f"{part}/{i}"], err_msg=part)


def test_knobs_round_trip():
    knobs = tune.Knobs(np.array([0.1, 0.3, 0.6]), 0.2, np.array([0.5, 2.0]))
    back = tune.from_raw(tune.to_raw(knobs, jnp.float64))
    for a, b in zip(knobs, back, strict=True):
        np.testing.assert_allclose(np.asarray(b), a, rtol=1e-12)
    assert abs(float(jnp.sum(back.weights)) - 1.0) < 1e-15


def test_forward_value_matches_the_gradient_pass(problem, gradient):
    J = gradient[0]
    assert abs(_objective(*problem) - float(J)) <= 1e-12 * abs(float(J))


def test_gradient_matches_central_differences(problem, gradient):
    """dJ/d(raw) against central differences with common random numbers (the same keys), all
    six coordinates: the weights' three logits (the issue's check), eps and the two gains."""
    raw, scenario, method, keys = problem
    g = np.asarray(ravel_pytree(gradient[3])[0])
    theta, unravel = ravel_pytree(raw)
    fd = np.array(
        [
            (
                _objective(unravel(theta.at[i].add(H_FD)), scenario, method, keys)
                - _objective(unravel(theta.at[i].add(-H_FD)), scenario, method, keys)
            )
            / (2 * H_FD)
            for i in range(theta.size)
        ]
    )
    rel = np.abs(g - fd) / np.abs(fd)
    print("relative errors (logits x3, eps, gains x2):", rel)
    assert np.all(np.abs(fd) > 1e-6)  # every coordinate acts on this setting
    assert np.all(rel[:3] <= 1e-3), rel
    assert np.all(rel <= 1e-3), rel


def test_gradient_through_an_active_filter_is_finite_and_nonzero(gradient):
    """eps and the gains act only through the CVaR-CBF filter (the barrier rows and the QP), so
    their gradients are the filter's; the filter changed u_nom on most steps of every run."""
    J, _, m, g = gradient
    assert np.all(m.active_steps >= N_STEPS // 2), m.active_steps
    assert np.all(m.filter_steps == N_STEPS)
    flat = np.asarray(ravel_pytree(g)[0])
    assert np.all(np.isfinite(flat)) and np.isfinite(J)
    assert abs(float(g.eps)) > 1e-6 and np.all(np.abs(np.asarray(g.gains)) > 1e-6)
    assert np.linalg.norm(np.asarray(g.logits)) > 1e-6


def test_gradient_is_exactly_zero_when_the_obstacle_is_never_seen(problem):
    """The control for the test above: the same runs with the obstacle never detected (the
    filter never runs) give a zero gradient in every coordinate."""
    raw, _, method, keys = problem
    _, _, m, g = _grad(raw, _scenario(time_to_collision=2.5, detect_range=0.5), method, keys)
    assert np.all(m.filter_steps == 0) and np.all(m.active_steps == 0)
    np.testing.assert_array_equal(np.asarray(ravel_pytree(g)[0]), 0.0)


# ----------------------------------------------------------------------------- tune, CLI


def test_tune_writes_json_as_it_goes(tmp_path, problem, gradient):
    """tune.json is rewritten after every step (read back from inside the progress callback)."""
    spec = tune.TuneSpec(
        init=POOR, tune=("weights", "eps"), steps=2, runs_per_step=RUNS, held_out=RUNS,
        n_steps=N_STEPS, dtype="float64",
    )  # fmt: skip
    seen, lines = [], []

    def log(line):
        lines.append(line)
        if line.startswith("step"):
            record = json.loads((tmp_path / "tune.json").read_text())
            seen.append((len(record["objective"]), record["complete"]))

    record = tune.tune(spec, tmp_path, log=log)
    assert seen == [(1, False), (2, False)]
    assert any("left" in ln and "eps" in ln and "objective" in ln for ln in lines)
    assert record["complete"] and len(record["history"]) == 2
    h0, h1 = record["history"][0]["knobs"], record["final"]
    assert h1["gains"] == h0["gains"] == {"alpha1": 1.0, "alpha2": 1.0}  # frozen group
    assert h1["eps"] != h0["eps"] and h1["weights"] != h0["weights"]


def _results(record: dict):
    """A record without its wall-clock times and command line."""
    if isinstance(record, dict):
        return {k: _results(v) for k, v in record.items() if k not in ("seconds", "command")}
    if isinstance(record, list):
        return [_results(v) for v in record]
    return record


def test_a_cut_tuning_resumes_to_the_same_record(tmp_path, problem, gradient):
    """Stopped right after step 1 was saved (as a kill there would), ``resume`` finishes it
    with the record of an uninterrupted tuning, bit for bit; the checkpoint goes at the end."""
    spec = tune.TuneSpec(
        init=POOR, tune=("weights", "eps"), steps=2, runs_per_step=RUNS, held_out=RUNS,
        n_steps=N_STEPS, dtype="float64",
    )  # fmt: skip
    straight = tune.tune(spec, tmp_path / "a", log=lambda s: None)

    class Cut(Exception):
        pass

    def log(line):
        if line.startswith("step   1/"):
            raise Cut

    with pytest.raises(Cut):
        tune.tune(spec, tmp_path / "b", log=log)
    partial = json.loads((tmp_path / "b" / "tune.json").read_text())
    assert partial["complete"] is False and len(partial["history"]) == 1
    assert (tmp_path / "b" / tune.CHECKPOINT).exists()
    with pytest.raises(ConfigError, match="pass --resume"):
        tune.check_out(spec, tmp_path / "b")
    lines = []
    resumed = tune.tune(spec, tmp_path / "b", resume=True, log=lines.append)
    assert lines[0] == f"resume: 1 of 2 steps already done in {tmp_path / 'b'}"
    assert not any(line.startswith("held-out before") for line in lines)  # kept, not re-run
    assert _results(resumed) == _results(straight)
    assert _results(json.loads((tmp_path / "b" / "tune.json").read_text())) == _results(straight)
    assert not (tmp_path / "b" / tune.CHECKPOINT).exists()
    other = dataclasses.replace(spec, seed=1)
    with pytest.raises(ConfigError, match="different tuning"):
        tune.check_out(other, tmp_path / "b", resume=True)


def test_cli_tune_writes_json_and_png(tmp_path, problem, gradient):
    out = tmp_path / "tune"
    argv = ["tune", "--init", "0.1,0.1,0.8", "--tune", "weights,eps,gains", *TINY]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main([*argv, "--out", str(out)]) == 0
    printed = buf.getvalue()
    record = json.loads((out / "tune.json").read_text())
    assert {"initial", "final", "objective", "held_out"} <= set(record)
    assert len(record["objective"]) == 2 and all(np.isfinite(record["objective"]))
    np.testing.assert_allclose(list(record["initial"]["weights"].values()), POOR, rtol=1e-12)
    for name in ("before", "after", "paper"):
        cell = record["held_out"][name]
        for key in ("success_rate", "sr_ci_low", "sr_ci_high", "mdp_m"):
            assert np.isfinite(cell[key]), (name, key)
        assert cell["sr_ci_low"] <= cell["success_rate"] <= cell["sr_ci_high"]
        assert cell["runs"] == RUNS
    assert record["final"] != record["initial"]
    png = (out / "tune.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "step   2/2" in printed and "held-out after" in printed and "tune.png" in printed


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["--init", "0.1,0.9"], ["--init", "3 comma-separated positive numbers"]),
        (["--init", "0.1,0,0.9"], ["--init", "positive", "'0.1,0,0.9'"]),
        (["--init", "a,b,c"], ["--init", "'a,b,c'"]),
        (["--tune", "weights,speed"], ["--tune", "unknown: speed"]),
        (["--tune", "eps,eps"], ["--tune", "once each"]),
        (["--steps", "0"], ["--steps", ">= 1"]),
        (["--runs-per-step", "-2"], ["--runs-per-step", ">= 1"]),
        (["--held-out", "x"], ["--held-out", "integer"]),
        (["--eps", "0.7"], ["--eps", "must lie in (0.01, 0.5)"]),
        (["--gains", "1"], ["--gains", "2 comma-separated positive numbers"]),
        (["--scenario", "4"], ["--scenario", "invalid choice"]),
        (["--method", "CBF"], ["--method", "invalid choice"]),
    ],
)
def test_cli_bad_flags_exit_2_naming_the_problem(argv, needles, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["tune", *argv, "--out", str(tmp_path / "never")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err
    assert not (tmp_path / "never").exists()  # refused before any work


def test_spec_validates_at_the_edge():
    with pytest.raises(ValueError, match="init"):
        tune.TuneSpec(init=(0.5, 0.5))
    with pytest.raises(ValueError, match="tune must name"):
        tune.TuneSpec(tune=("bias",))
    with pytest.raises(ValueError, match="held_out"):
        tune.TuneSpec(held_out=tune.TRAIN_OFFSET + 1)
    assert tune.TuneSpec(init=(1, 1, 8)).init == pytest.approx((0.1, 0.1, 0.8))


# ----------------------------------------------------------------------------- scenario files


def test_a_paper_scenario_file_tunes_as_its_preset(tmp_path, problem, gradient):
    """``scenario_file=paper3.toml`` (cut to the horizon) builds scenario 3's arrays bit for bit,
    so the tuning's record is the preset's (the compiled loop and gradient are shared); a
    paper tuning's spec record has no ``scenario_file`` key (its tune.json as before)."""
    from wbjax import scenario_file

    path = str(scenario_file.shipped_path("paper3"))
    kw = dict(init=POOR, tune=("weights", "eps"), steps=1, runs_per_step=RUNS, held_out=RUNS,
              n_steps=N_STEPS, dtype="float64")  # fmt: skip
    paper, file = tune.TuneSpec(**kw), tune.TuneSpec(**kw, scenario_file=path)
    a, b = tune.setup(paper), tune.setup(file)  # (scenario, method, config)
    assert jax.tree.structure(a[:2]) == jax.tree.structure(b[:2]) and a[2] == b[2]
    for x, y in zip(jax.tree.leaves(a[:2]), jax.tree.leaves(b[:2]), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    ra = tune.tune(paper, tmp_path / "a", log=lambda s: None)
    rb = tune.tune(file, tmp_path / "b", log=lambda s: None)
    assert "scenario_file" not in ra["spec"] and rb["spec"]["scenario_file"] == path
    rb["spec"].pop("scenario_file")
    assert _results(ra) == _results(rb)


def test_k_obstacle_terms_sum_each_obstacles_mean():
    """``run_terms`` of a K-obstacle trajectory: the distance terms are sum_k mean_t of the
    smooth hinges at obstacle k's contact distance and margin (numpy, float64, 1e-12); the
    other terms as for one obstacle."""
    rng = np.random.default_rng(3)
    T, K = N_STEPS, 3
    sc = _scenario()
    d = rng.uniform(1.0, 8.0, (T, K))
    contact, margin = np.array([2.3, 2.6, 2.8]), np.array([5.3, 5.6, 5.8])
    sc_k = sc._replace(
        contact=jnp.asarray(contact), barrier=sc.barrier._replace(clearance=jnp.asarray(margin))
    )
    state = np.column_stack([np.linspace(0, 20, T), rng.normal(0, 0.5, T), np.zeros(T),
                             np.full(T, 7.5)])  # fmt: skip
    u = rng.normal(0, 0.5, (T, 2))
    traj = rollout.Trajectory(*(None,) * len(rollout.Trajectory._fields))._replace(
        distance=jnp.asarray(d), state=jnp.asarray(state), u_safe=jnp.asarray(u)
    )
    loss = tune.DEFAULT_LOSS
    got = np.asarray(tune.run_terms(sc_k, traj, CONFIG.timing, loss))
    hinge = lambda x: tune.SMOOTH_M * np.logaddexp(0.0, x / tune.SMOOTH_M)  # noqa: E731
    want_clear = loss.clear * np.sum(np.mean(hinge(contact - d) ** 2, axis=0))
    want_margin = loss.margin * np.sum(np.mean(hinge(margin - d) ** 2, axis=0))
    np.testing.assert_allclose(got[:2], [want_clear, want_margin], rtol=1e-12)
    one = np.asarray(tune.run_terms(sc, traj._replace(distance=jnp.asarray(d[:, 0])),
                                    CONFIG.timing, loss))  # fmt: skip
    np.testing.assert_array_equal(got[2:], one[2:])


def test_cli_bad_scenario_file_exits_2_naming_it(tmp_path, capsys):
    from wbjax import scenario_file

    bad = tmp_path / "bad.toml"
    text = scenario_file.shipped_path("two-crossing").read_text()
    bad.write_text(text.replace("steps = 140", 'steps = "140"'))
    for path, needle in ((tmp_path / "missing.toml", "cannot read"), (bad, "steps")):
        out = tmp_path / "never"
        assert cli.main(["tune", "--scenario-file", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "--scenario-file" in err and str(path) in err and needle in err
        assert not out.exists()


# ----------------------------------------------------------------------------- the cheaper MPC


@pytest.mark.parametrize("flag", [False, True])
def test_cli_fast_mpc_reaches_the_config_and_only_its_record(tmp_path, monkeypatch, flag):
    """``wbjax tune --fast-mpc``: the spec's config (training and held-out runs) is the default
    one with ``rollout.FAST_MPC``, and tune.json's spec records it; without the flag the config
    and the record are as before the option (old tunings resume). run_and_report stubbed: no
    compilation."""
    seen = []
    monkeypatch.setattr(tune, "run_and_report", lambda spec, out, **kw: seen.append(spec))
    argv = ["tune", *TINY, "--out", str(tmp_path / "t"), "--no-cache"]
    with contextlib.redirect_stdout(io.StringIO()) as buf:
        assert cli.main(argv + (["--fast-mpc"] if flag else [])) == 0
    (spec,) = seen
    assert spec.fast_mpc is flag and ("--fast-mpc" in buf.getvalue()) is flag
    plain = dataclasses.replace(spec, fast_mpc=False)
    assert tune.setup(plain)[2] == CONFIG
    assert tune.setup(spec)[2] == (CONFIG._replace(**rollout.FAST_MPC) if flag else CONFIG)
    record, before = tune._spec_record(spec), tune._spec_record(plain)
    assert record.get("fast_mpc", "absent") == (True if flag else "absent")
    assert {k: v for k, v in record.items() if k != "fast_mpc"} == before
    if flag:  # a fast tuning is another tuning: resuming it without the flag is refused
        (tmp_path / "t").mkdir()
        (tmp_path / "t" / "tune.json").write_text(json.dumps({"spec": record}))
        with pytest.raises(ConfigError, match="different tuning"):
            tune.check_out(plain, tmp_path / "t", resume=True)
        assert tune.check_out(spec, tmp_path / "t", resume=True) is not None


def test_fast_mpc_spec_is_a_bool():
    with pytest.raises(ValueError, match="fast_mpc must be True or False"):
        tune.TuneSpec(fast_mpc=1)
