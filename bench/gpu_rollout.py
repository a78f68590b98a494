"""GPU benchmark (issue 13): every acceptance figure in one call, each result checked against float64.

Measures, in one run: the device copy bandwidth (the floor); the walking forward kernel and the fused
loss+gradient (viscosity, every radius correction, every other parameter) at B insertions x T steps, 30 and
300 segments, paper and physical modes; the same paper-mode model in eager and compiled PyTorch, forward
and forward+backward; K = 1,024 parameter sets' gradient against one forward+backward over the same steps;
1,024 independent calibrations of 10 insertions each (calib/batched.py), wall time. Writes JSON (default
bench/results/gpu_rollout.json, or gpu_rollout_cpu_smoke.json on CPU) and prints a short table last.

    python bench/gpu_rollout.py                  # GPU, full sizes, within --budget-s (default 540 s)
    python bench/gpu_rollout.py --quick          # small sizes (CPU smoke test, or a fast GPU check)

Needs numpy + warp (+ torch for the peer rows); nothing else.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

import warp as wp  # noqa: E402

from vascsim.core import forcemodel as FM  # noqa: E402
from vascsim.core.forcemodel import COL, curvature_grid, pack_params  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.kernels.simulator import Simulator  # noqa: E402

wp.config.log_level = wp.LOG_WARNING
T0 = time.perf_counter()
BYTES_FORWARD = 16.0   # a step reads depth, velocity, angle and writes force (float32)
BYTES_LOSS = 16.0      # the fused loss pass reads depth, velocity, angle, measured force; writes nothing per step


@wp.kernel
def make_motion(length: float, dt: float, depth_out: wp.array2d(dtype=float), vel_out: wp.array2d(dtype=float),
                angle_out: wp.array2d(dtype=float)):
    """Push-pull strokes with a per-insertion speed, [T, B], generated on the device."""
    t, b = wp.tid()
    speed = 0.01 + 0.02 * float(b % 97) / 97.0
    period = 0.02 / speed
    x = float(t) * dt
    ph = x / period - wp.floor(x / period)
    d = wp.min((wp.floor(x / period) * 0.5 + wp.min(ph, 0.75) / 0.75 - wp.max(ph - 0.75, 0.0) * 2.0) * 0.02,
               0.98 * length)
    depth_out[t, b] = wp.max(d, 0.0)
    vel_out[t, b] = wp.where(ph < 0.75, speed * 1.333, -speed * 4.0 * 0.5)
    angle_out[t, b] = 0.3 * float(b % 13) + x


@wp.kernel
def scale_kernel(x_in: wp.array2d(dtype=float), s: float, y_out: wp.array2d(dtype=float)):
    t, b = wp.tid()
    y_out[t, b] = x_in[t, b] * s + 1.0e-4


def vessel_with(n: int) -> VesselModel:
    s = np.linspace(0.0, 0.045, 301)
    pts = np.stack([s, 0.004 * np.sin(s / 0.01), np.zeros_like(s)], 1)
    x = (np.arange(n) + 0.5) / n
    radius = 3e-3 - 1.0e-3 * (x > 0.5) - 0.2e-3 * np.sin(17 * x) * (x > 0.66)
    return VesselModel.from_profile(pts, radius)


def left():
    return BUDGET - (time.perf_counter() - T0)


def timed(fn, device, repeats=10, inner=1):
    """Median seconds of fn (after a warm-up call): CUDA events around `inner` calls on a GPU."""
    fn()
    wp.synchronize()
    ts = []
    for _ in range(repeats):
        if device.is_cuda:
            e0, e1 = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
            wp.record_event(e0)
            for _ in range(inner):
                fn()
            wp.record_event(e1)
            ts.append(wp.get_event_elapsed_time(e0, e1) * 1e-3 / inner)
        else:
            t0 = time.perf_counter()
            for _ in range(inner):
                fn()
            wp.synchronize()
            ts.append((time.perf_counter() - t0) / inner)
    return float(np.median(ts))


def copy_bandwidth(device, nbytes):
    a = wp.zeros(nbytes // 4, dtype=float, device=device)
    b = wp.zeros(nbytes // 4, dtype=float, device=device)
    t = timed(lambda: wp.copy(b, a), device, 10, 5)
    return 2 * nbytes / t  # bytes read + written per second


def motion(device, vessel, B, T):
    d, v, a = (wp.empty((T, B), dtype=float, device=device) for _ in range(3))
    wp.launch(make_motion, dim=(T, B), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d, v, a], device=device)
    return d, v, a


def rel_err(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.abs(x - ref).max() / max(np.abs(ref).max(), 1e-300))


# ---- the walking kernels: forward, fused loss+gradient, float64 checks ------------------------------------
def grid_row(device, n_seg, mode, B, T, corr_row):
    vessel = vessel_with(n_seg)
    sim = Simulator(vessel, Params(), mode, device=device, dtype=np.float32)
    d, v, a = motion(device, vessel, B, T)
    pw = sim.array(sim.pack())
    cw = sim.array(corr_row[None, :n_seg])
    f = wp.empty((T, B), dtype=float, device=device)

    def forward():
        _, rec = sim.launch_records(pw, cw)
        sim.launch_walk_force(rec, pw, d, v, a, out=f)

    t_f = timed(forward, sim.device, 10, 10)
    _, rec = sim.launch_records(pw, cw)
    t_fk = timed(lambda: sim.launch_walk_force(rec, pw, d, v, a, out=f), sim.device, 10, 10)
    meas = wp.empty((T, B), dtype=float, device=device)
    wp.launch(scale_kernel, dim=(T, B), inputs=[f, 0.9], outputs=[meas], device=device)
    pg = sim.array(sim.pack(), requires_grad=True)
    cg = sim.array(corr_row[None, :n_seg], requires_grad=True)

    def fwd_bwd():
        pg.grad.zero_()
        cg.grad.zero_()
        return sim.walk_loss_grad(pg, cg, d, v, a, meas)

    t_fb = timed(fwd_bwd, sim.device, 10, 10)
    steps = B * T
    row = {"segments": n_seg, "mode": mode, "B": B, "T": T, "forward_s": t_f, "forward_steps_s": steps / t_f,
           "forward_kernel_only_s": t_fk, "forward_bytes_per_step": BYTES_FORWARD, "forward_backward_s": t_fb,
           "fb_over_f": t_fb / t_f, "loss_pass_bytes_per_step": BYTES_LOSS}
    # float64 reference on a subset of insertions: the same kernels in float64, and the NumPy model
    sub = min(B, 2048)
    sim64 = Simulator(vessel, Params(), mode, device=device, dtype=np.float64)
    ds, vs, as_ = motion(device, vessel, sub, T)       # the first `sub` insertions of the same motion
    dn, vn, an = (x.numpy().astype(np.float64) for x in (ds, vs, as_))
    f32 = sim.launch_walk_force(rec, pw, ds, vs, as_).numpy()
    pw64 = sim64.array(sim64.pack())
    _, rec64 = sim64.launch_records(pw64, sim64.array(corr_row[None, :n_seg]))
    f64 = sim64.launch_walk_force(rec64, pw64, sim64.array(dn), sim64.array(vn), sim64.array(an)).numpy()
    few = min(sub, 8)
    ref_np = FM.forces(vessel.with_radii(vessel.segment_radius_m * (1 + corr_row[:n_seg])), Params(), dn[:, :few].T,
                       vn[:, :few].T, an[:, :few].T, mode=mode)["force_N"].T
    row["check_forward_f32_vs_f64"] = rel_err(f32, f64)
    row["check_f64_vs_numpy_model"] = rel_err(f64[:, :few], ref_np)
    # gradient: float32 against float64 on the subset (loss of the same subset)
    m64 = f64 * 0.9 + 1e-4
    d64, v64, a64, mm64 = (sim64.array(x) for x in (dn, vn, an, m64))
    p64 = sim64.array(sim64.pack(), requires_grad=True)
    c64 = sim64.array(corr_row[None, :n_seg], requires_grad=True)
    l64, g64, h64 = (x.numpy().copy() for x in sim64.walk_loss_grad(p64, c64, d64, v64, a64, mm64))
    ps = sim.array(sim.pack(), requires_grad=True)
    cs = sim.array(corr_row[None, :n_seg], requires_grad=True)
    l32s, g32s, h32s = (x.numpy().copy() for x in sim.walk_loss_grad(
        ps, cs, sim.array(dn), sim.array(vn), sim.array(an), sim.array(m64)))
    row["check_gradient_f32_vs_f64"] = max(rel_err(g32s, g64), rel_err(h32s, h64))
    # float64 gradient against central differences (viscosity, one radius correction, contact stiffness)
    fd = []
    base, corr0 = sim64.pack(), corr_row[None, :n_seg].copy()

    def L(row_, corr_):
        _, rec = sim64.launch_records(sim64.array(row_), sim64.array(corr_))
        ff = sim64.launch_walk_force(rec, sim64.array(row_), d64, v64, a64).numpy()
        return float(((ff - m64) ** 2).sum())

    for name in ("viscosity_Pa_s", "contact_stiffness_N_m"):
        j = COL[name]
        h = 1e-6 * base[0, j]
        rp, rm = base.copy(), base.copy()
        rp[0, j] += h
        rm[0, j] -= h
        fd.append(abs((L(rp, corr0) - L(rm, corr0)) / (2 * h) - g64[0, j]) / max(abs(g64[0, j]), 1e-300))
    i = n_seg // 2
    cp, cm = corr0.copy(), corr0.copy()
    cp[0, i] += 1e-7
    cm[0, i] -= 1e-7
    fd.append(abs((L(base, cp) - L(base, cm)) / 2e-7 - h64[0, i]) / max(abs(h64[0, i]), 1e-300))
    row["check_f64_gradient_vs_central_differences"] = float(max(fd))
    row["checks_pass"] = bool(row["check_forward_f32_vs_f64"] < 1e-4 and row["check_f64_vs_numpy_model"] < 1e-9
                              and row["check_gradient_f32_vs_f64"] < 1e-2
                              and row["check_f64_gradient_vs_central_differences"] < 1e-4)
    return row, (d, v, a, f, meas)


# ---- the PyTorch peer ------------------------------------------------------------------------------------
def torch_model(torch, vessel: VesselModel, params: Params, dev):
    """The paper-mode model as a PyTorch user would write it (searchsorted, gathers, cumsum, autograd).
    th: dict of 0-d tensors (viscosity, pressure drop, contact stiffness, friction, offset) and corr (N,)."""
    pv = pack_params(params)
    f32 = torch.float32
    edges = torch.tensor(vessel.segment_edges_m, dtype=f32, device=dev)
    mid = torch.tensor(vessel.segment_start_m + 0.5 * vessel.segment_length_m, dtype=f32, device=dev)
    L = torch.tensor(vessel.segment_length_m, dtype=f32, device=dev)
    R0 = torch.tensor(vessel.segment_radius_m, dtype=f32, device=dev)
    inv_ds, k1g, k2g = curvature_grid(vessel)
    k1g = torch.tensor(k1g, dtype=f32, device=dev)
    k2g = torch.tensor(k2g, dtype=f32, device=dev)
    a, k = pv[COL["catheter_radius_m"]], pv[COL["shear_coefficient"]]
    rt, phi, lb = pv[COL["tip_radius_m"]], pv[COL["tip_bend_rad"]], pv[COL["tip_bend_length_m"]]
    cd, h = pv[COL["contact_damping_N_s_m"]], pv[COL["contact_smoothing_m"]]
    veps = pv[COL["friction_velocity_m_s"]]
    n = len(L)

    def forces(th, d, v, ang):
        eta, dp, kc, mu, off, corr = th["eta"], th["dp"], th["kc"], th["mu"], th["off"], th["corr"]
        R = R0 * (1 + corr)
        u = dp * (R * R - a * a) / (4 * eta * L)
        alpha = k * eta * u
        cum = torch.cat([torch.zeros(1, device=dev), torch.cumsum(L * alpha, 0)])
        i = torch.clamp(torch.searchsorted(edges, d, right=True) - 1, 0, n - 1)
        drag = -6 * math.pi * eta * a * (u[i] - v)
        shear = -(cum[i] - k * eta * v * d + (d - edges[i]) * alpha[i])
        j = torch.clamp(torch.searchsorted(mid, d, right=True) - 1, 0, n - 2)
        span = mid[j + 1] - mid[j]
        w = (d - mid[j]) / span
        dR = torch.where((w >= 0) & (w <= 1), (R[j + 1] - R[j]) / span, torch.zeros_like(w))
        Rl = R[j] + w.clamp(0, 1) * (R[j + 1] - R[j])
        x = d * inv_ds
        g = torch.clamp(x.long(), 0, len(k1g) - 2)
        wg = (x - g).clamp(0, 1)
        k1 = k1g[g] + wg * (k1g[g + 1] - k1g[g])
        k2 = k2g[g] + wg * (k2g[g + 1] - k2g[g])
        sp = math.sin(phi)
        ox = lb * sp * torch.cos(ang) - 0.5 * lb * lb * k1
        oy = lb * sp * torch.sin(ang) - 0.5 * lb * lb * k2
        on = torch.sqrt(ox * ox + oy * oy + 1e-12)
        delta = on + rt - Rl
        pen = torch.where(delta <= 0, torch.zeros_like(delta),
                          torch.where(delta < h, kc * delta * delta / (2 * h), kc * (delta - h / 2)))
        fn = torch.clamp(pen + cd * (delta / h).clamp(0, 1) * (-dR * v), min=0)
        cos = (ox * (sp * torch.cos(ang) - lb * k1) + oy * (sp * torch.sin(ang) - lb * k2)) / on
        contact = fn * (cos - dR) / torch.sqrt(1 + dR * dR) + mu * fn * torch.tanh(v / veps)
        return drag + shear + contact + off

    return forces


def torch_peer(device, n_seg, B, T, compile_too, res_rows, corr_row):
    import torch

    dev = "cuda" if device.is_cuda else "cpu"
    vessel = vessel_with(n_seg)
    p = Params()
    fm = torch_model(torch, vessel, p, dev)
    d, v, a = motion(device, vessel, B, T)
    td, tv, ta = wp.to_torch(d), wp.to_torch(v), wp.to_torch(a)
    pv = pack_params(p)

    def tensors():
        th = {k: torch.tensor(float(pv[COL[c]]), device=dev, requires_grad=True) for k, c in (
            ("eta", "viscosity_Pa_s"), ("dp", "segment_pressure_drop_Pa"), ("kc", "contact_stiffness_N_m"),
            ("mu", "friction_coefficient"), ("off", "force_offset_N"))}
        th["corr"] = torch.tensor(corr_row[:n_seg], dtype=torch.float32, device=dev, requires_grad=True)
        return th

    th = tensors()
    with torch.no_grad():
        ft = fm(th, td, tv, ta)
        meas = ft * 0.9 + 1e-4
    # the same model: the Warp float32 forward on the same inputs
    sim = Simulator(vessel, p, "paper", device=device, dtype=np.float32)
    pw, cw = sim.array(sim.pack()), sim.array(corr_row[None, :n_seg])
    _, rec = sim.launch_records(pw, cw)
    fw = sim.launch_walk_force(rec, pw, d, v, a)
    row = {"segments": n_seg, "B": B, "T": T,
           "check_torch_vs_warp_forward": rel_err(ft.cpu().numpy(), fw.numpy())}
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)

    def tt(fn, repeats=5):
        fn()
        sync()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            sync()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    variants = [("eager", fm)]
    if compile_too:
        try:
            variants.append(("compiled", torch.compile(fm)))
        except Exception as e:  # noqa: BLE001
            row["compile_error"] = str(e)[:200]
    for name, f in variants:
        try:
            t_c = time.perf_counter()

            def fwd():
                with torch.no_grad():
                    f(th, td, tv, ta)

            def fb():
                th2 = tensors()
                loss = ((f(th2, td, tv, ta) - meas) ** 2).sum()
                loss.backward()

            fwd()
            fb()
            sync()
            row[f"{name}_warmup_s"] = time.perf_counter() - t_c
            row[f"{name}_forward_s"] = tt(fwd)
            row[f"{name}_forward_backward_s"] = tt(fb)
        except Exception as e:  # noqa: BLE001
            row[f"{name}_error"] = str(e)[:300]
    w = [r for r in res_rows if r.get("B") == B and r.get("segments") == n_seg and r.get("mode") == "paper"
         and r.get("T") == T and "forward_s" in r]
    if w:
        for name, _ in variants:
            if f"{name}_forward_s" in row:
                row[f"warp_speedup_vs_{name}_forward"] = row[f"{name}_forward_s"] / w[0]["forward_s"]
                row[f"warp_speedup_vs_{name}_forward_backward"] = (row[f"{name}_forward_backward_s"]
                                                                   / w[0]["forward_backward_s"])
    del td, tv, ta
    return row


# ---- K parameter sets in one launch -------------------------------------------------------------------------
def multi_sets(device, Kp, ins, T, corr_row):
    vessel = vessel_with(30)
    sim = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32)
    B = Kp * ins
    d, v, a = motion(device, vessel, B, T)
    pw, cw = sim.array(sim.pack()), sim.array(corr_row[None, :30])
    _, rec = sim.launch_records(pw, cw)
    f = sim.launch_walk_force(rec, pw, d, v, a)
    meas = wp.empty((T, B), dtype=float, device=device)
    wp.launch(scale_kernel, dim=(T, B), inputs=[f, 0.9], outputs=[meas], device=device)
    rng = np.random.default_rng(0)
    rows = np.repeat(sim.pack(), Kp, 0)
    rows[:, COL["viscosity_Pa_s"]] *= np.exp(rng.normal(0, 0.3, Kp))
    corrs = corr_row[None, :30] * rng.uniform(0.5, 1.5, (Kp, 1))
    pk, ck = sim.array(rows, requires_grad=True), sim.array(corrs, requires_grad=True)
    p1, c1 = sim.array(rows[:1], requires_grad=True), sim.array(corrs[:1], requires_grad=True)

    def all_sets():
        pk.grad.zero_()
        ck.grad.zero_()
        return sim.walk_loss_grad(pk, ck, d, v, a, meas)

    def one_set():
        p1.grad.zero_()
        c1.grad.zero_()
        return sim.walk_loss_grad(p1, c1, d, v, a, meas)

    t_all = timed(all_sets, sim.device, 10, 3)
    t_one = timed(one_set, sim.device, 10, 3)
    # check: set k's gradient in the batch equals the gradient of set k alone on its own insertions
    lk, gk, hk = (x.numpy().copy() for x in all_sets())
    k = Kp // 2
    sl = slice(k * ins, (k + 1) * ins)
    dn, vn, an, mn = (x.numpy()[:, sl].copy() for x in (d, v, a, meas))
    sim64 = Simulator(vessel, Params(), "paper", device=device, dtype=np.float64)
    l64, g64, h64 = (x.numpy() for x in sim64.walk_loss_grad(
        sim64.array(rows[k:k + 1], requires_grad=True), sim64.array(corrs[k:k + 1], requires_grad=True),
        sim64.array(dn), sim64.array(vn), sim64.array(an), sim64.array(mn)))
    err = max(rel_err(gk[k:k + 1], g64), rel_err(hk[k:k + 1], h64), abs(lk[k] - l64[0]) / abs(l64[0]))
    return {"K": Kp, "insertions_per_set": ins, "T": T, "steps": B * T, "all_sets_gradient_s": t_all,
            "one_set_same_steps_gradient_s": t_one, "ratio": t_all / t_one,
            "check_set_vs_float64_alone": err, "checks_pass": bool(err < 1e-3)}


# ---- many independent calibrations ------------------------------------------------------------------------
def calibrations(device, Kc, ins, T, check_alone=3):
    from vascsim.calib.batched import calibrate_batched
    from vascsim.calib.data import Dataset
    from vascsim.calib.problem import Problem

    t_setup = time.perf_counter()
    vessel = vessel_with(30)
    clear = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    rng = np.random.default_rng(7)
    etas = 3.5e-3 * np.exp(rng.normal(0, 0.2, Kc))
    scales = rng.uniform(0.97, 1.03, (Kc, 30))
    B = Kc * ins
    d, v, a = motion(device, vessel, B, T)
    dn, vn, an = (x.numpy().T.astype(np.float64) for x in (d, v, a))   # (B, T)
    sim64 = Simulator(vessel, clear, "paper", device=device, dtype=np.float64)
    rows = np.repeat(sim64.pack(), Kc, 0)
    rows[:, COL["viscosity_Pa_s"]] = etas
    truth_f = sim64.fused_forces(dn, vn, an, params=rows, radius_correction=scales - 1.0)
    rms = float(np.sqrt(np.mean(truth_f ** 2)))
    meas = truth_f + rng.normal(0, 0.02 * rms, truth_f.shape)
    start = clear.replace(viscosity_Pa_s=4.0e-3)
    problems = []
    for k in range(Kc):
        sl = slice(k * ins, (k + 1) * ins)
        ds = Dataset(dn[sl], vn[sl], an[sl], meas[sl], np.tile(np.arange(T) * 1e-3, (ins, 1)),
                     np.ones((ins, T), bool))
        problems.append(Problem(vessel, start, ds, fit=("viscosity", "radius"), device=str(device)))
    setup_s = time.perf_counter() - t_setup
    res = calibrate_batched(problems, device=str(device))
    est = np.array([e["viscosity_Pa_s"] for e in res.estimates])
    out = {"datasets": Kc, "insertions_each": ins, "T": T, "parameters_each": len(problems[0].names),
           "setup_s": setup_s, "wall_s": res.wall_s, "evaluations": res.evaluations,
           "converged": int(res.converged.sum()), "iterations_max": int(res.iterations.max()),
           "viscosity_rel_error_median": float(np.median(np.abs(est / etas - 1))),
           "viscosity_rel_error_max": float(np.abs(est / etas - 1).max())}
    # check: a few datasets fitted alone give the same estimates
    errs = []
    for k in np.linspace(0, Kc - 1, min(check_alone, Kc)).astype(int):
        alone = calibrate_batched([problems[k]], device=str(device))
        errs.append(float(np.max(np.abs(res.theta[k] - alone.theta[0]) / np.maximum(np.abs(alone.theta[0]), 1e-8))))
    out["check_alone_vs_batched_theta_rel"] = max(errs) if errs else None
    # (the truth is reported, not checked: how well 10 noisy insertions determine it is the data's matter)
    out["checks_pass"] = bool(res.converged.all() and (not errs or max(errs) < 1e-5))
    out["notes"] = res.notes
    return out


# ---- a Gauss-Newton pass (J^T W J, J^T W r from one walking pass) against the forward ---------------------------
def gauss_newton_row(device, n_seg, B, T, corr_row):
    """Time of the fused Gauss-Newton kernel (per-segment local J^T J and J^T r sums, no per-step Jacobian) over
    the same steps as the forward kernel, and its result checked against the per-sample Jacobian in float64."""
    from vascsim.kernels import walk as W

    vessel = vessel_with(n_seg)
    sim = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32)
    d, v, a = motion(device, vessel, B, T)
    rows, corr = sim.pack(), corr_row[None, :n_seg]
    rec = sim.records(rows, corr)
    f = wp.empty((T, B), dtype=float, device=device)
    st_f = sim.steps(d, v, a)
    t_f = timed(lambda: sim.force_of(rec, st_f, out=f), sim.device, 10, 10)
    meas = wp.empty((T, B), dtype=float, device=device)
    wp.launch(scale_kernel, dim=(T, B), inputs=[f, 0.9], outputs=[meas], device=device)
    st = sim.steps(d, v, a, meas, per_set=B)
    groups = min(B, 1024) if sim.device.is_cuda else 1
    t_gn = timed(lambda: W.launch_walk_gauss_newton(sim.model, rec.params, rec.segments, st, sim.threads(st),
                                                     groups, sim.types), sim.device, 10, 10)
    t_gn_all = timed(lambda: sim.normal_of(rows, corr, st, groups), sim.device, 5, 1)
    row = {"segments": n_seg, "B": B, "T": T, "forward_kernel_s": t_f, "gauss_newton_kernel_s": t_gn,
           "gn_over_forward": t_gn / t_f, "gauss_newton_with_host_chain_s": t_gn_all}
    # check on a few insertions in float64: J^T J from the fused pass against the per-sample Jacobian's
    few = min(B, 8)
    sim64 = Simulator(vessel, Params(), "paper", device=device, dtype=np.float64)
    dn, vn, an = (x.numpy()[:, :few].T.astype(np.float64) for x in (d, v, a))
    mn = meas.numpy()[:, :few].T.astype(np.float64)
    _, jtj, jtr = sim64.gauss_newton(dn, mn, vn, an, radius_correction=corr[0])
    J = sim64.jacobian(dn, vn, an, radius_correction=corr[0]).reshape(few * T, -1)
    r = (sim64.fused_forces(dn, vn, an, radius_correction=corr[0]) - mn).reshape(-1)
    row["check_jtj_vs_per_sample_f64"] = rel_err(jtj[0], J.T @ J)
    row["check_jtr_vs_per_sample_f64"] = rel_err(jtr[0], J.T @ r)
    row["checks_pass"] = bool(row["check_jtj_vs_per_sample_f64"] < 1e-9 and row["check_jtr_vs_per_sample_f64"] < 1e-9)
    return row


# ---- the product's fit on the GPU against the same fit on the CPU ---------------------------------------------
def device_match(device, ins=10, T=2000, starts=2):
    """`vascsim.calibrate(..., device=...)` (the product's path, paper mode, viscosity + radii + offset) on the
    CPU and on this device from the same sessions: the estimates must agree within 1e-5 relative."""
    from vascsim import api
    from vascsim.calib.data import Dataset

    vessel = vessel_with(30)
    truth = Params(viscosity_Pa_s=4.2e-3)
    rng = np.random.default_rng(3)
    cpu = Simulator(vessel, truth, "paper", device="cpu", dtype=np.float64)
    dcpu, vcpu, acpu = motion(wp.get_device("cpu"), vessel, ins, T)
    dn, vn, an = (x.numpy().T.astype(np.float64) for x in (dcpu, vcpu, acpu))
    f = cpu.fused_forces(dn, vn, an)
    rms = float(np.sqrt(np.mean(f ** 2)))
    meas = f + 0.003 + rng.normal(0, 0.05 * rms, f.shape)
    ds = Dataset(dn, vn, an, meas, np.tile(np.arange(T) * 1e-3, (ins, 1)), np.ones((ins, T), bool))
    out = {"insertions": ins, "T": T, "starts": starts}
    est = {}
    for dev in ("cpu", str(device)):
        t0 = time.perf_counter()
        cal = api.calibrate(vessel, ds, Params(), fit="viscosity,radius,offset", starts=starts, device=dev)
        out[f"wall_s_{dev}"] = time.perf_counter() - t0
        out[f"converged_{dev}"] = bool(cal.converged)
        est[dev] = np.array([float(v) for v in cal.result.theta], np.float64)
    a_, b_ = est["cpu"], est[str(device)]
    out["estimate_rel_diff_max"] = float(np.max(np.abs(a_ - b_) / np.maximum(np.abs(a_), 1e-12)))
    out["checks_pass"] = bool(out["estimate_rel_diff_max"] < 1e-5)
    return out


def main():
    global BUDGET
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes (CPU smoke test)")
    ap.add_argument("--steps", type=int, default=1024)
    ap.add_argument("--sizes", type=int, nargs="*", help="insertion counts of the forward/gradient grid")
    ap.add_argument("--budget-s", type=float, default=540.0, help="stop starting new parts after this many s")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    ap.add_argument("--out")
    a = ap.parse_args()
    BUDGET = a.budget_s
    wp.init()
    cuda = wp.is_cuda_available()
    device = wp.get_device("cuda:0" if cuda else "cpu")
    T = 64 if a.quick else a.steps
    sizes = a.sizes or ([256, 1024] if a.quick else [131072, 1048576])
    res = {"device": device.name if cuda else "cpu", "steps": T, "budget_s": BUDGET, "rows": [], "skipped": []}
    try:
        import torch

        res["torch"] = torch.__version__
        if cuda:
            res["card"] = torch.cuda.get_device_name(0)
    except ImportError:
        torch = None
    res["warp"] = wp.config.version
    corr_row = 0.02 * np.sin(np.arange(300) * 0.7)
    # compile every kernel of the run first (both float types), outside every timing
    t_c = time.perf_counter()
    for n_seg, mode in ((30, "paper"), (30, "physical")):
        grid_row(device, n_seg, mode, 64, 16, corr_row)
    res["compile_warmup_s"] = time.perf_counter() - t_c
    print(f"kernels compiled and checked in {res['compile_warmup_s']:.1f} s", flush=True)
    bw = copy_bandwidth(device, (1 << 30) if cuda and not a.quick else (1 << 24))
    res["copy_bandwidth_B_s"] = bw
    print(f"device {res['device']}: copy bandwidth {bw / 1e12:.3f} TB/s (read + write)", flush=True)

    name_out = "gpu_rollout" if cuda else "gpu_rollout_cpu_smoke"

    def part(name, cost_s, fn):
        if left() < cost_s:
            res["skipped"].append(f"{name}: {left():.0f} s of budget left, needs about {cost_s:.0f} s")
            print(f"skipped {name} (budget)", flush=True)
            return None
        try:
            return fn()
        except Exception as e:  # noqa: BLE001  (out of memory at the largest sizes...: say so, go on)
            res.setdefault("errors", []).append(f"{name}: {type(e).__name__}: {str(e)[:300]}")
            print(f"{name}: {type(e).__name__}: {str(e)[:200]}", flush=True)
            traceback.print_exc(file=sys.stderr)
            return None
        finally:  # what is measured so far survives a kill
            res["wall_s"] = time.perf_counter() - T0
            write(name_out, {**res, "partial": True}, a.out)

    # 1) forward and fused gradient, both modes, 30 and 300 segments
    for B in sizes:
        for n_seg in (30, 300):
            for mode in ("paper", "physical"):
                out = part(f"grid N={n_seg} {mode} B={B}", 10 if cuda else 1,
                           lambda: grid_row(device, n_seg, mode, B, T, corr_row))
                if out is None:
                    continue
                row, _ = out
                floor = bw / BYTES_FORWARD
                row["floor_steps_s"] = floor
                row["share_of_floor"] = row["forward_steps_s"] / floor
                res["rows"].append(row)
                print(f"N={n_seg:3d} {mode:8s} B={B:8d}: forward {row['forward_steps_s']:.3e} steps/s "
                      f"({row['share_of_floor']:.0%} of floor), fwd+bwd {row['fb_over_f']:.2f}x forward, "
                      f"checks {'ok' if row['checks_pass'] else 'FAILED'}", flush=True)
    # 1a) a Gauss-Newton pass against the forward (the fused calibration kernels)
    if hasattr(Simulator, "normal_of"):
        gn = []
        for n_seg in (30, 300):
            r = part(f"gauss-newton N={n_seg}", 10 if cuda else 1, lambda: gauss_newton_row(device, n_seg, sizes[0], T, corr_row))
            if r:
                gn.append(r)
                print(f"N={n_seg:3d} Gauss-Newton pass {r['gn_over_forward']:.2f}x the forward kernel "
                      f"(checks {'ok' if r['checks_pass'] else 'FAILED'})", flush=True)
        res["gauss_newton"] = gn
    else:
        res["skipped"].append("gauss-newton: this checkout has no fused Gauss-Newton kernel")
    # 3b) the product's fit on this device against the CPU
    if cuda or a.quick:
        dm = part("device match", 60 if cuda else 1, lambda: device_match(device, *((10, 2000) if cuda and not a.quick else (2, 200))))
        if dm:
            res["device_match"] = dm
            print(f"calibrate on {device} vs cpu: estimates within {dm['estimate_rel_diff_max']:.1e} relative "
                  f"({dm['wall_s_cpu']:.1f} s cpu, {dm[f'wall_s_{device}']:.1f} s {device})", flush=True)
    # 3) independent calibrations
    Kc, ci = (1024, 10) if cuda and not a.quick else (4, 2)
    cal = part("calibrations", 90 if cuda else 1, lambda: calibrations(device, Kc, ci, max(T, 1024)))
    if cal:
        res["calibrations"] = cal
        print(f"{Kc} calibrations of {ci} insertions ({cal['parameters_each']} parameters each): "
              f"{cal['wall_s']:.1f} s, {cal['converged']} converged", flush=True)
    # 4) the PyTorch peer (paper mode, the largest size of the grid that torch fits; compile last)
    if torch is not None:
        peer = []
        Bt = 131072 if cuda and not a.quick else 256
        for n_seg in (30, 300):
            r = part(f"torch peer N={n_seg}", 45 if cuda else 1,
                     lambda: torch_peer(device, n_seg, Bt, T, cuda and not a.no_compile, res["rows"], corr_row))
            if r:
                peer.append(r)
                print("torch peer", json.dumps({k: (round(x, 6) if isinstance(x, float) else x)
                                                 for k, x in r.items()}), flush=True)
        res["torch_peer"] = peer
    # 2) K parameter sets at once against one set over the same steps
    Kp, ins = (1024, 10) if cuda and not a.quick else (16, 10)
    ms = part("K parameter sets", 20 if cuda else 1, lambda: multi_sets(device, Kp, ins, T, corr_row))
    if ms:
        res["multi_sets"] = ms
        print(f"K={Kp} parameter sets x {ins} insertions: gradient {ms['all_sets_gradient_s'] * 1e3:.2f} ms, "
              f"one set over the same steps {ms['one_set_same_steps_gradient_s'] * 1e3:.2f} ms "
              f"({ms['ratio']:.2f}x)", flush=True)
    # 1b) steps per thread (chunk), 30 segments, paper mode, at the first size: informs default_chunk
    def chunk_sweep():
        B = sizes[0]
        vessel = vessel_with(30)
        sim = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32)
        d, v, a_ = motion(device, vessel, B, T)
        pw, cw = sim.array(sim.pack()), sim.array(corr_row[None, :30])
        _, rec = sim.launch_records(pw, cw)
        f = wp.empty((T, B), dtype=float, device=device)
        pg, cg = sim.array(sim.pack(), requires_grad=True), sim.array(corr_row[None, :30], requires_grad=True)
        out = []
        for ch in sorted({16, 32, 64, 128, 256, T}):
            if ch > T:
                continue
            tf = timed(lambda: sim.launch_walk_force(rec, pw, d, v, a_, chunk=ch, out=f), sim.device, 5, 5)
            tb = timed(lambda: (pg.grad.zero_(), cg.grad.zero_(), sim.walk_loss_grad(pg, cg, d, v, a_, f, chunk=ch)),
                       sim.device, 5, 5)
            out.append({"chunk": ch, "forward_kernel_s": tf, "loss_grad_s": tb, "forward_steps_s": B * T / tf})
        return {"B": B, "T": T, "rows": out}

    cs = part("chunk sweep", 10 if cuda else 1, chunk_sweep)
    if cs:
        res["chunk_sweep"] = cs
        print("steps per thread:", ", ".join(f"{r['chunk']}: {r['forward_kernel_s'] * 1e3:.3f} / {r['loss_grad_s'] * 1e3:.3f} ms"
                                            for r in cs["rows"]), flush=True)
    # float32 against float64 (the smoke test's figure): the largest error seen by the grid checks
    f_err = [r["check_forward_f32_vs_f64"] for r in res["rows"]]
    res["float32_vs_float64"] = {"max_abs_error_over_max": max(f_err) if f_err else None}
    res["all_checks_pass"] = bool(all(r.get("checks_pass") for r in res["rows"])
                                  and res.get("multi_sets", {}).get("checks_pass", False)
                                  and res.get("calibrations", {}).get("checks_pass", False)
                                  and res.get("device_match", {}).get("checks_pass", True)
                                  and all(r.get("checks_pass") for r in res.get("gauss_newton", []))
                                  and all(p.get("check_torch_vs_warp_forward", 1) < 1e-3
                                          for p in res.get("torch_peer", [])))
    res["wall_s"] = time.perf_counter() - T0
    write(name_out, res, a.out)
    print(f"\ncard {res.get('card', res['device'])}, warp {res['warp']}, torch {res.get('torch')}, T = {T}, "
          f"copy {bw / 1e12:.3f} TB/s, {res['wall_s']:.0f} s, checks {'pass' if res['all_checks_pass'] else 'FAIL'}")
    print("segments mode          B  fwd steps/s  floor share  fwd+bwd/fwd  f32 err")
    for r in res["rows"]:
        print(f"{r['segments']:8d} {r['mode']:9s} {r['B']:8d} {r['forward_steps_s']:12.3e} {r['share_of_floor']:11.0%} "
              f"{r['fb_over_f']:12.2f} {r['check_forward_f32_vs_f64']:8.1e}")
    for p in res.get("torch_peer", []):
        s = [f"torch N={p['segments']} B={p['B']}:"]
        for k in ("eager", "compiled"):
            if f"warp_speedup_vs_{k}_forward" in p:
                s.append(f"warp vs {k}: forward {p[f'warp_speedup_vs_{k}_forward']:.2f}x, "
                         f"fwd+bwd {p[f'warp_speedup_vs_{k}_forward_backward']:.2f}x;")
        print(" ".join(s))
    if "multi_sets" in res:
        print(f"K={res['multi_sets']['K']} sets gradient / one fwd+bwd same steps: {res['multi_sets']['ratio']:.2f}x")
    if "calibrations" in res:
        c = res["calibrations"]
        print(f"{c['datasets']} calibrations x {c['insertions_each']} insertions: {c['wall_s']:.1f} s "
              f"({c['converged']} converged, viscosity error median {c['viscosity_rel_error_median']:.1%})")
    for s in res["skipped"]:
        print("skipped:", s)


BUDGET = 540.0

if __name__ == "__main__":
    main()
