"""The force law of one step, written once (equations: docs/model.md; NumPy reference: core/forcemodel.py).

``force_law`` returns the step's forces; ``force_law_grad`` is the same source compiled with its hand-written
derivative (``wp.static``): the local gradient d force / d (LOCAL_RECORD values of the step's segment,
LOCAL_DIRECT values of its parameter set), a ``types.LOCAL``-vector (the tip bend enters through its sine).
Every kernel that computes a force calls one of the two. Scalars are generic (float32 / float64).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING

from vascsim.core.forcemodel import ORIENT_EPS_M  # noqa: E402
from vascsim.kernels.types import FLAG_CONTACT, FLAG_RE_OUT_OF_RANGE, LOCAL  # noqa: E402

wp.set_module_options({"enable_backward": False})


@wp.func
def in_route(d: Any, v: Any, ang: Any, length: Any):
    """Depth on the route and finite inputs (else every force is 0 and the step is flagged outside)."""
    return d >= type(d)(0.0) and d <= length and wp.isfinite(v) and wp.isfinite(ang)


@wp.func
def walk_segment(d: Any, edges: wp.array(dtype=Any), n: int, i: int):
    """Segment i with edges[i] <= d < edges[i + 1] (clamped to [0, n - 1]), walked from the previous one
    (a binary search when i < 0): depth is continuous, so a step usually moves 0 or 1 segments."""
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
def curvature_cell(d: Any, inv_ds: Any, count: int):
    """(cell g, weight in the cell) of depth d on the uniform curvature grid of ``count`` cells."""
    x = d * inv_ds
    g = wp.min(int(x), count - 1)
    return g, wp.clamp(x - type(d)(g), type(d)(0.0), type(d)(1.0))


def _make_force_law(grad: bool):
    @wp.func
    def law(mode: int, ps: Any, rec: Any, i: int, n: int, d: Any, v: Any, ang: Any, k1: Any, k2: Any):
        """(force, drag, shear, contact, normal force, relative velocity, flags, local gradient) of one step
        at depth d in segment i of n (N, positive resisting insertion)."""
        zero = type(d)(0.0)
        one = type(d)(1.0)
        two = type(d)(2.0)
        half = type(d)(0.5)
        g = wp.vector(length=wp.static(LOCAL), dtype=type(d))
        flags = int(0)
        a = ps.catheter_radius_m
        eta = rec.viscosity_Pa_s
        u = rec.blood_velocity_m_s
        # ---- blood flow: tip drag (Stokes, or Schiller-Naumann in physical mode) and shear drag
        six_pi = type(d)(6.0) * type(d)(wp.pi)
        vrel = u - v
        drag0 = -six_pi * eta * a * vrel
        cre = one
        re = zero
        if mode != 0:
            re = ps.blood_density_kg_m3 * wp.abs(vrel) * two * a / eta
            if re > type(d)(1000.0):
                flags = flags | FLAG_RE_OUT_OF_RANGE
            cre = one + type(d)(0.15) * wp.pow(re + type(d)(1.0e-30), type(d)(0.687))
        drag = drag0 * cre
        ls = d - rec.start_m
        shear = -(rec.cum_alpha_N + rec.cum_beta_N_s_m * v + ls * (rec.shear_alpha_N_m + rec.shear_beta_N_s_m2 * v))
        # ---- the wall: linear between midpoints (interval i-1..i before the midpoint of i, i..i+1 after it),
        # constant beyond the end midpoints
        lo = int(1)
        if d < rec.mid_m:
            lo = 0
        if i == 0:
            lo = 1
        if i == n - 1:
            lo = 0
        R0 = rec.radius_m
        R1 = rec.radius_next_m
        m0 = rec.mid_m
        m1 = rec.mid_next_m
        if lo == 0:
            R0 = rec.radius_prev_m
            R1 = rec.radius_m
            m0 = rec.mid_prev_m
            m1 = rec.mid_m
        span = m1 - m0
        wr = (d - m0) / span
        w = wp.clamp(wr, zero, one)
        dR = (R1 - R0) / span
        ins = int(1)
        if wr < zero or wr > one:
            dR = zero
            ins = 0
        R_loc = R0 + w * (R1 - R0)
        # ---- contact of the tip ball (a cheap bound first: most steps cannot reach the wall)
        rt = ps.tip_radius_m
        sp = ps.sin_tip_bend
        lb = ps.tip_bend_length_m
        h = ps.contact_smoothing_m
        kc = ps.contact_stiffness_N_m
        cd = ps.contact_damping_N_s_m
        mu = ps.friction_coefficient
        veps = ps.friction_velocity_m_s
        eps = type(d)(ORIENT_EPS_M)
        contact = zero
        fn = zero
        reach = lb * wp.abs(sp) + half * lb * lb * (wp.abs(k1) + wp.abs(k2)) + eps + rt
        if reach > R_loc:
            ca = wp.cos(ang)
            sa = wp.sin(ang)
            ox = lb * sp * ca - half * lb * lb * k1
            oy = lb * sp * sa - half * lb * lb * k2
            on = wp.sqrt(ox * ox + oy * oy + eps * eps)
            delta = on + rt - R_loc
            pen = zero
            if delta > zero:
                if delta < h:
                    pen = kc * delta * delta / (two * h)
                else:
                    pen = kc * (delta - half * h)
            act = wp.clamp(delta / h, zero, one)
            fnr = pen + cd * act * (-dR * v)
            fn = wp.max(fnr, zero)
            if fn > zero:
                flags = flags | FLAG_CONTACT
            ex = sp * ca - lb * k1
            ey = sp * sa - lb * k2
            cosang = (ox * ex + oy * ey) / on
            q = wp.sqrt(one + dR * dR)
            tf = wp.tanh(v / veps)
            contact = fn * (cosang - dR) / q + mu * fn * tf
            if wp.static(grad):
                # adjoint of the contact force, seeded with 1
                g_fn = (cosang - dR) / q + mu * tf
                g_cos = fn / q
                g_dR = -fn * (one / q + (cosang - dR) * dR / (q * q * q))
                g[17] = fn * tf
                g[18] = -fn * mu * (one - tf * tf) * v / (veps * veps)
                g_fnr = zero
                if fnr > zero:
                    g_fnr = g_fn
                g_delta = zero
                g_h = zero
                g[16] = g_fnr * act * (-dR * v)
                g_act = g_fnr * cd * (-dR * v)
                g_dR = g_dR - g_fnr * cd * act * v
                xr = delta / h
                if xr > zero and xr < one:
                    g_delta = g_delta + g_act / h
                    g_h = g_h - g_act * delta / (h * h)
                if delta > zero:
                    if delta < h:
                        g[15] = g_fnr * delta * delta / (two * h)
                        g_delta = g_delta + g_fnr * kc * delta / h
                        g_h = g_h - g_fnr * kc * delta * delta / (two * h * h)
                    else:
                        g[15] = g_fnr * (delta - half * h)
                        g_delta = g_delta + g_fnr * kc
                        g_h = g_h - g_fnr * kc * half
                g[14] = g_h
                g_on = g_delta - g_cos * cosang / on
                g[11] = g_delta
                g_Rloc = -g_delta
                g_ox = g_cos * ex / on + g_on * ox / on
                g_oy = g_cos * ey / on + g_on * oy / on
                g_ex = g_cos * ox / on
                g_ey = g_cos * oy / on
                g[12] = g_ex * ca + g_ey * sa + g_ox * lb * ca + g_oy * lb * sa
                g[13] = -g_ex * k1 - g_ey * k2 + g_ox * (sp * ca - lb * k1) + g_oy * (sp * sa - lb * k2)
                g_R0 = g_Rloc * (one - w)
                g_R1 = g_Rloc * w
                if ins != 0:
                    g_R0 = g_R0 - g_dR / span
                    g_R1 = g_R1 + g_dR / span
                if lo == 0:
                    g[6] = g_R0
                    g[7] = g_R1
                else:
                    g[7] = g_R0
                    g[8] = g_R1
        force = drag + shear + contact + ps.force_offset_N
        if wp.static(grad):
            g[19] = one
            g[4] = -one
            g[5] = -v
            g[2] = -ls
            g[3] = -ls * v
            g0 = cre
            g[0] = -g0 * six_pi * a * vrel
            g[9] = -g0 * six_pi * eta * vrel
            g[1] = -g0 * six_pi * eta * a
            if mode != 0:
                ep = type(d)(0.687)
                gre = drag0 * type(d)(0.15) * ep * wp.pow(re + type(d)(1.0e-30), ep - one)
                sg = one
                if vrel < zero:
                    sg = -one
                av = wp.abs(vrel)
                g[0] = g[0] - gre * re / eta
                g[9] = g[9] + gre * ps.blood_density_kg_m3 * av * two / eta
                g[1] = g[1] + gre * ps.blood_density_kg_m3 * sg * two * a / eta
                g[10] = gre * av * two * a / eta
        return force, drag, shear, contact, fn, vrel, flags, g

    return law


force_law = _make_force_law(False)
force_law_grad = _make_force_law(True)

