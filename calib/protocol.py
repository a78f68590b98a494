"""What more data would buy: the expected standard error of each weak parameter if it were fitted together
with the kept ones, on the data in hand plus a proposed recording protocol, from the Fisher information
J^T J / s^2 of that protocol simulated at the fitted parameters (no noise needed: the information does not
depend on it beyond s).

Each protocol is what its label says: the motion's median speed is the label's factor times the recording's
(measured on the generated motion, whatever the profile's own speed convention), over the whole route (no step
cap); where the proposed insertions together exceed ``max_protocol_steps``, fewer are simulated (each a whole
route) and their information is scaled by count / simulated."""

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


def _rel(problem, p, th, se):
    from vascsim.calib.fit import _rel_se

    return _rel_se(problem, p, th, se)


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
            (np.isfinite(res.std_error[j]) and _rel(problem, problem.spec[j], res.theta[j], res.std_error[j]) > WEAK_REL_SE)]
    if not weak or not s > 0:
        return None
    d = problem.data
    speeds = np.abs(d.velocity_m_s[d.mask])
    v_med = float(np.median(speeds[speeds > 0])) if np.any(speeds > 0) else 0.01
    dt = float(np.median(np.diff(d.time_s[0, d.mask[0]]))) if d.mask[0].sum() > 1 else 5e-3
    extra, sims = {}, {}
    for label, kind, fac, count in PROTOCOLS:
        if kind is None:
            continue
        extra[label], sims[label] = _simulated_jacobian(problem, res, kind, v_med * fac, count, dt,
                                                        max_protocol_steps)

    def se_of(F, j):
        idx = sorted(set(kept) | {j})
        try:
            C = np.linalg.pinv(F[np.ix_(idx, idx)])
        except np.linalg.LinAlgError:
            return math.inf
        v = C[idx.index(j), idx.index(j)]
        return math.sqrt(v) * s if v > 0 else math.inf

    F0 = J.T @ J
    out = {"now": {}, "recorded_median_speed_m_s": v_med,
           "protocols": [{"name": p[0], "rel_se": {}, "median_speed_m_s": v_med * p[2], **sims.get(p[0], {})}
                         for p in PROTOCOLS]}
    for j in weak:
        nm = names[j]
        out["now"][nm] = _rel(problem, problem.spec[j], res.theta[j], se_of(F0, j))
        for p, (label, kind, fac, count) in zip(out["protocols"], PROTOCOLS):
            if kind is None:
                F = 2.0 * F0
            else:
                Je = extra[label]
                if Je is None:
                    p["rel_se"][nm] = None
                    continue
                F = F0 + Je.T @ Je
            p["rel_se"][nm] = _rel(problem, problem.spec[j], res.theta[j], se_of(F, j))
    return out


def profile_speed_factor(kind: str, route_m: float, dt: float) -> tuple[float, float]:
    """(median |velocity| / speed_m_s, net advance / speed_m_s) of ``motion_profile(kind)``: strokes move at
    half their ``speed_m_s`` and advance at a quarter of it; a push at its speed."""
    s0 = 0.01
    n = int(max(200, 2 * route_m / (s0 / 4) / dt))
    depth, _ = motion_profile(kind, n, dt, route_m, speed_m_s=s0, stroke_m=min(0.02, route_m / 4))
    v = np.abs(np.diff(depth)) / dt
    moving = v[depth[1:] < 0.97 * route_m]
    med = float(np.median(moving[moving > 0])) / s0 if np.any(moving > 0) else 1.0
    reach = np.flatnonzero(depth >= 0.97 * route_m)
    adv = (0.97 * route_m / (reach[0] * dt)) / s0 if reach.size else med
    return med, adv


def _simulated_jacobian(problem, res, kind, speed, count, dt, max_steps):
    """(Jacobian (samples, n) of ``count`` simulated insertions of ``kind`` whose median speed is ``speed``
    (m/s), each over the whole route, at the fit, {"simulated", "steps_per_insertion"}); where count whole
    insertions exceed max_steps, fewer are simulated and the Jacobian is scaled by sqrt(count / simulated)."""
    from vascsim.calib.backends import make_backend
    from vascsim.calib.problem import Problem

    L = problem.vessel.route_length_m
    med, adv = profile_speed_factor(kind, L, dt)
    param_speed = speed / med            # the profile's speed_m_s that gives this median speed
    steps = int(1.05 * L / (param_speed * adv) / dt)
    if steps < 10:
        return None, {}
    sim_count = int(min(count, max(1, max_steps // steps)))
    depth = np.empty((sim_count, steps))
    angle = np.empty((sim_count, steps))
    for k in range(sim_count):
        depth[k], angle[k] = motion_profile(kind, steps, dt, L, speed_m_s=param_speed, seed=1000 + k,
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
    sim_pb.sample_dt = np.full(sim_count, dt)
    sim_pb.session_of = np.arange(sim_count)
    if hasattr(problem, "sensor") and problem.drift_names:
        # the proposed sessions' own drift is not known: information on the blood and vessel parameters only
        from vascsim.calib import sensor as _sensor

        sim_pb._drift_basis = _sensor.drift_basis(t, ds.mask, sim_pb.session_of, 0)
        sim_pb.drift_names = []
        sim_pb._prior_sigma = 1.0
    sim_pb.prior_info = None
    be = make_backend("torch", sim_pb)   # the closed-form kernel Jacobian (no jit to rebuild)
    th = np.asarray(res.theta)
    if hasattr(problem, "drift_names") and problem.drift_names:
        keep = [j for j, p in enumerate(problem.spec) if p.kind != "drift"]
        sim_pb.spec = tuple(problem.spec[j] for j in keep)
        sim_pb._lay = None
        Jk = be.jacobian(th[keep])[:ds.sample_count]
        J = np.zeros((Jk.shape[0], len(problem.names)))
        J[:, keep] = Jk
    else:
        J = be.jacobian(th)[:ds.sample_count]
    J *= math.sqrt(count / sim_count)
    return J, {"simulated": sim_count, "steps_per_insertion": steps, "deepest_m": float(depth.max()),
               "simulated_median_speed_m_s":
               float(np.median(np.abs(np.diff(depth[0]))[np.abs(np.diff(depth[0])) > 0]) / dt)}
