"""Warp kernels of the force model (equations: docs/model.md; NumPy twin: vascsim.core.forcemodel).

Kernel arguments are grouped as model inputs (static vessel arrays), data inputs (``_in``) and data
outputs (``_out``). A parameter set is a row of ``params_in`` (columns: core.forcemodel.PARAM_COLUMNS);
step (b, t) uses row ``b % P``, or row ``b * T + t`` when there is one row per step (Jacobian rows in one
reverse pass). Scalars are generic (float32 or float64).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout (vascsim._env: quiet init)

from vascsim.core.forcemodel import COL, ORIENT_EPS_M  # noqa: E402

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

FLAG_OUT_OF_VESSEL = wp.constant(1)
FLAG_CONTACT = wp.constant(2)
FLAG_RE_OUT_OF_RANGE = wp.constant(4)


@wp.func
def find_interval(x: Any, edges: wp.array(dtype=Any), count: int):
    """i with edges[i] <= x < edges[i + 1], clamped to [0, count - 2] (binary search, O(log count))."""
    lo = int(0)
    hi = count - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if edges[mid] <= x:
            lo = mid
        else:
            hi = mid
    return lo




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


@wp.func
def contact_axial(params_in: wp.array2d(dtype=Any), p: int, R_loc: Any, dR: Any, k1: Any, k2: Any, ang: Any,
                  v: Any):
    """(axial contact force, normal force) of the tip ball on the wall (docs/model.md, "Contact")."""
    zero = type(v)(0.0)
    one = type(v)(1.0)
    rt = params_in[p, C_RT]
    phi = params_in[p, C_PHI]
    lb = params_in[p, C_LB]
    h = params_in[p, C_H]
    kc = params_in[p, C_KC]
    sp = wp.sin(phi)
    # cheap bound first: a tip that cannot reach the wall needs no trigonometry (most steps)
    reach = lb * wp.abs(sp) + type(v)(0.5) * lb * lb * (wp.abs(k1) + wp.abs(k2)) + type(v)(ORIENT_EPS_M) + rt
    if reach <= R_loc:
        return zero, zero
    ca = wp.cos(ang)
    sa = wp.sin(ang)
    ox = lb * sp * ca - type(v)(0.5) * lb * lb * k1
    oy = lb * sp * sa - type(v)(0.5) * lb * lb * k2
    eps = type(v)(ORIENT_EPS_M)
    on = wp.sqrt(ox * ox + oy * oy + eps * eps)
    delta = on + rt - R_loc
    pen = zero
    if delta > zero:
        if delta < h:
            pen = kc * delta * delta / (type(v)(2.0) * h)
        else:
            pen = kc * (delta - type(v)(0.5) * h)
    act = wp.clamp(delta / h, zero, one)
    fn = wp.max(pen + params_in[p, C_CD] * act * (-dR * v), zero)
    ex = sp * ca - lb * k1
    ey = sp * sa - lb * k2
    cosang = (ox * ex + oy * ey) / on
    axial = fn * (cosang - dR) / wp.sqrt(one + dR * dR) + params_in[p, C_MU] * fn * wp.tanh(v / params_in[p, C_VEPS])
    return axial, fn


@wp.func
def forces_from_values(
    mode: int,
    params_in: wp.array2d(dtype=Any),
    p: int,
    d: Any,
    v: Any,
    ang: Any,
    seg_start: Any,
    eta: Any,
    u: Any,
    alpha: Any,
    beta: Any,
    cum_alpha: Any,
    cum_beta: Any,
    R0: Any,
    R1: Any,
    mid0: Any,
    mid1: Any,
    inside: int,
    k1: Any,
    k2: Any,
):
    """The forces of one step from the table values it reads (segment i; midpoints j, j+1):
    (flags, relative velocity, drag, shear, contact, normal force, total). docs/model.md."""
    zero = type(d)(0.0)
    a = params_in[p, C_A]
    vrel = u - v
    flags = int(0)
    drag = type(d)(-6.0) * type(d)(wp.pi) * eta * a * vrel
    if mode != 0:
        re = params_in[p, C_RHO] * wp.abs(vrel) * type(d)(2.0) * a / eta
        if re > type(d)(1000.0):
            flags = flags | FLAG_RE_OUT_OF_RANGE
        drag = drag * (type(d)(1.0) + type(d)(0.15) * wp.pow(re + type(d)(1.0e-30), type(d)(0.687)))
    ls = d - seg_start
    shear = -(cum_alpha + cum_beta * v + ls * (alpha + beta * v))
    # local wall radius: linear between segment midpoints, constant beyond the end midpoints
    span = mid1 - mid0
    w = wp.clamp((d - mid0) / span, zero, type(d)(1.0))
    dR = (R1 - R0) / span
    if inside == 0:
        dR = zero
    R_loc = R0 + w * (R1 - R0)
    contact, fn = contact_axial(params_in, p, R_loc, dR, k1, k2, ang, v)
    if fn > zero:
        flags = flags | FLAG_CONTACT
    force = drag + shear + contact + params_in[p, C_OFF]
    return flags, vrel, drag, shear, contact, fn, force


@wp.kernel
def gathered_force_kernel(
    # Model (per step, fixed by the data: segment start, midpoints, in-range flag, curvatures):
    mode: int,
    seg_start_in: wp.array2d(dtype=Any),
    mid0_in: wp.array2d(dtype=Any),
    mid1_in: wp.array2d(dtype=Any),
    inside_in: wp.array2d(dtype=wp.int32),
    k1_in: wp.array2d(dtype=Any),
    k2_in: wp.array2d(dtype=Any),
    # Data in: one parameter row per step and the table values each step reads, gathered
    params_in: wp.array2d(dtype=Any),
    values_in: wp.array3d(dtype=Any),
    depth_in: wp.array2d(dtype=Any),
    velocity_in: wp.array2d(dtype=Any),
    angle_in: wp.array2d(dtype=Any),
    # Data out:
    force_out: wp.array2d(dtype=Any),
):
    """The total force per step from gathered table values (calibration Jacobians: the backward pass gives
    each step's gradient with respect to exactly the values it read, with no shared address)."""
    b, t = wp.tid()
    d = depth_in[b, t]
    v = velocity_in[b, t]
    ang = angle_in[b, t]
    if inside_in[b, t] < 0:
        force_out[b, t] = d * type(d)(0.0)
        return
    p = b * depth_in.shape[1] + t
    fl, vrel, drag, shear, contact, fn, force = forces_from_values(
        mode, params_in, p, d, v, ang, seg_start_in[b, t], values_in[b, t, 0], values_in[b, t, 1], values_in[b, t, 2],
        values_in[b, t, 3], values_in[b, t, 4], values_in[b, t, 5], values_in[b, t, 6], values_in[b, t, 7],
        mid0_in[b, t], mid1_in[b, t], inside_in[b, t], k1_in[b, t], k2_in[b, t])
    force_out[b, t] = force


@wp.func
def step_forces(
    seg_edges: wp.array(dtype=Any),
    seg_mid: wp.array(dtype=Any),
    cl_inv_ds: Any,
    cl_k1: wp.array(dtype=Any),
    cl_k2: wp.array(dtype=Any),
    mode: int,
    params_in: wp.array2d(dtype=Any),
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
    p: int,
    tp: int,
    d: Any,
    v: Any,
    ang: Any,
):
    """Every output of one step: (segment, flags, resistance, total resistance, blood velocity, relative
    velocity, drag, shear, contact, normal force, total force). Parameter row p, table row tp."""
    zero = type(d)(0.0)
    n = seg_mid.shape[0]
    length = seg_edges[n]
    if not (d >= zero and d <= length and wp.isfinite(v) and wp.isfinite(ang)):
        # outside the route (or NaN): a defined answer, no out-of-bounds read
        return -1, FLAG_OUT_OF_VESSEL, zero, zero, zero, zero, zero, zero, zero, zero, zero
    i = find_interval(d, seg_edges, n + 1)
    j = find_interval(d, seg_mid, n)
    w = (d - seg_mid[j]) / (seg_mid[j + 1] - seg_mid[j])
    inside = int(1)
    if w < zero or w > type(d)(1.0):
        inside = 0
    # curvature on a uniform arc-length grid: O(1) lookup
    x = d * cl_inv_ds
    g = wp.min(int(x), cl_k1.shape[0] - 2)
    wg = wp.clamp(x - type(d)(g), zero, type(d)(1.0))
    k1 = cl_k1[g] + wg * (cl_k1[g + 1] - cl_k1[g])
    k2 = cl_k2[g] + wg * (cl_k2[g + 1] - cl_k2[g])
    u = u_in[tp, i]
    flags, vrel, drag, shear, contact, fn, force = forces_from_values(
        mode, params_in, p, d, v, ang, seg_edges[i], eta_in[tp, i], u, alpha_in[tp, i], beta_in[tp, i],
        cum_alpha_in[tp, i], cum_beta_in[tp, i], radius_in[tp, j], radius_in[tp, j + 1], seg_mid[j], seg_mid[j + 1],
        inside, k1, k2)
    total = cum_rh_in[tp, i + 1] + (cum_rh0_in[tp, n] - cum_rh0_in[tp, i + 1])
    return i, flags, rh_in[tp, i], total, u, vrel, drag, shear, contact, fn, force


@wp.func
def rows_of_step(b: int, t: int, steps: int, param_rows: int, table_rows: int, param_per_step: int):
    """(parameter row, table row) of step (b, t): insertion b uses rows b % P and b % G (G replicas of the
    tables spread the backward pass's accumulation over G addresses), or row b * T + t with one per step."""
    if param_per_step != 0:
        return b * steps + t, b * steps + t
    return b % param_rows, b % table_rows


@wp.kernel
def rollout_kernel(
    # Model:
    seg_edges: wp.array(dtype=Any),
    seg_mid: wp.array(dtype=Any),
    cl_inv_ds: Any,
    cl_k1: wp.array(dtype=Any),
    cl_k2: wp.array(dtype=Any),
    mode: int,
    param_per_step: int,
    # Data in:
    params_in: wp.array2d(dtype=Any),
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
    depth_in: wp.array2d(dtype=Any),
    velocity_in: wp.array2d(dtype=Any),
    angle_in: wp.array2d(dtype=Any),
    # Data out:
    segment_out: wp.array2d(dtype=wp.int32),
    flags_out: wp.array2d(dtype=wp.int32),
    rh_out: wp.array2d(dtype=Any),
    total_rh_out: wp.array2d(dtype=Any),
    blood_u_out: wp.array2d(dtype=Any),
    rel_u_out: wp.array2d(dtype=Any),
    drag_out: wp.array2d(dtype=Any),
    shear_out: wp.array2d(dtype=Any),
    contact_out: wp.array2d(dtype=Any),
    normal_out: wp.array2d(dtype=Any),
    force_out: wp.array2d(dtype=Any),
):
    """One thread per insertion step: every force component (for views and per-component fits)."""
    b, t = wp.tid()
    p, tp = rows_of_step(b, t, depth_in.shape[1], params_in.shape[0], radius_in.shape[0], param_per_step)
    i, fl, rh, tot, u, vrel, drag, shear, contact, fn, force = step_forces(
        seg_edges, seg_mid, cl_inv_ds, cl_k1, cl_k2, mode, params_in, radius_in, eta_in, rh_in, u_in, alpha_in,
        beta_in, cum_rh_in, cum_rh0_in, cum_alpha_in, cum_beta_in, p, tp, depth_in[b, t], velocity_in[b, t],
        angle_in[b, t])
    segment_out[b, t] = i
    flags_out[b, t] = fl
    rh_out[b, t] = rh
    total_rh_out[b, t] = tot
    blood_u_out[b, t] = u
    rel_u_out[b, t] = vrel
    drag_out[b, t] = drag
    shear_out[b, t] = shear
    contact_out[b, t] = contact
    normal_out[b, t] = fn
    force_out[b, t] = force


@wp.kernel
def rollout_force_kernel(
    # Model:
    seg_edges: wp.array(dtype=Any),
    seg_mid: wp.array(dtype=Any),
    cl_inv_ds: Any,
    cl_k1: wp.array(dtype=Any),
    cl_k2: wp.array(dtype=Any),
    mode: int,
    param_per_step: int,
    # Data in:
    params_in: wp.array2d(dtype=Any),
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
    depth_in: wp.array2d(dtype=Any),
    velocity_in: wp.array2d(dtype=Any),
    angle_in: wp.array2d(dtype=Any),
    # Data out:
    force_out: wp.array2d(dtype=Any),
):
    """One thread per insertion step, the total force only (calibration and benchmarks: 16 bytes a step).
    A kernel of its own: a flag in rollout_kernel measured slower backward passes (its adjoint carries every
    output)."""
    b, t = wp.tid()
    p, tp = rows_of_step(b, t, depth_in.shape[1], params_in.shape[0], radius_in.shape[0], param_per_step)
    i, fl, rh, tot, u, vrel, drag, shear, contact, fn, force = step_forces(
        seg_edges, seg_mid, cl_inv_ds, cl_k1, cl_k2, mode, params_in, radius_in, eta_in, rh_in, u_in, alpha_in,
        beta_in, cum_rh_in, cum_rh0_in, cum_alpha_in, cum_beta_in, p, tp, depth_in[b, t], velocity_in[b, t],
        angle_in[b, t])
    force_out[b, t] = force


@wp.kernel
def squared_error_kernel(
    # Data in:
    force_in: wp.array2d(dtype=Any),
    measured_in: wp.array2d(dtype=Any),
    weight_in: wp.array2d(dtype=Any),
    # Data out:
    partial_out: wp.array(dtype=Any),
):
    """Per-insertion partial sums of w (F - F_measured)^2 (one thread per insertion; no shared address)."""
    b = wp.tid()
    s = force_in[b, 0] * type(force_in[b, 0])(0.0)
    for t in range(force_in.shape[1]):
        r = force_in[b, t] - measured_in[b, t]
        s = s + weight_in[b, t] * r * r
    partial_out[b] = s


@wp.kernel
def chunk_sum_kernel(x_in: wp.array(dtype=Any), chunk: int, sums_out: wp.array(dtype=Any)):
    """sums_out[c] = sum of x_in[c * chunk : (c + 1) * chunk]: one thread per chunk, no atomics. Two launches
    (chunks, then their sum) reduce a million partials without any shared address."""
    c = wp.tid()
    s = x_in[0] * type(x_in[0])(0.0)
    start = c * chunk
    stop = wp.min(start + chunk, x_in.shape[0])
    for i in range(start, stop):
        s = s + x_in[i]
    sums_out[c] = s


@wp.kernel
def pack_records_kernel(
    seg_edges: wp.array(dtype=Any),
    seg_mid: wp.array(dtype=Any),
    radius_in: wp.array2d(dtype=Any),
    eta_in: wp.array2d(dtype=Any),
    u_in: wp.array2d(dtype=Any),
    alpha_in: wp.array2d(dtype=Any),
    beta_in: wp.array2d(dtype=Any),
    cum_alpha_in: wp.array2d(dtype=Any),
    cum_beta_in: wp.array2d(dtype=Any),
    rec_out: wp.array3d(dtype=Any),
):
    """rec_out[p, i, :] (16 fields, kernels.walk.REC_*) from the tables of segment_tables_kernel: the record a
    walking step in segment i reads. One thread per (p, i); differentiable (the tables' reverse pass)."""
    p, i = wp.tid()
    n = seg_mid.shape[0]
    im = wp.max(i - 1, 0)
    ip = wp.min(i + 1, n - 1)
    rec_out[p, i, 0] = seg_edges[i]
    rec_out[p, i, 1] = eta_in[p, i]
    rec_out[p, i, 2] = u_in[p, i]
    rec_out[p, i, 3] = alpha_in[p, i]
    rec_out[p, i, 4] = beta_in[p, i]
    rec_out[p, i, 5] = cum_alpha_in[p, i]
    rec_out[p, i, 6] = cum_beta_in[p, i]
    rec_out[p, i, 7] = radius_in[p, im]
    rec_out[p, i, 8] = radius_in[p, i]
    rec_out[p, i, 9] = radius_in[p, ip]
    rec_out[p, i, 10] = seg_mid[im]
    rec_out[p, i, 11] = seg_mid[i]
    rec_out[p, i, 12] = seg_mid[ip]
    z = seg_edges[i] * type(seg_edges[i])(0.0)
    rec_out[p, i, 13] = z
    rec_out[p, i, 14] = z
    rec_out[p, i, 15] = z
