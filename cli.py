"""The ``vascsim`` command line. Heavy libraries are imported inside each verb, so that ``serve`` and
``console`` stay lean. stdout carries results only (tables, summaries); progress and notes go to stderr.
Bad input: a one-line message and exit code 2, no traceback (``--verbose`` shows dependencies' messages and,
for an internal error, the traceback)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vascsim import __version__
from vascsim._env import apply_telemetry_env, is_verbose, quiet_libraries, set_verbose

# Nothing phones home: the switches the installed dependencies read, before any is imported.
apply_telemetry_env()

from vascsim.core.errors import InputError  # noqa: E402

# Verbs that run the Warp kernels: Warp is initialised quietly before them.
_WARP_VERBS = {"simulate", "calibrate", "demo"}


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Help that shows each option's default (when it has one worth showing)."""

    def _get_help_string(self, action):
        h = action.help or ""
        if ("%(default)" in h or "default" in h.lower() or action.default is None or action.default is False
                or action.default is argparse.SUPPRESS or isinstance(action, argparse._HelpAction)):
            return h
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            h += " (default: %(default)s)"
        return h

class _Parser(argparse.ArgumentParser):
    """Every parser (the top one and each verb's) takes -v/--verbose and -q/--quiet, before or after the verb.
    Their default is SUPPRESS, so that a verb's parser does not reset what was given before the verb."""

    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kw)
        if kw.get("add_help", True):
            self.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                              help="let Warp, JAX, Ray and rerun print their own messages; tracebacks of internal "
                                   "errors (anywhere on the line)")
            self.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                              help="no progress lines or notes on stderr (warnings and errors still), anywhere on "
                                   "the line")

    def error(self, message):
        self.exit(2, f"vascsim: error: {message} (see --help)\n")


_quiet = False


def _say(msg: str) -> None:
    """A progress line or note on stderr (none with --quiet)."""
    if not _quiet:
        print(msg, file=sys.stderr, flush=True)


def _warn(msg: str) -> None:
    """A warning on stderr (also with --quiet)."""
    print(msg, file=sys.stderr, flush=True)


def _progress():
    """The API's progress sink: stderr, or nothing with --quiet."""
    return not _quiet


def _emit_json(doc) -> None:
    """One JSON document on stdout (finite numbers or null)."""
    import json

    from vascsim.api import finite_json

    print(json.dumps(finite_json(doc), indent=1, allow_nan=False))


def _check_writable(path, overwrite, field, suffixes=None, folder=False):
    from vascsim.api import check_writable

    return check_writable(path, overwrite, field, suffixes, folder)


# ---- vessel -------------------------------------------------------------------------------------------
def _vessel_doc(v, viscosity_Pa_s=3.5e-3) -> dict:
    """A vessel's segment table and route as a JSON document (vessel info / build --json)."""
    rh = v.poiseuille_resistance(viscosity_Pa_s)
    return {"name": v.name, "segment_count": v.segment_count, "route_length_m": v.route_length_m,
            "viscosity_Pa_s": viscosity_Pa_s, "total_resistance_Pa_s_m3": float(rh.sum()),
            "segments": [{"index": i, "start_m": float(v.segment_start_m[i]), "length_m": float(v.segment_length_m[i]),
                          "radius_m": float(v.segment_radius_m[i]), "resistance_Pa_s_m3": float(rh[i])}
                         for i in range(v.segment_count)],
            "route": v.route}


def _opening_doc(o, inlet) -> dict:
    return {"index": o.index, "centre_m": [float(x) for x in o.centroid_m], "radius_m": float(o.radius_m),
            "piece": int(o.component), "inlet": o.index == inlet}


def cmd_vessel_build(a):
    from vascsim.geometry.build import build_vessel

    if a.segments is not None and a.segment_length_m is not None:
        raise InputError("give --segments or --segment-length-m, not both", field="--segments")
    if a.segments is not None and a.segments < 2:    # before reading the mesh
        raise InputError(f"need at least 2 segments, got {a.segments}", field="--segments")
    if a.segment_length_m is not None and not a.segment_length_m > 0:
        raise InputError(f"must be positive, got {a.segment_length_m}", field="--segment-length-m")
    from vascsim.geometry.readers import is_vmtk_centreline, vessel_from_centreline

    _check_writable(a.output, a.overwrite, "--output")
    from vascsim.api import Progress

    n = a.segments if a.segment_length_m is None else None
    with Progress(_progress()).phase(f"building the vessel from {Path(a.mesh).name}"):
        if is_vmtk_centreline(a.mesh) if Path(a.mesh).is_file() else False:
            model = vessel_from_centreline(a.mesh, units=a.units, segment_count=n,
                                           segment_length_m=a.segment_length_m, start=a.from_, end=a.to,
                                           surface=getattr(a, "surface", None))
        elif getattr(a, "surface", None):
            raise InputError("--surface goes with a centreline file (.vtp/.vtk with MaximumInscribedSphereRadius); "
                             "this input is itself a surface", file=a.mesh, field="--surface")
        else:
            model = build_vessel(a.mesh, units=a.units, segment_count=n, segment_length_m=a.segment_length_m,
                                 start=a.from_, end=a.to)
    model.save(a.output)
    notes = [f"note: {r}" for r in model.build.get("repairs", [])]
    if model.build.get("radius_convention"):
        notes.append(f"radius convention: {model.build['radius_convention']}")
    chk = model.build.get("lumen_check")
    if chk:
        notes.append(f"centreline at least {chk['min_wall_distance_m'] * 1e3:.2f} mm inside the wall; radius of "
                     f"curvature at least {chk['min_curvature_radius_over_lumen_radius']:.2f} x the lumen radius")
    if model.route:
        js = ", ".join(f"{j['depth_m'] * 1e3:.1f} mm" for j in model.route["junctions"]) or "none"
        notes.append(f"route: opening {model.route['from_opening']} -> {model.route['to_opening']} "
                     f"(inlet {model.route['inlet_opening']}); junctions passed at {js}")
    for n_ in notes:
        _say(n_)
    if a.json:
        _emit_json({**_vessel_doc(model), "output": str(a.output), "repairs": model.build.get("repairs", []),
                    "lumen_check": chk})
    else:
        print(model.table())
    _say(f"wrote {a.output}")


def cmd_vessel_info(a):
    from vascsim.core.vessel import VesselModel

    v = VesselModel.load(a.vessel)
    if a.json:
        _emit_json(_vessel_doc(v, a.viscosity_Pa_s))
        return
    print(v.table(a.viscosity_Pa_s))
    for w in (v.build or {}).get("widenings", []):
        _say(f"flag: segment {w['segment']}: the wall lies {w['max_wall_distance_m'] * 1e3:.2f} mm from the route, "
             f"{w['max_wall_distance_over_radius']:.2f} x its radius (a widening or side opening not cut)")
    for h in (v.build or {}).get("wall_holes", []):
        x = [c * 1e3 for c in h["position_m"]]
        _say(f"note: a hole in the wall at ({x[0]:.1f}, {x[1]:.1f}, {x[2]:.1f}) mm was {h['action']} ({h['reason']})")
    if v.route:
        js = ", ".join(f"{j['depth_m'] * 1e3:.1f} mm" for j in v.route.get("junctions", [])) or "none"
        _say(f"route: opening {v.route['from_opening']} -> {v.route['to_opening']} "
             f"(inlet {v.route.get('inlet_opening')}); junctions at {js}")


def cmd_vessel_openings(a):
    from vascsim.api import Progress
    from vascsim.geometry.build import load_mesh, pick_inlet

    with Progress(_progress()).phase(f"reading {Path(a.mesh).name}"):
        m = load_mesh(a.mesh, a.units)
    for r in m.repairs:
        _say(f"note: {r}")
    inlet = pick_inlet(m) if m.openings else None
    if a.json:
        _emit_json({"mesh": str(a.mesh), "units": m.units, "openings": [_opening_doc(o, inlet) for o in m.openings],
                    "repairs": m.repairs})
        return
    if not m.openings:
        print("no openings: the mesh is a closed surface (a route needs two open ends)")
    for o in m.openings:
        print(o.describe() + ("  inlet" if o.index == inlet else ""))


def cmd_vessel_tree(a):
    from vascsim.api import Progress
    from vascsim.geometry.build import load_mesh, pick_inlet
    from vascsim.geometry.lumen import Lumen

    with Progress(_progress()).phase(f"reading {Path(a.mesh).name}"):
        m = load_mesh(a.mesh, a.units)
    for r in m.repairs:
        _say(f"note: {r}")
    from vascsim.geometry.build import blind_tree_lines, lumen_openings

    ends = lumen_openings(m)
    if len(ends) == 1:   # one open end (one opening, or two concentric rims): the lumen ends blind
        if a.inlet is not None and a.inlet != ends[0].index:
            raise InputError(f"the lumen's only open end is opening {ends[0].index}", field="--inlet")
        print("\n".join(blind_tree_lines(m)))
        return 0
    if len(m.openings) < 2:
        raise InputError("a branch tree needs at least two openings (see `vascsim vessel openings`)", file=a.mesh)
    inlet = pick_inlet(m) if a.inlet is None else a.inlet
    if not (0 <= inlet < len(m.openings)):
        raise InputError(f"opening {inlet} does not exist (0..{len(m.openings) - 1})", field="--inlet")
    with Progress(_progress()).phase("tracing the lumen (voxel distance field)"):
        lumen = Lumen(m.mesh.vertices, m.mesh.faces, m.openings)
        tree = lumen.tree(inlet)
    unreached = [o.index for o in m.openings if o.index != inlet and o.index not in tree.paths]
    if a.json:
        _emit_json({"mesh": str(a.mesh), "units": m.units, "inlet": inlet, "inlet_given": a.inlet is not None,
                    "openings": [_opening_doc(o, inlet) for o in m.openings],
                    "junctions": [{"index": k, "centre_m": [float(x) for x in j["point_m"]],
                                   "radius_m": float(j["radius_m"]), "subtrees": [list(map(int, s)) for s in j["subtrees"]]}
                                  for k, j in enumerate(tree.junctions)],
                    "branches": [{"id": b["id"], "from": b["from"], "to": b["to"], "length_m": float(b["length_m"]),
                                  "median_radius_m": float(b["median_radius_m"])} for b in tree.branches],
                    "unreached_openings": unreached, "voxel_pitch_m": float(lumen.pitch)})
        return
    print(f"openings ({len(m.openings)}; inlet: opening {inlet}"
          + (")" if a.inlet is not None else ", the widest; among equals, the one apart from the others)"))
    for o in m.openings:
        print("  " + o.describe() + ("  inlet" if o.index == inlet else ""))
    print(f"junctions ({len(tree.junctions)})")
    for k, j in enumerate(tree.junctions):
        c = j["point_m"] * 1e3
        subs = "; ".join(",".join(str(i) for i in s) for s in j["subtrees"])
        print(f"  {k:3d}  centre ({c[0]:9.3f}, {c[1]:9.3f}, {c[2]:9.3f}) mm  radius {j['radius_m'] * 1e3:6.3f} mm  "
              f"splits to openings {subs}")
    print(f"branches ({len(tree.branches)})")
    for b in tree.branches:
        print(f"  {b['id']:3d}  {b['from']:>12s} -> {b['to']:<12s} length {b['length_m'] * 1e3:8.2f} mm  "
              f"median radius {b['median_radius_m'] * 1e3:6.3f} mm")
    if unreached:
        print(f"not reached through the lumen from the inlet: openings {', '.join(map(str, unreached))}")
    print(f"(voxel pitch {lumen.pitch * 1e3:.3f} mm; lengths and radii from the voxel distance field; "
          f"build a route with `vascsim vessel build MESH --from I --to J`)")


def cmd_vessel_synth(a):
    from vascsim.core.jsonio import write_json
    from vascsim.geometry.synth import synth_vessel

    out = Path(a.output)
    truth = Path(a.truth) if a.truth else out.with_suffix(".truth.json")
    _check_writable(out, a.overwrite, "--output")
    _check_writable(truth, a.overwrite, "--truth")
    sv = synth_vessel(a.kind, ring_vertices=a.ring_vertices)
    out.parent.mkdir(parents=True, exist_ok=True)
    sv.trimesh().export(out)
    doc = sv.truth()
    doc["segment_radius_m_30"] = sv.segment_radius_m(30).tolist()
    write_json(truth, doc)
    _say(f"wrote {out} and {truth}")


# ---- simulate / synth / model build ------------------------------------------------------------------
def _load_vp(a):
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel

    vessel = VesselModel.load(a.vessel)
    params = Params.load(a.params) if a.params else Params()
    return vessel, params


def _check_device(device):
    """A Warp device that exists here, or InputError naming the ones that do."""
    if device is None:
        return None
    from vascsim._env import warp_devices

    devs = warp_devices()
    if device in devs or (device == "cuda" and any(d.startswith("cuda") for d in devs)):
        return device
    raise InputError(f"Warp device {device!r} is not available here (devices: {', '.join(devs)})", field="--device")


def cmd_simulate(a):
    import numpy as np

    from vascsim import api

    out = _check_writable(a.out, a.overwrite, "--out", (".npz", ".csv", ".parquet"))
    vessel, params = _load_vp(a)
    device = _check_device(a.device)
    if a.trajectory:
        from vascsim.core.session import read_session

        s = read_session(a.trajectory, require_force=False)
        for w in s.warnings:
            _say(f"note: {w}")
        bad = np.flatnonzero((s.depth_m < 0) | (s.depth_m > vessel.route_length_m))
        if bad.size:
            _say(f"note: {bad.size} rows lie outside the route (0..{vessel.route_length_m:.4g} m): flagged, force 0")
        t, d, f, ids = api.simulate_session(vessel, s, params, mode=a.mode, device=device, progress=_progress())
        prov = {"profile": f"trajectory {a.trajectory}", "dt_s": None}
    else:
        if not a.profile:
            raise InputError("give --profile KIND (with --batch) or --trajectory session.csv", field="--profile")
        t1, d, f = api.run_simulation(vessel, params, profile=a.profile, batch=a.batch, steps=a.steps, dt_s=a.dt_s,
                                      mode=a.mode, seed=a.seed, device=device, progress=_progress())
        t = np.broadcast_to(t1, d.shape)
        ids = np.broadcast_to(np.arange(d.shape[0])[:, None], d.shape)
        prov = {"profile": a.profile, "dt_s": a.dt_s, "seed": a.seed, "batch": a.batch, "steps": a.steps}
    from vascsim.core.hashing import file_sha256

    if out.suffix == ".npz":
        api.save_forces(out, t, d, f, overwrite=a.overwrite, vessel=vessel, params=params, mode=a.mode,
                        source="vascsim simulate", vessel_path=str(a.vessel), vessel_file_sha256=file_sha256(a.vessel),
                        device=str(device or "default"), **prov)
    else:
        from vascsim.core.session import write_session

        meta = {"source": "vascsim simulate", "kind": "simulation", "mode": a.mode,
                "vessel_sha256": file_sha256(a.vessel), "vessel_path": str(a.vessel), "profile": prov["profile"],
                "dt_s": prov["dt_s"], "device": str(device or "default")}
        cols = {"insertion_id": ids, "time_s": t, "depth_m": d, "force_N": f.force_N, "drag_N": f.drag_N,
                "shear_N": f.shear_N, "contact_N": f.contact_N, "segment": f.segment,
                "resistance_Pa_s_m3": f.resistance_Pa_s_m3, "outside_route": (f.flags & 1).astype(np.int8)}
        out.parent.mkdir(parents=True, exist_ok=True)
        write_session(out, {k: np.ascontiguousarray(v).reshape(-1) for k, v in cols.items()},
                      meta, overwrite=a.overwrite)
    _say(f"wrote {out}: {d.shape[0]} insertions x {d.shape[1]} steps; peak force {np.abs(f.force_N).max():.4g} N")


def forces_npz(time_s, depth_m, forces, **provenance) -> dict:
    """Moved to :func:`vascsim.api.forces_npz` (kept here for callers of the old place)."""
    from vascsim.api import forces_npz as _f

    return _f(time_s, depth_m, forces, **provenance)


def cmd_synth(a):
    from vascsim.calib.synth import synth_sessions

    vessel, params = _load_vp(a)
    from vascsim.api import Progress

    with Progress(_progress()).phase(f"simulating {a.insertions} sessions"):
        truth = synth_sessions(vessel, params, a.out, mode=a.mode, insertions=a.insertions,
                               sample_rate_hz=a.sample_rate_hz, noise_fraction=a.noise_fraction, offset_N=a.offset_N,
                               quantum_N=a.quantum_N, seed=a.seed, overwrite=a.overwrite)
    _say(f"wrote {len(truth['files'])} sessions and truth.json to {a.out}")


def _calibrate_batch(a):
    """`calibrate --batch manifest`: every calibration of the manifest at once (calib.batched.calibrate_many),
    each written to <--out>/<name>/model.json (and <--report>/<name>/); a summary in <--out>/batch.json."""
    from vascsim.calib.batched import calibrate_many, load_batch_manifest
    from vascsim.calib.data import load_sessions
    from vascsim.calib.problem import Problem, parse_groups
    from vascsim.calib.report import calibrated_model, write_report
    from vascsim.core.jsonio import write_json
    from vascsim.core.params import Params

    entries = load_batch_manifest(a.batch)
    vessel, params = _load_vp(a)
    out = Path(a.out)
    if out.suffix == ".json":
        raise InputError("with --batch, --out is a folder (one <name>/model.json per calibration)", field="--out")
    for e in entries:   # refuse before fitting, not after
        _check_writable(out / e.name / "model.json", a.overwrite, "--out")
        if a.report:
            _check_writable(Path(a.report) / e.name, a.overwrite, "--report", folder=True)
    problems = []
    for e in entries:
        data = load_sessions(e.files)
        problems.append(Problem(vessel, Params.load(e.params) if e.params else params, data, mode=a.mode,
                                fit=parse_groups(a.fit), fix=parse_groups(a.fix), smoothness=a.smoothness,
                                device=a.device))
    _say(f"calibrating {len(entries)} data sets at once ({sum(p.data.sample_count for p in problems)} samples)")
    results = calibrate_many(problems, backend=a.backend, method=a.method, starts=a.starts,
                             max_iterations=a.max_evaluations, shear_uncertainty=a.shear_uncertainty,
                             robust=a.robust, radius_accuracy=a.radius_accuracy)
    summary, failed = [], 0
    for e, pb, res in zip(entries, problems, results):
        row = {"name": e.name, "files": e.files}
        if isinstance(res, Exception):
            failed += 1
            row.update(status="failed", error=str(res))
            _say(f"{e.name}: fit failed: {res}")
        else:
            model = calibrated_model(pb, res)
            (out / e.name).mkdir(parents=True, exist_ok=True)
            model.save(out / e.name / "model.json")
            if a.report:
                write_report(pb, res, model, Path(a.report) / e.name, None, model_path=out / e.name / "model.json",
                             vessel_path=a.vessel, params_path=e.params or a.params)
            row.update(status="ok" if res.converged else "not_converged", model=str(out / e.name / "model.json"),
                       estimates={k: st["estimate"] for k, st in res.estimates.items()})
            vis = res.estimates.get("viscosity_Pa_s", {})
            _say(f"{e.name}: {row['status']}, {len(res.held)} held" +
                 (f", viscosity {vis['estimate']:.5g} Pa s" if vis.get("identifiable") else ""))
        summary.append(row)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "batch.json", {"calibrations": summary})
    _say(f"wrote {len(entries) - failed} models under {out} (summary: {out / 'batch.json'})")
    return 3 if failed else 0


def cmd_model_build(a):
    from vascsim.core.modelfile import CalibratedModel

    _check_writable(a.output, a.overwrite, "--output")
    vessel, params = _load_vp(a)
    CalibratedModel(vessel, params, a.mode).save(a.output)
    _say(f"wrote {a.output} (nominal model, no fit)")


def cmd_calibrate(a):
    import math

    from vascsim import api
    from vascsim.calib.fit import FitError

    if a.batch:
        return _calibrate_batch(a)
    if not a.data:
        raise InputError("give --data (session files) or --batch (a manifest of calibrations)", field="--data")
    _check_writable(a.out, a.overwrite, "--out", (".json",))
    if a.report:
        _check_writable(a.report, a.overwrite, "--report", folder=True)
    vessel, params = _load_vp(a)
    sensor = {k: v for k, v in (("lag_s", a.sensor_lag_s), ("window_s", a.sensor_window_s),
                                ("drift_order", a.drift_order)) if v is not None}
    try:
        cal = api.run_calibration(vessel, a.data, params, fit=a.fit, fix=a.fix, mode=a.mode, backend=a.backend,
                                  method=a.method, starts=a.starts, smoothness=a.smoothness, robust=a.robust,
                                  radius_accuracy=a.radius_accuracy, shear_uncertainty=a.shear_uncertainty,
                                  max_evaluations=a.max_evaluations, device=a.device, progress=_progress(),
                                  prior=a.prior, sensor=sensor, force_column=a.force_column,
                                  force_gain=a.force_gain)
    except FitError as e:
        _warn(f"vascsim: fit failed: {_one_line(e)}")
        return 3
    if _quiet:
        for n in cal.notes:
            _warn(f"note: {n}")
    pb, res = cal.problem, cal.result
    cal.save(a.out, overwrite=True)  # checked above, before the fit
    truth = None
    tp = Path(cal.files[0]).parent / "truth.json"
    if tp.exists():
        from vascsim.core.jsonio import read_json

        truth = read_json(tp)
    if a.report:
        cal.write_report(a.report, truth, overwrite=True, model_path=a.out, vessel_path=a.vessel,
                         params_path=a.params, progress=_progress())
    if a.json:
        doc = cal.summary(truth)
        doc.update(model=str(a.out), report=str(a.report) if a.report else None)
        _emit_json(doc)
    else:
        lines = [cal.table()]
        nrad = sum(1 for p in res.spec if p.kind == "radius")
        held_r = [p for p, st in res.by_param() if p.kind == "radius" and not st["identifiable"]]
        if nrad:
            lines.append(f"radii: {nrad - len(held_r)} of {nrad} segments identifiable" +
                         (f"; held at the nominal radius: {', '.join(str(p.segment) for p in held_r)} (reasons in the "
                          "report and model.json)" if held_r else ""))
        for k, v in pb.not_identifiable.items():
            lines.append(f"not identifiable: {k}: {v}")
        cn = res.condition_number
        nk = sum(1 for s_ in res.estimates.values() if s_["identifiable"])
        lines.append(f"condition number of the scaled J^T J of the {nk} kept parameters: {cn:.3g}"
                     if math.isfinite(cn) else "condition number: infinite")
        if truth is not None:
            from vascsim.calib.report import baseline_errors

            be_ = baseline_errors(pb, res, truth)
            if be_:
                lines.append(f"radius RMS error against the truth: calibrated {be_['calibrated_rms']:.2%}, "
                             f"uncalibrated (nominal) {be_['nominal_rms']:.2%}; 95% intervals cover {be_['covered']} "
                             f"of {be_['intervals']}")
        dg = res.diagnostics
        rb = dg.get("robust", {})
        if rb.get("method") == "huber":
            where = ""
            if rb.get("down_weighted"):
                lo, hi = rb.get("depth_range_m") or [math.nan, math.nan]
                lo, hi = (math.nan if lo is None else lo), (math.nan if hi is None else hi)
                segs = ", ".join(str(k) for k in rb.get("segments", {}))
                where = (f"; {rb['below_half_weight']} below half weight, at depth {lo * 1e3:.1f}-{hi * 1e3:.1f} mm"
                         + (f" (segments {segs})" if segs else "") + f", in {len(rb.get('insertions', {}))} insertions")
            lines.append(f"robust fit (Huber, c = {rb['threshold_sd']:g} sd of {rb['noise_N']:.3g} N; "
                         f"{rb.get('why', '')}): {rb['down_weighted']} of {rb['samples']} samples down-weighted "
                         f"(Gaussian noise alone: about {rb['expected_down_weighted_gaussian']:.0f}){where}; "
                         "intervals from the sandwich covariance")
        if dg.get("round_off_fit"):
            lines.append(f"note: {dg['note']}")
        if dg.get("convergence_note"):
            lines.append(f"note: {dg['convergence_note']}")
        lines += [f"misfit: {f}" for f in dg.get("flags", [])]
        lines += [f"likely cause: {c}" for c in dg.get("likely_causes", [])]
        print("\n".join(lines))
    _say(f"wrote {a.out}" + (f" and the report in {a.report}" if a.report else ""))
    if not res.converged:
        _warn(f"warning: the fit did not meet its tolerance: {api._hint(res, '--max-evaluations')}")
        return 3
    return 0


def cmd_serve(a):
    from vascsim.runtime.cli import serve_main

    return serve_main(a)


def cmd_console(a):
    from vascsim.hardware.cli import console_main

    return console_main(a)


def cmd_keygen(a):
    from vascsim.link.keys import write_new_key

    write_new_key(a.file, overwrite=a.overwrite)
    _say(f"wrote {a.file} (keep it private; give the same file to serve and console)")


def cmd_model_sign(a):
    from vascsim.link.keys import load_key
    from vascsim.runtime.modelload import key_id, sign_model_file

    key = load_key(a.key)
    if a.output and Path(a.output).resolve() != Path(a.model).resolve():
        _check_writable(a.output, a.overwrite, "--output")
    out = sign_model_file(a.model, key, a.output)
    _say(f"signed {out} (key id {key_id(key)})")


def cmd_view(a):
    from vascsim.views.rerun_views import view_file

    from vascsim.api import Progress

    # a phase while a .rrd is written (a viewer, once open, runs until closed: no "still running" lines)
    with Progress(_progress() and bool(a.save)).phase(f"recording {Path(a.file).name}"):
        out = view_file(a.file, vessel_path=a.vessel, save=a.save, insertion=a.insertion, web=a.web,
                        web_port=a.web_port, grpc_port=a.port, overwrite=a.overwrite)
    if out:
        _say(f"wrote {out}")


def cmd_sweep(a):
    from vascsim.sweep.runner import sweep_main

    return sweep_main(a)


def cmd_bench(a):
    import subprocess

    root = Path(__file__).resolve().parent / "bench"
    scripts = sorted(p.stem for p in root.glob("*.py") if not p.stem.startswith("_")) if root.is_dir() else []
    if not scripts:
        raise InputError("the benchmark scripts live in the source checkout (bench/); this install has none",
                         field="NAME")
    if a.name is None:
        print("benchmarks: " + ", ".join(scripts) + "  (vascsim bench NAME [--out DIR|FILE.json] [args]; JSON to "
              "~/.cache/vascsim/bench/ by default, to the committed bench/results/ only with --results)")
        return 0
    if a.name not in scripts:
        raise InputError(f"unknown benchmark {a.name!r}; choose one of {', '.join(scripts)}", field="NAME")
    import os

    env = dict(os.environ)
    args = list(a.args)
    if "--results" in args:  # on purpose: the committed figures
        args = [x for x in args if x != "--results"]
        env["VASCSIM_BENCH_RESULTS"] = "1"
    return subprocess.call([sys.executable, str(root / f"{a.name}.py"), *args], env=env)


def cmd_demo(a):
    from vascsim.demo import run_demo

    return run_demo(a.out, quick=a.quick)


# ---- parser -------------------------------------------------------------------------------------------
# Help for options whose block gives none (so that --help shows every default with its unit).
_HELP = {
    "mode": "force model: paper (the seed paper's equations) or physical (docs/model.md)",
    "seed": "random seed",
    "ring_vertices": "vertices per ring of the tube mesh",
    "insertions": "insertions (one session file each)",
    "sample_rate_hz": "sensor sample rate in Hz",
    "backend": "autodiff bridge to the kernels",
    "method": "optimiser: lm (Levenberg-Marquardt) or adam",
    "output": "file to write",
    "model": "model.json to serve",
    "duration_s": "run time in seconds (none: until Ctrl-C)",
    "status_interval_s": "seconds between status lines on stderr (0: none)",
    "view_rate_hz": "live view update rate in Hz",
    "sensor_noise_N": "force sensor noise sd in N",
    "sensor_offset_N": "force sensor offset in N",
    "out": "output folder",
    "mesh": "surface mesh (STL, OBJ or PLY)",
    "vessel": "vessel.json",
    "units": "units of the mesh coordinates (default: guessed, said)",
}


def _fill_help(p: argparse.ArgumentParser) -> None:
    for act in p._actions:
        if isinstance(act, argparse._SubParsersAction):
            for sp in act.choices.values():
                _fill_help(sp)
        elif act.help is None and act.dest in _HELP:
            act.help = _HELP[act.dest]


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vascsim", description="Vascular interventional surgery training simulator (SI units).",
                epilog="Every verb has --help. Bad input: one line naming file, line and field; exit code 2.")
    p.add_argument("--version", action="version", version=f"vascsim {__version__}")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    v = sub.add_parser("vessel", help="build and inspect segmented vessel models")
    vs = v.add_subparsers(dest="vcmd", required=True, parser_class=_Parser)
    b = vs.add_parser("build", help="mesh (STL/OBJ/PLY/VTP/VTK), label volume (NIfTI/NRRD) or VMTK centreline "
                                    "(.vtp) -> vessel.json")
    b.add_argument("mesh")
    b.add_argument("--units", choices=["mm", "cm", "m"], help="units of the mesh coordinates (default: guessed, said)")
    b.add_argument("--segments", type=int, default=None, help="segment count (default 30, the paper's)")
    b.add_argument("--segment-length-m", type=float, default=None, help="segment length in metres instead")
    b.add_argument("--from", dest="from_", type=int, help="start opening index (see `vessel openings`)")
    b.add_argument("--to", type=int, help="end opening index")
    b.add_argument("--surface", help="for a centreline file: the vessel's surface mesh (default: a mesh beside it "
                                     "with the same stem); the vessel is then built from the surface")
    b.add_argument("-o", "--output", required=True, help="vessel.json to write")
    b.add_argument("--overwrite", action="store_true", help="replace an existing --output file")
    b.add_argument("--json", action="store_true", help="the segment table as one JSON document on stdout")
    b.set_defaults(func=cmd_vessel_build, _segments_default=30)
    i = vs.add_parser("info", help="segment table of a vessel.json")
    i.add_argument("vessel")
    i.add_argument("--viscosity-Pa-s", type=float, default=3.5e-3, help="viscosity for the resistance column")
    i.add_argument("--json", action="store_true", help="one JSON document on stdout instead of the table")
    i.set_defaults(func=cmd_vessel_info)
    o = vs.add_parser("openings", help="list the open ends of a mesh")
    o.add_argument("mesh")
    o.add_argument("--units", choices=["mm", "cm", "m"])
    o.add_argument("--json", action="store_true", help="one JSON document on stdout instead of the list")
    o.set_defaults(func=cmd_vessel_openings)
    tr = vs.add_parser("tree", help="branch graph of a mesh: openings (inlet named), junctions, branches")
    tr.add_argument("mesh")
    tr.add_argument("--units", choices=["mm", "cm", "m"])
    tr.add_argument("--inlet", type=int, help="opening the tree starts from (default: the widest)")
    tr.add_argument("--json", action="store_true", help="one JSON document on stdout instead of the listing")
    tr.set_defaults(func=cmd_vessel_tree)
    s = vs.add_parser("synth", help="synthetic vessel mesh with exact truth")
    s.add_argument("kind", help="straight, tapered, stenosis, curved, paper or bifurcation (a Y)")
    s.add_argument("-o", "--output", required=True, help="mesh file to write (.stl, .ply, .obj), in metres")
    s.add_argument("--ring-vertices", type=int, default=64)
    s.add_argument("--truth", help="truth JSON (default: beside the mesh)")
    s.add_argument("--overwrite", action="store_true", help="replace existing mesh and truth files")
    s.set_defaults(func=cmd_vessel_synth)

    def vp(x, params_required=False):
        x.add_argument("--vessel", required=True, help="vessel.json")
        x.add_argument("--params", required=params_required, help="params.json (flat SI values)")
        x.add_argument("--mode", choices=["paper", "physical"], default="paper")

    sm = sub.add_parser("simulate", help="batched insertions through the Warp kernels")
    vp(sm)
    sm.add_argument("--profile", help="push, strokes, rotate or random")
    sm.add_argument("--batch", type=int, default=16, help="insertions B")
    sm.add_argument("--steps", type=int, default=2000, help="steps T per insertion")
    sm.add_argument("--dt-s", type=float, default=1e-3, help="time step in seconds")
    sm.add_argument("--seed", type=int, default=0)
    sm.add_argument("--trajectory", help="session CSV with time_s, depth_m[, angle_rad, velocity_m_s]")
    sm.add_argument("--device", default=None, help="Warp device: cpu, cuda or cuda:N (default: Warp's, a GPU if present)")
    sm.add_argument("--out", required=True, help="forces.npz, or a session forces.csv / forces.parquet (docs/formats.md)")
    sm.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    sm.set_defaults(func=cmd_simulate)

    sy = sub.add_parser("synth", help="synthetic sessions with a sensor model, and their truth")
    vp(sy)
    sy.add_argument("--out", required=True, help="folder for session_*.csv and truth.json")
    sy.add_argument("--insertions", type=int, default=10)
    sy.add_argument("--sample-rate-hz", type=float, default=200.0)
    sy.add_argument("--noise-fraction", type=float, default=0.05, help="noise sd / RMS of the true force")
    sy.add_argument("--offset-N", type=float, default=0.0, help="sensor offset in N")
    sy.add_argument("--quantum-N", type=float, default=0.0, help="sensor quantisation step in N")
    sy.add_argument("--seed", type=int, default=0)
    sy.add_argument("--overwrite", action="store_true", help="replace existing session files in --out")
    sy.set_defaults(func=cmd_synth)

    ca = sub.add_parser("calibrate", help="fit viscosity and radius corrections to recorded forces")
    vp(ca)
    ca.add_argument("--data", nargs="+", help="session CSV files (globs allowed)")
    ca.add_argument("--batch", help="a manifest (YAML/JSON) of many calibrations fitted at once: --out is then a folder "
                                    "(<out>/<name>/model.json each; calib/batched.py load_batch_manifest)")
    ca.add_argument("--backend", choices=["torch", "jax"], default="torch")
    ca.add_argument("--fit", default="auto",
                    help="comma list of auto,viscosity,radius,offset,contact,stiffness,friction,shear,flow (default "
                         "auto: viscosity, radius and the sensor offset, plus contact stiffness and friction when the "
                         "data hold wall contact)")
    ca.add_argument("--fix", default="", help="comma list of groups to hold at params.json's values, e.g. offset or "
                                              "contact (default: none)")
    ca.add_argument("--method", choices=["lm", "adam"], default="lm")
    ca.add_argument("--starts", type=int, default=8,
                    help="multi-start: starting points evaluated in one launch before the LM polish (default 8)")
    ca.add_argument("--shear-uncertainty", type=float, default=0.0,
                    help="relative 1-sd uncertainty of the shear coefficient (not fitted) to include in the intervals "
                         "(default 0: intervals conditional on params.json's shear_coefficient)")
    ca.add_argument("--radius-accuracy", type=float, default=0.05,
                    help="the mesh's radius accuracy (relative, 1 sd): a radius is fitted only where the data know it "
                         "at least this well, else the nominal radius is kept (default 0.05: 5%%)")
    ca.add_argument("--robust", choices=["auto", "huber", "off"], default="auto",
                    help="auto (default): least squares, refitted with Huber weights (per sample and per depth bin, "
                         "sandwich covariance) when the residuals show force the model does not produce (spikes above "
                         "the model, depth bins beyond 5 standard errors); huber: always; off: never")
    ca.add_argument("--max-evaluations", type=int, default=200,
                    help="residual evaluations of each local polish (default 200)")
    ca.add_argument("--smoothness", type=float, default=0.0, help="weight of the radius smoothness penalty")
    ca.add_argument("--device", default="cpu", help="Warp device of the force kernels: cpu or cuda (same estimates)")
    ca.add_argument("--prior", help="an earlier fit's model.json: the viscosity, shear coefficient, contact stiffness "
                                    "and friction it identified become Gaussian priors (estimates and covariance), "
                                    "e.g. viscosity from contact-free phantom sessions")
    ca.add_argument("--force-column", default=None,
                    help="the column to fit (default force_N); e.g. sensor_force_N of a console --record file (the "
                         "handle sensor's reading), divided by the haptic gain")
    ca.add_argument("--force-gain", type=float, default=None,
                    help="the haptic gain of --force-column (rendered N per physical N: serve --gain; default: the "
                         "recording's haptic_gain metadata)")
    ca.add_argument("--sensor-lag-s", type=float, default=None,
                    help="the force sensor's first-order lag (s; default: the sessions' sensor_lag_s, else none, or "
                         "estimated when the residuals call for it)")
    ca.add_argument("--sensor-window-s", type=float, default=None,
                    help="each sample is the mean of the last this many s (an integrating ADC; default: the sessions' "
                         "sensor_window_s, else none, or estimated)")
    ca.add_argument("--drift-order", type=int, default=None,
                    help="per-session polynomial order of the sensor offset drift (default: 0, raised when an "
                         "information criterion says the data call for it)")
    ca.add_argument("--out", required=True, help="model.json to write (with --batch: a folder)")
    ca.add_argument("--report", help="folder for report.md, report.json and plots")
    ca.add_argument("--overwrite", action="store_true", help="replace an existing --out file and --report folder")
    ca.add_argument("--json", action="store_true", help="the results as one JSON document on stdout instead of "
                                                        "the table")
    ca.set_defaults(func=cmd_calibrate)

    mo = sub.add_parser("model", help="model files")
    ms = mo.add_subparsers(dest="mcmd", required=True, parser_class=_Parser)
    mb = ms.add_parser("build", help="a model.json from fixed parameters (no fit)")
    vp(mb)
    mb.add_argument("-o", "--output", required=True)
    mb.add_argument("--overwrite", action="store_true", help="replace an existing --output file")
    mb.set_defaults(func=cmd_model_build)
    mg = ms.add_parser("sign", help="sign a model.json with a local key (HMAC-SHA256; serve --require-signature)")
    mg.add_argument("model")
    mg.add_argument("--key", required=True, help="key file (vascsim keygen)")
    mg.add_argument("-o", "--output", help="signed model to write (default: in place)")
    mg.add_argument("--overwrite", action="store_true", help="let --output replace an existing file")
    mg.set_defaults(func=cmd_model_sign)

    sv = sub.add_parser("serve", help="serve a model to the console in real time")
    sv.add_argument("--model", required=True)
    g = sv.add_mutually_exclusive_group(required=True)
    g.add_argument("--udp", help="HOST:PORT or [IPv6]:PORT to listen on (default host 127.0.0.1)")
    g.add_argument("--serial", help="serial device")
    sv.add_argument("--console-profile", help="console profile JSON (the hard force, current and slew limits)")
    sv.add_argument("--record", help="session CSV to record to (force_N physical, rendered_force_N rendered)")
    sv.add_argument("--overwrite", action="store_true", help="let --record replace an existing file")
    sv.add_argument("--gain", type=float, default=None, help="one haptic gain for every component (1: physical)")
    sv.add_argument("--duration-s", type=float, default=None)
    sv.add_argument("--status-interval-s", type=float, default=5.0)
    lp = sv.add_mutually_exclusive_group()
    lp.add_argument("--spin", action="store_true", help="always poll without sleeping (default: poll while frames flow where two or "
                    "more cores are usable and block when idle, else block until just before each expected frame and spin around it)")
    lp.add_argument("--block", action="store_true", help="always block between frames (saves a core, slower)")
    sv.add_argument("--realtime", choices=("auto", "on", "off"), default="auto",
                    help="run the loop at a real-time priority (Linux SCHED_FIFO): auto tries and falls back to the "
                    "ordinary priority where not permitted, on refuses to start without it")
    sv.add_argument("--rt-priority", type=int, default=40, help="SCHED_FIFO priority of the loop (1-99)")
    sv.add_argument("--key", help="key file (vascsim keygen) for the link (HMAC tag per frame; default: the user's "
                    "link key, created on first use, docs/protocol.md) and model signatures")
    sv.add_argument("--model-key", help="key file for model signatures only (default: --key)")
    sv.add_argument("--require-signature", action="store_true", help="refuse models (and hot swaps) not signed "
                    "with the key (vascsim model sign)")
    sv.add_argument("--insecure", action="store_true", help="an unkeyed link: anyone who can reach the port or "
                    "line can set the force (said in the start line)")
    sv.add_argument("--session-timeout-s", type=float, default=1.0,
                    help="a silent peer's session ends after this many seconds; then a new console may bind")
    sv.add_argument("--rebind", action="store_true", help="let a HELLO from a new address take over the session")
    sv.add_argument("--serial-reconnect-s", type=float, default=2.0, help="a serial line that hung up is reopened "
                    "for this long; then serve exits 1")
    sv.add_argument("--view", action="store_true", help="stream to a local rerun viewer at --view-rate-hz")
    sv.add_argument("--view-save", help="stream the live view into this .rrd instead")
    sv.add_argument("--view-rate-hz", type=float, default=30.0)
    sv.set_defaults(func=cmd_serve)

    co = sub.add_parser("console", help="the virtual console (1 kHz) over UDP or serial; exit 1 if it lost its host")
    g = co.add_mutually_exclusive_group(required=True)
    g.add_argument("--udp", help="HOST:PORT or [IPv6]:PORT of the host")
    g.add_argument("--serial", help="serial device")
    co.add_argument("--motion", help="session CSV to replay, or a script: push, strokes, rotate, random")
    co.add_argument("--duration-s", type=float, default=5.0)
    co.add_argument("--console-profile", help="console profile JSON")
    co.add_argument("--record", help="session CSV to record to")
    co.add_argument("--overwrite", action="store_true", help="let --record replace an existing file")
    co.add_argument("--key", help="key file of the link (the server's --key; default: the user's link key)")
    co.add_argument("--insecure", action="store_true", help="an unkeyed link (the server's --insecure)")
    co.add_argument("--serial-reconnect-s", type=float, default=2.0, help="a serial line that hung up is reopened "
                    "for this long; then console exits 1")
    co.add_argument("--sensor-noise-N", type=float, default=0.0)
    co.add_argument("--sensor-offset-N", type=float, default=0.0)
    co.add_argument("--hand", action="store_true",
                    help="closed loop: a mass-spring-damper hand follows the motion and yields to the rendered force")
    co.set_defaults(func=cmd_console)

    kg = sub.add_parser("keygen", help="write a new random key file (32 bytes, hex, mode 0600)")
    kg.add_argument("file")
    kg.add_argument("--overwrite", action="store_true")
    kg.set_defaults(func=cmd_keygen)

    vw = sub.add_parser("view", help="open any file vascsim writes: vessel.json, model.json, forces.npz, a session "
                                     "CSV/Parquet, a mesh, truth/summary JSON, a results table, a .rrd or a "
                                     "calibration report folder",
                        description="Open any vascsim file in the rerun viewer (analytics off for that viewer only; "
                                    "your own rerun setting is not changed), or --save it as a .rrd. A calibration "
                                    "report folder (calibrate --report DIR) shows the fit: the calibrated vessel, the "
                                    "sessions with the model against the data, the residuals, the report and its plots.")
    vw.add_argument("file", help="vessel.json, model.json, forces.npz, session .csv/.parquet, .rrd or a report folder")
    vw.add_argument("--vessel", help="vessel.json for a session file, or an old forces.npz (one from vascsim "
                                     "simulate carries its vessel)")
    vw.add_argument("--save", help="write a .rrd recording instead of opening a viewer")
    vw.add_argument("--overwrite", action="store_true", help="replace an existing --save file")
    vw.add_argument("--insertion", type=int, default=0, help="which insertion of a simulation, session or report folder to show in 3D (0-based)")
    vw.add_argument("--web", action="store_true",
                    help="serve a web viewer on 127.0.0.1 until Ctrl-C, instead of a native window")
    vw.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer (with --web)")
    vw.add_argument("--port", type=int, default=0, help="gRPC port of the viewer's data server on 127.0.0.1 (0: a free port)")
    vw.set_defaults(func=cmd_view)

    sw = sub.add_parser("sweep", help="run a manifest of calibrations and simulations on Ray")
    sw.add_argument("manifest", help="manifest.yaml or .json")
    sw.add_argument("--out", required=True, help="results folder (resumes what is there)")
    sw.add_argument("--address", help="Ray cluster address (default: a local Ray instance)")
    sw.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance")
    sw.set_defaults(func=cmd_sweep)

    be = sub.add_parser("bench", help="run a benchmark script of bench/ (JSON to ~/.cache/vascsim/bench, or --out; "
                                      "--results: to the committed bench/results/)")
    be.add_argument("name", nargs="?", help="benchmark name (none: list them)")
    be.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the script")
    be.set_defaults(func=cmd_bench)

    de = sub.add_parser("demo", help="the end-to-end demo on bundled data")
    de.add_argument("--out", default="out/demo")
    de.add_argument("--quick", action="store_true", help="smaller sizes (for tests)")
    de.set_defaults(func=cmd_demo)
    _fill_help(p)
    return p


def main(argv=None) -> int:
    global _quiet
    parser = build_parser()
    a = parser.parse_args(argv)
    set_verbose(getattr(a, "verbose", False))
    _quiet = bool(getattr(a, "quiet", False))
    quiet_libraries()
    if getattr(a, "func", None) is cmd_vessel_build and a.segments is None and a.segment_length_m is None:
        a.segments = 30
    try:
        if a.cmd in _WARP_VERBS:
            import vascsim.kernels.simulator  # noqa: F401  (sets Warp's log level; then a quiet init)
            from vascsim._env import init_warp

            init_warp()
        rc = a.func(a)
        return int(rc or 0)
    except InputError as e:
        print(f"vascsim: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except RecursionError:
        print("vascsim: error: input nested too deeply", file=sys.stderr)
        return 2
    except OSError as e:
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"vascsim: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vascsim: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - a bug: one line, the traceback only when asked for
        if is_verbose():
            raise
        print(f"vascsim: internal error: {type(e).__name__}: {_one_line(e)} (run with --verbose for the traceback)",
              file=sys.stderr)
        return 1


def _one_line(e) -> str:
    return " ".join(str(e).split())


if __name__ == "__main__":
    sys.exit(main())
