"""Insertion-steps per second of the walking kernels (kernels/walk.py): the rollout with every output, the
force alone, the fused loss+gradient and the Gauss-Newton pass (J^T J, J^T r), against a vectorised NumPy
implementation of the same paper-mode model, in one run (B=1024, T=2048, 30 segments by default)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import timed as _timed  # noqa: E402
from _common import write  # noqa: E402

import warp as wp  # noqa: E402

from vascsim.core import forcemodel as FM  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402
from vascsim.kernels.simulator import Simulator, motion_batch  # noqa: E402


def timeit(fn, repeats=5):
    return _timed(fn, repeats, wp.synchronize)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out")
    a = ap.parse_args()
    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    p = Params()
    B, T = a.batch, a.steps
    base, ang0 = motion_batch("strokes", 16, T, 1e-3, v, seed=1)
    d = np.tile(base, (B // 16 + 1, 1))[:B]
    ang = np.tile(ang0, (B // 16 + 1, 1))[:B]
    vel = np.gradient(d, 1e-3, axis=1)
    meas = FM.forces(v, p, d[:16], vel[:16], ang[:16])["force_N"]
    meas = np.tile(meas, (B // 16 + 1, 1))[:B] * 1.05
    res = {"batch": B, "steps": T, "segments": 30, "device": a.device}
    for dtype in (np.float32,):
        sim = Simulator(v, p, "paper", device=a.device, dtype=dtype)
        pw, cw = sim.array(sim.pack()), sim.array(np.zeros((1, 30)))
        dt_, vt_, at_, mt_ = (sim.time_major(x) for x in (d, vel, ang, meas))
        fw = wp.empty((T, B), dtype=sim.wp_dtype, device=sim.device)
        st = sim.steps(dt_, vt_, at_, mt_, per_set=B)

        def rollout():
            sim.rollout(d, vel, ang)

        def walk_fwd():
            _, rec = sim.launch_records(pw, cw)
            sim.launch_walk_force(rec, pw, dt_, vt_, at_, out=fw)

        def walk_fwd_bwd():
            sim.walk_loss_grad(pw, cw, dt_, vt_, at_, mt_)

        def gauss_newton():
            sim.normal_of(sim.pack(), np.zeros((1, 30)), st)

        for key, fn in (("rollout_all_outputs", rollout), ("walk_forward", walk_fwd),
                        ("walk_forward_backward", walk_fwd_bwd), ("gauss_newton", gauss_newton)):
            t = timeit(fn, a.repeats)
            res[f"{key}_s"], res[f"{key}_steps_per_s"] = t, B * T / t
        res["warp_forward_s"] = res["walk_forward_s"]
        res["backward_over_forward"] = res["walk_forward_backward_s"] / res["walk_forward_s"]
        res["gauss_newton_over_forward"] = res["gauss_newton_s"] / res["walk_forward_s"]
    # the NumPy peer: the same paper-mode model, vectorised (searchsorted + gathers), forward only
    t_np = timeit(lambda: FM.forces(v, p, d, vel, ang, mode="paper"), a.repeats)
    res["numpy_forward_steps_per_s"] = B * T / t_np
    res["numpy_forward_s"] = t_np
    res["warp_over_numpy_forward"] = t_np / res["warp_forward_s"]
    for k, val in res.items():
        print(f"{k:36s} {val:.4g}" if isinstance(val, float) else f"{k:36s} {val}")
    write("kernels_cpu" if a.device == "cpu" else f"kernels_{a.device.replace(':', '')}", res, a.out)


if __name__ == "__main__":
    main()
