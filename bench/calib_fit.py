"""Calibration on synthetic paper-mode data (30 segments, 10 insertions, force noise 5% of the signal's RMS):
recovery, wall time of both backends, and the peer scipy.optimize.least_squares on a NumPy implementation of
the same model with a finite-difference Jacobian, all in one run. ``--trials N`` adds a coverage study of the
95% intervals over N seeded data sets."""

from __future__ import annotations

import argparse
import glob
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.calib.data import load_sessions  # noqa: E402
from vascsim.calib.fit import calibrate  # noqa: E402
from vascsim.calib.problem import Problem  # noqa: E402
from vascsim.calib.synth import synth_sessions  # noqa: E402
from vascsim.core.forcemodel import forces  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402

TRUTH = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)   # the tip stays clear of the wall: blood-flow forces only


def case(seed, insertions, rate, tmp, speed=0.01):
    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    d = Path(tmp) / f"s{seed}_{rate:g}_{speed:g}"
    truth = synth_sessions(v, TRUTH, d, insertions=insertions, sample_rate_hz=rate, noise_fraction=0.05, seed=seed,
                           speed_m_s=speed)
    return v, truth, load_sessions(sorted(glob.glob(str(d / "session_*.csv"))))


def errors(res, truth):
    vis = res.estimates["viscosity_Pa_s"]["estimate"] / TRUTH.viscosity_Pa_s - 1
    rad = [res.estimates[f"radius_m[{i}]"]["estimate"] / truth["radius_m"][i] - 1
           for i in range(30) if f"radius_m[{i}]" in res.estimates]
    return vis, float(np.max(np.abs(rad)))


def scipy_peer(v, data, start: Params):
    """The peer a researcher would write: the NumPy model and least_squares with a 2-point Jacobian."""
    a = start.catheter_radius_m
    R0 = v.segment_radius_m
    m = data.mask

    def resid(th):
        p = start.replace(viscosity_Pa_s=math.exp(th[0]))
        R = a + (R0 - a) * np.exp(th[1:])
        f = forces(v, p, data.depth_m, data.velocity_m_s, data.angle_rad, radius_correction=R / R0 - 1)["force_N"]
        return f[m] - data.force_N[m]

    th0 = np.concatenate([[math.log(start.viscosity_Pa_s)], np.zeros(30)])
    t0 = time.perf_counter()
    r = least_squares(resid, th0, method="lm", x_scale="jac")
    return time.perf_counter() - t0, math.exp(r.x[0]), a + (R0 - a) * np.exp(r.x[1:]), r.nfev


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--insertions", type=int, default=10)
    ap.add_argument("--rate-hz", type=float, nargs="+", default=[200.0, 1000.0])
    ap.add_argument("--trials", type=int, default=0)
    ap.add_argument("--trial-rate-hz", type=float, default=100.0)
    ap.add_argument("--out")
    a = ap.parse_args()
    out = {"insertions": a.insertions, "noise_fraction_of_rms": 0.05, "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        for rate, speed in [(r, 0.01) for r in a.rate_hz]:
            v, truth, data = case(1, a.insertions, rate, tmp, speed)
            start = TRUTH.replace(viscosity_Pa_s=TRUTH.viscosity_Pa_s * 1.3)
            row = {"sample_rate_hz": rate, "insertion_speed_m_s": speed, "samples": data.sample_count}
            for be in ("torch", "jax"):
                cold = calibrate(Problem(v, start, data), backend=be)   # first fit: imports, jit, kernel loads
                res = calibrate(Problem(v, start, data), backend=be)    # a warm process (a sweep's later jobs)
                ve, re_ = errors(res, truth)
                row[be] = {"seconds": res.seconds, "cold_seconds": cold.seconds, "viscosity_rel_error": ve, "radius_max_rel_error": re_,
                           "converged": res.converged, "jacobians": res.jacobians,
                           "viscosity_rel_std_error": res.estimates["viscosity_Pa_s"]["std_error"] / res.estimates["viscosity_Pa_s"]["estimate"],
                           "theta": res.theta.tolist()}
            row["torch_vs_jax_max_rel_difference"] = float(np.max(np.abs(np.array(row["torch"]["theta"]) - np.array(row["jax"]["theta"]))))
            t, vis, rad, nfev = scipy_peer(v, data, start)
            row["scipy_peer"] = {"seconds": t, "viscosity_rel_error": vis / TRUTH.viscosity_Pa_s - 1,
                                 "radius_max_rel_error": float(np.max(np.abs(rad / np.array(truth["radius_m"]) - 1))),
                                 "evaluations": nfev}
            row["torch_over_scipy_time"] = row["torch"]["seconds"] / t
            out["cases"].append(row)
            print(f"{rate:6.0f} Hz {speed * 1e3:4.0f} mm/s {data.sample_count:7d} samples | torch {row['torch']['seconds']:5.2f} s (cold {row['torch']['cold_seconds']:.2f})  jax "
                  f"{row['jax']['seconds']:5.2f} s  scipy peer {t:5.2f} s | viscosity err {row['torch']['viscosity_rel_error']:+.3%} "
                  f"radius max err {row['torch']['radius_max_rel_error']:.3%}")
        if a.trials:
            hits, total = 0, 0
            t0 = time.perf_counter()
            for seed in range(100, 100 + a.trials):
                v, truth, data = case(seed, a.insertions, a.trial_rate_hz, tmp)
                res = calibrate(Problem(v, TRUTH.replace(viscosity_Pa_s=4.0e-3), data), backend="torch")
                true = {"viscosity_Pa_s": TRUTH.viscosity_Pa_s}
                true.update({f"radius_m[{i}]": truth["radius_m"][i] for i in range(30)})
                for k, st in res.estimates.items():
                    if st["ci95"] is not None:
                        total += 1
                        hits += st["ci95"][0] <= true[k] <= st["ci95"][1]
            out["coverage"] = {"trials": a.trials, "sample_rate_hz": a.trial_rate_hz, "intervals": total,
                               "inside": hits, "fraction": hits / total, "seconds": time.perf_counter() - t0}
            print(f"coverage of the 95% intervals over {a.trials} trials: {hits}/{total} = {hits / total:.3f}")
    write("calib_fit", out, a.out)


if __name__ == "__main__":
    main()
