"""Scalar force evaluator: per-segment tables precomputed at load, O(log N) per frame, no array allocation.

The same equations as vascsim.core.forcemodel and the Warp kernels (docs/model.md); plain Python floats and
lists, so that one frame costs a few microseconds and no numpy temporaries.
"""

from __future__ import annotations

import math
from bisect import bisect_right

from vascsim.core.forcemodel import COL, ORIENT_EPS_M, curvature_grid, pack_params, segment_tables
from vascsim.core.modelfile import CalibratedModel

OUT_OF_VESSEL = 1
CONTACT = 2


class Evaluator:
    """``evaluate(depth_m, velocity_m_s, angle_rad) -> (drag_N, shear_N, contact_N, force_N, segment, flags)``."""

    def __init__(self, model: CalibratedModel):
        v, p = model.vessel, model.params
        self.model = model
        self.mode = model.mode
        tb = segment_tables(v, p, model.mode)
        pv = pack_params(p)
        self.n = v.segment_count
        self.edges = [float(x) for x in v.segment_edges_m]
        self.length = self.edges[-1]
        self.mid = [float(s + 0.5 * ln) for s, ln in zip(v.segment_start_m, v.segment_length_m)]
        self.R = tb.radius_m.tolist()
        self.eta = tb.viscosity_Pa_s.tolist()
        self.u = tb.blood_velocity_m_s.tolist()
        self.alpha = tb.shear_alpha_N_m.tolist()
        self.beta = tb.shear_beta_N_s_m2.tolist()
        self.cum_a = tb.cum_alpha.tolist()
        self.cum_b = tb.cum_beta.tolist()
        self.rh = tb.resistance_Pa_s_m3.tolist()
        inv_ds, k1, k2 = curvature_grid(v)
        self.inv_ds, self.k1, self.k2 = float(inv_ds), k1.tolist(), k2.tolist()
        self.g_last = len(self.k1) - 2
        g = lambda c: float(pv[COL[c]])  # noqa: E731
        self.a = g("catheter_radius_m")
        self.rho = g("blood_density_kg_m3")
        self.rt, self.lb, self.h = g("tip_radius_m"), g("tip_bend_length_m"), g("contact_smoothing_m")
        self.sp = math.sin(g("tip_bend_rad"))
        self.kc, self.cd = g("contact_stiffness_N_m"), g("contact_damping_N_s_m")
        self.mu, self.veps = g("friction_coefficient"), g("friction_velocity_m_s")
        self.offset = g("force_offset_N")
        self.six_pi_a = 6.0 * math.pi * self.a

    def evaluate(self, d: float, v: float, ang: float):
        if not (d >= 0.0 and d <= self.length and math.isfinite(v) and math.isfinite(ang)):
            return 0.0, 0.0, 0.0, 0.0, -1, OUT_OF_VESSEL
        i = bisect_right(self.edges, d) - 1
        if i > self.n - 1:
            i = self.n - 1
        eta = self.eta[i]
        vrel = self.u[i] - v
        drag = -self.six_pi_a * eta * vrel
        if self.mode == "physical":
            re = self.rho * abs(vrel) * 2.0 * self.a / eta
            drag *= 1.0 + 0.15 * (re + 1e-30) ** 0.687
        ls = d - self.edges[i]
        shear = -(self.cum_a[i] + self.cum_b[i] * v + ls * (self.alpha[i] + self.beta[i] * v))
        # wall radius between segment midpoints
        mid = self.mid
        j = bisect_right(mid, d) - 1
        if j < 0:
            j = 0
        elif j > self.n - 2:
            j = self.n - 2
        span = mid[j + 1] - mid[j]
        w = (d - mid[j]) / span
        R = self.R
        dR = (R[j + 1] - R[j]) / span
        if w < 0.0 or w > 1.0:
            dR = 0.0
            w = 0.0 if w < 0.0 else 1.0
        R_loc = R[j] + w * (R[j + 1] - R[j])
        x = d * self.inv_ds
        g = int(x)
        if g > self.g_last:
            g = self.g_last
        wg = x - g
        wg = 0.0 if wg < 0.0 else (1.0 if wg > 1.0 else wg)
        k1 = self.k1[g] + wg * (self.k1[g + 1] - self.k1[g])
        k2 = self.k2[g] + wg * (self.k2[g + 1] - self.k2[g])
        contact = 0.0
        flags = 0
        lb, sp = self.lb, self.sp
        if lb * abs(sp) + 0.5 * lb * lb * (abs(k1) + abs(k2)) + ORIENT_EPS_M + self.rt > R_loc:
            ca, sa = math.cos(ang), math.sin(ang)
            ox = lb * sp * ca - 0.5 * lb * lb * k1
            oy = lb * sp * sa - 0.5 * lb * lb * k2
            on = math.sqrt(ox * ox + oy * oy + ORIENT_EPS_M * ORIENT_EPS_M)
            delta = on + self.rt - R_loc
            h = self.h
            if delta > 0.0:
                pen = self.kc * delta * delta / (2.0 * h) if delta < h else self.kc * (delta - 0.5 * h)
                act = delta / h if delta < h else 1.0
                fn = pen + self.cd * act * (-dR * v)
                if fn > 0.0:
                    ex = sp * ca - lb * k1
                    ey = sp * sa - lb * k2
                    cosang = (ox * ex + oy * ey) / on
                    contact = fn * (cosang - dR) / math.sqrt(1.0 + dR * dR) + self.mu * fn * math.tanh(v / self.veps)
                    flags = CONTACT
        return drag, shear, contact, drag + shear + contact + self.offset, i, flags
