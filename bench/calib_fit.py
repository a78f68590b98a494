"""Acceptance of the default calibration (issue 12) over seeded `vascsim synth` data sets: paper vessel, 30
segments, 10 insertions at 200 Hz, tip contact on (the default Params), force noise 5% of the RMS force.

Scenarios (each over --seeds seeds, default `calibrate` settings: --fit auto, 8 starts, torch):
  offset      defaults plus a sensor offset of 3 mN (about 0.2 x the RMS force)
  clear       well specified, tip clear of the wall (blood-flow forces only), no offset: intervals must cover 95%
  shear       as offset, with a shear coefficient 1.5x the model's in the data
  shear_clear tip clear of the wall (blood-flow forces only), shear coefficient 1.5x: must be flagged
  shear_u40   as shear, fitted with --shear-uncertainty 0.4 (the shear coefficient's uncertainty propagated)
  physical    physical mode, defaults plus the offset
  unmodelled  tip clear in the model, but the data's tip touches the wall softly (about 9% of the samples, peak
              about 3 noise sd): a small unmodelled contact
`--robust off` reruns them with least squares only (the default is calibrate's, auto; the unmodelled row of
bench/RESULTS.md compares both).
Per scenario: converged fits, coverage of the 95% intervals of the parameters called identifiable, any such
interval wider than a factor 10, calibrated vs nominal radius RMS error, misfit flags, viscosity error, the
largest relative error of a parameter called identifiable, how often the robust refit fired, seconds per fit.
"""

from __future__ import annotations

import argparse
import glob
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
from vascsim.calib.report import baseline_errors  # noqa: E402
from vascsim.calib.synth import synth_sessions  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402

OFFSET_N = 3.0e-3
ROBUST = "auto"
CLEAR = dict(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
# a small contact the fitted model lacks: the data's tip is bent (0.13 rad, 1.25 mm ball) and touches the wall
# softly in the deep segments (about 9% of the samples, peak about 3 noise sd); the model's tip is CLEAR's
TOUCH = dict(tip_bend_rad=0.13, tip_radius_m=1.25e-3, contact_stiffness_N_m=0.3, contact_damping_N_s_m=0.0,
             friction_coefficient=0.0)
SCENARIOS = {
    "offset": dict(mode="paper", data={}, model={}, offset=OFFSET_N),
    "clear": dict(mode="paper", data=CLEAR, model=CLEAR, offset=0.0),
    "shear": dict(mode="paper", data={"shear_coefficient": 1.5 * 2 * math.pi}, model={}, offset=OFFSET_N),
    "shear_clear": dict(mode="paper", data={"shear_coefficient": 1.5 * 2 * math.pi, **CLEAR}, model=CLEAR,
                        offset=0.0),
    "shear_u40": dict(mode="paper", data={"shear_coefficient": 1.5 * 2 * math.pi}, model={}, offset=OFFSET_N,
                      shear_uncertainty=0.4),
    "physical": dict(mode="physical", data={}, model={}, offset=OFFSET_N),
    "unmodelled": dict(mode="paper", data=TOUCH, model=CLEAR, offset=0.0),
    # physical mode with the mesh's real accuracy stated: `vascsim synth` perturbs the radii by U(-3%, +3%), sd 1.7%
    "physical_mesh2pct": dict(mode="physical", data={}, model={}, offset=OFFSET_N, radius_accuracy=0.02),
}


def true_value(p, truth):
    """The truth of fitted parameter ``p`` (calib.params.Param)."""
    if p.kind == "offset":
        return truth["sensor"]["offset_N"]
    if p.kind == "radius":
        return truth["radius_m"][p.segment]
    return truth["parameters"].get(p.key)


def run_case(vessel, name, sc, seed, tmp):
    d = Path(tmp) / f"{name}_{seed}"
    truth = synth_sessions(vessel, Params(**sc["data"]), d, mode=sc["mode"], seed=seed, offset_N=sc["offset"])
    data = load_sessions(sorted(glob.glob(str(d / "session_*.csv"))))
    t0, c0 = time.perf_counter(), time.process_time()
    pb = Problem(vessel, Params(**sc["model"]), data, mode=sc["mode"])
    res = calibrate(pb, shear_uncertainty=sc.get("shear_uncertainty", 0.0), robust=ROBUST,
                    radius_accuracy=sc.get("radius_accuracy", 0.05))
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    pairs, wide = [], []
    for p, st in res.by_param():
        if st["ci95"] is None:
            continue
        tv = true_value(p, truth)
        lo, hi = st["ci95"]
        pairs.append((p.key, bool(lo <= tv <= hi)))
        if p.kind != "offset" and (lo <= 0 or hi / lo > 10):
            wide.append(p.key)
    be = baseline_errors(pb, res, truth)
    rel = {p.key: st["estimate"] / true_value(p, truth) - 1 for p, st in res.by_param()
           if st["identifiable"] and p.kind != "offset"}
    worst = max(rel, key=lambda k: abs(rel[k]), default=None)
    rb = res.diagnostics.get("robust", {})
    return {"seed": seed, "converged": res.converged, "seconds": sec, "cpu_seconds": cpu, "identifiable": len(pairs),
            "covered": sum(c for _, c in pairs), "missed": [k for k, c in pairs if not c], "wide_identifiable": wide,
            "held": len(res.held), "radius_rms_calibrated": be["calibrated_rms"], "radius_rms_nominal": be["nominal_rms"],
            "misfit": res.diagnostics["misfit"], "flags": res.diagnostics["flags"],
            "causes": res.diagnostics["likely_causes"],
            "viscosity": res.estimates["viscosity_Pa_s"]["estimate"],
            "viscosity_identifiable": res.estimates["viscosity_Pa_s"]["identifiable"],
            "viscosity_rel_error": res.estimates["viscosity_Pa_s"]["estimate"] / truth["parameters"]["viscosity_Pa_s"] - 1,
            "worst_identifiable": worst, "worst_rel_error": rel[worst] if worst else None,
            "worst_rel_se": (res.estimates[worst]["std_error"] / res.estimates[worst]["estimate"]) if worst else None,
            "robust": rb.get("method", "off"), "down_weighted": rb.get("down_weighted", 0),
            "below_half_weight": rb.get("below_half_weight", 0)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--physical-seeds", type=int, default=None, help="seeds for the physical scenario (default --seeds)")
    ap.add_argument("--robust", default="auto", choices=("auto", "huber", "off"))
    ap.add_argument("--out")
    a = ap.parse_args()
    global ROBUST
    ROBUST = a.robust
    sv = synth_vessel("paper")
    vessel = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    out = {"seeds": a.seeds, "robust": a.robust, "offset_N": OFFSET_N, "noise_fraction_of_rms": 0.05, "insertions": 10,
           "sample_rate_hz": 200.0, "scenarios": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.scenarios:
            sc = SCENARIOS[name]
            n = a.physical_seeds if (name == "physical" and a.physical_seeds) else a.seeds
            rows = []
            for seed in range(1, n + 1):
                rows.append(run_case(vessel, name, sc, seed, tmp))
                r = rows[-1]
                print(f"{name:12s} seed {seed:3d}: conv {r['converged']!s:5s} {r['covered']:2d}/{r['identifiable']:2d} "
                      f"held {r['held']:2d} rms {r['radius_rms_calibrated']:.3%} vs {r['radius_rms_nominal']:.3%} "
                      f"misfit {r['misfit']!s:5s} rob {r['robust'][:5]} eta {r['viscosity_rel_error']:+.1%} {r['seconds']:5.1f} s ({r['cpu_seconds']:.1f} s cpu)  missed {r['missed']}",
                      flush=True)
            cov = sum(r["covered"] for r in rows)
            tot = sum(r["identifiable"] for r in rows)
            summ = {"fits": len(rows), "converged": sum(r["converged"] for r in rows), "intervals": tot,
                    "covered": cov, "coverage": cov / tot if tot else None,
                    "wide_called_identifiable": sum(len(r["wide_identifiable"]) for r in rows),
                    "radius_rms_calibrated_mean": float(np.mean([r["radius_rms_calibrated"] for r in rows])),
                    "radius_rms_nominal_mean": float(np.mean([r["radius_rms_nominal"] for r in rows])),
                    "calibrated_below_nominal": sum(r["radius_rms_calibrated"] < r["radius_rms_nominal"] for r in rows),
                    "misfit_flagged": sum(r["misfit"] for r in rows),
                    "viscosity_identifiable": sum(r["viscosity_identifiable"] for r in rows),
                    "viscosity_rel_error_mean": float(np.mean([r["viscosity_rel_error"] for r in rows])),
                    "viscosity_rel_error_mean_identifiable": float(np.mean([r["viscosity_rel_error"] for r in rows
                                                                             if r["viscosity_identifiable"]]))
                    if any(r["viscosity_identifiable"] for r in rows) else None,
                    "worst_identifiable_abs_rel_error_median": float(np.median([abs(r["worst_rel_error"] or 0)
                                                                               for r in rows])),
                    "robust_fired": sum(r["robust"] == "huber" for r in rows),
                    "seconds_per_fit_median": float(np.median([r["seconds"] for r in rows])),
                    "seconds_per_fit_max": float(np.max([r["seconds"] for r in rows])),
                    "cpu_seconds_per_fit_median": float(np.median([r["cpu_seconds"] for r in rows]))}
            print(name, summ, flush=True)
            out["scenarios"][name] = {"summary": summ, "fits": rows}
    write("calib_fit", out, a.out)


if __name__ == "__main__":
    main()
