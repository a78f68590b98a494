"""Two autodiff bridges to the Warp rollout with one interface: residuals(theta) and jacobian(theta).

torch: a ``torch.autograd.Function`` around the Warp tape. jax: ``jax.custom_vjp`` whose forward and
backward call the Warp tape through ``jax.pure_callback``. The Jacobian comes from ONE reverse pass: every
force sample gets its own copy of the parameter row (the kernels' per-step parameter dimension), every
output is seeded with 1, and each copy's gradient is that sample's row of dF/d(row); the framework's own
autodiff then chains it through the parameterisation theta -> row.
"""

from __future__ import annotations


import numpy as np

from vascsim.calib.problem import Problem
from vascsim.core.forcemodel import PARAM_COLUMNS

K = len(PARAM_COLUMNS)


class Backend:
    name = "base"

    def __init__(self, problem: Problem):
        self.pb = problem
        self.evaluations = 0
        self.jacobians = 0

    def residuals(self, theta) -> np.ndarray:
        raise NotImplementedError

    def jacobian(self, theta) -> np.ndarray:
        raise NotImplementedError


# ----------------------------------------------------------------------------------------------------
class TorchBackend(Backend):
    name = "torch"

    def __init__(self, problem: Problem):
        super().__init__(problem)
        import torch

        self.torch = torch
        pb = problem

        class WarpForces(torch.autograd.Function):
            @staticmethod
            def forward(ctx, rows, corr):
                ctx.save_for_backward(rows, corr)
                return torch.from_numpy(pb.forces_np(rows.detach().numpy(), corr.detach().numpy()).copy())

            @staticmethod
            def backward(ctx, g):
                rows, corr = ctx.saved_tensors
                gr, gc = pb.vjp_np(rows.detach().numpy(), corr.detach().numpy(), g.detach().numpy())
                return torch.from_numpy(gr.copy()), torch.from_numpy(gc.copy())

        self.WarpForces = WarpForces
        # the parameterisation theta -> row is Problem.rows, evaluated with torch ops (autograd chains it)
        def rows_of(theta):
            return pb.rows(theta, torch)

        self.rows_of = rows_of

    def _split(self, x):
        return x[..., :K], x[..., K:]

    def residuals(self, theta) -> np.ndarray:
        torch = self.torch
        self.evaluations += 1
        with torch.no_grad():
            x = self.rows_of(torch.as_tensor(theta, dtype=torch.float64))
            rows, corr = self._split(x[None, :])
            f = self.WarpForces.apply(rows, corr)
        r = f.numpy()[self.pb.data.mask] - self.pb.measured
        return np.concatenate([r, self.pb.smooth_rows(theta)])

    def jacobian(self, theta) -> np.ndarray:
        """The per-step rows of the Warp function's backward (what ``WarpForces.backward`` returns for every
        output seeded with 1) chained with d rows / d theta, without torch's per-output autograd overhead;
        ``jacobian_autograd`` is the same through torch (a test checks they agree)."""
        self.jacobians += 1
        J = self.pb.step_jacobian_np(np.asarray(theta, dtype=np.float64))[self.pb.data.mask.ravel()]
        return np.concatenate([J, self.pb.smooth_jac()])

    def jacobian_autograd(self, theta) -> np.ndarray:
        torch = self.torch
        th = torch.as_tensor(theta, dtype=torch.float64)
        x = self.rows_of(th).detach()
        S = self.pb.B * self.pb.T
        X = x.expand(S, x.shape[0]).clone().requires_grad_(True)
        rows, corr = self._split(X)
        f = self.WarpForces.apply(rows, corr)
        f.sum().backward()
        M = self.pb.rows_jacobian(theta)  # (K + N, n_theta), closed form (equals torch's autograd of rows_of)
        J = X.grad.numpy() @ M
        J = J[self.pb.data.mask.ravel()]
        return np.concatenate([J, self.pb.smooth_jac()])


# ----------------------------------------------------------------------------------------------------
class JaxBackend(Backend):
    name = "jax"

    def __init__(self, problem: Problem):
        super().__init__(problem)
        import jax

        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        self.jax, self.jnp = jax, jnp
        pb = problem
        B, T = pb.B, pb.T

        @jax.custom_vjp
        def warp_forces(rows, corr):
            return jax.pure_callback(lambda r, c: pb.forces_np(np.asarray(r), np.asarray(c)),
                                     jax.ShapeDtypeStruct((B, T), jnp.float64), rows, corr)

        def fwd(rows, corr):
            return warp_forces(rows, corr), (rows, corr)

        def bwd(res, g):
            rows, corr = res
            gr, gc = jax.pure_callback(
                lambda r, c, gg: pb.vjp_np(np.asarray(r), np.asarray(c), np.asarray(gg)),
                (jax.ShapeDtypeStruct(rows.shape, jnp.float64), jax.ShapeDtypeStruct(corr.shape, jnp.float64)),
                rows, corr, g)
            return gr, gc

        warp_forces.defvjp(fwd, bwd)
        self.warp_forces = warp_forces
        def rows_of(theta):  # Problem.rows with jax.numpy: jacfwd differentiates it
            return pb.rows(theta, jnp)

        self.rows_of = jax.jit(rows_of)
        jac_map = jax.jacfwd(rows_of)
        S = B * T

        def jac_full(th):
            x = rows_of(th)
            X = jnp.broadcast_to(x, (S, x.shape[0]))
            _, vjp = jax.vjp(lambda X: warp_forces(X[:, :K], X[:, K:]), X)
            (gX,) = vjp(jnp.ones((B, T)))
            return gX @ jac_map(th)

        def forces_of(th):
            x = rows_of(th)
            return warp_forces(x[None, :K], x[None, K:])

        self._jac = jax.jit(jac_full)
        self._forces = jax.jit(forces_of)

    def residuals(self, theta) -> np.ndarray:
        self.evaluations += 1
        f = self._forces(self.jnp.asarray(theta))
        r = np.asarray(f)[self.pb.data.mask] - self.pb.measured
        return np.concatenate([r, self.pb.smooth_rows(theta)])

    def jacobian(self, theta) -> np.ndarray:
        self.jacobians += 1
        J = np.asarray(self._jac(self.jnp.asarray(theta)))
        J = J[self.pb.data.mask.ravel()]
        return np.concatenate([J, self.pb.smooth_jac()])


def make_backend(name: str, problem: Problem) -> Backend:
    if name == "torch":
        return TorchBackend(problem)
    if name == "jax":
        return JaxBackend(problem)
    from vascsim.core.errors import InputError

    raise InputError(f"unknown backend {name!r}; choose torch or jax", field="--backend")
