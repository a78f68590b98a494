"""Per-segment tables of each parameter set and the records the walking kernels read (docs/model.md).

``segment_tables_kernel`` is differentiable (wp.Tape): the calibration's chain from the local gradients of
the steps to the parameters runs through it (kernels/jacobian.py). Parameter rows are packed in
core.forcemodel.PARAM_COLUMNS order, read by name through the ``C_*`` constants. Scalars are generic.
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout (vascsim._env: quiet init)

from vascsim.core.forcemodel import COL  # noqa: E402
from vascsim.kernels.launch import launch  # noqa: E402

wp.set_module_options({"enable_backward": True})

C_ETA = wp.constant(COL["viscosity_Pa_s"])
C_DP = wp.constant(COL["segment_pressure_drop_Pa"])
C_Q = wp.constant(COL["flow_m3_s"])
C_A = wp.constant(COL["catheter_radius_m"])
C_RT = wp.constant(COL["tip_radius_m"])
C_PHI = wp.constant(COL["tip_bend_rad"])
C_LB = wp.constant(COL["tip_bend_length_m"])
C_K = wp.constant(COL["shear_coefficient"])
C_FD = wp.constant(COL["flow_direction"])
C_RHO = wp.constant(COL["blood_density_kg_m3"])
C_KC = wp.constant(COL["contact_stiffness_N_m"])
C_CD = wp.constant(COL["contact_damping_N_s_m"])
C_H = wp.constant(COL["contact_smoothing_m"])
C_MU = wp.constant(COL["friction_coefficient"])
C_VEPS = wp.constant(COL["friction_velocity_m_s"])
C_OFF = wp.constant(COL["force_offset_N"])
C_MU0 = wp.constant(COL["carreau_mu0_Pa_s"])
C_LAM = wp.constant(COL["carreau_lambda_s"])
C_NN = wp.constant(COL["carreau_n"])

# the tables segment_tables_kernel writes, in its output order
TABLE_NAMES = ("radius", "eta", "rh", "u", "alpha", "beta", "cum_rh", "cum_rh0", "cum_alpha", "cum_beta")


@wp.kernel
def segment_tables_kernel(
    # Model:
    seg_length: wp.array(dtype=Any),
    radius0: wp.array(dtype=Any),
    mode: int,
    carreau: int,
    # Data in:
    params_in: wp.array2d(dtype=Any),
    correction_in: wp.array2d(dtype=Any),
    # Data out:
    radius_out: wp.array2d(dtype=Any),
    eta_out: wp.array2d(dtype=Any),
    rh_out: wp.array2d(dtype=Any),
    u_out: wp.array2d(dtype=Any),
    alpha_out: wp.array2d(dtype=Any),
    beta_out: wp.array2d(dtype=Any),
    cum_rh_out: wp.array2d(dtype=Any),
    cum_rh0_out: wp.array2d(dtype=Any),
    cum_alpha_out: wp.array2d(dtype=Any),
    cum_beta_out: wp.array2d(dtype=Any),
):
    """One thread per table row g (a parameter set, or a replica of one: row g uses parameter row g % P):
    per-segment tables and their prefix sums (N is small)."""
    row = wp.tid()
    p = row % params_in.shape[0]
    n = seg_length.shape[0]
    crow = row % correction_in.shape[0]
    eta0 = params_in[p, C_ETA]
    a = params_in[p, C_A]
    fd = params_in[p, C_FD]
    k = params_in[p, C_K]
    q = params_in[p, C_Q]
    one = type(eta0)(1.0)
    pi = type(eta0)(wp.pi)
    s_rh = eta0 * type(eta0)(0.0)
    s_rh0 = s_rh
    s_al = s_rh
    s_be = s_rh
    cum_rh_out[row, 0] = s_rh
    cum_rh0_out[row, 0] = s_rh
    cum_alpha_out[row, 0] = s_rh
    cum_beta_out[row, 0] = s_rh
    for i in range(n):
        L = seg_length[i]
        R = radius0[i] * (one + correction_in[crow, i])
        R2 = R * R
        R4 = R2 * R2
        eta = eta0
        rh = eta0 * type(eta0)(0.0)
        rh0 = rh
        u = rh
        al = rh
        be = rh
        if mode == 0:
            rh = type(eta0)(8.0) * eta * L / (pi * R4)
            rh0 = rh
            u = fd * params_in[p, C_DP] * (R2 - a * a) / (type(eta0)(4.0) * eta * L)
            al = k * eta * u
            be = -k * eta
        else:
            if carreau != 0:
                gam = type(eta0)(4.0) * q / (pi * R2 * R)
                lg = params_in[p, C_LAM] * gam
                eta = eta0 + (params_in[p, C_MU0] - eta0) * wp.pow(one + lg * lg, (params_in[p, C_NN] - one) * type(eta0)(0.5))
            lnk = wp.log(R / a)
            a2 = a * a
            D = R4 - a2 * a2 - (R2 - a2) * (R2 - a2) / lnk
            rh = type(eta0)(8.0) * eta * L / (pi * D)
            rh0 = type(eta0)(8.0) * eta * L / (pi * R4)
            u = fd * type(eta0)(2.0) * q * (R2 - a2) / (pi * R4)
            g = type(eta0)(0.5) * pi * (type(eta0)(-2.0) * a2 + (R2 - a2) / lnk)
            qc = type(eta0)(2.0) * pi * ((R2 - a2) * type(eta0)(0.25) - a2 * lnk * type(eta0)(0.5)) / lnk
            on = one
            if k == type(eta0)(0.0):
                on = type(eta0)(0.0)
            al = on * type(eta0)(8.0) * eta * g * fd * q / (pi * D)
            be = -on * (type(eta0)(8.0) * eta * g * qc / (pi * D) + type(eta0)(2.0) * pi * eta / lnk)
        radius_out[row, i] = R
        eta_out[row, i] = eta
        rh_out[row, i] = rh
        u_out[row, i] = u
        alpha_out[row, i] = al
        beta_out[row, i] = be
        s_rh = s_rh + rh
        s_rh0 = s_rh0 + rh0
        s_al = s_al + L * al
        s_be = s_be + L * be
        cum_rh_out[row, i + 1] = s_rh
        cum_rh0_out[row, i + 1] = s_rh0
        cum_alpha_out[row, i + 1] = s_al
        cum_beta_out[row, i + 1] = s_be


def launch_tables(model, params, correction, requires_grad=False) -> dict:
    """Tables of P parameter rows (P, K) with radius corrections (P or 1, N): dict TABLE_NAMES -> (P, N) or
    (P, N + 1) arrays (cum_*: prefix sums). One thread per parameter row."""
    P, n = params.shape[0], model.seg_length.shape[0]
    tabs = {}
    for name in TABLE_NAMES:
        width = n + 1 if name.startswith("cum_") else n
        # every entry is written by the kernel (their gradients start at 0)
        tabs[name] = wp.empty((P, width), dtype=params.dtype, device=params.device, requires_grad=requires_grad)
    launch(segment_tables_kernel, dim=P,
              inputs=[model.seg_length, model.radius0, model.mode, model.carreau, params, correction],
              outputs=[tabs[k] for k in TABLE_NAMES], device=params.device)
    return tabs


@wp.kernel(enable_backward=False)
def pack_records_kernel(
    # Model:
    seg_edges: wp.array(dtype=Any),
    seg_mid: wp.array(dtype=Any),
    # Data in:
    radius_in: wp.array2d(dtype=Any),
    eta_in: wp.array2d(dtype=Any),
    rh_in: wp.array2d(dtype=Any),
    u_in: wp.array2d(dtype=Any),
    alpha_in: wp.array2d(dtype=Any),
    beta_in: wp.array2d(dtype=Any),
    cum_rh_in: wp.array2d(dtype=Any),
    cum_rh0_in: wp.array2d(dtype=Any),
    cum_alpha_in: wp.array2d(dtype=Any),
    cum_beta_in: wp.array2d(dtype=Any),
    # Data out:
    rec_out: wp.array2d(dtype=Any),
):
    """rec_out[p, i]: the SegmentRecord a step in segment i reads (one thread per (p, i))."""
    p, i = wp.tid()
    n = seg_mid.shape[0]
    im = wp.max(i - 1, 0)
    ip = wp.min(i + 1, n - 1)
    rec_out[p, i].start_m = seg_edges[i]
    rec_out[p, i].viscosity_Pa_s = eta_in[p, i]
    rec_out[p, i].blood_velocity_m_s = u_in[p, i]
    rec_out[p, i].shear_alpha_N_m = alpha_in[p, i]
    rec_out[p, i].shear_beta_N_s_m2 = beta_in[p, i]
    rec_out[p, i].cum_alpha_N = cum_alpha_in[p, i]
    rec_out[p, i].cum_beta_N_s_m = cum_beta_in[p, i]
    rec_out[p, i].radius_prev_m = radius_in[p, im]
    rec_out[p, i].radius_m = radius_in[p, i]
    rec_out[p, i].radius_next_m = radius_in[p, ip]
    rec_out[p, i].mid_prev_m = seg_mid[im]
    rec_out[p, i].mid_m = seg_mid[i]
    rec_out[p, i].mid_next_m = seg_mid[ip]
    rec_out[p, i].resistance_Pa_s_m3 = rh_in[p, i]
    rec_out[p, i].total_resistance_Pa_s_m3 = cum_rh_in[p, i + 1] + (cum_rh0_in[p, n] - cum_rh0_in[p, i + 1])


def launch_pack_records(model, tabs, types):
    """(P, N) SegmentRecords of the tables."""
    P, n = tabs["radius"].shape
    rec = wp.empty((P, n), dtype=types.SegmentRecord, device=tabs["radius"].device)
    launch(pack_records_kernel, dim=(P, n), inputs=[model.seg_edges, model.seg_mid] + [tabs[k] for k in TABLE_NAMES],
              outputs=[rec], device=rec.device)
    return rec


@wp.kernel(enable_backward=False)
def pack_params_kernel(
    # Data in:
    params_in: wp.array2d(dtype=Any),
    # Data out:
    ps_out: wp.array(dtype=Any),
):
    """ps_out[p]: the ParamSet of packed row p (the values a step reads directly)."""
    p = wp.tid()
    ps_out[p].catheter_radius_m = params_in[p, C_A]
    ps_out[p].blood_density_kg_m3 = params_in[p, C_RHO]
    ps_out[p].tip_radius_m = params_in[p, C_RT]
    ps_out[p].sin_tip_bend = wp.sin(params_in[p, C_PHI])
    ps_out[p].tip_bend_length_m = params_in[p, C_LB]
    ps_out[p].contact_smoothing_m = params_in[p, C_H]
    ps_out[p].contact_stiffness_N_m = params_in[p, C_KC]
    ps_out[p].contact_damping_N_s_m = params_in[p, C_CD]
    ps_out[p].friction_coefficient = params_in[p, C_MU]
    ps_out[p].friction_velocity_m_s = params_in[p, C_VEPS]
    ps_out[p].force_offset_N = params_in[p, C_OFF]


def launch_pack_params(params, types):
    """(P,) ParamSets of P packed rows."""
    ps = wp.empty(params.shape[0], dtype=types.ParamSet, device=params.device)
    launch(pack_params_kernel, dim=params.shape[0], inputs=[params], outputs=[ps], device=params.device)
    return ps
