"""Calibration speed on CPU (issue 19 targets) and the estimates the fused path must reproduce.

Scenarios (paper vessel of 30 segments, default `calibrate` settings: --fit auto, 8 starts, robust auto):
  synth     `vascsim synth` defaults (10 insertions at 200 Hz, seed 0, noise 5% of the RMS force)
  long      10 sessions x 4,000 samples at 1 kHz (random-depth insertions, noise 5% of the RMS force)
  many      64 `synth` data sets (seeds 1..64) through vascsim.calibrate_many, against one of them alone (best
            of --repeats); --batch auto|on|off: calibrate_many's batch (auto: batched on a GPU, one after another
            on a CPU); --sequential: and against the same fits one after the other (vascsim.calibrate each),
            with the largest difference and each fit's own time (the spread of the fits' costs)

Wall times are the best of --repeats runs (the machine is shared); ratios come from the same run
(``--baseline /path/with/main`` times main's code on the same data first, in a subprocess).
``--record FILE`` writes the estimates of synth and long (bench/results/calib_estimates_main.json: main's code
before the fused path); ``--check FILE`` compares this code's with them (relative difference; the offset's,
whose true value is 0, relative to its standard error).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.calib.data import Dataset, load_sessions  # noqa: E402
from vascsim.calib.fit import calibrate  # noqa: E402
from vascsim.calib.problem import Problem  # noqa: E402
from vascsim.calib.synth import synth_sessions  # noqa: E402
from vascsim.core.forcemodel import forces  # noqa: E402
from vascsim.core.motion import motion_profile  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402


def paper_vessel() -> VesselModel:
    sv = synth_vessel("paper")
    return VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))


def synth_data(vessel, seed, tmp) -> Dataset:
    d = Path(tmp) / f"synth_{seed}"
    synth_sessions(vessel, Params(), d, seed=seed, overwrite=True)
    return load_sessions(sorted(glob.glob(str(d / "session_*.csv"))))


def long_data(vessel, sessions=10, samples=4000, rate_hz=1000.0, seed=0) -> Dataset:
    """``sessions`` insertions of ``samples`` samples at ``rate_hz``: random smooth depth over the route, the
    radii perturbed by U(-3%, 3%) as synth does, Gaussian noise 5% of the RMS force (declared)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    true = vessel.with_radii(vessel.segment_radius_m * rng.uniform(0.97, 1.03, vessel.segment_count))
    D, V, A, F = [], [], [], []
    for k in range(sessions):
        depth, angle = motion_profile("random", samples, dt, vessel.route_length_m, seed=seed * 7919 + k)
        vel = np.gradient(depth, dt)
        D.append(depth), V.append(vel), A.append(angle)
        F.append(forces(true, Params(), depth, vel, angle)["force_N"])
    F = np.array(F)
    sigma = 0.05 * float(np.sqrt(np.mean(F ** 2)))
    F = F + rng.normal(0.0, sigma, F.shape)
    t = np.broadcast_to(np.arange(samples) * dt, F.shape).copy()
    return Dataset(np.array(D), np.array(V), np.array(A), F, t, np.ones(F.shape, bool),
                   noise_N=np.full(sessions, sigma))


def estimates(res) -> dict:
    return {k: st["estimate"] for k, st in res.estimates.items()}


def fit_once(vessel, data):
    t0 = time.perf_counter()
    pb = Problem(vessel, Params(), data)
    res = calibrate(pb)
    return time.perf_counter() - t0, res


def best_of(fn, repeats):
    ts, out = [], None
    for _ in range(repeats):
        t, out = fn()
        ts.append(t)
    return min(ts), ts, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenarios", nargs="+", default=["synth", "long", "many"])
    ap.add_argument("--many", type=int, default=64)
    ap.add_argument("--sequential", action="store_true", help="also fit the --many data sets one after the other")
    ap.add_argument("--batch", choices=["auto", "on", "off"], default="auto", help="calibrate_many's batch")
    ap.add_argument("--record", help="write the estimates of synth and long to this JSON file")
    ap.add_argument("--check", help="compare the estimates with this recorded JSON file")
    ap.add_argument("--baseline", help="a PYTHONPATH holding another vascsim (e.g. main's): its synth and long "
                                       "fits run first, in a subprocess of this run, for the ratios")
    ap.add_argument("--out")
    a = ap.parse_args()
    baseline = None
    if a.baseline:
        import subprocess

        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "PYTHONPATH": a.baseline}
            subprocess.run([sys.executable, __file__, "--scenarios", "synth", "long", "--repeats", str(a.repeats),
                            "--out", f"{tmp}/b.json"], env=env, check=True, capture_output=True, text=True)
            baseline = json.loads(Path(f"{tmp}/b.json").read_text())["scenarios"]
    vessel = paper_vessel()
    batch = {"auto": None, "on": True, "off": False}[a.batch]
    out = {"repeats": a.repeats, "load_average_at_start": list(os.getloadavg()), "scenarios": {}}
    est = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.scenarios:
            if name in ("synth", "long"):
                data = synth_data(vessel, 0, tmp) if name == "synth" else long_data(vessel)
                best, ts, res = best_of(lambda: fit_once(vessel, data), a.repeats)
                est[name] = {"estimates": estimates(res), "held": list(res.held), "loss_N2": res.loss,
                             "converged": res.converged,
                             "std_error": {k: st["std_error"] for k, st in res.estimates.items()}}
                out["scenarios"][name] = {"samples": int(data.sample_count), "best_s": best, "runs_s": ts,
                                          "parameters": len(res.names), "held": len(res.held),
                                          "converged": bool(res.converged)}
                print(name, out["scenarios"][name], flush=True)
            elif name == "many":
                from vascsim import calibrate_many

                sets = [synth_data(vessel, s, tmp) for s in range(1, a.many + 1)]
                one = []
                for _ in range(a.repeats):
                    t0 = time.perf_counter()
                    calibrate_many([sets[0]], vessel=vessel, batch=batch)
                    one.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                many = calibrate_many(sets, vessel=vessel, batch=batch)
                t_many = time.perf_counter() - t0
                out["scenarios"]["many"] = {"K": a.many, "batch": a.batch, "one_best_s": min(one), "one_runs_s": one,
                                            "many_s": t_many, "ratio": t_many / min(one),
                                            "converged": int(sum(c.converged for c in many)),
                                            "load_average": list(os.getloadavg())}
                if a.sequential:   # the same fits one after the other (vascsim.calibrate each)
                    from vascsim import calibrate as calibrate_one

                    t0 = time.perf_counter()
                    alone, each = [], []
                    for ds in sets:
                        t1 = time.perf_counter()
                        alone.append(calibrate_one(vessel, ds))
                        each.append(time.perf_counter() - t1)
                    t_seq = time.perf_counter() - t0
                    worst = max(abs(c.estimates[k]["estimate"] - a_.estimates[k]["estimate"])
                                / max(abs(a_.estimates[k]["estimate"]), a_.estimates[k]["std_error"] or 0.0, 1e-300)
                                for c, a_ in zip(many, alone) for k in a_.estimates)
                    out["scenarios"]["many"].update(sequential_s=t_seq, many_over_sequential=t_many / t_seq,
                                                    sequential_each_s=each,
                                                    max_rel_difference_batch_vs_alone=worst)
                print("many", out["scenarios"]["many"], flush=True)
    out["load_average_at_end"] = list(os.getloadavg())
    if baseline:
        out["baseline"] = {"pythonpath": a.baseline, "scenarios": baseline}
        for name, b in baseline.items():
            if name in out["scenarios"]:
                out["scenarios"][name]["baseline_best_s"] = b["best_s"]
                out["scenarios"][name]["speedup_over_baseline"] = b["best_s"] / out["scenarios"][name]["best_s"]
        print("against the baseline:", {k: v.get("speedup_over_baseline") for k, v in out["scenarios"].items()})
    if a.record:
        Path(a.record).write_text(json.dumps(est, indent=1, sort_keys=True) + "\n")
    if a.check:
        ref = json.loads(Path(a.check).read_text())
        worst = {}
        for name, e in est.items():
            if name not in ref:
                continue
            r = ref[name]["estimates"]
            # relative to each value, but the offset's (near 0 without an offset) to its standard error
            scale = {k: max(abs(r[k]), e["std_error"].get(k) or 0.0) if k == "force_offset_N" else abs(r[k])
                     for k in r}
            worst[name] = max(abs(e["estimates"][k] - r[k]) / max(scale[k], 1e-300) for k in r)
            worst[name + "_same_held"] = sorted(e["held"]) == sorted(ref[name]["held"])
        out["check_against_fixture"] = worst
        print("max relative difference from the fixture:", worst)
    write("calib_speed", out, a.out)


if __name__ == "__main__":
    main()
