"""What more data would buy: the expected standard error of each weak parameter if it were fitted together
with the kept ones, on the data in hand plus a proposed recording protocol, from the Fisher information
J^T J / s^2 of that protocol simulated at the fitted parameters (no noise needed: the information does not
depend on it beyond s)."""

from __future__ import annotations

import math

import numpy as np

from vascsim.calib.data import Dataset
from vascsim.core.motion import motion_profile

# (label, motion profile, speed factor against the recorded median speed, insertions)
PROTOCOLS = (
    ("x2 insertions, same protocol", None, 1.0, 0),
    ("+10 strokes at 3x the speed", "strokes", 3.0, 10),
    ("+10 strokes at 1/3 the speed", "strokes", 1 / 3, 10),
    ("+10 constant-speed pushes", "push", 1.0, 10),
)
WEAK_REL_SE = 0.1   # parameters with a relative standard error above this (or held) are "weak"


def _rel(problem, name, th, se):
    from vascsim.calib.fit import _rel_se

    return _rel_se(problem, name, th, se)


def protocol_gain(problem, res, J=None, max_protocol_steps: int = 40000) -> dict | None:
    """{"now": {name: rel SE}, "protocols": [{"name", "rel_se": {name: rel SE}}]} for the weak parameters."""
    from vascsim.calib.backends import make_backend

    if J is None:
        J = make_backend(res.backend, problem).jacobian(res.theta)
    m = problem.data.sample_count
    J = J[:m]
    s = res.residual_std_N
    names = problem.names
    kept = [j for j, nm in enumerate(names) if nm not in res.held]
    weak = [j for j, nm in enumerate(names) if nm in res.held or
            (np.isfinite(res.std_error[j]) and _rel(problem, nm, res.theta[j], res.std_error[j]) > WEAK_REL_SE)]
    if not weak or not s > 0:
        return None
    d = problem.data
    speeds = np.abs(d.velocity_m_s[d.mask])
    v_med = float(np.median(speeds[speeds > 0])) if np.any(speeds > 0) else 0.01
    dt = float(np.median(np.diff(d.time_s[0, d.mask[0]]))) if d.mask[0].sum() > 1 else 5e-3
    extra = {}
    for label, kind, fac, count in PROTOCOLS:
        if kind is None:
            continue
        extra[label] = _simulated_jacobian(problem, res, kind, v_med * fac, count, dt, max_protocol_steps)

    def se_of(F, j):
        idx = sorted(set(kept) | {j})
        try:
            C = np.linalg.pinv(F[np.ix_(idx, idx)])
        except np.linalg.LinAlgError:
            return math.inf
        v = C[idx.index(j), idx.index(j)]
        return math.sqrt(v) * s if v > 0 else math.inf

    F0 = J.T @ J
    out = {"now": {}, "protocols": [{"name": p[0], "rel_se": {}} for p in PROTOCOLS]}
    for j in weak:
        nm = names[j]
        out["now"][nm] = _rel(problem, nm, res.theta[j], se_of(F0, j))
        for p, (label, kind, fac, count) in zip(out["protocols"], PROTOCOLS):
            if kind is None:
                F = 2.0 * F0
            else:
                Je = extra[label]
                if Je is None:
                    p["rel_se"][nm] = None
                    continue
                F = F0 + Je.T @ Je
            p["rel_se"][nm] = _rel(problem, nm, res.theta[j], se_of(F, j))
    return out


def _simulated_jacobian(problem, res, kind, speed, count, dt, max_steps):
    """Jacobian (samples, n) of ``count`` simulated insertions of ``kind`` at ``speed`` (m/s), at the fit."""
    from vascsim.calib.backends import make_backend
    from vascsim.calib.problem import Problem

    L = problem.vessel.route_length_m
    steps = int(min(max_steps // max(count, 1), 1.05 * L / (speed / 4 if kind == "strokes" else speed) / dt))
    if steps < 10:
        return None
    depth = np.empty((count, steps))
    angle = np.empty((count, steps))
    for k in range(count):
        depth[k], angle[k] = motion_profile(kind, steps, dt, L, speed_m_s=speed, seed=1000 + k,
                                            stroke_m=min(0.02, L / 4))
    vel = np.gradient(depth, dt, axis=1)
    t = np.broadcast_to(np.arange(steps) * dt, depth.shape).copy()
    ds = Dataset(depth, vel, angle, np.zeros_like(depth), t, np.ones_like(depth, dtype=bool))
    sim_pb = Problem.__new__(Problem)
    # the same parameterisation as the fitted problem, on the simulated motion
    sim_pb.__dict__.update({k: v for k, v in problem.__dict__.items() if k not in ("data", "_geometry", "_lay")})
    sim_pb.data = ds
    sim_pb._geometry = None
    sim_pb._lay = None
    sim_pb.B, sim_pb.T = depth.shape
    sim_pb.measured = np.zeros(ds.sample_count)
    sim_pb.weight = ds.mask.astype(np.float64)
    be = make_backend("torch", sim_pb)   # the closed-form kernel Jacobian (no jit to rebuild)
    return be.jacobian(res.theta)[:ds.sample_count]
