"""Many independent calibrations at once: every dataset's rows in one launch of the fused loss+gradient kernel.

``calibrate_batched(problems)`` minimises, for each Problem k separately, the objective of ``calib.fit``
(sum over its samples of (F - F_measured)^2 plus its smoothness rows, in its theta parameterisation) by a
BFGS iteration batched over k: each iteration evaluates the K losses and exact gradients in one
``Simulator.walk_loss_grad`` launch (K parameter sets, one per dataset, each applied to its own insertions).
The datasets must share one vessel and mode (a sweep's model files differ in their parameters); their
parameters, fitted names, insertion counts and lengths may differ (padded with zero-weight samples).

numpy + warp only (no SciPy): runs where the GPU benchmark runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.forcemodel import PARAM_COLUMNS


@dataclass
class BatchedResult:
    theta: list[np.ndarray]            # per problem, in its names' order
    estimates: list[dict[str, float]]  # per problem: Problem.physical(theta)
    loss: np.ndarray                   # (K,) final objective
    iterations: np.ndarray             # (K,) BFGS iterations until converged
    converged: np.ndarray              # (K,) bool
    evaluations: int                   # batched loss+gradient launches
    wall_s: float
    notes: list[str] = field(default_factory=list)


class BatchedObjective:
    """K problems' objectives and gradients, (K, n_max) theta -> ((K,) loss, (K, n_max) gradient), one launch."""

    def __init__(self, problems, device=None, dtype=np.float64):
        from vascsim.kernels.simulator import Simulator

        if not problems:
            raise InputError("no problems to calibrate", field="problems")
        p0 = problems[0]
        for k, pb in enumerate(problems):
            if pb.mode != p0.mode:
                raise InputError(f"problem {k}: mode {pb.mode!r} differs from {p0.mode!r}; batch one mode",
                                 field="mode")
            same = (pb.vessel is p0.vessel or (
                np.array_equal(pb.vessel.segment_edges_m, p0.vessel.segment_edges_m)
                and np.array_equal(pb.vessel.segment_radius_m, p0.vessel.segment_radius_m)
                and np.array_equal(pb.vessel.kappa_normal_1_m, p0.vessel.kappa_normal_1_m)
                and np.array_equal(pb.vessel.kappa_binormal_1_m, p0.vessel.kappa_binormal_1_m)))
            if not same:
                raise InputError(f"problem {k}: its vessel differs from problem 0's; one batch shares one vessel "
                                 "(group the datasets by vessel)", field="vessel")
            if len(pb.names) == 0:
                raise InputError(f"problem {k}: nothing to fit", field="fit")
        self.problems = problems
        self.K = K = len(problems)
        self.n = n = max(len(pb.names) for pb in problems)
        Kc, N = len(PARAM_COLUMNS), p0.vessel.segment_count
        carreau = {pb.params.viscosity_model for pb in problems}
        if len(carreau) > 1:
            raise InputError("the problems mix viscosity models; batch one", field="viscosity_model")
        self.sim = Simulator(p0.vessel, p0.params, p0.mode, device=device, dtype=dtype)
        # padded layouts (zero where a problem has fewer parameters)
        self.place = np.zeros((K, Kc, n))
        self.is_log = np.zeros((K, n), bool)
        self.keep = np.zeros((K, Kc))
        self.seg = np.zeros((K, N, n))
        self.is_radius = np.zeros((K, n), bool)
        self.r0 = np.ones((K, n))
        self.base = np.zeros((K, Kc))
        self.a = np.zeros(K)
        self.used = np.zeros((K, n), bool)
        smooth = []
        for k, pb in enumerate(problems):
            place, is_log, keep, seg, is_radius, r0 = pb._layout()
            m = len(pb.names)
            self.place[k, :, :m], self.is_log[k, :m], self.keep[k] = place, is_log, keep
            self.seg[k, :, :m], self.is_radius[k, :m], self.r0[k, :m] = seg, is_radius, r0
            self.base[k], self.a[k], self.used[k, :m] = pb.base_row, pb.a, True
            S = pb.smooth_jac()
            smooth.append(S)
        s_max = max(S.shape[0] for S in smooth)
        self.S = np.zeros((K, s_max, n))
        for k, S in enumerate(smooth):
            self.S[k, :S.shape[0], :S.shape[1]] = S
        self.StS = np.einsum("ksi,ksj->kij", self.S, self.S)
        # data, padded to Bm insertions x Tm steps each, time-major [Tm, K * Bm]
        Bm = max(pb.data.depth_m.shape[0] for pb in problems)
        Tm = max(pb.data.depth_m.shape[1] for pb in problems)
        d = np.full((K, Bm, Tm), -1.0)
        v = np.zeros((K, Bm, Tm))
        ang = np.zeros((K, Bm, Tm))
        f = np.zeros((K, Bm, Tm))
        w = np.zeros((K, Bm, Tm))
        for k, pb in enumerate(problems):
            ds = pb.data
            B, T = ds.depth_m.shape
            m = ds.mask
            d[k, :B, :T] = np.where(m, ds.depth_m, -1.0)
            v[k, :B, :T] = np.where(m, ds.velocity_m_s, 0.0)
            ang[k, :B, :T] = np.where(m, ds.angle_rad, 0.0)
            f[k, :B, :T] = np.where(m, ds.force_N, 0.0)
            w[k, :B, :T] = m
        self.shape = (Bm, Tm)
        self.steps = K * Bm * Tm
        flat = lambda x: self.sim.array(np.ascontiguousarray(x.reshape(K * Bm, Tm).T))  # noqa: E731
        self.d, self.v, self.ang, self.f, self.w = (flat(x) for x in (d, v, ang, f, w))
        self.evaluations = 0

    def theta0(self) -> np.ndarray:
        th = np.zeros((self.K, self.n))
        for k, pb in enumerate(self.problems):
            th[k, :len(pb.names)] = pb.theta0()
        return th

    def rows(self, theta):
        """theta (K, n) -> (packed rows (K, K_cols), radius corrections (K, N)), as Problem.rows for each k."""
        e = np.exp(np.where(self.used, theta, 0.0))
        scal = np.where(self.is_log, e, theta)
        scal = np.where(self.is_radius | ~self.used, 0.0, scal)
        row = self.base * self.keep + np.einsum("kcn,kn->kc", self.place, scal)
        rel = (self.a[:, None] + (self.r0 - self.a[:, None]) * e) / self.r0 - 1.0
        corr = np.einsum("kNn,kn->kN", self.seg, np.where(self.is_radius, rel, 0.0))
        return row, corr

    def __call__(self, theta):
        """((K,) objectives, (K, n) gradients) at theta (K, n)."""
        theta = np.asarray(theta, dtype=np.float64)
        row, corr = self.rows(theta)
        sim = self.sim
        pw = sim.array(row, requires_grad=True)
        cw = sim.array(corr, requires_grad=True)
        loss, gp, gc = sim.walk_loss_grad(pw, cw, self.d, self.v, self.ang, self.f, self.w)
        self.evaluations += 1
        loss, gp, gc = loss.numpy().astype(np.float64), gp.numpy().astype(np.float64), gc.numpy().astype(np.float64)
        e = np.exp(np.where(self.used, theta, 0.0))
        g_scal = np.einsum("kcn,kc->kn", self.place, gp) * np.where(self.is_log, e, 1.0)
        g_rad = np.einsum("kNn,kN->kn", self.seg, gc) * (self.r0 - self.a[:, None]) * e / self.r0
        g = np.where(self.is_radius, g_rad, g_scal) * self.used
        St = np.einsum("kij,kj->ki", self.StS, theta)
        loss = loss + np.einsum("ki,ki->k", theta, St)
        return loss, g + 2.0 * St


def calibrate_batched(problems, device=None, max_iterations: int = 500, dtype=np.float64,
                      rtol: float = 1e-14) -> BatchedResult:
    """Fit each problem separately (same objective and parameterisation as calib.fit), all at once.

    Converged: the BFGS step's predicted decrease g'Hg is below ``rtol`` times the objective (or the
    objective cannot decrease further at float64 resolution with a step that small)."""
    t0 = time.perf_counter()
    obj = BatchedObjective(problems, device=device, dtype=dtype)
    theta = obj.theta0()
    res = bfgs_batched(obj, theta, max_iterations=max_iterations, rtol=rtol)
    theta, loss, its, conv = res
    thetas = [theta[k, :len(pb.names)].copy() for k, pb in enumerate(problems)]
    notes = []
    if not conv.all():
        notes.append(f"{int((~conv).sum())} of {len(problems)} fits did not converge in {max_iterations} iterations")
    return BatchedResult(thetas, [pb.physical(th) for pb, th in zip(problems, thetas)], loss, its, conv,
                         obj.evaluations, time.perf_counter() - t0, notes)


def bfgs_batched(obj, theta, max_iterations=500, rtol=1e-14):
    """Minimise K independent smooth objectives at once. obj(theta (K, n)) -> ((K,), (K, n)).
    Returns (theta, objective, iterations, converged). Armijo backtracking per problem; every trial point of
    every problem is evaluated in the same batched call."""
    K, n = theta.shape
    f, g = obj(theta)
    H = np.broadcast_to(np.eye(n), (K, n, n)).copy()
    first = np.ones(K, bool)
    done = np.zeros(K, bool)
    its = np.zeros(K, int)
    for _ in range(max_iterations):
        act = ~done
        if not act.any():
            break
        p = -np.einsum("kij,kj->ki", H, g)
        slope = np.einsum("ki,ki->k", g, p)
        bad = slope >= 0
        if bad.any():                      # not a descent direction: restart from the gradient
            H[bad] = np.eye(n)
            p[bad] = -g[bad]
            slope[bad] = -np.einsum("ki,ki->k", g[bad], g[bad])
        done |= act & (-slope <= rtol * np.maximum(np.abs(f), 1e-300))
        act = ~done
        if not act.any():
            break
        step = np.ones(K)
        big = np.abs(p).max(axis=1)
        step[first] = np.minimum(1.0, 0.1 / np.maximum(big[first], 1e-300))
        pending = act.copy()
        th_new, f_new, g_new = theta.copy(), f.copy(), g.copy()
        for _ls in range(60):
            trial = theta + step[:, None] * p
            trial[~pending] = th_new[~pending]
            ft, gt = obj(trial)
            ok = pending & np.isfinite(ft) & (ft <= f + 1e-4 * step * slope)
            th_new[ok], f_new[ok], g_new[ok] = trial[ok], ft[ok], gt[ok]
            pending &= ~ok
            if not pending.any():
                break
            step[pending] *= 0.5
        # a problem whose line search failed sits at its minimum to float64 resolution
        done |= pending
        moved = act & ~pending
        s = th_new - theta
        y = g_new - g
        sy = np.einsum("ki,ki->k", s, y)
        upd = moved & (sy > 1e-300)
        sc = upd & first
        if sc.any():
            yy = np.einsum("ki,ki->k", y[sc], y[sc])
            H[sc] = (sy[sc] / yy)[:, None, None] * np.eye(n)
        if upd.any():
            rho = 1.0 / sy[upd]
            I = np.eye(n)
            V = I - rho[:, None, None] * np.einsum("ki,kj->kij", s[upd], y[upd])
            H[upd] = V @ H[upd] @ np.swapaxes(V, 1, 2) + rho[:, None, None] * np.einsum(
                "ki,kj->kij", s[upd], s[upd])
        first &= ~upd
        theta, f, g = th_new, f_new, g_new
        its += moved
    return theta, f, its, done
