"""What a fit asks of the model, all on the walking kernels (kernels/walk.py), one interface:

  residuals(theta)          F - F_measured of every sample (in the data mask's order), plus the smoothness rows
  normal(theta, weight)     the Gauss-Newton pieces of the data rows from ONE fused pass: (sum w r^2,
                            J^T W J (n, n), J^T W r (n,)), J = d residual / d theta; no per-sample Jacobian
  jacobian(theta)           the per-sample Jacobian (samples + smoothness rows, n), built only where a caller
                            needs one (robust sandwich, score tests, sensor filters)
  batch_losses(thetas)      the weighted losses of many parameter vectors in one launch (multi-start, paths)

With sensor dynamics (``problem.sensor_is_identity`` False: a lag, sample averaging or drift terms) the
residuals are the Problem's own recorded force (``Problem.recorded``: the force at sub-sample resolution through
the sensor, plus the drift) and the Jacobian its ``recorded_jacobian`` (a lag or averaging: forward mode in the
walking kernels, at the samples); ``normal`` is then J^T W J of that Jacobian, or, with a drift alone, the fused
pass with the drift's columns in closed form (``Problem.drift_normal``).

The backend names ("torch", "jax") choose the autodiff bridge ``forces_function()`` offers for user code: a
differentiable function theta -> forces of that framework whose backward pass is J^T g from the same kernels
(the fit itself needs neither framework). ``Batcher`` (calib/batched.py) serves the requests of many fits
running at once in one launch each.
"""

from __future__ import annotations

import functools

import numpy as np

from vascsim.calib.problem import Problem
from vascsim.core.forcemodel import PARAM_COLUMNS
from vascsim.kernels.jacobian import chain_normal

K = len(PARAM_COLUMNS)


class Backend:
    name = "fused"

    def __init__(self, problem: Problem):
        self.pb = problem
        self.evaluations = 0
        self.jacobians = 0
        self.batcher = getattr(problem, "_batcher", None)

    # ---- what a fit asks -------------------------------------------------------------------------------
    def residuals(self, theta) -> np.ndarray:
        self.evaluations += 1
        th = np.asarray(theta, dtype=np.float64)
        if not identity_sensor(self.pb):
            r = self.pb.recorded(th) - self.pb.measured
        else:
            f = self.batcher.forces(self.pb, th) if self.batcher else forces_at(self.pb, th)
            r = f[self.pb.data.mask] - self.pb.measured
        return np.concatenate([r, self.pb.smooth_rows(th)])

    def normal(self, theta, weight=None):
        """(sum w r^2, J^T W J, J^T W r) of the data rows at theta; ``weight`` (samples,) in the mask's order
        (None: problem.weight)."""
        self.jacobians += 1
        th = np.asarray(theta, dtype=np.float64)
        w = self.pb.weight[self.pb.data.mask] if weight is None else np.asarray(weight, dtype=np.float64)
        sen = getattr(self.pb, "sensor", None)
        if not identity_sensor(self.pb) and sen is not None and sen.drift_order > 0 and not sen.filters:
            # a drift alone: still one fused pass
            self.evaluations += 1
            return self.pb.drift_normal(th, w)
        if not identity_sensor(self.pb):
            r = self.residuals(th)[:w.size]
            J = self.jacobian(th)[:w.size]
            return float(w @ (r * r)), J.T @ (J * w[:, None]), J.T @ (w * r)
        if self.batcher:
            return self.batcher.normal(self.pb, th, w)
        return normal_at(self.pb, th[None, :], [w])[0]

    def jacobian(self, theta) -> np.ndarray:
        self.jacobians += 1
        th = np.asarray(theta, dtype=np.float64)
        J = sample_jacobian(self.pb, th)
        return np.concatenate([J, self.pb.smooth_jac()])

    # ---- the autodiff bridges ----------------------------------------------------------------------------
    def forces_function(self):
        raise NotImplementedError

    def vjp_rows(self, rows: np.ndarray, corr: np.ndarray, g: np.ndarray):
        """(d<g, F>/d row (K,), d<g, F>/d corr (N,)) at one parameter row: J^T g from the kernels."""
        J = row_jacobian(self.pb, rows, corr)
        gg = np.asarray(g, dtype=np.float64).reshape(-1)
        v = J.T @ gg
        return v[:K], v[K:]


def single_threaded_blas(fn):
    """Run ``fn`` with BLAS on one thread (threadpoolctl, when installed): a fit's matrices are small (samples x
    parameters), and BLAS threads spinning beside the kernels cost 3x its wall time on a busy 2-core machine."""
    @functools.wraps(fn)
    def run(*args, **kwargs):
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            return fn(*args, **kwargs)
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)
    return run


def identity_sensor(problem) -> bool:
    return bool(getattr(problem, "sensor_is_identity", True))


def forces_at(problem, theta) -> np.ndarray:
    """Model force (B, T) at theta (zero outside the mask); a theta out of range (exp overflow) is refused by
    the simulator's check of the corrections (InputError), without a warning on the way."""
    with np.errstate(over="ignore", invalid="ignore"):
        row, corr = problem.rows_np(theta)
    return problem.forces_np(row[None, :], corr[None, :])


def normal_at(problem, thetas, weights):
    """[(loss, J^T W J (n, n), J^T W r (n,))] of the data rows of one problem at P parameter vectors (P, n),
    weights [(samples,)] per vector, in one walking pass (P sets over P copies of the data)."""
    thetas = np.atleast_2d(thetas)
    P = thetas.shape[0]
    rows, corrs = (np.stack(x) for x in zip(*(problem.rows_np(t) for t in thetas)))
    st = problem.fit_steps(P, [problem.weight_tb(w) for w in weights])
    loss, A, h, D = problem.sim.normal_of(rows, corrs, st)
    jtj, jtr = chain_normal(D, A, h)
    out = []
    for p in range(P):
        M = problem.rows_jacobian(thetas[p])
        out.append((float(loss[p]), M.T @ jtj[p] @ M, M.T @ jtr[p]))
    return out


def row_jacobian(problem, row, corr) -> np.ndarray:
    """Per-sample d F / d (row, corr) (samples in the mask's order, K + N)."""
    st = problem.fit_steps(1)
    J = problem.sim.jacobian_of(np.asarray(row, dtype=np.float64).reshape(1, -1),
                                np.asarray(corr, dtype=np.float64).reshape(1, -1), st)
    B, T = problem.B, problem.T
    return J[:B, :T][problem.data.mask]


def sample_jacobian(problem, theta) -> np.ndarray:
    """Per-sample d residual / d theta (samples, n), through the sensor when it is not the identity."""
    if not identity_sensor(problem):
        return problem.recorded_jacobian(theta)      # drift and fitted sensor columns included
    row, corr = problem.rows_np(theta)
    return row_jacobian(problem, row, corr) @ problem.rows_jacobian(theta)


# ----------------------------------------------------------------------------------------------------
class TorchBackend(Backend):
    name = "torch"

    def forces_function(self):
        """theta (torch float64 tensor) -> forces (B, T), differentiable by torch autograd."""
        import torch

        be, pb = self, self.pb

        class WarpForces(torch.autograd.Function):
            @staticmethod
            def forward(ctx, x):
                ctx.save_for_backward(x)
                xn = x.detach().numpy()
                return torch.from_numpy(pb.forces_np(xn[None, :K], xn[None, K:]).copy())

            @staticmethod
            def backward(ctx, g):
                (x,) = ctx.saved_tensors
                xn = x.detach().numpy()
                gr, gc = be.vjp_rows(xn[:K], xn[K:], g.detach().numpy()[pb.data.mask])
                return torch.from_numpy(np.concatenate([gr, gc]))

        return lambda theta: WarpForces.apply(pb.rows(theta, torch))

    def jacobian_autograd(self, theta) -> np.ndarray:
        """The per-sample Jacobian through torch: the kernels' d F / d (row, corr) chained by torch's
        autograd of the parameterisation (a test checks it against ``jacobian``)."""
        import torch

        th = torch.as_tensor(np.asarray(theta, dtype=np.float64))
        M = torch.autograd.functional.jacobian(lambda t: self.pb.rows(t, torch), th).numpy()
        row, corr = self.pb.rows_np(theta)
        J = row_jacobian(self.pb, row, corr) @ M
        return np.concatenate([J, self.pb.smooth_jac()])


class JaxBackend(Backend):
    name = "jax"

    def forces_function(self):
        """theta (jax array) -> forces (B, T), differentiable by jax (custom_vjp around the kernels)."""
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        be, pb = self, self.pb
        shape = (pb.B, pb.T)

        @jax.custom_vjp
        def warp_forces(x):
            return jax.pure_callback(lambda x: pb.forces_np(np.asarray(x)[None, :K], np.asarray(x)[None, K:]),
                                     jax.ShapeDtypeStruct(shape, jnp.float64), x)

        def fwd(x):
            return warp_forces(x), x

        def bwd(x, g):
            def vjp(x, g):
                gr, gc = be.vjp_rows(np.asarray(x)[:K], np.asarray(x)[K:], np.asarray(g)[pb.data.mask])
                return np.concatenate([gr, gc])
            return (jax.pure_callback(vjp, jax.ShapeDtypeStruct(x.shape, jnp.float64), x, g),)

        warp_forces.defvjp(fwd, bwd)
        return lambda theta: warp_forces(pb.rows(theta, jnp))


def make_backend(name: str, problem: Problem) -> Backend:
    if name == "torch":
        return TorchBackend(problem)
    if name == "jax":
        return JaxBackend(problem)
    from vascsim.core.errors import InputError

    raise InputError(f"unknown backend {name!r}; choose torch or jax", field="--backend")

