"""The steering actuator's rate limit in both paths (issue 17 item 2), tested against each other.

One JAX compilation for the module: ``sil.jax_reference(2, 3 runs, steer_rate=R)`` (float64,
recorded; the batch shape of tests/test_sil.py and tests/test_rt_parity.py) with R = 0.4 rad/s
at the road wheels (6 rad/s at a 14.8:1 steering wheel, the figure of the issue).

* **batch path**: the applied steering moves by at most ``R dt`` per step and the limit binds
  (without it the same runs steer faster);
* **parity**: the vehicle ``Controller`` (``steer_rate=R``) fed the rollout's inputs, its
  normals and its u_nom, with the rollout's applied steering as the *measured* angle, computes
  the same steering box and the same u_safe (``<= 1e-4``, the QP tolerance, as the other parity
  tests) at every step;
* **SIL**: the vehicle loop over CAN against the rate-limited plant agrees with the batch
  rollout's verdicts, and its commands respect the rate (what the plant receives is reachable).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

pytest.importorskip("jax")

from wbjax import sil  # noqa: E402
from wbjax.rt.controller import Controller  # noqa: E402

RUNS, RATE, DT = 3, 0.4, 0.05


@functools.cache
def _ref(rate):
    return sil.jax_reference(2, RUNS, seed=0, steer_rate=rate)


def test_batch_path_rate_limits_the_applied_steering():
    ref, free = _ref(RATE), _ref(None)
    d = np.abs(np.diff(ref.traj["u_safe"][:, :, 1], axis=1, prepend=0.0))
    assert d.max() <= RATE * DT * (1 + 1e-12)
    assert d.max() >= RATE * DT * (1 - 1e-9)  # it binds in these runs
    d_free = np.abs(np.diff(free.traj["u_safe"][:, :, 1], axis=1, prepend=0.0))
    assert d_free.max() > 2 * RATE * DT  # without the limit the same runs steer faster
    assert ref.success.all() and free.success.all()
    # the limit changes the run, the rest of the loop does not: the same first step
    np.testing.assert_array_equal(ref.traj["state"][:, 0], free.traj["state"][:, 0])


class _FedNominal(Controller):
    def __init__(self, config, u_nom, **kw) -> None:
        super().__init__(config, **kw)
        self.u_nom = u_nom

    def nominal(self, s, t, gps, heading):
        return self.u_nom[s.k].copy(), self.u_nom[s.k : s.k + 1], t, 0


def test_parity_of_the_rate_box_with_the_batch_path():
    ref = _ref(RATE)
    traj = ref.traj
    for r in range(RUNS):
        world = sil.World(ref, r)
        ctl = _FedNominal(sil.controller_config(ref), traj["u_nom"][r], normals=world.normals)
        steer = 0.0  # the applied (measured) steering angle
        err = 0.0
        for k in range(ref.scenario.n_steps):
            ctl.step(world.inputs(k, traj["state"][r, k], steer))
            rec = ctl.last
            assert rec.steer_box == pytest.approx(
                (max(-0.5, steer - RATE * DT), min(0.5, steer + RATE * DT)), abs=1e-12
            )
            err = max(err, float(np.abs(rec.u_safe - traj["u_safe"][r, k]).max()))
            steer = float(traj["u_safe"][r, k, 1])
        assert err <= 1e-4, (r, err)


def test_sil_agrees_with_the_batch_path_under_the_rate_limit(tmp_path):
    ref = _ref(RATE)
    rows = sil.run_sil(ref, tmp_path, transport="inprocess", progress=False, logs=True)
    assert all(x.agree for x in rows) and all(x.success for x in rows)
    assert all(x.stop_cycles == 0 for x in rows)
    assert max(abs(x.min_distance_m - x.jax_min_distance_m) for x in rows) < 0.3
    # the vehicle's commands are reachable: within R dt (+ 1e-4 CAN quantisation) of the
    # measured angle it was given
    from wbjax.rt.loop import read_log

    _, cycles, _ = read_log(tmp_path / "logs" / "run_0000.jsonl")
    for c in cycles:
        meas = c["inputs"]["feedback"]["steering"]
        assert abs(c["record"]["command"]["steer"] - meas) <= RATE * DT + 1e-9
