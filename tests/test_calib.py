import glob
import json
import subprocess
import sys

import numpy as np
import pytest

from vascsim.calib.data import load_sessions
from vascsim.calib.fit import calibrate
from vascsim.calib.problem import Problem
from vascsim.calib.report import calibrated_model, write_report
from vascsim.calib.synth import synth_sessions
from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel

CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)


@pytest.fixture(scope="module")
def small_case(tmp_path_factory):
    d = tmp_path_factory.mktemp("sessions")
    v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    truth = synth_sessions(v, CLEAR, d, insertions=3, sample_rate_hz=100.0, noise_fraction=0.02, seed=5)
    return v, truth, sorted(glob.glob(str(d / "session_*.csv")))


def test_recovery_and_backends_agree(small_case):
    v, truth, files = small_case
    data = load_sessions(files)
    start = CLEAR.replace(viscosity_Pa_s=4.4e-3)
    res = {}
    for be in ("torch", "jax"):
        res[be] = calibrate(Problem(v, start, data), backend=be)
        assert res[be].converged
    a, b = res["torch"], res["jax"]
    np.testing.assert_allclose(a.theta, b.theta, rtol=1e-3, atol=1e-9)
    vis = a.estimates["viscosity_Pa_s"]
    assert vis["ci95"][0] < 3.5e-3 < vis["ci95"][1]
    assert abs(vis["estimate"] / 3.5e-3 - 1) < 0.03
    rad = np.array([a.estimates[f"radius_m[{i}]"]["estimate"] for i in range(8)])
    np.testing.assert_allclose(rad, truth["radius_m"], rtol=0.02)


def test_jacobian_matches_finite_differences(small_case):
    v, truth, files = small_case
    from vascsim.calib.backends import make_backend

    pb = Problem(v, CLEAR, load_sessions(files))
    be = make_backend("torch", pb)
    th = pb.theta0() + 0.01
    J = be.jacobian(th)
    for k in (0, 3):
        e = np.zeros_like(th)
        e[k] = 1e-6
        fd = (be.residuals(th + e) - be.residuals(th - e)) / 2e-6
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())


def test_unvisited_segment_and_static_viscosity_are_not_identifiable(tmp_path):
    v = VesselModel.straight(np.full(6, 3e-3), 9e-3)
    from vascsim.core.forcemodel import forces
    from vascsim.core.session import write_session

    t = np.arange(400) * 1e-2
    depth = np.full_like(t, 3.0e-3)  # catheter at rest in segment 2: no velocity variation
    f = forces(v, CLEAR, depth, np.zeros_like(t))["force_N"]
    f = f + np.random.default_rng(0).normal(0, 1e-7, f.shape)
    write_session(tmp_path / "s.csv", {"time_s": t, "depth_m": depth, "force_N": f, "velocity_m_s": 0 * t})
    pb = Problem(v, CLEAR, load_sessions([tmp_path / "s.csv"]))
    assert "radius[5]" in pb.not_identifiable and "radius[2]" in pb.names
    res = calibrate(pb, backend="torch")
    assert "log_viscosity" in res.not_identifiable or res.estimates["viscosity_Pa_s"]["std_error"] is None \
        or res.estimates["viscosity_Pa_s"]["std_error"] > res.estimates["viscosity_Pa_s"]["estimate"]


def test_model_file_and_report(small_case, tmp_path):
    v, truth, files = small_case
    pb = Problem(v, CLEAR, load_sessions(files))
    res = calibrate(pb, backend="torch")
    model = calibrated_model(pb, res)
    model.save(tmp_path / "model.json")
    back = CalibratedModel.load(tmp_path / "model.json")
    doc = json.loads((tmp_path / "model.json").read_text())
    assert isinstance(doc["viscosity_Pa_s"], dict) and "ci95" in doc["viscosity_Pa_s"]
    assert isinstance(doc["vessel"]["segments"][0]["radius_m"], dict)
    assert back.params.viscosity_Pa_s == pytest.approx(res.estimates["viscosity_Pa_s"]["estimate"])
    assert set(doc["fit"]["provenance"]["data_sha256"]) == set(files)
    out = write_report(pb, res, model, tmp_path / "report", truth)
    for f in ("report.md", "report.json", "radius.png", "resistance.png", "force.png", "residuals.png"):
        assert (out / f).stat().st_size > 100


def test_loader_errors_reach_the_cli_without_traceback(tmp_path, small_case):
    v, truth, files = small_case
    v.save(tmp_path / "v.json")
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,depth_m,force_N\n0,0,0\n0.1,0.001,nan\n")
    r = subprocess.run([sys.executable, "-m", "vascsim", "calibrate", "--vessel", str(tmp_path / "v.json"),
                        "--data", str(bad), "--out", str(tmp_path / "m.json")], capture_output=True, text=True)
    assert r.returncode == 2
    assert f"{bad}:3" in r.stderr and "force_N" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(InputError, match="no session files"):
        load_sessions([])


# ---- issue 12: calibration that tells the truth -------------------------------------------------------
SHEAR_15 = CLEAR.replace(shear_coefficient=1.5 * 2 * np.pi)


def _case(tmp, params, offset=0.0, v=None, seed=5):
    v = v if v is not None else VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    truth = synth_sessions(v, params, tmp, insertions=3, sample_rate_hz=100.0, noise_fraction=0.02, seed=seed,
                           offset_N=offset)
    return v, truth, load_sessions(sorted(glob.glob(str(tmp / "session_*.csv"))))


def test_offset_is_fitted_by_default_and_named_when_fixed(tmp_path):
    v, truth, data = _case(tmp_path, CLEAR, offset=2e-5)
    res = calibrate(Problem(v, CLEAR, data))
    assert "force_offset_N" in res.names and res.converged
    off = res.estimates["force_offset_N"]
    assert off["ci95"][0] <= 2e-5 <= off["ci95"][1]
    assert not res.diagnostics["misfit"]
    fixed = calibrate(Problem(v, CLEAR, data, fix=("offset",)))
    assert "force_offset_N" not in fixed.names
    assert fixed.diagnostics["misfit"] and fixed.diagnostics["likely_causes"][0].startswith("offset")


def test_shear_coefficient_off_is_flagged(tmp_path):
    v, truth, data = _case(tmp_path, SHEAR_15)
    res = calibrate(Problem(v, CLEAR, data))
    dg = res.diagnostics
    assert dg["misfit"]
    assert any("shear coefficient" in c for c in dg["likely_causes"])
    assert dg["radius_shift"]["mean_log_ratio"] > 0.05


def test_contact_data_hold_what_they_cannot_see_with_a_reason(tmp_path):
    v, truth, data = _case(tmp_path, Params())           # default tip: wall contact in the deep segments
    pb = Problem(v, Params(), data)
    assert pb.contact["in_data"] and "log_contact_stiffness" in pb.names and "force_offset_N" in pb.names
    res = calibrate(pb)
    vis = res.estimates["viscosity_Pa_s"]
    assert vis["identifiable"] is False and vis["held_at_prior"] and vis["ci95"] is None
    assert vis["estimate"] == pytest.approx(Params().viscosity_Pa_s)
    assert "below the noise" in res.not_identifiable["log_viscosity"]
    for k, st in res.estimates.items():       # nothing wider than a factor 10 is called identifiable
        if st["identifiable"] and k != "force_offset_N":
            assert st["ci95"][1] / st["ci95"][0] < 10
    model = calibrated_model(pb, res)
    doc = model.to_dict()
    assert doc["viscosity_Pa_s"]["held_at_prior"] is True and "below the noise" in doc["viscosity_Pa_s"]["reason"]
    assert res.trace and {"evaluation", "cost"} <= set(res.trace[0])


def test_cli_fit_failure_is_one_line_exit_3(tmp_path):
    v, truth, data = _case(tmp_path, Params())
    v.save(tmp_path / "v.json")
    r = subprocess.run([sys.executable, "-m", "vascsim", "calibrate", "--vessel", str(tmp_path / "v.json"), "--data",
                        str(tmp_path / "session_*.csv"), "--fit", "viscosity", "--out", str(tmp_path / "m.json")],
                       capture_output=True, text=True)
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr and "fit failed" in r.stderr and "below the noise" in r.stderr


def test_closed_form_parameter_map_and_fast_jacobian_match_autograd(small_case):
    import torch

    from vascsim.calib.backends import make_backend

    v, truth, files = small_case
    pb = Problem(v, CLEAR, load_sessions(files), fit=("viscosity", "radius", "offset", "contact", "shear"))
    th = pb.theta0() + 0.02
    M = torch.autograd.functional.jacobian(lambda t: pb.rows(t, torch), torch.as_tensor(th)).numpy()
    np.testing.assert_allclose(pb.rows_jacobian(th), M, rtol=1e-14, atol=1e-300)
    be = make_backend("torch", pb)
    np.testing.assert_allclose(be.jacobian(th), be.jacobian_autograd(th), rtol=1e-12, atol=1e-18)


def test_rendered_force_scale_is_named_not_a_traceback(tmp_path):
    from vascsim.calib.fit import FitError
    from vascsim.core.session import read_session, write_session

    v, truth, data = _case(tmp_path, Params())
    for k, f in enumerate(sorted(glob.glob(str(tmp_path / "session_*.csv")))):
        s = read_session(f)   # what an old `serve --record` wrote: the rendered force, 300x the physical one
        write_session(tmp_path / f"served_{k}.csv", {"time_s": s.time_s, "depth_m": s.depth_m, "force_N": 300 * s.force_N})
    pb = Problem(v, Params(), load_sessions(sorted(glob.glob(str(tmp_path / "served_*.csv")))))
    assert any("physical force" in n for n in pb.notes)
    try:
        res = calibrate(pb)
    except FitError as e:
        assert "physical force" in str(e)
    else:
        assert res.diagnostics["misfit"] and any(c.startswith("force scale") for c in res.diagnostics["likely_causes"])


def test_unmodelled_contact_is_named(tmp_path):
    v = VesselModel.straight(np.linspace(3e-3, 1.6e-3, 8), 12e-3)
    touching = Params(tip_bend_rad=0.15, tip_radius_m=1.0e-3, contact_stiffness_N_m=0.1, friction_coefficient=0.0)
    _, truth, data = _case(tmp_path, touching, v=v)
    res = calibrate(Problem(v, CLEAR, data))     # the model's tip never touches the wall
    dg = res.diagnostics
    assert dg["misfit"] and any(c.startswith("contact") for c in dg["likely_causes"])


# ---- issue 12: robust fit of an unmodelled contact -----------------------------------------------------
def test_robust_fit_covers_radii_that_least_squares_biases(tmp_path):
    """The data's bent tip touches the wall softly in the deep segments (peak about 3 noise sd); the fitted
    model's tip is clear. Least squares shrinks/widens the deep radii to mimic the contact force with tight
    intervals that miss the truth; the local refit (what --robust auto chooses here: structure in a minority of
    depth bins, the rest within the noise) leaves out only those bins and covers the radii or holds them."""
    from vascsim.geometry.synth import synth_vessel

    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(15))
    touch = Params(tip_bend_rad=0.13, tip_radius_m=1.25e-3, contact_stiffness_N_m=0.3, contact_damping_N_s_m=0.0,
                   friction_coefficient=0.0)
    truth = synth_sessions(v, touch, tmp_path, insertions=4, sample_rate_hz=100.0, seed=1)
    data = load_sessions(sorted(glob.glob(str(tmp_path / "session_*.csv"))))

    def missed(res):
        out = []
        for i, tr in enumerate(truth["radius_m"]):
            ci = res.estimates[f"radius_m[{i}]"]["ci95"]
            if ci is not None and not ci[0] <= tr <= ci[1]:
                out.append(i)
        return out

    plain = calibrate(Problem(v, CLEAR, data), robust="off")
    assert plain.diagnostics["robust"]["method"] == "off" and plain.weights is None
    bad = missed(plain)
    assert bad and all(i >= 12 for i in bad)           # the deep radii, called identifiable, intervals off
    rob = calibrate(Problem(v, CLEAR, data))           # auto: local structure switches the local refit on
    rb = rob.diagnostics["robust"]
    assert rb["method"] == "local" and rb["why"].startswith("auto")
    assert not set(bad) & set(missed(rob))
    assert rb["left_out"] > 0 and set(rb["segments"]) <= {11, 12, 13, 14}
    # local: every sample outside the left-out bins keeps weight 1
    assert rob.weights.shape == (data.sample_count,) and set(np.unique(rob.weights)) <= {0.0, 1.0}


def _t3_sessions(v, tmp_path, seed=2):
    """Sessions made here with Student-t(3) noise (heavy tails, finite variance)."""
    from vascsim.core.forcemodel import forces
    from vascsim.core.motion import motion_profile
    from vascsim.core.session import write_session

    rng = np.random.default_rng(seed)
    files = []
    for k in range(3):
        dt = 0.01
        steps = int(1.05 * v.route_length_m / (0.02 * (1 + k) / 4) / dt)
        d, ang = motion_profile("strokes", steps, dt, v.route_length_m, speed_m_s=0.02 * (1 + k), seed=k)
        vel = np.gradient(d, dt)
        f = forces(v, CLEAR, d, vel, ang)["force_N"]
        sig = 0.02 * float(np.sqrt(np.mean(f ** 2)))
        p = tmp_path / f"t{k}.csv"
        write_session(p, {"time_s": np.arange(steps) * dt, "depth_m": d, "angle_rad": ang, "velocity_m_s": vel,
                          "force_N": f + sig * rng.standard_t(3, steps)}, metadata={"sensor_noise_N": f"{sig:.6g}"})
        files.append(p)
    return files


def test_heavy_tailed_noise_does_not_fire_the_refit(small_case, tmp_path):
    """Large residuals spread everywhere (t(3) noise) are the noise's shape, not force the model lacks: least
    squares stands (no refit), and its intervals cover."""
    v, truth, files = small_case
    data = load_sessions(_t3_sessions(v, tmp_path))
    res = calibrate(Problem(v, CLEAR, data), starts=1)
    assert res.diagnostics["robust"]["method"].startswith("off") and res.weights is None
    assert res.diagnostics["noise_shape"]["beyond_2sd_fraction"] > 0.05
    vis = res.estimates["viscosity_Pa_s"]
    assert vis["ci95"][0] < CLEAR.viscosity_Pa_s < vis["ci95"][1]


def test_protocol_advice_simulates_what_its_labels_say(small_case):
    """+10 strokes at 3x the speed move at 3x the recorded median speed (strokes move at half their nominal
    speed_m_s), 1/3 at 1/3, each over the whole route (no step cap cuts it)."""
    from vascsim.calib.protocol import PROTOCOLS, profile_speed_factor, protocol_gain

    med, adv = profile_speed_factor("strokes", 0.04, 0.005)
    assert abs(med - 0.5) < 0.02 and abs(adv - 0.25) < 0.02
    assert profile_speed_factor("push", 0.04, 0.005)[0] == pytest.approx(1.0, rel=0.01)
    v, truth, files = small_case
    pb = Problem(v, CLEAR, load_sessions(files))
    res = calibrate(pb, starts=1)
    res.held = list(res.held) + ["log_viscosity"]       # ask for the advice on the viscosity
    out = protocol_gain(pb, res, max_protocol_steps=3000)
    v_rec = out["recorded_median_speed_m_s"]
    for p, (label, kind, fac, count) in zip(out["protocols"], PROTOCOLS):
        if kind is None:
            continue
        assert p["simulated_median_speed_m_s"] == pytest.approx(fac * v_rec, rel=0.05), label
        assert p["deepest_m"] >= 0.97 * v.route_length_m, label      # the whole route, not cut
        assert 1 <= p["simulated"] <= count


def test_sandwich_equals_laplace_with_unit_weights(small_case):
    from vascsim.calib.fit import sandwich_covariance

    rng = np.random.default_rng(0)
    J = rng.normal(size=(200, 4)) * [1.0, 1e3, 1e-3, 10.0]
    np.testing.assert_allclose(sandwich_covariance(J, np.ones(200), 2.5, 7.0), 2.5 * np.linalg.inv(J.T @ J),
                               rtol=1e-9)
    w = np.ones(200)
    w[:20] = 0.3                                    # clipped samples: psi' = 0 (out of A), psi^2 = clip^2 in B
    Ji = J[20:]
    Ai = np.linalg.inv(Ji.T @ Ji)
    np.testing.assert_allclose(sandwich_covariance(J, w, 2.5, 7.0),
                               2.5 * Ai + 49.0 * Ai @ (J[:20].T @ J[:20]) @ Ai, rtol=1e-9)
    # the whole fit: Huber with an infinite threshold (every weight 1) is least squares, covariance included
    v, truth, files = small_case
    data = load_sessions(files)
    a = calibrate(Problem(v, CLEAR, data), robust="off")
    b = calibrate(Problem(v, CLEAR, data), robust="huber", huber_c=np.inf)
    assert b.diagnostics["robust"]["down_weighted"] == 0
    np.testing.assert_allclose(b.theta, a.theta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-6, atol=0)


def test_radius_accuracy_decides_which_radii_are_fitted(small_case):
    """A radius is fitted only where the data know it better than the mesh: a mesh stated at 0.01% accuracy keeps
    every radius nominal (with the reason); the default 5% fits them; a nonsense accuracy is one clear error."""
    v, truth, files = small_case
    data = load_sessions(files)
    res = calibrate(Problem(v, CLEAR, data), starts=1)
    fitted = [k for k in res.names if k.startswith("radius[") and k not in res.held]
    assert fitted and res.diagnostics["radius_accuracy"] == 0.05
    tight = calibrate(Problem(v, CLEAR, data), starts=1, radius_accuracy=1e-4)
    assert set(fitted) <= set(tight.held)
    assert all("(--radius-accuracy)" in tight.not_identifiable[k] for k in fitted)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(InputError) as e:
            calibrate(Problem(v, CLEAR, data), radius_accuracy=bad)
        assert e.value.field == "--radius-accuracy"
