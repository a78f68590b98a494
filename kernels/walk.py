"""Bandwidth-floor kernels: one thread walks a chunk of one insertion's steps (docs/model.md, "GPU kernels").

Layout: per-step arrays are time-major, ``[T, B]``: thread b reads ``x[t, b]``, so the threads of a warp read
consecutive addresses at every step. A thread keeps the record of its current segment (one packed row of
``rec[p, i, :]``, fields REC_*) and of its current curvature cell in registers, and walks the segment index
from the previous step (depth is continuous): a step reads 12 bytes (depth, velocity, angle) and writes 4 (force),
and reloads a record only when it crosses a segment or cell edge.

The loss kernel fuses force, residual and the adjoint of the squared-error loss in one pass (it writes no
per-step array): a hand-written adjoint accumulates in registers the gradient with respect to the direct
parameters (for the whole chunk) and to the current segment's record (flushed when the segment changes, into
one of G buffer rows, G spread over insertions, so no address is shared by the threads of a warp). Reductions
of the partials are plain sums in a second small pass; the tables' own adjoint runs through wp.Tape on the
(tiny) table kernel. Scalars are generic (float32 / float64).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout

from vascsim.core.forcemodel import ORIENT_EPS_M  # noqa: E402

wp.set_module_options({"enable_backward": False})

# packed per-segment record: what a step in segment i reads (radius and midpoint of i-1, i, i+1 for the wall
# interpolation between midpoints); 16 scalars (64 bytes in float32)
REC_START, REC_ETA, REC_U, REC_ALPHA, REC_BETA, REC_CUM_ALPHA, REC_CUM_BETA = 0, 1, 2, 3, 4, 5, 6
REC_RM, REC_RI, REC_RP, REC_MM, REC_MI, REC_MP = 7, 8, 9, 10, 11, 12
REC_WIDTH = 16
# adjoint fields accumulated per segment: record fields 1..9 (eta .. R_{i+1}), stored at 0..8
SEG_ADJ = 9
# per-thread direct partials: loss, then the adjoints of these parameter columns (forcemodel.COL names)
DIRECT = ("catheter_radius_m", "blood_density_kg_m3", "tip_radius_m", "tip_bend_rad", "tip_bend_length_m",
          "contact_smoothing_m", "contact_stiffness_N_m", "contact_damping_N_s_m", "friction_coefficient",
          "friction_velocity_m_s", "force_offset_N")
DIRECT_WIDTH = 1 + len(DIRECT)


@wp.func
def walk_segment(d: Any, edges: wp.array(dtype=Any), n: int, i: int):
    """Segment i with edges[i] <= d < edges[i + 1] (clamped to [0, n - 1]), walked from the previous one
    (a binary search when i < 0)."""
    if i < 0:
        lo = int(0)
        hi = n
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if edges[mid] <= d:
                lo = mid
            else:
                hi = mid
        return lo
    k = i
    while k < n - 1 and edges[k + 1] <= d:
        k = k + 1
    while k > 0 and edges[k] > d:
        k = k - 1
    return k


@wp.func
def step_force(mode: int, d: Any, v: Any, ang: Any, ls: Any, eta: Any, u: Any, al: Any, be: Any, cal: Any,
               cbe: Any, R0: Any, R1: Any, w: Any, dR: Any, k1: Any, k2: Any, a: Any, rho: Any, rt: Any, sp: Any,
               lb: Any, h: Any, kc: Any, cd: Any, mu: Any, veps: Any, off: Any):
    """Total force of one step (forces.forces_from_values + contact_axial, with the values in registers)."""
    zero = type(d)(0.0)
    one = type(d)(1.0)
    vrel = u - v
    drag = type(d)(-6.0) * type(d)(wp.pi) * eta * a * vrel
    if mode != 0:
        re = rho * wp.abs(vrel) * type(d)(2.0) * a / eta
        drag = drag * (one + type(d)(0.15) * wp.pow(re + type(d)(1.0e-30), type(d)(0.687)))
    shear = -(cal + cbe * v + ls * (al + be * v))
    R_loc = R0 + w * (R1 - R0)
    contact = zero
    reach = lb * wp.abs(sp) + type(d)(0.5) * lb * lb * (wp.abs(k1) + wp.abs(k2)) + type(d)(ORIENT_EPS_M) + rt
    if reach > R_loc:
        ca = wp.cos(ang)
        sa = wp.sin(ang)
        ox = lb * sp * ca - type(d)(0.5) * lb * lb * k1
        oy = lb * sp * sa - type(d)(0.5) * lb * lb * k2
        eps = type(d)(ORIENT_EPS_M)
        on = wp.sqrt(ox * ox + oy * oy + eps * eps)
        delta = on + rt - R_loc
        pen = zero
        if delta > zero:
            if delta < h:
                pen = kc * delta * delta / (type(d)(2.0) * h)
            else:
                pen = kc * (delta - type(d)(0.5) * h)
        act = wp.clamp(delta / h, zero, one)
        fn = wp.max(pen + cd * act * (-dR * v), zero)
        ex = sp * ca - lb * k1
        ey = sp * sa - lb * k2
        cosang = (ox * ex + oy * ey) / on
        contact = fn * (cosang - dR) / wp.sqrt(one + dR * dR) + mu * fn * wp.tanh(v / veps)
    return drag + shear + contact + off


@wp.func
def local_wall(d: Any, i: int, n: int, Rm: Any, Ri: Any, Rp: Any, mm: Any, mi: Any, mp: Any):
    """(R0, R1, w, dR, lo) of the midpoint interval j around depth d in segment i (j = i - 1 + lo, clamped as
    find_interval on the midpoints): the wall radius is R0 + w (R1 - R0)."""
    lo = int(1)
    if d < mi:
        lo = 0
    if i == 0:
        lo = 1
    if i == n - 1:
        lo = 0
    R0 = Ri
    R1 = Rp
    m0 = mi
    m1 = mp
    if lo == 0:
        R0 = Rm
        R1 = Ri
        m0 = mm
        m1 = mi
    span = m1 - m0
    wr = (d - m0) / span
    w = wp.clamp(wr, type(d)(0.0), type(d)(1.0))
    dR = (R1 - R0) / span
    ins = int(1)
    if wr < type(d)(0.0) or wr > type(d)(1.0):
        dR = type(d)(0.0)
        ins = 0
    return R0, R1, w, dR, span, lo, ins


@wp.func
def in_route(d: Any, v: Any, ang: Any, length: Any):
    return d >= type(d)(0.0) and d <= length and wp.isfinite(v) and wp.isfinite(ang)


@wp.func
def load_record(rec_in: wp.array3d(dtype=Any), p: int, i: int):
    """Segment i's packed record of parameter set p: the 13 values a step in that segment reads."""
    return (rec_in[p, i, 0], rec_in[p, i, 1], rec_in[p, i, 2], rec_in[p, i, 3], rec_in[p, i, 4], rec_in[p, i, 5],
            rec_in[p, i, 6], rec_in[p, i, 7], rec_in[p, i, 8], rec_in[p, i, 9], rec_in[p, i, 10], rec_in[p, i, 11],
            rec_in[p, i, 12])


@wp.func
def load_cell(cl_rec: wp.array2d(dtype=Any), g: int):
    """Curvature cell g: k1 and k2 at its two ends."""
    return cl_rec[g, 0], cl_rec[g, 1], cl_rec[g, 2], cl_rec[g, 3]


@wp.kernel
def walk_force_kernel(
    # Model:
    seg_edges: wp.array(dtype=Any),
    cl_rec: wp.array2d(dtype=Any),
    cl_inv_ds: Any,
    mode: int,
    steps_per_thread: int,
    per_set: int,
    # Data in:
    params_in: wp.array2d(dtype=Any),
    rec_in: wp.array3d(dtype=Any),
    depth_in: wp.array2d(dtype=Any),
    velocity_in: wp.array2d(dtype=Any),
    angle_in: wp.array2d(dtype=Any),
    # Data out:
    force_out: wp.array2d(dtype=Any),
):
    """force_out[t, b] for steps t of chunk c of insertion b (thread (c, b)); insertion b uses parameter set
    b // per_set. Arrays [T, B]."""
    c, b = wp.tid()
    T = depth_in.shape[0]
    n = rec_in.shape[1]
    p = b // per_set
    d0 = depth_in[0, b]
    zero = d0 * type(d0)(0.0)
    a = params_in[p, 3]
    rt = params_in[p, 4]
    sp = wp.sin(params_in[p, 5])
    lb = params_in[p, 6]
    rho = params_in[p, 9]
    kc = params_in[p, 10]
    cd = params_in[p, 11]
    h = params_in[p, 12]
    mu = params_in[p, 13]
    veps = params_in[p, 14]
    off = params_in[p, 15]
    length = seg_edges[n]
    G = cl_rec.shape[0]
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    st = zero
    eta = zero
    u = zero
    al = zero
    be = zero
    cal = zero
    cbe = zero
    Rm = zero
    Ri = zero
    Rp = zero
    mm = zero
    mi = zero
    mp = zero
    ka = zero
    kb = zero
    kc1 = zero
    kd = zero
    t0 = c * steps_per_thread
    t1 = wp.min(t0 + steps_per_thread, T)
    nd = depth_in[t0, b]
    nv = velocity_in[t0, b]
    na = angle_in[t0, b]
    for t in range(t0, t1):
        d = nd
        v = nv
        ang = na
        if t + 1 < t1:  # the next step's loads go out before this step's arithmetic (more bytes in flight)
            nd = depth_in[t + 1, b]
            nv = velocity_in[t + 1, b]
            na = angle_in[t + 1, b]
        f = zero
        if in_route(d, v, ang, length):
            i = walk_segment(d, seg_edges, n, i)
            if i != cur:
                cur = i
                st, eta, u, al, be, cal, cbe, Rm, Ri, Rp, mm, mi, mp = load_record(rec_in, p, i)
            x = d * cl_inv_ds
            g = wp.min(int(x), G - 1)
            if g != g_cur:
                g_cur = g
                ka, kb, kc1, kd = load_cell(cl_rec, g)
            wg = wp.clamp(x - type(d)(g), zero, type(d)(1.0))
            k1 = ka + wg * (kb - ka)
            k2 = kc1 + wg * (kd - kc1)
            R0, R1, w, dR, span, lo, ins = local_wall(d, i, n, Rm, Ri, Rp, mm, mi, mp)
            f = step_force(mode, d, v, ang, d - st, eta, u, al, be, cal, cbe, R0, R1, w, dR, k1, k2, a, rho, rt,
                           sp, lb, h, kc, cd, mu, veps, off)
        force_out[t, b] = f


@wp.kernel
def walk_loss_grad_kernel(
    # Model:
    seg_edges: wp.array(dtype=Any),
    cl_rec: wp.array2d(dtype=Any),
    cl_inv_ds: Any,
    mode: int,
    steps_per_thread: int,
    per_set: int,
    groups: int,
    # Data in:
    params_in: wp.array2d(dtype=Any),
    rec_in: wp.array3d(dtype=Any),
    depth_in: wp.array2d(dtype=Any),
    velocity_in: wp.array2d(dtype=Any),
    angle_in: wp.array2d(dtype=Any),
    measured_in: wp.array2d(dtype=Any),
    weight_in: wp.array2d(dtype=Any),
    # Data out:
    direct_out: wp.array2d(dtype=Any),
    seg_adj_out: wp.array3d(dtype=Any),
):
    """Loss sum w (F - F_meas)^2 over chunk c of insertion b and its adjoint, in one pass.

    direct_out[c * B + b, :]: (loss, d loss / d DIRECT columns) of the chunk (tip bend: d/d sin(phi));
    seg_adj_out[p * groups + (b % per_set) % groups, i, :]: d loss / d record fields 1..9 of segment i, added
    when the thread leaves a segment (rows spread over ``groups`` so that neighbouring threads never share
    an address). weight_in with 0 rows means unit weights."""
    c, b = wp.tid()
    T = depth_in.shape[0]
    n = rec_in.shape[1]
    p = b // per_set
    grow = p * groups + (b % per_set) % groups
    has_w = weight_in.shape[0] > 0
    d0 = depth_in[0, b]
    zero = d0 * type(d0)(0.0)
    one = type(d0)(1.0)
    two = type(d0)(2.0)
    half = type(d0)(0.5)
    a = params_in[p, 3]
    rt = params_in[p, 4]
    sp = wp.sin(params_in[p, 5])
    lb = params_in[p, 6]
    rho = params_in[p, 9]
    kc = params_in[p, 10]
    cd = params_in[p, 11]
    h = params_in[p, 12]
    mu = params_in[p, 13]
    veps = params_in[p, 14]
    off = params_in[p, 15]
    six_pi = type(d0)(6.0) * type(d0)(wp.pi)
    eps = type(d0)(ORIENT_EPS_M)
    length = seg_edges[n]
    G = cl_rec.shape[0]
    # direct accumulators
    loss = zero
    ga = zero
    grho = zero
    grt = zero
    gsp = zero
    glb = zero
    gh = zero
    gkc = zero
    gcd = zero
    gmu = zero
    gveps = zero
    goff = zero
    # current segment's record and its adjoint accumulators
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    st = zero
    eta = zero
    u = zero
    al = zero
    be = zero
    cal = zero
    cbe = zero
    Rm = zero
    Ri = zero
    Rp = zero
    mm = zero
    mi = zero
    mp = zero
    a_eta = zero
    a_u = zero
    a_al = zero
    a_be = zero
    a_cal = zero
    a_cbe = zero
    a_Rm = zero
    a_Ri = zero
    a_Rp = zero
    ka = zero
    kb = zero
    kc1 = zero
    kd = zero
    t0 = c * steps_per_thread
    t1 = wp.min(t0 + steps_per_thread, T)
    nd = depth_in[t0, b]
    nv = velocity_in[t0, b]
    na = angle_in[t0, b]
    nm = measured_in[t0, b]
    nw = one
    if has_w:
        nw = weight_in[t0, b]
    for t in range(t0, t1):
        d = nd
        v = nv
        ang = na
        fm = nm
        wt = nw
        if t + 1 < t1:  # prefetch the next step
            nd = depth_in[t + 1, b]
            nv = velocity_in[t + 1, b]
            na = angle_in[t + 1, b]
            nm = measured_in[t + 1, b]
            if has_w:
                nw = weight_in[t + 1, b]
        if not in_route(d, v, ang, length):
            loss = loss + wt * fm * fm  # the force there is 0
        else:
            i = walk_segment(d, seg_edges, n, i)
            if i != cur:
                if cur >= 0:
                    wp.atomic_add(seg_adj_out, grow, cur, 0, a_eta)
                    wp.atomic_add(seg_adj_out, grow, cur, 1, a_u)
                    wp.atomic_add(seg_adj_out, grow, cur, 2, a_al)
                    wp.atomic_add(seg_adj_out, grow, cur, 3, a_be)
                    wp.atomic_add(seg_adj_out, grow, cur, 4, a_cal)
                    wp.atomic_add(seg_adj_out, grow, cur, 5, a_cbe)
                    wp.atomic_add(seg_adj_out, grow, cur, 6, a_Rm)
                    wp.atomic_add(seg_adj_out, grow, cur, 7, a_Ri)
                    wp.atomic_add(seg_adj_out, grow, cur, 8, a_Rp)
                cur = i
                a_eta = zero
                a_u = zero
                a_al = zero
                a_be = zero
                a_cal = zero
                a_cbe = zero
                a_Rm = zero
                a_Ri = zero
                a_Rp = zero
                st, eta, u, al, be, cal, cbe, Rm, Ri, Rp, mm, mi, mp = load_record(rec_in, p, i)
            x = d * cl_inv_ds
            g = wp.min(int(x), G - 1)
            if g != g_cur:
                g_cur = g
                ka, kb, kc1, kd = load_cell(cl_rec, g)
            wg = wp.clamp(x - type(d)(g), zero, one)
            k1 = ka + wg * (kb - ka)
            k2 = kc1 + wg * (kd - kc1)
            R0, R1, w, dR, span, lo, ins = local_wall(d, i, n, Rm, Ri, Rp, mm, mi, mp)
            ls = d - st
            # ---- forward (as step_force), keeping what the adjoint needs
            vrel = u - v
            drag0 = -six_pi * eta * a * vrel
            cre = one
            re = zero
            if mode != 0:
                re = rho * wp.abs(vrel) * two * a / eta
                cre = one + type(d)(0.15) * wp.pow(re + type(d)(1.0e-30), type(d)(0.687))
            drag = drag0 * cre
            shear = -(cal + cbe * v + ls * (al + be * v))
            R_loc = R0 + w * (R1 - R0)
            contact = zero
            reach = lb * wp.abs(sp) + half * lb * lb * (wp.abs(k1) + wp.abs(k2)) + eps + rt
            touching = reach > R_loc
            ca = zero
            sa = zero
            ox = zero
            oy = zero
            on = one
            delta = zero
            pen = zero
            act = zero
            fnr = zero
            fn = zero
            ex = zero
            ey = zero
            cosang = zero
            q = one
            tf = zero
            if touching:
                ca = wp.cos(ang)
                sa = wp.sin(ang)
                ox = lb * sp * ca - half * lb * lb * k1
                oy = lb * sp * sa - half * lb * lb * k2
                on = wp.sqrt(ox * ox + oy * oy + eps * eps)
                delta = on + rt - R_loc
                if delta > zero:
                    if delta < h:
                        pen = kc * delta * delta / (two * h)
                    else:
                        pen = kc * (delta - half * h)
                act = wp.clamp(delta / h, zero, one)
                fnr = pen + cd * act * (-dR * v)
                fn = wp.max(fnr, zero)
                ex = sp * ca - lb * k1
                ey = sp * sa - lb * k2
                cosang = (ox * ex + oy * ey) / on
                q = wp.sqrt(one + dR * dR)
                tf = wp.tanh(v / veps)
                contact = fn * (cosang - dR) / q + mu * fn * tf
            f = drag + shear + contact + off
            r = f - fm
            loss = loss + wt * r * r
            gf = two * wt * r
            # ---- adjoint
            goff = goff + gf
            a_cal = a_cal - gf
            a_cbe = a_cbe - gf * v
            a_al = a_al - gf * ls
            a_be = a_be - gf * ls * v
            g0 = gf * cre
            a_eta = a_eta - g0 * six_pi * a * vrel
            ga = ga - g0 * six_pi * eta * vrel
            a_u = a_u - g0 * six_pi * eta * a
            if mode != 0:
                ep = type(d)(0.687)
                gre = gf * drag0 * type(d)(0.15) * ep * wp.pow(re + type(d)(1.0e-30), ep - one)
                av = wp.abs(vrel)
                sg = one
                if vrel < zero:
                    sg = -one
                a_eta = a_eta - gre * re / eta
                ga = ga + gre * rho * av * two / eta
                a_u = a_u + gre * rho * sg * two * a / eta
                grho = grho + gre * av * two * a / eta
            if touching:
                g_fn = gf * ((cosang - dR) / q + mu * tf)
                g_cos = gf * fn / q
                g_dR = -gf * fn * (one / q + (cosang - dR) * dR / (q * q * q))
                gmu = gmu + gf * fn * tf
                gveps = gveps - gf * fn * mu * (one - tf * tf) * v / (veps * veps)
                g_fnr = zero
                if fnr > zero:
                    g_fnr = g_fn
                gkc_pen = zero
                g_delta = zero
                g_pen = g_fnr
                gcd = gcd + g_fnr * act * (-dR * v)
                g_act = g_fnr * cd * (-dR * v)
                g_dR = g_dR - g_fnr * cd * act * v
                xr = delta / h
                if xr > zero and xr < one:
                    g_delta = g_delta + g_act / h
                    gh = gh - g_act * delta / (h * h)
                if delta > zero:
                    if delta < h:
                        gkc_pen = g_pen * delta * delta / (two * h)
                        g_delta = g_delta + g_pen * kc * delta / h
                        gh = gh - g_pen * kc * delta * delta / (two * h * h)
                    else:
                        gkc_pen = g_pen * (delta - half * h)
                        g_delta = g_delta + g_pen * kc
                        gh = gh - g_pen * kc * half
                gkc = gkc + gkc_pen
                g_on = g_delta - g_cos * cosang / on
                grt = grt + g_delta
                g_Rloc = -g_delta
                g_ox = g_cos * ex / on + g_on * ox / on
                g_oy = g_cos * ey / on + g_on * oy / on
                g_ex = g_cos * ox / on
                g_ey = g_cos * oy / on
                gsp = gsp + g_ex * ca + g_ey * sa + g_ox * lb * ca + g_oy * lb * sa
                glb = glb - g_ex * k1 - g_ey * k2 + g_ox * (sp * ca - lb * k1) + g_oy * (sp * sa - lb * k2)
                # wall radius: R_loc = R0 + w (R1 - R0), dR = (R1 - R0) / span (0 outside the midpoints)
                g_R0 = g_Rloc * (one - w)
                g_R1 = g_Rloc * w
                if ins != 0:
                    g_R0 = g_R0 - g_dR / span
                    g_R1 = g_R1 + g_dR / span
                if lo == 0:
                    a_Rm = a_Rm + g_R0
                    a_Ri = a_Ri + g_R1
                else:
                    a_Ri = a_Ri + g_R0
                    a_Rp = a_Rp + g_R1
    if cur >= 0:
        wp.atomic_add(seg_adj_out, grow, cur, 0, a_eta)
        wp.atomic_add(seg_adj_out, grow, cur, 1, a_u)
        wp.atomic_add(seg_adj_out, grow, cur, 2, a_al)
        wp.atomic_add(seg_adj_out, grow, cur, 3, a_be)
        wp.atomic_add(seg_adj_out, grow, cur, 4, a_cal)
        wp.atomic_add(seg_adj_out, grow, cur, 5, a_cbe)
        wp.atomic_add(seg_adj_out, grow, cur, 6, a_Rm)
        wp.atomic_add(seg_adj_out, grow, cur, 7, a_Ri)
        wp.atomic_add(seg_adj_out, grow, cur, 8, a_Rp)
    row = c * depth_in.shape[1] + b   # consecutive threads write consecutive rows
    direct_out[row, 0] = loss
    direct_out[row, 1] = ga
    direct_out[row, 2] = grho
    direct_out[row, 3] = grt
    direct_out[row, 4] = gsp
    direct_out[row, 5] = glb
    direct_out[row, 6] = gh
    direct_out[row, 7] = gkc
    direct_out[row, 8] = gcd
    direct_out[row, 9] = gmu
    direct_out[row, 10] = gveps
    direct_out[row, 11] = goff


@wp.kernel
def sum_chunks_kernel(x_in: wp.array2d(dtype=Any), chunks: int, sums_out: wp.array2d(dtype=Any)):
    """sums_out[b, k] = sum over c of x_in[c * B + b, k] (B = sums_out rows; coalesced: k, then b fastest)."""
    b, k = wp.tid()
    B = sums_out.shape[0]
    s = x_in[b, k]
    for c in range(1, chunks):
        s = s + x_in[c * B + b, k]
    sums_out[b, k] = s


@wp.kernel
def sum_rows_kernel(x_in: wp.array2d(dtype=Any), rows: int, sums_out: wp.array2d(dtype=Any)):
    """sums_out[o, k] = sum of x_in[o * rows : (o + 1) * rows, k] (one thread per (o, k); threads of a warp
    read consecutive k: coalesced; no atomics)."""
    o, k = wp.tid()
    s = x_in[0, k] * type(x_in[0, k])(0.0)
    for r in range(o * rows, o * rows + rows):
        s = s + x_in[r, k]
    sums_out[o, k] = s


@wp.kernel
def seed_records_kernel(seg_sum_in: wp.array2d(dtype=Any), rec_grad_out: wp.array3d(dtype=Any)):
    """rec_grad_out[p, i, 1 + k] = seg_sum_in[p, i * SEG_ADJ + k]: the summed record adjoints as the seed of
    the tables' reverse pass."""
    p, i = wp.tid()
    for k in range(9):
        rec_grad_out[p, i, 1 + k] = seg_sum_in[p, i * 9 + k]


@wp.kernel
def add_direct_kernel(direct_in: wp.array2d(dtype=Any), params_in: wp.array2d(dtype=Any),
                      grad_out: wp.array2d(dtype=Any), loss_out: wp.array(dtype=Any)):
    """Add the summed direct adjoints (DIRECT columns) to the tables' parameter gradient; the tip bend's
    adjoint was taken with respect to sin(phi)."""
    p = wp.tid()
    loss_out[p] = direct_in[p, 0]
    grad_out[p, 3] = grad_out[p, 3] + direct_in[p, 1]
    grad_out[p, 9] = grad_out[p, 9] + direct_in[p, 2]
    grad_out[p, 4] = grad_out[p, 4] + direct_in[p, 3]
    grad_out[p, 5] = grad_out[p, 5] + direct_in[p, 4] * wp.cos(params_in[p, 5])
    grad_out[p, 6] = grad_out[p, 6] + direct_in[p, 5]
    grad_out[p, 12] = grad_out[p, 12] + direct_in[p, 6]
    grad_out[p, 10] = grad_out[p, 10] + direct_in[p, 7]
    grad_out[p, 11] = grad_out[p, 11] + direct_in[p, 8]
    grad_out[p, 13] = grad_out[p, 13] + direct_in[p, 9]
    grad_out[p, 14] = grad_out[p, 14] + direct_in[p, 10]
    grad_out[p, 15] = grad_out[p, 15] + direct_in[p, 11]


def declare_overloads(kernels, dtypes=(wp.float32, wp.float64)):
    """Instantiate generic kernels for the given scalar types before their module first loads, so that the
    module compiles once (each new overload otherwise recompiles it: seconds on a GPU)."""
    _array = wp.array

    for k in kernels:
        for T in dtypes:
            types = []
            for arg in k.adj.args:
                t = arg.type
                if isinstance(t, _array) and t.dtype is Any:
                    t = _array(dtype=T, ndim=t.ndim)
                elif t is Any:
                    t = T
                types.append(t)
            wp.overload(k, types)
