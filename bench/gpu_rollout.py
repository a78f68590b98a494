"""GPU benchmark (issue 8): Warp rollout forward and forward+backward against the copy-bandwidth floor and the
same paper-mode model in eager and compiled PyTorch; CUDA-graph replay of a calibration step; float32 against
float64; K parameter sets at once against one at a time. One script, one call, a short table last.

    python bench/gpu_rollout.py               # on a GPU machine (full sizes)
    python bench/gpu_rollout.py --quick       # small sizes, also on CPU (CI smoke test)
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import timed as _timed  # noqa: E402
from _common import write  # noqa: E402

import warp as wp  # noqa: E402

from vascsim.core.forcemodel import COL, PARAM_COLUMNS, curvature_grid, pack_params  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.kernels import forces as K  # noqa: E402
from vascsim.kernels.simulator import TABLE_NAMES, Simulator  # noqa: E402

wp.config.log_level = wp.LOG_WARNING


@wp.kernel
def make_motion(length: float, dt: float, depth_out: wp.array2d(dtype=float), vel_out: wp.array2d(dtype=float),
                angle_out: wp.array2d(dtype=float)):
    """Push-pull strokes with a per-insertion speed, generated on the device (no host transfer)."""
    b, t = wp.tid()
    speed = 0.01 + 0.02 * float(b % 97) / 97.0
    period = 0.02 / speed
    x = float(t) * dt
    ph = x / period - wp.floor(x / period)
    d = wp.min((wp.floor(x / period) * 0.5 + wp.min(ph, 0.75) / 0.75 - wp.max(ph - 0.75, 0.0) * 2.0) * 0.02,
               0.98 * length)
    depth_out[b, t] = wp.max(d, 0.0)
    vel_out[b, t] = wp.where(ph < 0.75, speed * 1.333, -speed * 4.0 * 0.5)
    angle_out[b, t] = 0.3 * float(b % 13) + x


def vessel_with(n: int) -> VesselModel:
    s = np.linspace(0.0, 0.045, 301)
    pts = np.stack([s, 0.004 * np.sin(s / 0.01), np.zeros_like(s)], 1)
    x = (np.arange(n) + 0.5) / n
    radius = 3e-3 - 1.0e-3 * (x > 0.5) - 0.2e-3 * np.sin(17 * x) * (x > 0.66)
    return VesselModel.from_profile(pts, radius)


def timed(fn, repeats=5):
    return _timed(fn, repeats, wp.synchronize)


def copy_bandwidth(device, nbytes):
    a = wp.zeros(nbytes // 4, dtype=float, device=device)
    b = wp.zeros(nbytes // 4, dtype=float, device=device)
    t = timed(lambda: wp.copy(b, a), 10)
    return 2 * nbytes / t  # bytes read + written per second


def torch_model(torch, vessel: VesselModel, params: Params, dev):
    """The paper-mode model as a PyTorch user would write it (searchsorted, gathers, cumsum, autograd)."""
    pv = pack_params(params)
    edges = torch.tensor(vessel.segment_edges_m, dtype=torch.float32, device=dev)
    mid = torch.tensor(vessel.segment_start_m + 0.5 * vessel.segment_length_m, dtype=torch.float32, device=dev)
    L = torch.tensor(vessel.segment_length_m, dtype=torch.float32, device=dev)
    R0 = torch.tensor(vessel.segment_radius_m, dtype=torch.float32, device=dev)
    inv_ds, k1g, k2g = curvature_grid(vessel)
    k1g = torch.tensor(k1g, dtype=torch.float32, device=dev)
    k2g = torch.tensor(k2g, dtype=torch.float32, device=dev)
    a, dp, k = pv[COL["catheter_radius_m"]], pv[COL["segment_pressure_drop_Pa"]], pv[COL["shear_coefficient"]]
    rt, phi, lb = pv[COL["tip_radius_m"]], pv[COL["tip_bend_rad"]], pv[COL["tip_bend_length_m"]]
    kc, cd, h = pv[COL["contact_stiffness_N_m"]], pv[COL["contact_damping_N_s_m"]], pv[COL["contact_smoothing_m"]]
    mu, veps = pv[COL["friction_coefficient"]], pv[COL["friction_velocity_m_s"]]
    n = len(L)

    def forces(eta, corr, d, v, ang):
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
        return drag + shear + contact

    return forces


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--steps", type=int, default=1024)
    ap.add_argument("--out")
    a = ap.parse_args()
    wp.init()
    cuda = wp.is_cuda_available()
    device = "cuda:0" if cuda else "cpu"
    dev = wp.get_device(device)
    T = 64 if a.quick else a.steps
    sizes = [256, 1024] if a.quick else [1024, 16384, 131072, 1048576]
    res = {"device": dev.name if cuda else "cpu", "steps": T, "rows": []}
    if cuda:
        import torch

        res["card"] = torch.cuda.get_device_name(0)
        res["torch"] = torch.__version__
    res["warp"] = wp.config.version
    bw = copy_bandwidth(device, (1 << 30) if not a.quick else (1 << 24))
    res["copy_bandwidth_B_s"] = bw
    print(f"device {res['device']}: copy bandwidth {bw / 1e12:.3f} TB/s (read + write)", flush=True)
    bytes_per_step = 16.0   # reads depth, velocity, angle (12 B), writes force (4 B)
    for n_seg in (30, 300):
        vessel = vessel_with(n_seg)
        for mode in ("paper", "physical"):
            sim = Simulator(vessel, Params(), mode, device=device, dtype=np.float32)
            for B in sizes:
                try:
                    d = wp.zeros((B, T), dtype=float, device=device)
                    v = wp.zeros((B, T), dtype=float, device=device)
                    ang = wp.zeros((B, T), dtype=float, device=device)
                    wp.launch(make_motion, dim=(B, T), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d, v, ang],
                              device=device)
                    pw = sim.array(sim.pack())
                    cw = sim.array(np.zeros((1, n_seg)))
                    tabs = sim.launch_tables(pw, cw)
                    t_f = timed(lambda: sim.launch_rollout(tabs, pw, d, v, ang, force_only=True), 5)
                    meas = wp.zeros((B, T), dtype=float, device=device)
                    ones = wp.full((B, T), 1.0, dtype=float, device=device)
                    rep = min(4096, B) if cuda else 1

                    def fwd_bwd():
                        pg = sim.array(sim.pack(), requires_grad=True)
                        cg = sim.array(np.zeros((1, n_seg)), requires_grad=True)
                        tape = wp.Tape()
                        with tape:
                            tb = sim.launch_tables(pg, cg, requires_grad=True, rows=rep)
                            out = sim.launch_rollout(tb, pg, d, v, ang, requires_grad=True, force_only=True)
                            part = wp.zeros(B, dtype=float, device=device, requires_grad=True)
                            wp.launch(K.squared_error_kernel, dim=B, inputs=[out["force_N"], meas, ones],
                                      outputs=[part], device=device)
                            loss = sim.reduce_sum(part)
                        tape.backward(loss=loss)
                        return pg.grad, cg.grad

                    t_fb = timed(fwd_bwd, 3)
                    floor = bw / bytes_per_step
                    row = {"segments": n_seg, "mode": mode, "B": B, "forward_steps_s": B * T / t_f,
                           "forward_s": t_f, "forward_backward_s": t_fb, "fb_over_f": t_fb / t_f,
                           "floor_steps_s": floor, "share_of_floor": B * T / t_f / floor}
                    res["rows"].append(row)
                    print(f"N={n_seg:3d} {mode:8s} B={B:8d}: forward {B * T / t_f:.3e} steps/s "
                          f"({row['share_of_floor']:.0%} of floor), fwd+bwd {t_fb / t_f:.1f}x forward", flush=True)
                    del d, v, ang, meas, ones
                except Exception as e:  # out of memory at the largest sizes: say so, go on
                    res["rows"].append({"segments": n_seg, "mode": mode, "B": B, "error": str(e)[:200]})
                    print(f"N={n_seg} {mode} B={B}: {type(e).__name__}: {str(e)[:120]}", flush=True)
    # PyTorch peer, paper mode, 30 segments
    if cuda:
        import torch

        vessel = vessel_with(30)
        fm = torch_model(torch, vessel, Params(), "cuda")
        peer = []
        compiled = None
        try:
            compiled = torch.compile(fm)
        except Exception as e:
            res["torch_compile_error"] = str(e)[:200]
        for B in ([1024, 16384, 131072] if not a.quick else [256]):
            d = wp.zeros((B, T), dtype=float, device=device)
            v = wp.zeros((B, T), dtype=float, device=device)
            ang = wp.zeros((B, T), dtype=float, device=device)
            wp.launch(make_motion, dim=(B, T), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d, v, ang], device=device)
            td, tv, ta = wp.to_torch(d), wp.to_torch(v), wp.to_torch(ang)

            def tsync(fn):
                fn()
                torch.cuda.synchronize()
                ts = []
                for _ in range(5):
                    t0 = time.perf_counter()
                    fn()
                    torch.cuda.synchronize()
                    ts.append(time.perf_counter() - t0)
                return statistics.median(ts)

            eta = torch.tensor(3.5e-3, device="cuda", requires_grad=True)
            corr = torch.zeros(30, device="cuda", requires_grad=True)
            row = {"B": B}
            for name, f in (("eager", fm), ("compiled", compiled)):
                if f is None:
                    continue
                try:
                    with torch.no_grad():
                        row[f"{name}_forward_s"] = tsync(lambda: f(eta, corr, td, tv, ta))

                    def fb():
                        loss = (f(eta, corr, td, tv, ta) ** 2).sum()
                        loss.backward()
                    row[f"{name}_forward_backward_s"] = tsync(fb)
                except Exception as e:
                    row[f"{name}_error"] = str(e)[:200]
            w = [r for r in res["rows"] if r.get("B") == B and r.get("segments") == 30 and r.get("mode") == "paper"
                 and "forward_s" in r]
            if w:
                for name in ("eager", "compiled"):
                    if f"{name}_forward_s" in row:
                        row[f"warp_speedup_vs_{name}_forward"] = row[f"{name}_forward_s"] / w[0]["forward_s"]
                        row[f"warp_speedup_vs_{name}_forward_backward"] = row[f"{name}_forward_backward_s"] / w[0]["forward_backward_s"]
            peer.append(row)
            print("torch peer", json.dumps({k: (round(x, 5) if isinstance(x, float) else x) for k, x in row.items()}), flush=True)
        res["torch_peer"] = peer
    # CUDA graph of one calibration step (tables, rollout, loss, backward) at a small size
    if cuda:
        vessel = vessel_with(30)
        sim = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32)
        B = 1024
        d = wp.zeros((B, T), dtype=float, device=device)
        v = wp.zeros((B, T), dtype=float, device=device)
        ang = wp.zeros((B, T), dtype=float, device=device)
        wp.launch(make_motion, dim=(B, T), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d, v, ang], device=device)
        meas = wp.zeros((B, T), dtype=float, device=device)
        ones = wp.full((B, T), 1.0, dtype=float, device=device)
        pg = sim.array(sim.pack(), requires_grad=True)
        cg = sim.array(np.zeros((1, 30)), requires_grad=True)
        tape = wp.Tape()
        with tape:
            tb = sim.launch_tables(pg, cg, requires_grad=True, rows=1024)
            out = sim.launch_rollout(tb, pg, d, v, ang, requires_grad=True, force_only=True)
            part = wp.zeros(B, dtype=float, device=device, requires_grad=True)
            wp.launch(K.squared_error_kernel, dim=B, inputs=[out["force_N"], meas, ones], outputs=[part], device=device)
            loss = sim.reduce_sum(part)

        def step():
            tape.forward() if hasattr(tape, "forward") else None
            tape.zero()
            tape.backward(loss=loss)
        try:
            with wp.ScopedCapture(device=device) as cap:
                tape.zero()
                tape.backward(loss=loss)
            t_graph = timed(lambda: wp.capture_launch(cap.graph), 20)
            t_plain = timed(lambda: (tape.zero(), tape.backward(loss=loss)), 20)
            res["cuda_graph"] = {"B": B, "plain_backward_s": t_plain, "graph_backward_s": t_graph,
                                 "speedup": t_plain / t_graph}
            print(f"CUDA graph (backward of a calibration step, B={B}): {t_plain * 1e6:.0f} us plain, "
                  f"{t_graph * 1e6:.0f} us replayed", flush=True)
        except Exception as e:
            res["cuda_graph"] = {"error": str(e)[:200]}
    # float32 against float64 on the same inputs
    vessel = vessel_with(30)
    B = 4096 if cuda else 64
    d32 = wp.zeros((B, T), dtype=float, device=device)
    v32 = wp.zeros((B, T), dtype=float, device=device)
    a32 = wp.zeros((B, T), dtype=float, device=device)
    wp.launch(make_motion, dim=(B, T), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d32, v32, a32], device=device)
    dn, vn, an = d32.numpy(), v32.numpy(), a32.numpy()
    f32 = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32).rollout(dn, vn, an).force_N
    f64 = Simulator(vessel, Params(), "paper", device=device, dtype=np.float64).rollout(dn.astype(np.float64), vn.astype(np.float64), an.astype(np.float64)).force_N
    scale = np.abs(f64).max()
    res["float32_vs_float64"] = {"max_abs_error_over_max": float(np.abs(f32 - f64).max() / scale),
                                 "median_rel_error": float(np.median(np.abs(f32 - f64) / np.maximum(np.abs(f64), 1e-12 * scale)))}
    print(f"float32 vs float64: max |error| / max |F| = {res['float32_vs_float64']['max_abs_error_over_max']:.2e}", flush=True)
    # K parameter sets at once (one launch) against one at a time
    Kp = 1024 if cuda else 16
    ins = 10
    d1 = wp.zeros((ins, T), dtype=float, device=device)
    v1 = wp.zeros((ins, T), dtype=float, device=device)
    a1 = wp.zeros((ins, T), dtype=float, device=device)
    wp.launch(make_motion, dim=(ins, T), inputs=[float(vessel.route_length_m), 1e-3], outputs=[d1, v1, a1], device=device)
    dn, vn, an = d1.numpy(), v1.numpy(), a1.numpy()
    sim = Simulator(vessel, Params(), "paper", device=device, dtype=np.float32)
    meas = sim.rollout(dn, vn, an).force_N
    rng = np.random.default_rng(0)
    rows = np.repeat(sim.pack(), Kp, 0)
    rows[:, COL["viscosity_Pa_s"]] *= np.exp(rng.normal(0, 0.3, Kp))
    order_d, order_v, order_a = (np.repeat(x, Kp, 0) for x in (dn, vn, an))   # insertion j of set k at j*K + k
    t_all = timed(lambda: sim.loss_and_grad(order_d, np.repeat(meas, Kp, 0), order_v, order_a, params=rows), 3)
    t_one = timed(lambda: sim.loss_and_grad(dn, meas, vn, an, params=rows[:1]), 5)
    res["multi_start"] = {"K": Kp, "insertions": ins, "all_at_once_gradient_s": t_all, "one_gradient_s": t_one,
                          "sequential_estimate_s": t_one * Kp, "speedup": t_one * Kp / t_all}
    print(f"K={Kp} parameter sets: one gradient evaluation of all at once {t_all * 1e3:.1f} ms against "
          f"{t_one * Kp * 1e3:.0f} ms one at a time ({t_one * Kp / t_all:.0f}x)", flush=True)
    write("gpu_rollout" if cuda else "gpu_rollout_cpu_smoke", res, a.out)
    print("\nsegments mode      B        fwd steps/s  floor share  fwd+bwd/fwd")
    for r in res["rows"]:
        if "forward_s" in r:
            print(f"{r['segments']:8d} {r['mode']:9s} {r['B']:8d} {r['forward_steps_s']:12.3e} {r['share_of_floor']:11.0%} "
                  f"{r['fb_over_f']:11.1f}")


if __name__ == "__main__":
    main()
