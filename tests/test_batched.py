"""Many calibrations at once (calib/batched.py): each fit in the batch equals its fit alone."""

import glob

import numpy as np
import pytest

from vascsim.calib.batched import calibrate_batched, calibrate_many
from vascsim.calib.data import load_sessions
from vascsim.calib.fit import calibrate
from vascsim.calib.problem import Problem
from vascsim.calib.synth import synth_sessions
from vascsim.core.errors import InputError
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel

CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
VESSEL = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    out = []
    for k, (eta, ins, off) in enumerate(((3.5e-3, 2, 0.0), (2.8e-3, 3, 2e-5), (4.2e-3, 1, 0.0))):
        d = tmp_path_factory.mktemp(f"sessions{k}")
        synth_sessions(VESSEL, CLEAR.replace(viscosity_Pa_s=eta), d, insertions=ins, sample_rate_hz=100.0,
                       noise_fraction=0.02, seed=11 + k, offset_N=off)
        out.append(load_sessions(sorted(glob.glob(str(d / "session_*.csv")))))
    return out


def _problems(datasets, device):
    return [Problem(VESSEL, CLEAR.replace(viscosity_Pa_s=4.0e-3), ds, smoothness=1e-6 * k, device=device)
            for k, ds in enumerate(datasets)]


def test_calibrate_many_equals_each_fit_alone(datasets, device):
    together = calibrate_many(_problems(datasets, device), batch=True)
    alone = [calibrate(pb) for pb in _problems(datasets, device)]
    for a, t in zip(alone, together):
        assert t.converged == a.converged and t.held == a.held
        for name, st in a.estimates.items():
            assert t.estimates[name]["estimate"] == pytest.approx(st["estimate"], rel=1e-9, abs=1e-15), name
            if st["ci95"] is not None:
                np.testing.assert_allclose(t.estimates[name]["ci95"], st["ci95"], rtol=1e-8)
        assert t.diagnostics["misfit"] == a.diagnostics["misfit"]
    assert abs(together[1].estimates["viscosity_Pa_s"]["estimate"] / 2.8e-3 - 1) < 0.05


def test_batched_least_squares_equals_separate_fits(datasets, device):
    together = calibrate_batched(_problems(datasets, device))
    assert together.converged.all() and together.evaluations > 0
    for k, pb in enumerate(_problems(datasets, device)):
        alone = calibrate_batched([pb])
        np.testing.assert_allclose(together.theta[k], alone.theta[0], rtol=1e-9, atol=1e-12)
    # and the full fit (least squares, nothing held) finds the same minimum
    pb = _problems(datasets, device)[1]
    lm = calibrate(pb, robust="off")
    if not lm.held:
        np.testing.assert_allclose(together.theta[1], lm.theta, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("batch", [True, False])
def test_a_failing_fit_does_not_stop_the_others(datasets, batch):
    pbs = _problems(datasets, "cpu")
    pbs[0].measured = pbs[0].measured * np.nan   # the model cannot meet NaN forces: that fit fails alone
    out = calibrate_many(pbs, batch=batch)
    assert isinstance(out[0], Exception) and "Traceback" not in str(out[0])
    assert out[1].converged and out[2].converged


def test_batch_needs_one_vessel(datasets):
    other = Problem(VesselModel.straight(np.full(8, 3e-3), 12e-3), CLEAR, datasets[0])
    with pytest.raises(InputError, match="vessel differs"):
        calibrate_many([Problem(VESSEL, CLEAR, datasets[0]), other])


def test_cli_batch_writes_each_model_and_equals_the_api(datasets, tmp_path):
    import json
    import subprocess
    import sys

    import vascsim

    VESSEL.save(tmp_path / "vessel.json")
    CLEAR.save(tmp_path / "params.json")
    entries = []
    for k, ds in enumerate(datasets[:2]):
        entries.append({"name": f"set{k}", "data": ds.files})
    (tmp_path / "batch.json").write_text(json.dumps({"calibrations": entries}))
    cmd = [sys.executable, "-m", "vascsim", "calibrate", "--vessel", str(tmp_path / "vessel.json"), "--params",
           str(tmp_path / "params.json"), "--batch", str(tmp_path / "batch.json"), "--out", str(tmp_path / "out"),
           "--starts", "2"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((tmp_path / "out" / "batch.json").read_text())["calibrations"]
    cals = vascsim.calibrate_many([ds.files for ds in datasets[:2]], VESSEL, CLEAR, starts=2)
    for row, cal in zip(summary, cals):
        assert (tmp_path / "out" / row["name"] / "model.json").is_file()
        for k, st in cal.estimates.items():
            assert row["estimates"][k] == pytest.approx(st["estimate"], rel=1e-9, abs=1e-15), k
    (tmp_path / "bad.json").write_text(json.dumps({"calibrations": [{"name": "x"}]}))
    r = subprocess.run(cmd[:-5] + [str(tmp_path / "bad.json"), "--out", str(tmp_path / "o2")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "bad.json" in r.stderr and "calibrations[0]" in r.stderr and "data" in r.stderr


def test_sensor_dynamics_fall_back_to_the_filtered_per_sample_jacobian(datasets):
    """A Problem with sensor dynamics (sensor_is_identity False, the interface of calib/problem.py): the
    Gauss-Newton pieces come from the filtered per-sample Jacobian, which matches central differences of the
    filtered residuals."""
    from vascsim.calib.backends import make_backend

    pb = _problems(datasets, "cpu")[1]
    rows = np.flatnonzero(pb.data.mask.ravel())
    ins = np.broadcast_to(np.arange(pb.B)[:, None], pb.data.mask.shape).ravel()[rows]

    def lag(x, a=0.3):   # a first-order lag over each insertion's samples
        y = np.array(x, dtype=np.float64, copy=True)
        for k in range(1, y.shape[0]):
            same = ins[k] == ins[k - 1]
            y[k] = np.where(same, a * y[k - 1] + (1 - a) * y[k], y[k])
        return y

    base = type(pb)
    # a subclass (whatever calib/problem.py defines for these, the subclass's win)
    pb.__class__ = type("Lagged", (base,), {"sensor_is_identity": False, "sensor_filter": lambda self, x: lag(x)})
    be = make_backend("torch", pb)
    th = pb.theta0() + 0.01
    J = be.jacobian(th)[:pb.data.sample_count]
    for k in (0, 2, len(th) - 1):
        e = np.zeros_like(th)
        e[k] = 1e-6
        fd = (be.residuals(th + e) - be.residuals(th - e))[:J.shape[0]] / 2e-6
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())
    w = np.linspace(0.5, 1.5, J.shape[0])
    loss, A, g = be.normal(th, w)
    r = be.residuals(th)[:J.shape[0]]
    np.testing.assert_allclose(A, J.T @ (J * w[:, None]), rtol=1e-12)
    np.testing.assert_allclose(g, J.T @ (w * r), rtol=1e-12)
    assert loss == pytest.approx(float(w @ (r * r)), rel=1e-12)
    pb.__class__ = type("Plain", (base,), {"sensor_is_identity": True})   # the fused pieces, unfiltered
    J0 = be.jacobian(th)[:J.shape[0]]
    np.testing.assert_allclose(be.normal(th, w)[1], J0.T @ (J0 * w[:, None]), rtol=1e-10)


def test_a_launch_carries_only_the_asking_fits_and_each_gets_its_own_numbers(datasets):
    """The Batcher's compact launches (Steps.block: set a reads fit k's data block) give a fit that asks alone
    (here the last of three, with the others done) exactly the forces and Gauss-Newton pieces of its own problem."""
    from vascsim.calib.backends import forces_at, normal_at
    from vascsim.calib.batched import Batcher

    pbs = _problems(datasets, "cpu")
    b = Batcher(pbs)
    b.start(2)
    b.start_server()
    try:
        pb = pbs[2]
        th = pb.theta0() + 0.02
        np.testing.assert_array_equal(b.forces(pb, th), forces_at(pb, th))
        w = np.linspace(0.5, 1.5, pb.data.sample_count)
        got, want = b.normal(pb, th, w), normal_at(pb, th[None, :], [w])[0]
        assert got[0] == want[0]
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[2], want[2])
        rows, corrs = (np.stack(x) for x in zip(*(pb.rows_np(pb.theta0() + e) for e in (0.0, 0.01))))
        f = b.forces_of_sets(pb, rows, corrs)
        np.testing.assert_array_equal(f[1], forces_at(pb, pb.theta0() + 0.01))
        with pytest.raises(InputError, match="radius corrections"):
            b.forces(pb, th + 1e3)   # exp overflow: refused, the server goes on
        np.testing.assert_array_equal(b.forces(pb, th), forces_at(pb, th))
        assert b.launches["forces"] == 2 and b.launches["normal"] == 1
    finally:
        b.finish(2)
        b.stop_server()


def test_launch_resolves_each_overload_once():
    from vascsim.kernels import launch as L
    from vascsim.kernels.simulator import Simulator

    f = {}
    for dt in (np.float32, np.float64):
        sim = Simulator(VESSEL, CLEAR, dtype=dt)
        d = np.linspace(0.0, 10e-3, 50)[None, :]
        f[dt] = sim.fused_forces(d, np.full_like(d, 0.01))
    assert f[np.float64].dtype == np.float64 and f[np.float32].dtype == np.float32
    np.testing.assert_allclose(f[np.float32], f[np.float64], rtol=1e-4, atol=1e-9)
    n = len(L._OVERLOADS)
    Simulator(VESSEL, CLEAR, dtype=np.float64).fused_forces(d, np.full_like(d, 0.01))
    assert len(L._OVERLOADS) == n   # the same argument types: no new entry
    assert L.nothing((0, 3), float, "cpu") is L.nothing((0, 3), float, "cpu")
