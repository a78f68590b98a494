"""Fitting: Levenberg-Marquardt on the kernels' exact Jacobian (default) or Adam, multi-start in one
launch, and Gauss-Newton (Laplace) uncertainties with identifiability checks."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from vascsim.calib.backends import make_backend
from vascsim.calib.problem import Problem

Z95 = 1.959963984540054


@dataclass
class FitResult:
    names: list[str]
    theta: np.ndarray
    std_error: np.ndarray            # in theta units; NaN where not identifiable
    covariance: np.ndarray
    correlation: np.ndarray
    estimates: dict                  # name (SI) -> {estimate, std_error, ci95}
    not_identifiable: dict
    loss: float
    residual_std_N: float
    dof: int
    iterations: int
    evaluations: int
    jacobians: int
    converged: bool
    message: str
    seconds: float
    backend: str
    method: str
    condition_number: float
    eigenvalues: list = field(default_factory=list)
    weakest_direction: dict = field(default_factory=dict)
    residuals: np.ndarray | None = None
    starts: int = 1


def _progress(enabled):
    t0 = time.perf_counter()

    def show(k, loss):
        if enabled and (k <= 3 or k % 10 == 0):
            end = "\r" if sys.stderr.isatty() else "\n"
            sys.stderr.write(f"  fit: evaluation {k:4d}  loss {loss:.6e} N^2  {time.perf_counter() - t0:6.1f} s{end}")
            sys.stderr.flush()
    return show


def calibrate(problem: Problem, backend: str = "torch", method: str = "lm", starts: int = 1, seed: int = 0,
              max_iterations: int = 100, progress: bool = False) -> FitResult:
    t0 = time.perf_counter()
    be = make_backend(backend, problem)
    theta0 = problem.theta0()
    n = len(theta0)
    if n == 0:
        raise ValueError("nothing to fit")
    if starts > 1:
        theta0 = _best_start(problem, theta0, starts, seed)
    show = _progress(progress)
    cache, jcache = {}, {}

    def fun(th):
        key = th.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = be.residuals(th)
            show(be.evaluations, float(cache[key] @ cache[key]))
        return cache[key]

    def jac(th):
        # one entry: the scaling, the solver and the final uncertainty often ask at the same point
        key = th.tobytes()
        if key not in jcache:
            jcache.clear()
            jcache[key] = be.jacobian(th)
        return jcache[key]

    if method == "lm":
        # scale each parameter by its Jacobian column (as x_scale="jac" does), with a floor so that a
        # parameter the data cannot see (a zero column) does not get an infinite scale
        cn = np.linalg.norm(jac(theta0), axis=0)
        cn = np.maximum(cn, 1e-9 * max(cn.max(), 1e-300))
        res = least_squares(fun, theta0, jac=jac, method="lm", x_scale=1.0 / cn,
                            max_nfev=max_iterations, xtol=1e-10, ftol=1e-10, gtol=1e-10)
        theta, converged, msg, nit = res.x, res.status > 0, res.message, int(res.njev or res.nfev)
    elif method == "adam":
        theta, converged, msg, nit = _adam(be, theta0, max_iterations * 20, show)
    else:
        from vascsim.core.errors import InputError

        raise InputError(f"unknown method {method!r}; choose lm or adam", field="--method")
    if progress:
        sys.stderr.write("\n")
    r = fun(np.asarray(theta, dtype=np.float64))
    J = jac(np.asarray(theta, dtype=np.float64))
    m = problem.data.sample_count
    dof = max(1, m - n)
    loss = float(r @ r)
    s2 = float(r[:m] @ r[:m]) / dof
    # identifiability: column-scaled singular values of J
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    Js = J / scale
    U, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    not_id = dict(problem.not_identifiable)
    weak = sv < 1e-7 * sv[0]
    bad = set()
    for k in np.flatnonzero(weak):
        for j in np.flatnonzero(np.abs(Vt[k]) > 0.3):
            bad.add(int(j))
    for j in sorted(bad):
        not_id[problem.names[j]] = "the data cannot determine it (a near-zero singular value of the Jacobian)"
    good = np.array([j not in bad for j in range(n)])
    cov = np.full((n, n), np.nan)
    JtJ = J[:, good].T @ J[:, good]
    cov_g = s2 * np.linalg.pinv(JtJ)
    cov[np.ix_(good, good)] = cov_g
    se = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    eig = np.linalg.eigvalsh(Js.T @ Js)
    wk = Vt[-1]
    phys = problem.physical(theta)
    estimates = {}
    for j, name in enumerate(problem.names):
        key = list(phys)[j]
        val = phys[key]
        if not good[j]:
            estimates[key] = {"estimate": val, "std_error": None, "ci95": None, "identifiable": False}
            continue
        lo, hi = theta[j] - Z95 * se[j], theta[j] + Z95 * se[j]
        if name.startswith("log_"):
            ci = [math.exp(lo), math.exp(hi)]
            sd = val * se[j]
        elif name.startswith("radius["):
            i = int(name[7:-1])
            R0, a = problem.R0[i], problem.a
            ci = [a + (R0 - a) * math.exp(lo), a + (R0 - a) * math.exp(hi)]
            sd = (val - a) * se[j]
        else:
            ci, sd = [lo, hi], se[j]
        estimates[key] = {"estimate": val, "std_error": float(sd), "ci95": [float(ci[0]), float(ci[1])],
                          "identifiable": True}
    return FitResult(
        names=problem.names, theta=theta, std_error=se, covariance=cov, correlation=corr, estimates=estimates,
        not_identifiable=not_id, loss=loss, residual_std_N=math.sqrt(s2), dof=dof,
        iterations=nit, evaluations=be.evaluations, jacobians=be.jacobians, converged=bool(converged),
        message=str(msg), seconds=time.perf_counter() - t0, backend=be.name, method=method,
        condition_number=cond, eigenvalues=[float(e) for e in eig],
        weakest_direction={problem.names[j]: float(wk[j]) for j in np.argsort(-np.abs(wk))[:5]},
        residuals=r[:m], starts=starts)


def _best_start(problem: Problem, theta0, starts, seed):
    """Evaluate ``starts`` perturbed starting points in one kernel launch; return the best."""
    rng = np.random.default_rng(seed)
    th = theta0[None, :] + rng.normal(0.0, 0.1, (starts, len(theta0)))
    th[0] = theta0
    rows, corrs = zip(*(problem.rows_np(t) for t in th))
    rows, corrs = np.stack(rows), np.stack(corrs)
    # insertion j of start k sits at batch index j * starts + k, so that it uses parameter row k
    B = problem.B
    order = np.arange(B * starts).reshape(B, starts)
    d = problem.data
    f = problem.sim.rollout(np.repeat(d.depth_m, starts, 0), np.repeat(d.velocity_m_s, starts, 0),
                            np.repeat(d.angle_rad, starts, 0), params=rows, radius_correction=corrs).force_N
    err = ((f - np.repeat(d.force_N, starts, 0)) ** 2 * np.repeat(d.mask, starts, 0)).sum(axis=1)
    loss = np.array([err[order[:, k]].sum() for k in range(starts)])
    return th[int(np.argmin(loss))]


def _adam(be, theta, iters, show, lr=0.01):
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    prev = math.inf
    for k in range(1, iters + 1):
        r = be.residuals(theta)
        J = be.jacobian(theta)
        g = 2 * J.T @ r
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        theta = theta - lr * (m / (1 - 0.9 ** k)) / (np.sqrt(v / (1 - 0.999 ** k)) + 1e-12)
        loss = float(r @ r)
        show(k, loss)
        if abs(prev - loss) < 1e-10 * max(loss, 1e-30):
            return theta, True, "loss stopped changing", k
        prev = loss
    return theta, False, f"Adam did not converge in {iters} iterations", iters
