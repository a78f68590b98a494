"""The walking kernels (kernels/walk.py): chunks, parameter sets, buffer rows, weights, finite differences."""

import numpy as np
import pytest

from vascsim.core import forcemodel as FM
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels.simulator import Simulator, motion_batch


@pytest.fixture(scope="module")
def narrow_vessel():
    """A curved vessel narrow enough that the tip touches the wall on most steps (every contact branch)."""
    from vascsim.geometry.synth import synth_vessel

    sv = synth_vessel("curved")
    return VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30) * 0.45, name="narrow")


def _data(vessel, B=4, T=240, seed=3):
    d, ang = motion_batch("strokes", B, T, 5e-3, vessel, seed=seed)
    vel = np.gradient(d, 5e-3, axis=1)
    d[0, -5:] = 1.0          # beyond the route
    d[1, 7] = -1e-3          # before it
    vel[-1, 11] = np.nan     # undefined velocity
    return d, vel, ang


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_walking_forces_equal_rollout(device, narrow_vessel, paper_vessel, mode):
    for vessel in (narrow_vessel, paper_vessel):
        d, vel, ang = _data(vessel)
        sim = Simulator(vessel, Params(contact_damping_N_s_m=0.1), mode, device=device, dtype=np.float64)
        corr = np.linspace(-0.03, 0.03, 30)
        ref = sim.rollout(d, vel, ang, radius_correction=corr)
        for chunk in (None, 1, 37):
            import warp as wp

            pk = sim.pack()
            pw, cw = sim.array(pk), sim.array(corr[None])
            _, rec = sim.launch_records(pw, cw)
            f = sim.launch_walk_force(rec, pw, sim.time_major(d), sim.time_major(vel), sim.time_major(ang),
                                      chunk=chunk).numpy().T
            wp.synchronize()
            np.testing.assert_allclose(f, ref.force_N, rtol=1e-13, atol=1e-18)
        if vessel is narrow_vessel:
            assert (ref.contact_normal_N > 0).mean() > 0.5


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_fused_gradient_of_several_sets_equals_each_set_alone(device, narrow_vessel, mode):
    """P parameter sets on consecutive blocks of insertions, any chunk and buffer rows, per-step weights: each
    set's loss and gradient equal its own launch and 2 J^T W r of the Gauss-Newton pass."""
    d, vel, ang = _data(narrow_vessel, B=6)
    vel = np.nan_to_num(vel)
    rows = [Params(contact_damping_N_s_m=0.1, viscosity_Pa_s=3e-3), Params(contact_damping_N_s_m=0.05),
            Params(friction_coefficient=0.3, tip_bend_rad=0.5)]
    corr = np.stack([np.linspace(-0.02, 0.02, 30), np.zeros(30), np.linspace(0.03, -0.01, 30)])
    sim = Simulator(narrow_vessel, Params(), mode, device=device, dtype=np.float64)
    meas = sim.rollout(d, vel, ang, params=rows[0]).force_N * 0.9 + 1e-4
    w = np.random.default_rng(1).uniform(0.5, 2.0, d.shape)
    alone = [sim.fused_loss_and_grad(d[2 * k:2 * k + 2], meas[2 * k:2 * k + 2], vel[2 * k:2 * k + 2],
                                     ang[2 * k:2 * k + 2], weight=w[2 * k:2 * k + 2], params=rows[k],
                                     radius_correction=corr[k]) for k in range(3)]
    l0 = np.array([a[0] for a in alone])
    gp0 = np.concatenate([a[1] for a in alone])
    gc0 = np.concatenate([a[2] for a in alone])
    for chunk, groups in ((None, None), (50, 2)):
        pk = sim.pack(rows)
        pw, cw = sim.array(pk, requires_grad=True), sim.array(corr, requires_grad=True)
        tm = sim.time_major
        loss, gp, gc = sim.walk_loss_grad(pw, cw, tm(d), tm(vel), tm(ang), tm(meas), tm(w), chunk=chunk,
                                          groups=groups)
        np.testing.assert_allclose(loss.numpy(), l0, rtol=1e-13)
        np.testing.assert_allclose(gp.numpy(), gp0, rtol=1e-11, atol=1e-13 * np.abs(gp0).max())
        np.testing.assert_allclose(gc.numpy(), gc0, rtol=1e-11, atol=1e-13 * np.abs(gc0).max())
    _, _, jtr = sim.gauss_newton(d, meas, vel, ang, weight=w, params=rows, radius_correction=corr)
    np.testing.assert_allclose(2 * jtr[:, :len(FM.PARAM_COLUMNS)], gp0, rtol=1e-10, atol=1e-12 * np.abs(gp0).max())
    assert np.count_nonzero(gp0[:, FM.COL["contact_stiffness_N_m"]]) == 3


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_fused_gradient_matches_central_differences(device, narrow_vessel, mode):
    d, vel, ang = _data(narrow_vessel, B=2, T=200, seed=5)
    vel = np.nan_to_num(vel)
    p = Params(contact_damping_N_s_m=0.1)
    sim = Simulator(narrow_vessel, p, mode, device=device, dtype=np.float64)
    corr = np.linspace(-0.02, 0.02, 30)[None, :]
    meas = sim.rollout(d, vel, ang).force_N * 0.9 + 1e-4
    loss, gp, gc = sim.fused_loss_and_grad(d, meas, vel, ang, radius_correction=corr)

    def L(row, c):
        f = sim.fused_forces(d, vel, ang, params=row, radius_correction=c)
        return float(((f - meas) ** 2).sum())

    row = FM.pack_params(p)
    cols = ["viscosity_Pa_s", "catheter_radius_m", "tip_radius_m", "tip_bend_rad", "tip_bend_length_m",
            "contact_stiffness_N_m", "contact_damping_N_s_m", "contact_smoothing_m", "friction_coefficient",
            "friction_velocity_m_s", "force_offset_N", "shear_coefficient",
            "segment_pressure_drop_Pa" if mode == "paper" else "flow_m3_s"]
    for name in cols:
        j = FM.COL[name]
        h = 1e-6 * (abs(row[j]) or 1e-3)
        rp, rm = row.copy(), row.copy()
        rp[j] += h
        rm[j] -= h
        fd = (L(rp, corr) - L(rm, corr)) / (2 * h)
        assert gp[0, j] == pytest.approx(fd, rel=1e-5, abs=1e-12 * abs(loss) / h), name
    for i in (0, 9, 14, 29):
        cp, cm = corr.copy(), corr.copy()
        cp[0, i] += 1e-7
        cm[0, i] -= 1e-7
        fd = (L(row, cp) - L(row, cm)) / 2e-7
        assert gc[0, i] == pytest.approx(fd, rel=1e-5, abs=1e-14), i


def test_fused_float32_close_to_float64(device, paper_vessel):
    d, vel, ang = _data(paper_vessel, B=8, T=300, seed=9)
    vel = np.nan_to_num(vel)
    f64 = Simulator(paper_vessel, Params(), "paper", device=device, dtype=np.float64).fused_forces(d, vel, ang)
    f32 = Simulator(paper_vessel, Params(), "paper", device=device, dtype=np.float32).fused_forces(d, vel, ang)
    assert np.abs(f32 - f64).max() < 1e-5 * np.abs(f64).max()


def test_parameter_sets_must_split_the_insertions(paper_vessel):
    from vascsim.core.errors import InputError

    sim = Simulator(paper_vessel, Params())
    with pytest.raises(InputError, match="do not split"):
        sim.fused_forces(np.zeros((3, 4)), np.zeros((3, 4)), params=[Params(), Params()])


def test_calibrate_on_a_missing_cuda_device_is_a_one_line_error(tmp_path):
    import subprocess
    import sys

    import warp as wp

    from vascsim.calib.synth import synth_sessions

    wp.init()
    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA device")
    v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 8), 12e-3)
    v.save(tmp_path / "vessel.json")
    synth_sessions(v, Params(), tmp_path, insertions=1, sample_rate_hz=50.0)
    r = subprocess.run([sys.executable, "-m", "vascsim", "calibrate", "--vessel", str(tmp_path / "vessel.json"),
                        "--data", str(tmp_path / "session_000.csv"), "--out", str(tmp_path / "m.json"),
                        "--device", "cuda"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [x for x in r.stderr.strip().splitlines() if x.strip()]
    assert "CUDA" in lines[-1] and "device" in lines[-1] and "Traceback" not in r.stderr
