"""Acceptance of issue 20 (sensor dynamics, robust refit) on sessions from an independent generator, not
`vascsim synth`: irregular human-like motion made here (a smoothed random velocity with a forward bias, at 2 kHz),
the true force from core/forcemodel.py's NumPy model at 2 kHz, then a sensor made here: a first-order lag
integrated at 2 kHz, sampling at 200 Hz (instantaneous, or an integrating ADC: the mean of the last 5 ms), a
per-session offset drift (a warm-up of 2 mN over the session), noise (Gaussian or Student-t(3), 5% of the RMS
force) and quantisation; velocity from the sampled depth (an encoder's). Paper vessel, 30 segments, 10
insertions, one session file each, a 3 mN offset, `calibrate` defaults.

The tip touches the wall (the default Params: segments 14-29) in the data and the model alike. Cases: none (no
imperfection), drift, lag, adc, t3, quant, contact (a local contact mismatch: the data's tip also catches on
the wall in two segments, 5 and 6, where the model's geometry has no contact: a bump of up to 5 noise sd over
them, force the model does not produce). Each over --seeds seeds; t3, quant and contact
are fitted twice (defaults and --robust off) to compare with least squares.

Per fit: coverage of the 95% intervals of what is called identifiable, radius RMS error (calibrated and
nominal), the sensor found, the likely causes, whether the robust refit fired, seconds.
    python bench/calib_imperfect.py --seeds 3 [--cases none drift ...] [--out DIR]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.calib.data import load_sessions  # noqa: E402
from vascsim.calib.fit import calibrate  # noqa: E402
from vascsim.calib.problem import Problem  # noqa: E402
from vascsim.core.forcemodel import forces  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.session import write_session  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402

FINE_HZ = 2000.0
RATE_HZ = 200.0
OFFSET_N = 3.0e-3
BUMP_SEGMENTS = (5, 6)
BUMP_SD = 5.0
CASES = {
    "none": {},
    "drift": {"drift_N": 2e-3},
    "lag": {"lag_s": 0.020},
    "adc": {"adc": True},
    "t3": {"t3": True},
    "quant": {"quantum_N": 0.5e-3},
    "contact": {"bump": True},
}
COMPARE_LS = ("t3", "quant", "contact")


def human_motion(rng, route_m, fine_dt):
    """Depth (m) at fine_dt: a forward-biased smoothed random velocity (0.5-3 cm/s bursts, pauses, pull-backs),
    reflected into [0, 0.98 route]."""
    mean_v = rng.uniform(0.008, 0.02)
    n = int(1.15 * route_m / (0.45 * mean_v) / fine_dt)
    white = rng.normal(0.0, 1.0, n)
    k = int(0.4 / fine_dt)                                  # 0.4 s smoothing: human bandwidth
    ker = np.hanning(2 * k + 1)
    ker /= ker.sum()
    v = mean_v * (0.45 + 1.3 * np.convolve(white, ker, mode="same") * math.sqrt(2 * k + 1) / 2.0)
    depth = np.empty(n)
    x, end = 0.0, 0.98 * route_m
    for i in range(n):
        x += v[i] * fine_dt
        if x < 0:
            x = -x
        if x > end:
            x = 2 * end - x
        depth[i] = x
    return depth


def make_sessions(vessel, case, seed, out_dir, mode="paper", insertions=10):
    spec = CASES[case]
    rng = np.random.default_rng(1000 + seed)
    scale = np.clip(1 + rng.normal(0, 0.017, vessel.segment_count), 0.96, 1.04)
    true_vessel = vessel.with_radii(vessel.segment_radius_m * scale)
    params = Params()
    fine_dt, step = 1.0 / FINE_HZ, int(FINE_HZ / RATE_HZ)
    sessions = []
    for k in range(insertions):
        d = human_motion(rng, vessel.route_length_m, fine_dt)
        v = np.gradient(d, fine_dt)
        ang = np.cumsum(rng.normal(0, 0.002, d.size))
        f = forces(true_vessel, params, d, v, ang, mode=mode)["force_N"]
        y = f + OFFSET_N
        if spec.get("lag_s"):
            a = math.exp(-fine_dt / spec["lag_s"])
            from scipy.signal import lfilter

            y, _ = lfilter([1 - a], [1, -a], y, zi=[a * y[0]])
        if spec.get("adc"):     # each 200 Hz sample the mean of the last 5 ms
            c = np.cumsum(np.concatenate([[0.0], y]))
            idx = np.arange(step, y.size, step)
            ys = (c[idx] - c[idx - step]) / step
            idx = idx - 1
        else:
            idx = np.arange(step - 1, y.size, step)
            ys = y[idx]
        t = idx * fine_dt
        if spec.get("drift_N"):   # a warm-up: 2 mN over the session, settling
            u = (t - t[0]) / (t[-1] - t[0])
            ys = ys + spec["drift_N"] * (1 - np.exp(-2.5 * u)) / (1 - math.exp(-2.5))
        sessions.append((t, d[idx], ang[idx], ys, f[idx]))
    rms = float(np.sqrt(np.mean(np.concatenate([s[4] for s in sessions]) ** 2)))
    sigma = 0.05 * rms
    if spec.get("bump"):
        lo = vessel.segment_start_m[BUMP_SEGMENTS[0]]
        hi = vessel.segment_start_m[BUMP_SEGMENTS[-1]] + vessel.segment_length_m[BUMP_SEGMENTS[-1]]
        for s in sessions:
            u = (s[1] - lo) / (hi - lo)
            s[3][:] += np.where((u > 0) & (u < 1), BUMP_SD * sigma * np.sin(np.pi * np.clip(u, 0, 1)), 0.0)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k, (t, d, ang, ys, _f) in enumerate(sessions):
        noise = (rng.standard_t(3, ys.size) * sigma) if spec.get("t3") else rng.normal(0, sigma, ys.size)
        meas = ys + noise
        if spec.get("quantum_N"):
            meas = np.round(meas / spec["quantum_N"]) * spec["quantum_N"]
        vel = np.gradient(d, t)     # from the encoder's samples
        p = out / f"s{k:02d}.csv"
        write_session(p, {"time_s": t, "depth_m": d, "force_N": meas, "angle_rad": ang, "velocity_m_s": vel},
                      metadata={"source": "bench/calib_imperfect.py", "sensor_noise_N": f"{sigma:.6g}",
                                "sample_rate_hz": f"{RATE_HZ:g}", "mode": mode}, overwrite=True)
        files.append(str(p))
    # the drift's mean over a session is part of the constant offset (the drift terms are zero-mean per session)
    mean_drift = spec.get("drift_N", 0.0) * float(np.mean([np.mean((1 - np.exp(-2.5 * (s[0] - s[0][0]) / (s[0][-1] -
                                                            s[0][0]))) / (1 - math.exp(-2.5))) for s in sessions]))
    truth = {"radius_m": true_vessel.segment_radius_m.tolist(), "params": params.to_dict(),
             "offset_N": OFFSET_N + mean_drift,
             "sigma_N": sigma}
    return files, truth


def true_value(p, truth):
    """The truth of fitted parameter ``p`` (calib.params.Param); None where the generator has none (drift)."""
    if p.kind == "offset":
        return truth["offset_N"]
    if p.kind == "radius":
        return truth["radius_m"][p.segment]
    if p.kind == "drift":
        return None
    return truth["params"].get(p.key)


def fit_one(vessel, case, files, truth, robust):
    data = load_sessions(files)
    t0 = time.perf_counter()
    pb = Problem(vessel, Params(), data, mode="paper")
    res = calibrate(pb, robust=robust)
    sec = time.perf_counter() - t0
    pairs = []
    for p, st in res.by_param():
        tv = true_value(p, truth)
        if st["ci95"] is None or not st.get("identifiable") or tv is None:
            continue
        pairs.append((p.key, bool(st["ci95"][0] <= tv <= st["ci95"][1])))
    R0 = vessel.segment_radius_m
    Rt = np.array(truth["radius_m"])
    Rc = np.array([res.estimates.get(f"radius_m[{i}]", {"estimate": R0[i]})["estimate"] for i in range(R0.size)])
    rb = res.diagnostics.get("robust", {})
    return {"converged": res.converged, "seconds": sec, "identifiable": len(pairs),
            "covered": sum(c for _, c in pairs), "missed": [k for k, c in pairs if not c],
            "held": len(res.held), "radius_rel_error": (Rc / Rt - 1).tolist(),
            "radius_rms_calibrated": float(np.sqrt(np.mean((Rc / Rt - 1) ** 2))),
            "radius_rms_nominal": float(np.sqrt(np.mean((R0 / Rt - 1) ** 2))),
            "radius_identifiable": [bool(res.estimates.get(f"radius_m[{i}]", {}).get("identifiable")) for i in
                                    range(R0.size)],
            "radius_rel_se": [(lambda st: st["std_error"] / st["estimate"] if st.get("std_error") else None)(
                res.estimates.get(f"radius_m[{i}]", {})) for i in range(R0.size)],
            "misfit": res.diagnostics["misfit"], "causes": res.diagnostics["likely_causes"],
            "sensor": res.diagnostics.get("sensor"), "robust": rb.get("method", "off"),
            "left_out": rb.get("left_out", rb.get("down_weighted", 0)),
            "viscosity_identifiable": res.estimates["viscosity_Pa_s"]["identifiable"],
            "model_contact_segments": _contact_segments(pb, res)}


def _contact_segments(pb, res):
    from vascsim.calib.fit import _segment_contact

    return [int(i) for i in np.flatnonzero(_segment_contact(pb, res.theta) > 0)]


CAUSE_KEY = {"drift": "offset drift", "lag": "sensor lag", "adc": "sample averaging"}


def summarise(case, rows, ls_rows=None):
    cov = sum(r["covered"] for r in rows)
    tot = sum(r["identifiable"] for r in rows)
    s = {"fits": len(rows), "converged": sum(r["converged"] for r in rows), "intervals": tot, "covered": cov,
         "coverage": cov / tot if tot else None,
         "radius_rms_calibrated_mean": float(np.mean([r["radius_rms_calibrated"] for r in rows])),
         "radius_rms_nominal_mean": float(np.mean([r["radius_rms_nominal"] for r in rows])),
         "calibrated_below_nominal": sum(r["radius_rms_calibrated"] < r["radius_rms_nominal"] for r in rows),
         "refit_fired": sum(r["robust"] not in ("off",) and not str(r["robust"]).startswith("off") for r in rows),
         "seconds_median": float(np.median([r["seconds"] for r in rows]))}
    if case in CAUSE_KEY:
        s["cause_named_first"] = sum(bool(r["causes"]) and r["causes"][0].startswith(CAUSE_KEY[case]) for r in rows)
        s["cause_named"] = sum(any(c.startswith(CAUSE_KEY[case]) for c in r["causes"]) for r in rows)
    if ls_rows:
        a = np.array([r["radius_rms_calibrated"] for r in rows])
        b = np.array([r["radius_rms_calibrated"] for r in ls_rows])
        s["least_squares_radius_rms_mean"] = float(b.mean())
        s["radius_rms_over_least_squares"] = float(a.mean() / b.mean())
        if case == "contact":
            worst, ok, ok_se, n = [], 0, 0, 0
            for r, q in zip(rows, ls_rows):
                touch = set(BUMP_SEGMENTS)      # where the data hold force the model does not produce
                for i, (ea, eb) in enumerate(zip(r["radius_rel_error"], q["radius_rel_error"])):
                    if i in touch:
                        continue
                    n += 1
                    ok += abs(ea) <= 2 * max(abs(eb), 1e-4)
                    worst.append(abs(ea) / max(abs(eb), 1e-4))
                    # the same against least squares' error as it is known: its standard error where the
                    # realised error happened to be smaller (a lucky least-squares estimate is not a standard)
                    ok_se += abs(ea) <= 2 * max(abs(eb), q["radius_rel_se"][i] or 0.0, 1e-4)
            s["radii_outside_the_mismatch_within_2x_least_squares_error"] = f"{ok} of {n}"
            s["radii_outside_the_mismatch_within_2x_least_squares_error_or_se"] = f"{ok_se} of {n}"
            s["outside_the_mismatch_worst_error_ratio"] = float(max(worst)) if worst else None
    return s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--cases", nargs="+", default=list(CASES))
    ap.add_argument("--out")
    a = ap.parse_args()
    sv = synth_vessel("paper")
    vessel = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    out = {"seeds": a.seeds, "generator": "bench/calib_imperfect.py (independent of vascsim synth)",
           "fine_rate_hz": FINE_HZ, "sample_rate_hz": RATE_HZ, "offset_N": OFFSET_N, "noise": "5% of the RMS force",
           "cases": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for case in a.cases:
            rows, ls_rows = [], []
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                files, truth = make_sessions(vessel, case, seed, Path(tmp) / f"{case}_{seed}")
                r = fit_one(vessel, case, files, truth, "auto")
                r["seed"] = seed
                rows.append(r)
                line = (f"{case:8s} seed {seed:2d}: {r['covered']:2d}/{r['identifiable']:2d} held {r['held']:2d} rms "
                        f"{r['radius_rms_calibrated']:.3%} vs {r['radius_rms_nominal']:.3%} refit {r['robust'][:5]} "
                        f"sensor {r['sensor'] and {k: r['sensor'][k] for k in ('lag_s', 'window_s', 'drift_order')}} "
                        f"{r['seconds']:.0f} s cause {(r['causes'] or ['-'])[0][:50]!r} missed {r['missed']}")
                if case in COMPARE_LS:
                    q = fit_one(vessel, case, files, truth, "off")
                    ls_rows.append(q)
                    line += f" | LS {q['covered']}/{q['identifiable']} rms {q['radius_rms_calibrated']:.3%}"
                print(line, flush=True)
            out["cases"][case] = {"summary": summarise(case, rows, ls_rows or None), "fits": rows,
                                  "least_squares_fits": ls_rows or None}
            print(case, out["cases"][case]["summary"], flush=True)
            write("calib_imperfect", out, a.out)     # after every case: a later failure keeps what was measured


if __name__ == "__main__":
    main()
