"""The force model in NumPy: per-segment tables and the per-step forces (equations: docs/model.md).

This is the reference the Warp kernels are tested against, the peer of the benchmarks, and the source of
the runtime's precomputed tables. Sign convention: every force is the axial force on the catheter,
positive when it resists insertion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vascsim.core.params import MODES, Params
from vascsim.core.vessel import VesselModel

# Columns of the packed parameter array (shared with the kernels).
PARAM_COLUMNS = (
    "viscosity_Pa_s", "segment_pressure_drop_Pa", "flow_m3_s", "catheter_radius_m", "tip_radius_m",
    "tip_bend_rad", "tip_bend_length_m", "shear_coefficient", "flow_direction", "blood_density_kg_m3",
    "contact_stiffness_N_m", "contact_damping_N_s_m", "contact_smoothing_m", "friction_coefficient",
    "friction_velocity_m_s", "force_offset_N", "carreau_mu0_Pa_s", "carreau_lambda_s", "carreau_n",
)
COL = {name: i for i, name in enumerate(PARAM_COLUMNS)}
ORIENT_EPS_M = 1.0e-6   # smooths |offset| at the centreline so that its gradient exists


def pack_params(params: Params) -> np.ndarray:
    """(K,) float64 vector in PARAM_COLUMNS order."""
    return np.array([getattr(params, c) for c in PARAM_COLUMNS], dtype=np.float64)


def mode_id(mode: str) -> int:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return MODES.index(mode)


@dataclass
class SegmentTables:
    """Per-segment quantities of one parameter set (all (N,) or (N + 1,) float64).

    radius_m: corrected radius. viscosity_Pa_s: per-segment viscosity (Carreau varies it).
    resistance_Pa_s_m3: resistance of the segment with the catheter inside (paper: without).
    resistance_free_Pa_s_m3: resistance without the catheter. blood_velocity_m_s: at the catheter.
    shear_alpha_N_m, shear_beta_N_s_m2: axial force per catheter length on the catheter, alpha + beta v,
    in the insertion direction (so shear_N = -sum l (alpha + beta v)). cum_*: prefix sums over segments
    (index i holds the sum over segments < i).
    """

    radius_m: np.ndarray
    viscosity_Pa_s: np.ndarray
    resistance_Pa_s_m3: np.ndarray
    resistance_free_Pa_s_m3: np.ndarray
    blood_velocity_m_s: np.ndarray
    shear_alpha_N_m: np.ndarray
    shear_beta_N_s_m2: np.ndarray
    cum_resistance: np.ndarray
    cum_resistance_free: np.ndarray
    cum_alpha: np.ndarray
    cum_beta: np.ndarray


def segment_tables(vessel: VesselModel, params: Params | np.ndarray, mode: str = "paper",
                   radius_correction=None, viscosity_model: str | None = None) -> SegmentTables:
    """Tables of one parameter set. ``radius_correction``: (N,) relative, R = R0 (1 + c)."""
    pv = pack_params(params) if isinstance(params, Params) else np.asarray(params, dtype=np.float64)
    if viscosity_model is None:
        viscosity_model = params.viscosity_model if isinstance(params, Params) else "newtonian"
    m = mode_id(mode)
    n = vessel.segment_count
    c = np.zeros(n) if radius_correction is None else np.asarray(radius_correction, dtype=np.float64)
    R = vessel.segment_radius_m * (1.0 + c)
    L = vessel.segment_length_m
    eta0, dp, Q = pv[COL["viscosity_Pa_s"]], pv[COL["segment_pressure_drop_Pa"]], pv[COL["flow_m3_s"]]
    a = pv[COL["catheter_radius_m"]]
    k = pv[COL["shear_coefficient"]]
    fd = pv[COL["flow_direction"]]
    if m == 0:
        eta = np.full(n, eta0)
        rh = 8.0 * eta * L / (math.pi * R ** 4)
        rh0 = rh
        u = fd * dp * (R * R - a * a) / (4.0 * eta * L)
        alpha = k * eta * u
        beta = -k * eta
    else:
        if viscosity_model == "carreau":
            mu0, lam, nn = pv[COL["carreau_mu0_Pa_s"]], pv[COL["carreau_lambda_s"]], pv[COL["carreau_n"]]
            gamma = 4.0 * Q / (math.pi * R ** 3)
            eta = eta0 + (mu0 - eta0) * (1.0 + (lam * gamma) ** 2) ** ((nn - 1.0) / 2.0)
        else:
            eta = np.full(n, eta0)
        lnk = np.log(R / a)
        D = R ** 4 - a ** 4 - (R * R - a * a) ** 2 / lnk
        rh = 8.0 * eta * L / (math.pi * D)
        rh0 = 8.0 * eta * L / (math.pi * R ** 4)
        u = fd * 2.0 * Q * (R * R - a * a) / (math.pi * R ** 4)
        g = 0.5 * math.pi * (-2.0 * a * a + (R * R - a * a) / lnk)
        qc = 2.0 * math.pi * ((R * R - a * a) / 4.0 - a * a * lnk / 2.0) / lnk
        on = 1.0 if k != 0.0 else 0.0
        alpha = on * 8.0 * eta * g * fd * Q / (math.pi * D)
        beta = -on * (8.0 * eta * g * qc / (math.pi * D) + 2.0 * math.pi * eta / lnk)
    cz = lambda x: np.concatenate([[0.0], np.cumsum(x)])  # noqa: E731
    return SegmentTables(R, eta, rh, rh0, u, alpha, beta, cz(rh), cz(rh0), cz(L * alpha), cz(L * beta))


def curvature_grid(vessel: VesselModel) -> tuple[float, np.ndarray, np.ndarray]:
    """Bishop curvatures resampled on a uniform arc-length grid: (1 / spacing in 1/m, k1 (G,), k2 (G,)).

    A uniform grid makes the per-step lookup O(1) (index = floor(depth / spacing)) in every evaluator.
    """
    g = max(64, 2 * len(vessel.centreline_s_m))
    s = np.linspace(0.0, vessel.route_length_m, g)
    return ((g - 1) / vessel.route_length_m, np.interp(s, vessel.centreline_s_m, vessel.kappa_normal_1_m),
            np.interp(s, vessel.centreline_s_m, vessel.kappa_binormal_1_m))


def _interp_grid(inv_ds: float, arr: np.ndarray, d: np.ndarray) -> np.ndarray:
    x = d * inv_ds
    j = np.clip(np.floor(x).astype(np.int64), 0, len(arr) - 2)
    w = np.clip(x - j, 0.0, 1.0)
    return arr[j] + w * (arr[j + 1] - arr[j])


def local_radius(vessel: VesselModel, R: np.ndarray, d: np.ndarray):
    """Wall radius at depth d: piecewise linear through the segment midpoints; returns (R_loc, dR/ds)."""
    mid = vessel.segment_start_m + 0.5 * vessel.segment_length_m
    j = np.clip(np.searchsorted(mid, d, side="right") - 1, 0, len(mid) - 2)
    w = (d - mid[j]) / (mid[j + 1] - mid[j])
    slope = (R[j + 1] - R[j]) / (mid[j + 1] - mid[j])
    inside = (d >= mid[0]) & (d <= mid[-1])
    w = np.clip(w, 0.0, 1.0)
    return R[j] + w * (R[j + 1] - R[j]), np.where(inside, slope, 0.0)


def contact_force(pv: np.ndarray, R_loc, dR, k1, k2, angle, v):
    """(axial contact force N, normal force N) of the tip ball against the wall."""
    rt, phi, lb = pv[COL["tip_radius_m"]], pv[COL["tip_bend_rad"]], pv[COL["tip_bend_length_m"]]
    kc, cd, h = pv[COL["contact_stiffness_N_m"]], pv[COL["contact_damping_N_s_m"]], pv[COL["contact_smoothing_m"]]
    mu, veps = pv[COL["friction_coefficient"]], pv[COL["friction_velocity_m_s"]]
    sp = math.sin(phi)
    ox = lb * sp * np.cos(angle) - 0.5 * lb * lb * k1
    oy = lb * sp * np.sin(angle) - 0.5 * lb * lb * k2
    on = np.sqrt(ox * ox + oy * oy + ORIENT_EPS_M ** 2)
    delta = on + rt - R_loc
    pen = np.where(delta <= 0, 0.0, np.where(delta < h, kc * delta * delta / (2 * h), kc * (delta - 0.5 * h)))
    act = np.clip(delta / h, 0.0, 1.0)
    fn = np.maximum(pen + cd * act * (-dR * v), 0.0)
    ex = sp * np.cos(angle) - lb * k1
    ey = sp * np.sin(angle) - lb * k2
    cosang = (ox * ex + oy * ey) / on
    axial = fn * (cosang - dR) / np.sqrt(1.0 + dR * dR) + mu * fn * np.tanh(v / veps)
    return axial, fn


def forces(vessel: VesselModel, params: Params, depth_m, velocity_m_s, angle_rad=None, mode: str = "paper",
           radius_correction=None) -> dict[str, np.ndarray]:
    """Vectorised forces for arrays of any shape (one parameter set). Keys as in the simulate CSV."""
    d = np.asarray(depth_m, dtype=np.float64)
    v = np.asarray(velocity_m_s, dtype=np.float64)
    ang = np.zeros_like(d) if angle_rad is None else np.asarray(angle_rad, dtype=np.float64)
    pv = pack_params(params)
    tb = segment_tables(vessel, params, mode, radius_correction)
    seg = vessel.segment_index(d)
    out_of = seg < 0
    i = np.where(out_of, 0, seg)
    dd = np.where(out_of, 0.0, d)
    vv = np.where(out_of, 0.0, v)
    a = pv[COL["catheter_radius_m"]]
    eta = tb.viscosity_Pa_s[i]
    vrel = tb.blood_velocity_m_s[i] - vv
    drag = -6.0 * math.pi * eta * a * vrel
    if mode == "physical":
        re = pv[COL["blood_density_kg_m3"]] * np.abs(vrel) * 2.0 * a / eta
        drag = drag * (1.0 + 0.15 * re ** 0.687)
    ls = dd - vessel.segment_start_m[i]
    shear = -(tb.cum_alpha[i] + tb.cum_beta[i] * vv + ls * (tb.shear_alpha_N_m[i] + tb.shear_beta_N_s_m2[i] * vv))
    inv_ds, g1, g2 = curvature_grid(vessel)
    k1 = _interp_grid(inv_ds, g1, dd)
    k2 = _interp_grid(inv_ds, g2, dd)
    R_loc, dR = local_radius(vessel, tb.radius_m, dd)
    contact, fn = contact_force(pv, R_loc, dR, k1, k2, ang, vv)
    total_rh = tb.cum_resistance[i + 1] + (tb.cum_resistance_free[-1] - tb.cum_resistance_free[i + 1])
    z = lambda x: np.where(out_of, 0.0, x)  # noqa: E731
    force = drag + shear + contact + pv[COL["force_offset_N"]]
    return {
        "segment": seg,
        "resistance_Pa_s_m3": z(tb.resistance_Pa_s_m3[i]),
        "total_resistance_Pa_s_m3": z(total_rh),
        "blood_velocity_m_s": z(tb.blood_velocity_m_s[i]),
        "relative_velocity_m_s": z(vrel),
        "drag_N": z(drag),
        "shear_N": z(shear),
        "contact_N": z(contact),
        "contact_normal_N": z(fn),
        "force_N": z(force),
        "out_of_vessel": out_of,
    }
