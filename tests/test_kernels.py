import math

import numpy as np
import pytest

from vascsim.core import forcemodel as FM
from vascsim.core.errors import InputError
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels.simulator import Simulator, motion_batch

P_CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)  # the tip never touches a 3 mm vessel


def straight(radius=3e-3, n=10, length=15e-3):
    return VesselModel.straight(np.full(n, radius), length)


def test_analytic_paper_mode_float64(device):
    v = straight()
    p = P_CLEAR
    sim = Simulator(v, p, "paper", device=device, dtype=np.float64)
    d = np.array([[7.2e-3]])
    vel = np.array([[0.01]])
    f = sim.rollout(d, vel)
    R, L, a, eta, dp = 3e-3, 1.5e-3, p.catheter_radius_m, p.viscosity_Pa_s, p.segment_pressure_drop_Pa
    rh = 8 * eta * L / (math.pi * R ** 4)
    u = dp / (4 * eta * L) * (R * R - a * a)
    assert f.segment[0, 0] == 4
    assert f.resistance_Pa_s_m3[0, 0] == pytest.approx(rh, rel=1e-12)
    assert f.total_resistance_Pa_s_m3[0, 0] == pytest.approx(10 * rh, rel=1e-12)
    assert f.blood_velocity_m_s[0, 0] == pytest.approx(u, rel=1e-12)
    assert f.drag_N[0, 0] == pytest.approx(-6 * math.pi * eta * a * (u - 0.01), rel=1e-12)
    k = p.shear_coefficient
    assert f.shear_N[0, 0] == pytest.approx(k * eta * (0.01 * 7.2e-3 - 7.2e-3 * u), rel=1e-10)
    assert f.contact_N[0, 0] == 0.0


def test_float32_matches_float64(device, paper_vessel):
    d, ang = motion_batch("strokes", 3, 400, 5e-3, paper_vessel, seed=1)
    f64 = Simulator(paper_vessel, Params(), "paper", device=device, dtype=np.float64).rollout(d, None, ang, dt_s=5e-3)
    f32 = Simulator(paper_vessel, Params(), "paper", device=device, dtype=np.float32).rollout(d, None, ang, dt_s=5e-3)
    clear = f64.contact_normal_N == 0
    np.testing.assert_allclose(f32.drag_N[clear], f64.drag_N[clear], rtol=2e-5, atol=1e-12)
    np.testing.assert_allclose(f32.resistance_Pa_s_m3, f64.resistance_Pa_s_m3, rtol=1e-6)


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_kernels_match_numpy_reference(device, paper_vessel, curved_vessel, mode):
    for vessel in (paper_vessel, curved_vessel):
        d, ang = motion_batch("random", 4, 300, 5e-3, vessel, seed=2)
        vel = np.gradient(d, 5e-3, axis=1)
        f = Simulator(vessel, Params(), mode, device=device, dtype=np.float64).rollout(d, vel, ang)
        ref = FM.forces(vessel, Params(), d, vel, ang, mode=mode)
        for k in ("drag_N", "shear_N", "contact_N", "force_N", "total_resistance_Pa_s_m3"):
            np.testing.assert_allclose(getattr(f, k), ref[k], rtol=1e-10, atol=1e-15)


def test_series_pressure_drops_sum_to_q_times_total_resistance():
    v = straight(n=6)
    p = Params(flow_m3_s=5e-6)
    tb = FM.segment_tables(v, p, "physical")
    dps = p.flow_m3_s * tb.resistance_free_Pa_s_m3
    assert dps.sum() == pytest.approx(p.flow_m3_s * tb.cum_resistance_free[-1], rel=1e-12)


def test_annulus_tends_to_poiseuille_as_catheter_vanishes():
    v = straight(n=4)
    rels = []
    for a in (1e-4, 1e-6, 1e-9, 1e-30):
        tb = FM.segment_tables(v, Params(catheter_radius_m=a), "physical")
        rel = tb.resistance_Pa_s_m3[0] / tb.resistance_free_Pa_s_m3[0] - 1
        # to leading order the excess is 1 / (ln(R/a) - 1): it vanishes, logarithmically slowly
        assert rel == pytest.approx(1 / (math.log(3e-3 / a) - 1), rel=0.02)
        rels.append(rel)
    assert np.all(np.diff(rels) < 0) and rels[-1] < 0.02


def test_low_reynolds_drag_is_stokes(device):
    v = straight()
    p = P_CLEAR.replace(flow_m3_s=0.0, viscosity_Pa_s=1.0)  # Re << 1
    f = Simulator(v, p, "physical", device=device, dtype=np.float64).rollout([[5e-3]], [[1e-3]])
    stokes = 6 * math.pi * 1.0 * p.catheter_radius_m * 1e-3
    re = p.blood_density_kg_m3 * 1e-3 * 2 * p.catheter_radius_m / 1.0
    assert re < 0.01
    assert f.drag_N[0, 0] == pytest.approx(stokes, rel=0.15 * re ** 0.687 * 1.01)
    assert f.drag_N[0, 0] == pytest.approx(stokes * (1 + 0.15 * re ** 0.687), rel=1e-9)


def test_contact_zero_when_clear_and_monotone_in_penetration(device):
    radii = np.linspace(2.6e-3, 1.8e-3, 30)
    p = Params(contact_damping_N_s_m=0.0, friction_coefficient=0.0)
    fns = []
    for r in radii:
        v = straight(radius=r)
        f = Simulator(v, p, "paper", device=device, dtype=np.float64).rollout([[5e-3]], [[0.0]])
        fns.append(f.contact_normal_N[0, 0])
    fns = np.array(fns)
    reach = p.tip_bend_length_m * math.sin(p.tip_bend_rad) + p.tip_radius_m
    assert np.all(fns[radii > reach + 1e-6] == 0)
    assert np.all(np.diff(fns) >= 0) and fns[-1] > 0


def test_out_of_vessel_and_nan_are_flagged(device, paper_vessel):
    sim = Simulator(paper_vessel, Params(), device=device)
    f = sim.rollout([[-1e-3, 0.02, 1.0, np.nan]], [[0.0, 0.0, 0.0, 0.0]])
    assert list(f.segment[0]) == [-1, f.segment[0, 1], -1, -1]
    assert f.flags[0, 0] & 1 and f.flags[0, 2] & 1 and f.flags[0, 3] & 1
    assert f.force_N[0, 0] == 0 and f.force_N[0, 2] == 0


def test_bad_inputs():
    sim = Simulator(straight(), Params())
    with pytest.raises(InputError, match="does not match"):
        sim.rollout(np.zeros((2, 5)), np.zeros((2, 4)))
    with pytest.raises(InputError, match="radius_correction"):
        sim.rollout(np.zeros((1, 5)), np.zeros((1, 5)), radius_correction=np.zeros(3))
    with pytest.raises(InputError, match="> -1"):
        sim.rollout(np.zeros((1, 5)), np.zeros((1, 5)), radius_correction=np.full(10, -1.5))


def _params_of(row):
    return Params(**{c: float(row[j]) for j, c in enumerate(FM.PARAM_COLUMNS)})


def _reference_forces(vessel, row, corr, d, vel, ang, mode):
    """The float64 NumPy model (core/forcemodel.py) at a packed row and radius corrections."""
    return FM.forces(vessel, _params_of(row), d, vel, ang, mode=mode, radius_correction=corr)["force_N"]


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_gradients_match_central_differences_of_the_numpy_model(device, paper_vessel, mode):
    d, ang = motion_batch("strokes", 2, 200, 5e-3, paper_vessel, seed=3)
    vel = np.gradient(d, 5e-3, axis=1)
    p = Params(contact_damping_N_s_m=0.1)
    sim = Simulator(paper_vessel, p, mode, device=device, dtype=np.float64)
    meas = sim.rollout(d, vel, ang).force_N * 0.9 + 1e-4
    corr = np.linspace(-0.02, 0.02, 30)
    loss, gp, gc = sim.fused_loss_and_grad(d, meas, vel, ang, radius_correction=corr)
    row = FM.pack_params(p)

    def L(row, c):
        return float(((_reference_forces(paper_vessel, row, c, d, vel, ang, mode) - meas) ** 2).sum())

    assert loss == pytest.approx(L(row, corr), rel=1e-12)
    cols = ["viscosity_Pa_s", "contact_stiffness_N_m", "contact_damping_N_s_m", "friction_coefficient",
            "segment_pressure_drop_Pa" if mode == "paper" else "flow_m3_s"]
    for name in cols:
        j = FM.COL[name]
        h = 1e-5 * row[j]
        rp, rm = row.copy(), row.copy()
        rp[j] += h
        rm[j] -= h
        fd = (L(rp, corr) - L(rm, corr)) / (2 * h)
        assert gp[0, j] == pytest.approx(fd, rel=1e-5, abs=1e-12 * abs(loss) / h), name
    for i in (0, 14, 20, 27):
        cp, cm = corr.copy(), corr.copy()
        cp[i] += 1e-7
        cm[i] -= 1e-7
        fd = (L(row, cp) - L(row, cm)) / 2e-7
        assert gc[0, i] == pytest.approx(fd, rel=1e-5, abs=1e-14), i


def test_warp_gradcheck(device):
    import warp as wp
    import warp.autograd  # noqa: F401

    from vascsim.kernels.tables import TABLE_NAMES, segment_tables_kernel

    v = straight(n=5)
    sim = Simulator(v, P_CLEAR, "paper", device=device, dtype=np.float64)
    pw = sim.array(sim.pack(), requires_grad=True)
    cw = sim.array(np.full((1, 5), 0.01), requires_grad=True)
    tabs = {k: wp.zeros((1, 6 if k.startswith("cum") else 5), dtype=wp.float64, device=sim.device, requires_grad=True)
            for k in TABLE_NAMES}
    ok = wp.autograd.gradcheck(segment_tables_kernel, dim=1,
                               inputs=[sim.model.seg_length, sim.model.radius0, 0, 0, pw, cw],
                               outputs=list(tabs.values()), eps=1e-7, atol=1e-4, rtol=1e-4,
                               raise_exception=False, show_summary=False, device=sim.device)
    assert ok


def test_parameter_batch_broadcasts(device, paper_vessel):
    d, ang = motion_batch("push", 4, 100, 5e-3, paper_vessel)
    rows = [Params(viscosity_Pa_s=3e-3), Params(viscosity_Pa_s=4e-3)]
    sim = Simulator(paper_vessel, Params(), device=device, dtype=np.float64)
    f = sim.rollout(d, None, ang, dt_s=5e-3, params=rows)
    f0 = sim.rollout(d[2:3], None, ang[2:3], dt_s=5e-3, params=rows[0])
    f1 = sim.rollout(d[1:2], None, ang[1:2], dt_s=5e-3, params=rows[1])
    np.testing.assert_allclose(f.force_N[2], f0.force_N[0])
    np.testing.assert_allclose(f.force_N[1], f1.force_N[0])


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_gauss_newton_pieces_match_the_jacobian_and_central_differences(device, curved_vessel, mode):
    """The per-sample Jacobian against central differences of the NumPy model (every parameter column a fit
    can free, and radius corrections), and the fused J^T W J, J^T W r against that Jacobian: weights, two
    parameter sets on consecutive blocks of insertions, steps beyond the route (zero rows)."""
    vessel = curved_vessel.with_radii(curved_vessel.segment_radius_m * 0.45)   # the tip touches the wall often
    d, ang = motion_batch("strokes", 4, 150, 5e-3, vessel, seed=7)
    vel = np.gradient(d, 5e-3, axis=1)
    d[0, -5:] = 1.0
    p = Params(contact_damping_N_s_m=0.1)
    sim = Simulator(vessel, p, mode, device=device, dtype=np.float64)
    rows = np.stack([FM.pack_params(p), FM.pack_params(p.replace(viscosity_Pa_s=3e-3, friction_coefficient=0.2))])
    corr = np.stack([np.linspace(-0.03, 0.03, 30), np.linspace(0.02, -0.02, 30)])
    J = sim.jacobian(d[:2], vel[:2], ang[:2], params=rows[0], radius_correction=corr[0])
    assert np.all(J[0, -5:] == 0)
    K = len(FM.PARAM_COLUMNS)
    cols = ["viscosity_Pa_s", "contact_stiffness_N_m", "friction_coefficient", "shear_coefficient", "force_offset_N",
            "tip_bend_rad", "catheter_radius_m", "segment_pressure_drop_Pa" if mode == "paper" else "flow_m3_s"]
    fmax = np.abs(_reference_forces(vessel, rows[0], corr[0], d[:2], vel[:2], ang[:2], mode)).max()
    for name in cols:
        j = FM.COL[name]
        h = 1e-5 * (abs(rows[0, j]) or 1e-3)
        rp, rm = rows[0].copy(), rows[0].copy()
        rp[j] += h
        rm[j] -= h
        fd = (_reference_forces(vessel, rp, corr[0], d[:2], vel[:2], ang[:2], mode)
              - _reference_forces(vessel, rm, corr[0], d[:2], vel[:2], ang[:2], mode)) / (2 * h)
        # atol: the differences' round-off (eps |F| / h)
        np.testing.assert_allclose(J[..., j], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max() + 1e-15 * fmax / h,
                                   err_msg=name)
    assert np.abs(J[..., FM.COL["contact_stiffness_N_m"]]).max() > 0
    for i in (0, 13, 29):
        cp, cm = corr[0].copy(), corr[0].copy()
        cp[i] += 1e-7
        cm[i] -= 1e-7
        fd = (_reference_forces(vessel, rows[0], cp, d[:2], vel[:2], ang[:2], mode)
              - _reference_forces(vessel, rows[0], cm, d[:2], vel[:2], ang[:2], mode)) / 2e-7
        np.testing.assert_allclose(J[..., K + i], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max() + 1e-15 * fmax / 1e-7,
                                   err_msg=i)
    meas = _reference_forces(vessel, rows[0], corr[0], d, vel, ang, mode) * 0.9 + 1e-4
    w = np.random.default_rng(2).uniform(0.5, 2.0, d.shape)
    loss, jtj, jtr = sim.gauss_newton(d, meas, vel, ang, weight=w, params=rows, radius_correction=corr)
    for k in range(2):
        sl = slice(2 * k, 2 * k + 2)
        Jk = sim.jacobian(d[sl], vel[sl], ang[sl], params=rows[k], radius_correction=corr[k]).reshape(-1, K + 30)
        r = (sim.fused_forces(d[sl], vel[sl], ang[sl], params=rows[k], radius_correction=corr[k]) - meas[sl]).ravel()
        wk = w[sl].ravel()
        assert loss[k] == pytest.approx(float(wk @ (r * r)), rel=1e-12)
        ref = Jk.T @ (Jk * wk[:, None])
        np.testing.assert_allclose(jtj[k], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
        np.testing.assert_allclose(jtr[k], Jk.T @ (wk * r), rtol=1e-10, atol=1e-12 * np.abs(Jk.T @ (wk * r)).max())
