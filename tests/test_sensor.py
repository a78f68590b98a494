"""The force sensor's dynamics (calib/sensor.py, Problem.sensor_filter) and two-stage priors (calib/prior.py)."""

import math

import numpy as np
import pytest

from vascsim.calib import sensor as S
from vascsim.calib.data import load_sessions
from vascsim.calib.fit import calibrate
from vascsim.calib.problem import Problem
from vascsim.calib.report import calibrated_model
from vascsim.core.forcemodel import forces
from vascsim.core.motion import motion_profile
from vascsim.core.params import Params
from vascsim.core.session import write_session
from vascsim.core.vessel import VesselModel

CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)


def test_lag_matches_the_analytic_first_order_responses():
    tau, dt = 0.02, 0.005
    t = np.arange(200) * dt
    # a ramp (piecewise linear: the first-order hold is exact): y = t - tau (1 - exp(-t / tau))
    np.testing.assert_allclose(S.apply_filter(t, dt, lag_s=tau), t - tau * (1 - np.exp(-t / tau)), atol=1e-12)
    # a unit step at t = 0 from rest, sampled finely: y = 1 - exp(-t / tau)
    dtf = tau / 2000
    tf = np.arange(1, 20000) * dtf
    x = np.concatenate([[0.0], np.ones(tf.size)])
    y = S.apply_filter(x, dtf, lag_s=tau)[1:]
    np.testing.assert_allclose(y, 1 - np.exp(-tf / tau), atol=2 * dtf / tau)
    # settled at the start, DC gain 1, linear in each column
    np.testing.assert_allclose(S.apply_filter(np.full(50, 3.0), dt, lag_s=tau), 3.0, rtol=1e-12)
    X = np.stack([t, np.sin(40 * t)], axis=1)
    Y = S.apply_filter(X, dt, lag_s=tau)
    np.testing.assert_allclose(Y[:, 1], S.apply_filter(X[:, 1], dt, lag_s=tau), atol=1e-14)


def test_sample_averaging_is_the_window_mean_and_the_adjoint_is_the_transpose():
    dt = 0.005
    t = np.arange(100) * dt
    for w in (dt, 0.4 * dt, 2.5 * dt):
        y = S.apply_filter(t, dt, window_s=w)
        k = int(math.ceil(w / dt)) + 1
        np.testing.assert_allclose(y[k:], t[k:] - w / 2, atol=1e-12)   # mean of a ramp over [t - w, t]
        assert abs(S.window_taps(dt, w).sum() - 1) < 1e-12
    rng = np.random.default_rng(0)
    x, g = rng.normal(size=80), rng.normal(size=80)
    lhs = g @ S.apply_filter(x, dt, lag_s=0.013, window_s=dt)
    assert abs(lhs - x @ S.filter_adjoint(g, dt, lag_s=0.013, window_s=dt)) < 1e-10


def _sessions(tmp_path, *, lag_s=0.0, drift_N=0.0, n=3, rate=100.0, seed=0, static=False, noise=2e-6, v=None):
    """Sessions made here (not `vascsim synth`): strokes through a straight 8-segment vessel, the true force
    through a lag at 20x the sample rate, a linear drift per session, Gaussian noise."""
    v = v or VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    rng = np.random.default_rng(seed)
    files = []
    for k in range(n):
        fine = 20
        dtf = 1 / (rate * fine)
        steps = int(1.05 * v.route_length_m / (0.02 * (1 + k) / 4) / dtf)
        d, ang = motion_profile("strokes", steps, dtf, v.route_length_m, speed_m_s=0.02 * (1 + k), seed=k)
        if static:
            d = np.full(steps // 4, 3e-3)
            ang = np.zeros_like(d)
        vel = np.gradient(d, dtf)
        f = forces(v, CLEAR, d, vel, ang)["force_N"] + 1e-4
        if lag_s:
            f = S.apply_filter(f, dtf, lag_s=lag_s)
        idx = np.arange(fine - 1, f.size, fine)
        t = idx * dtf
        y = f[idx] + drift_N * (t - t[0]) / (t[-1] - t[0]) + rng.normal(0, noise, idx.size)
        p = tmp_path / f"s{k}.csv"
        write_session(p, {"time_s": t, "depth_m": d[idx], "force_N": y, "angle_rad": ang[idx],
                          "velocity_m_s": vel[idx]}, metadata={"sensor_noise_N": str(noise)})
        files.append(p)
    return v, files


def test_problem_filters_the_model_force_and_jacobian_and_adds_drift_columns(tmp_path):
    from vascsim.calib.backends import make_backend

    v, files = _sessions(tmp_path, n=2, rate=50.0)
    data = load_sessions(files)
    pb = Problem(v, CLEAR, data, sensor={"lag_s": 0.02, "window_s": 0.01, "drift_order": 1})
    assert not pb.sensor_is_identity and pb.names[-2:] == ["drift[0,1]", "drift[1,1]"]
    pb.set_sensor(fit=("lag_s",))
    be = make_backend("torch", pb)
    th = pb.theta0() + 0.01
    J = be.jacobian(th)
    for k in (0, 3, len(th) - 2, len(th) - 1):   # viscosity, a radius, a drift term, the fitted lag
        e = np.zeros_like(th)
        e[k] = 1e-6
        fd = (be.residuals(th + e) - be.residuals(th - e)) / 2e-6
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-4, atol=1e-5 * np.abs(fd).max())
    r = be.residuals(th)
    assert abs(pb.batch_losses(th[None, :])[0] / (r @ r) - 1) < 1e-10
    # the interface: sensor_filter works per insertion on mask-order samples and (B, T) rows alike
    pid = Problem(v, CLEAR, data)
    assert pid.sensor_is_identity
    raw = pid.forces_np(*[x[None, :] for x in pid.rows_np(pid.theta0())])
    pid.sensor = S.Sensor(lag_s=0.02)
    np.testing.assert_allclose(pid.sensor_filter(raw[data.mask]), pid.sensor_filter(raw)[data.mask], atol=1e-15)
    np.testing.assert_allclose(pid.sensor_filter(raw)[0, :50], S.apply_filter(raw[0], pid.sample_dt[0], 0.02)[:50])


def test_drift_is_found_and_recovered(tmp_path):
    v, files = _sessions(tmp_path, drift_N=2e-5, n=2)
    res = calibrate(Problem(v, CLEAR, load_sessions(files)), starts=1, robust="off")
    sen = res.diagnostics["sensor"]
    assert sen["drift_order"] >= 1
    assert res.diagnostics["likely_causes"][0].startswith("offset drift")
    # a linear ramp of 2e-5 N over the session is P1 * 1e-5 in normalised time
    for s in (0, 1):
        st = res.estimates[f"drift_N[{s},1]"]
        assert st["ci95"][0] < 1e-5 < st["ci95"][1]


def test_lag_is_found_fitted_and_named(tmp_path):
    from vascsim.calib.protocol import _simulated_jacobian

    v, files = _sessions(tmp_path, lag_s=0.03, n=2, noise=2e-7)
    pb = Problem(v, CLEAR, load_sessions(files))
    res = calibrate(pb, starts=1, robust="off")
    st = res.estimates["sensor_lag_s"]
    assert st["identifiable"] and abs(st["estimate"] / 0.03 - 1) < 0.1 and st["ci95"][0] < st["estimate"] < st["ci95"][1]
    assert res.diagnostics["likely_causes"][0].startswith("sensor lag")
    vis = res.estimates["viscosity_Pa_s"]
    assert vis["ci95"][0] < CLEAR.viscosity_Pa_s < vis["ci95"][1]
    # the report's protocol advice simulates other motion through the fitted lag (a copy of the problem on
    # other data: none of the sub-sample inputs of the recording)
    J, info = _simulated_jacobian(pb, res, "push", 0.02, 2, 0.01, 2000)
    assert J.shape == (info["simulated"] * info["steps_per_insertion"], len(pb.names)) and np.all(np.isfinite(J))


def test_declared_lag_is_used_and_not_estimated(tmp_path):
    v, files = _sessions(tmp_path, lag_s=0.03, n=1)
    pb = Problem(v, CLEAR, load_sessions(files), sensor={"lag_s": 0.03})
    assert pb.sensor.source["lag_s"].startswith("given")
    res = calibrate(pb, starts=1, robust="off")
    assert "sensor_lag_s" not in res.estimates and not res.diagnostics["sensor"]["found"]
    with pytest.raises(Exception, match="sensor-lag-s"):
        Problem(v, CLEAR, load_sessions(files), sensor={"lag_s": -1.0})


def test_prior_carries_through_with_its_interval(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    v, files = _sessions(tmp_path / "a", n=2)
    stage1 = calibrate(Problem(v, CLEAR, load_sessions(files)), starts=1, robust="off")
    vis1 = stage1.estimates["viscosity_Pa_s"]
    assert vis1["identifiable"]
    model = calibrated_model(Problem(v, CLEAR, load_sessions(files)), stage1)
    path = tmp_path / "stage1.json"
    model.save(path)
    # stage 2: the catheter at rest -- the data alone cannot see the viscosity
    _, files2 = _sessions(tmp_path / "b", n=1, static=True, v=v)
    alone = calibrate(Problem(v, CLEAR, load_sessions(files2)), starts=1, robust="off")
    assert not alone.estimates["viscosity_Pa_s"]["identifiable"]
    pb = Problem(v, CLEAR.replace(viscosity_Pa_s=5e-3), load_sessions(files2), prior=path)
    assert abs(pb.params.viscosity_Pa_s / vis1["estimate"] - 1) < 1e-12    # the prior's mean is the start
    res = calibrate(pb, starts=1, robust="off")
    vis = res.estimates["viscosity_Pa_s"]
    assert vis["identifiable"] and vis["prior"]["from"] == str(path)
    assert abs(vis["estimate"] / vis1["estimate"] - 1) < 0.02
    assert 0.8 < vis["std_error"] / vis1["std_error"] < 1.05    # the prior's interval, not narrower
    assert "with the prior" in vis["interval"]


def test_bad_prior_and_force_column_are_one_line_errors(tmp_path):
    import subprocess
    import sys

    from vascsim.core.errors import InputError

    v, files = _sessions(tmp_path, n=1, rate=50.0)
    v.save(tmp_path / "v.json")
    r = subprocess.run([sys.executable, "-m", "vascsim", "calibrate", "--vessel", str(tmp_path / "v.json"), "--data",
                        str(files[0]), "--out", str(tmp_path / "m.json"), "--prior", str(tmp_path / "none.json")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "none.json" in r.stderr
    assert not (tmp_path / "m.json").exists()
    with pytest.raises(InputError, match="no column"):
        load_sessions(files, force_column="sensor_force_N", force_gain=2.0)
    # a console-like recording: the sensor reads the rendered force (gain 2) -- fitted divided by the gain
    d0 = load_sessions(files)
    n = int(d0.mask[0].sum())
    cols = {"time_s": d0.time_s[0, :n], "depth_m": d0.depth_m[0, :n], "force_N": d0.force_N[0, :n] * 0,
            "sensor_force_N": 2.0 * d0.force_N[0, :n]}
    write_session(tmp_path / "c.csv", cols, metadata={"sensor_force_noise_N": "4e-6"})
    with pytest.raises(InputError, match="haptic gain"):
        load_sessions([tmp_path / "c.csv"], force_column="sensor_force_N")
    d1 = load_sessions([tmp_path / "c.csv"], force_column="sensor_force_N", force_gain=2.0)
    np.testing.assert_allclose(d1.force_N[d1.mask], d0.force_N[0, :n], rtol=1e-9)
    assert d1.noise_N[0] == pytest.approx(2e-6)


def test_wrong_mode_is_named(tmp_path):
    from vascsim.calib.synth import synth_sessions

    v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    synth_sessions(v, CLEAR, tmp_path, mode="physical", insertions=2, sample_rate_hz=100.0, noise_fraction=0.02,
                   seed=3)
    data = load_sessions(sorted(tmp_path.glob("session_*.csv")))
    pb = Problem(v, CLEAR, data, mode="paper")
    assert any("wrong --mode?" in n for n in pb.notes), pb.notes
    from vascsim.calib.fit import FitError

    try:
        res = calibrate(pb, starts=1, robust="off")
    except FitError as e:        # a fit that cannot follow the data still names the mode
        assert "wrong --mode" in str(e) and "--mode physical" in str(e)
    else:
        causes = res.diagnostics["likely_causes"]
        assert causes and causes[0].startswith("wrong --mode"), causes


def test_the_filtering_walk_and_the_fused_drift_pass_equal_the_host_paths(tmp_path, device):
    """walk_record_kernel (lag and averaging as a state per thread) equals the host filter of the sub-sample
    force; the forward-mode Jacobians of a lag and of averaging equal the host filter of the sub-sample
    Jacobian; with a drift alone, the fused Gauss-Newton pass (J_model^T W C from the kernel's extra columns)
    equals J^T W J of the per-sample Jacobian. On every Warp device present (time-major on a GPU, per thread on
    a CPU)."""
    from vascsim.calib.backends import make_backend

    v, files = _sessions(tmp_path, n=2, rate=50.0)
    data = load_sessions(files)
    pb = Problem(v, CLEAR, data, sensor={"lag_s": 0.02, "window_s": 0.01}, device=device)
    th = pb.theta0() + 0.01
    rows, corrs = (np.stack(x) for x in zip(*(pb.rows_np(th + 0.02 * k) for k in range(3))))
    lags, wins = np.array([0.02, 0.0, 0.035]), np.array([0.01, 0.013, 0.0])
    got = pb.recorded_forces(rows, corrs, lags, wins)
    f = pb.fine_forces(rows, corrs, time_major=True)
    want = pb._record_time_major(f, np.repeat(lags, pb.B), np.repeat(wins, pb.B)).T.reshape(3, pb.B, pb.T)
    m = data.mask
    np.testing.assert_allclose(got[:, m], want[:, m], rtol=0, atol=1e-12 * np.abs(want).max())
    # a window longer than the taps a thread keeps: the host path
    assert pb.recorded_forces(rows, corrs, lags, np.full(3, 0.2)) is None
    # the lag's Jacobian in forward mode (walk_lag_jacobian_kernel) equals the host filter of the chained
    # sub-sample Jacobian, column by column
    pl = Problem(v, Params(), data, sensor={"lag_s": 0.02}, device=device)   # the default tip
    th = pl.theta0() + 0.01
    row, corr = pl.rows_np(th)
    M = pl.rows_jacobian(th)[:len(row) + len(corr)]
    Jf = pl.sim.jacobian_of(row[None], corr[None], pl._fine_steps(1), chain=M, time_major=True)
    for lag, win in ((0.02, 0.0), (0.0, 0.013)):     # (and the averaging's, walk_window_jacobian_kernel)
        got = pl._sensor_jacobian(row, corr, M, lag, win)
        want = pl._record_time_major(Jf, np.full(pl.B, lag), np.full(pl.B, win))
        scale = np.abs(want).max(axis=(0, 1))
        assert np.all(scale > 0)
        np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-12)

    pd = Problem(v, CLEAR, data, sensor={"drift_order": 2}, device=device)
    assert not pd.sensor_is_identity and not pd.sensor.filters
    be = make_backend("torch", pd)
    th = pd.theta0() + 0.01
    th[-4:] = [1e-5, -2e-5, 3e-6, 1e-6]
    w = np.random.default_rng(0).uniform(0.2, 1.0, data.sample_count)
    loss, A, g = be.normal(th, w)
    r = be.residuals(th)[:w.size]
    J = be.jacobian(th)[:w.size]
    assert abs(loss / float(w @ (r * r)) - 1) < 1e-12
    np.testing.assert_allclose(A, J.T @ (J * w[:, None]), rtol=0, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(g, J.T @ (w * r), rtol=0, atol=1e-12 * np.abs(g).max())
