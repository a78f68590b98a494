"""Batched calibration (calib/batched.py): K fits in one launch give each fit's own estimates."""

import glob

import numpy as np
import pytest

from vascsim.calib.batched import BatchedObjective, calibrate_batched
from vascsim.calib.data import load_sessions
from vascsim.calib.problem import Problem
from vascsim.calib.synth import synth_sessions
from vascsim.core.errors import InputError
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel

CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    out = []
    for k, (eta, ins) in enumerate(((3.5e-3, 2), (2.8e-3, 3), (4.2e-3, 1))):
        d = tmp_path_factory.mktemp(f"sessions{k}")
        synth_sessions(v, CLEAR.replace(viscosity_Pa_s=eta), d, insertions=ins, sample_rate_hz=100.0,
                       noise_fraction=0.02, seed=11 + k)
        data = load_sessions(sorted(glob.glob(str(d / "session_*.csv"))))
        out.append(Problem(v, CLEAR.replace(viscosity_Pa_s=4.0e-3), data, smoothness=1e-6 * k))
    return out


def test_batched_objective_equals_each_problems_objective(problems):
    obj = BatchedObjective(problems)
    rng = np.random.default_rng(0)
    th = obj.theta0() + 0.02 * rng.standard_normal((obj.K, obj.n))
    loss, grad = obj(th)
    for k, pb in enumerate(problems):
        m = len(pb.names)
        row, corr = pb.rows_np(th[k, :m])
        f = pb.sim.rollout(pb.data.depth_m, pb.data.velocity_m_s, pb.data.angle_rad, params=row,
                           radius_correction=corr).force_N
        r = np.concatenate([f[pb.data.mask] - pb.measured, pb.smooth_rows(th[k, :m])])
        assert loss[k] == pytest.approx(float(r @ r), rel=1e-12)
        for j in (0, m // 2, m - 1):       # central differences of the objective in theta
            h = 1e-6
            tp, tm = th.copy(), th.copy()
            tp[k, j] += h
            tm[k, j] -= h
            fd = (obj(tp)[0][k] - obj(tm)[0][k]) / (2 * h)
            assert grad[k, j] == pytest.approx(fd, rel=1e-5, abs=1e-9 * loss[k]), (k, j)


def test_batched_estimates_equal_separate_fits(problems):
    together = calibrate_batched(problems)
    assert together.converged.all() and together.evaluations > 0
    for k, pb in enumerate(problems):
        alone = calibrate_batched([pb])
        np.testing.assert_allclose(together.theta[k], alone.theta[0], rtol=1e-5, atol=1e-8)
        for name, value in alone.estimates[0].items():
            assert together.estimates[k][name] == pytest.approx(value, rel=1e-5), name
    # and the least-squares fit of calib.fit (Levenberg-Marquardt) finds the same minimum
    from vascsim.calib.fit import calibrate

    lm = calibrate(problems[1], backend="torch", robust="off")   # least squares (its smoothness penalty leaves
    # structure that --robust auto would reweight)
    np.testing.assert_allclose(together.theta[1], lm.theta, rtol=1e-5, atol=1e-7)
    assert abs(together.estimates[1]["viscosity_Pa_s"] / 2.8e-3 - 1) < 0.05


def test_batch_needs_one_vessel(problems):
    other = Problem(VesselModel.straight(np.full(8, 3e-3), 12e-3), CLEAR, problems[0].data)
    with pytest.raises(InputError, match="vessel differs"):
        BatchedObjective([problems[0], other])
