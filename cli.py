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
    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kw)

    def error(self, message):
        self.exit(2, f"vascsim: error: {message} (see --help)\n")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- vessel -------------------------------------------------------------------------------------------
def cmd_vessel_build(a):
    from vascsim.geometry.build import build_vessel

    if a.segments is not None and a.segment_length_m is not None:
        raise InputError("give --segments or --segment-length-m, not both", field="--segments")
    from vascsim.geometry.readers import is_vmtk_centreline, vessel_from_centreline

    n = a.segments if a.segment_length_m is None else None
    if is_vmtk_centreline(a.mesh) if Path(a.mesh).is_file() else False:
        model = vessel_from_centreline(a.mesh, units=a.units, segment_count=n, segment_length_m=a.segment_length_m)
    else:
        model = build_vessel(a.mesh, units=a.units, segment_count=n, segment_length_m=a.segment_length_m,
                             start=a.from_, end=a.to)
    model.save(a.output)
    for r in model.build.get("repairs", []):
        _say(f"note: {r}")
    chk = model.build.get("lumen_check")
    if chk:
        _say(f"centreline at least {chk['min_wall_distance_m'] * 1e3:.2f} mm inside the wall; radius of curvature "
             f"at least {chk['min_curvature_radius_over_lumen_radius']:.2f} x the lumen radius")
    if model.route:
        js = ", ".join(f"{j['depth_m'] * 1e3:.1f} mm" for j in model.route["junctions"]) or "none"
        _say(f"route: opening {model.route['from_opening']} -> {model.route['to_opening']} "
             f"(inlet {model.route['inlet_opening']}); junctions passed at {js}")
    print(model.table())
    _say(f"wrote {a.output}")


def cmd_vessel_info(a):
    from vascsim.core.vessel import VesselModel

    v = VesselModel.load(a.vessel)
    print(v.table(a.viscosity_Pa_s))
    if v.route:
        js = ", ".join(f"{j['depth_m'] * 1e3:.1f} mm" for j in v.route.get("junctions", [])) or "none"
        _say(f"route: opening {v.route['from_opening']} -> {v.route['to_opening']} "
             f"(inlet {v.route.get('inlet_opening')}); junctions at {js}")


def cmd_vessel_openings(a):
    from vascsim.geometry.build import load_mesh, pick_inlet

    m = load_mesh(a.mesh, a.units)
    for r in m.repairs:
        _say(f"note: {r}")
    if not m.openings:
        print("no openings: the mesh is a closed surface (a route needs two open ends)")
    inlet = pick_inlet(m)
    for o in m.openings:
        print(o.describe() + ("  inlet" if o.index == inlet else ""))


def cmd_vessel_tree(a):
    from vascsim.geometry.build import load_mesh, pick_inlet
    from vascsim.geometry.lumen import Lumen

    m = load_mesh(a.mesh, a.units)
    for r in m.repairs:
        _say(f"note: {r}")
    if len(m.openings) < 2:
        raise InputError("a branch tree needs at least two openings (see `vascsim vessel openings`)", file=a.mesh)
    inlet = pick_inlet(m) if a.inlet is None else a.inlet
    if not (0 <= inlet < len(m.openings)):
        raise InputError(f"opening {inlet} does not exist (0..{len(m.openings) - 1})", field="--inlet")
    lumen = Lumen(m.mesh.vertices, m.mesh.faces, m.openings)
    tree = lumen.tree(inlet)
    print(f"openings ({len(m.openings)}; inlet: opening {inlet}"
          + (")" if a.inlet is not None else ", the widest; among equals, the one apart from the others)"))
    for o in m.openings:
        print("  " + o.describe() + ("  inlet" if o.index == inlet else ""))
    unreached = [o.index for o in m.openings if o.index != inlet and o.index not in tree.paths]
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

    sv = synth_vessel(a.kind, ring_vertices=a.ring_vertices)
    out = Path(a.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    sv.trimesh().export(out)
    truth = Path(a.truth) if a.truth else out.with_suffix(".truth.json")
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


def _check_out(path, overwrite, suffixes):
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise InputError(f"must end in {' or '.join(suffixes)}", field="--out")
    if out.exists() and not overwrite:
        raise InputError(f"{out} exists; pass --overwrite", field="--out")
    return out


def cmd_simulate(a):
    import numpy as np

    from vascsim.kernels.simulator import Simulator, motion_batch

    out = _check_out(a.out, a.overwrite, (".npz", ".csv", ".parquet"))
    vessel, params = _load_vp(a)
    sim = Simulator(vessel, params, a.mode, device=_check_device(a.device))
    if a.trajectory:
        from vascsim.core.session import read_session

        s = read_session(a.trajectory, require_force=False)
        for w in s.warnings:
            _say(f"note: {w}")
        d = s.depth_m[None, :]
        bad = np.flatnonzero((d[0] < 0) | (d[0] > vessel.route_length_m))
        if bad.size:
            _say(f"note: {bad.size} rows lie outside the route (0..{vessel.route_length_m:.4g} m): flagged, force 0")
        f = sim.rollout(d, s.velocity()[None, :], None if s.angle_rad is None else s.angle_rad[None, :])
        t = s.time_s[None, :]
        ids = (s.insertion_id if s.insertion_id is not None else np.zeros(len(s), dtype=np.int64))[None, :]
    else:
        if not a.profile:
            raise InputError("give --profile KIND (with --batch) or --trajectory session.csv", field="--profile")
        d, ang = motion_batch(a.profile, a.batch, a.steps, a.dt_s, vessel, seed=a.seed)
        f = sim.rollout(d, None, ang, dt_s=a.dt_s)
        t = np.broadcast_to(np.arange(a.steps) * a.dt_s, d.shape)
        ids = np.broadcast_to(np.arange(d.shape[0])[:, None], d.shape)
    out.parent.mkdir(parents=True, exist_ok=True)
    from vascsim.core.hashing import file_sha256

    meta = {"source": "vascsim simulate", "mode": a.mode, "vessel_sha256": file_sha256(a.vessel),
            "device": str(sim.device)}
    if out.suffix == ".npz":
        np.savez_compressed(out, **forces_npz(t, d, f))
    else:
        from vascsim.core.session import write_session

        cols = {"insertion_id": ids, "time_s": t, "depth_m": d, "force_N": f.force_N, "drag_N": f.drag_N,
                "shear_N": f.shear_N, "contact_N": f.contact_N, "segment": f.segment,
                "resistance_Pa_s_m3": f.resistance_Pa_s_m3, "outside_route": (f.flags & 1).astype(np.int8)}
        write_session(out, {k: np.ascontiguousarray(v).reshape(-1) for k, v in cols.items()},
                      meta, overwrite=a.overwrite)
    _say(f"wrote {out}: {d.shape[0]} insertions x {d.shape[1]} steps; peak force {np.abs(f.force_N).max():.4g} N")


def forces_npz(time_s, depth_m, forces) -> dict:
    """The arrays of forces.npz (docs/formats.md), each (B, T): time_s, depth_m, every output of the
    simulator, with its bit field ``flags`` split into named boolean arrays."""
    import numpy as np

    out = {"time_s": np.ascontiguousarray(np.broadcast_to(time_s, depth_m.shape)), "depth_m": depth_m}
    for k, v in forces.as_dict().items():
        if k == "flags":
            out["outside_route"] = (v & 1) != 0
            out["wall_contact"] = (v & 2) != 0
            out["reynolds_out_of_range"] = (v & 4) != 0
        else:
            out[k] = v
    return out


def cmd_synth(a):
    from vascsim.calib.synth import synth_sessions

    vessel, params = _load_vp(a)
    truth = synth_sessions(vessel, params, a.out, mode=a.mode, insertions=a.insertions, sample_rate_hz=a.sample_rate_hz,
                           noise_fraction=a.noise_fraction, offset_N=a.offset_N, quantum_N=a.quantum_N, seed=a.seed,
                           overwrite=a.overwrite)
    _say(f"wrote {len(truth['files'])} sessions and truth.json to {a.out}")


def cmd_model_build(a):
    from vascsim.core.modelfile import CalibratedModel

    vessel, params = _load_vp(a)
    CalibratedModel(vessel, params, a.mode).save(a.output)
    _say(f"wrote {a.output} (nominal model, no fit)")


def cmd_calibrate(a):
    import glob
    import math

    from vascsim.calib.data import load_sessions
    from vascsim.calib.fit import FitError, calibrate
    from vascsim.calib.problem import Problem, parse_groups
    from vascsim.calib.report import baseline_errors, calibrated_model, write_report

    vessel, params = _load_vp(a)
    files = []
    for pat in a.data:
        hits = sorted(glob.glob(pat))
        files += hits if hits else [pat]
    data = load_sessions(files, force_column=a.force_column, force_gain=a.force_gain)
    for w in data.warnings:
        _say(f"note: {w}")
    sensor = {k: v for k, v in (("lag_s", a.sensor_lag_s), ("window_s", a.sensor_window_s),
                                ("drift_order", a.drift_order)) if v is not None}
    pb = Problem(vessel, params, data, mode=a.mode, fit=parse_groups(a.fit), fix=parse_groups(a.fix),
                 smoothness=a.smoothness, device=a.device, sensor=sensor, prior=a.prior)
    for note in pb.notes:
        _say(f"note: {note}")
    _say(f"calibrating {', '.join(pb.fit)} on {data.sample_count} samples from {len(files)} files "
         f"({len(pb.names)} parameters, backend {a.backend}, {a.starts} starts"
         + (", wall contact in the data" if pb.contact["in_data"] else "") + ")")
    try:
        res = calibrate(pb, backend=a.backend, method=a.method, starts=a.starts, max_iterations=a.max_evaluations,
                        progress=True, shear_uncertainty=a.shear_uncertainty, robust=a.robust,
                        radius_accuracy=a.radius_accuracy)
    except FitError as e:
        _say(f"vascsim: fit failed: {e}")
        return 3
    model = calibrated_model(pb, res)
    model.save(a.out)
    truth = None
    tp = Path(files[0]).parent / "truth.json"
    if tp.exists():
        from vascsim.core.jsonio import read_json

        truth = read_json(tp)
    if a.report:
        write_report(pb, res, model, a.report, truth, model_path=a.out, vessel_path=a.vessel, params_path=a.params)
    for key, st in res.estimates.items():
        if "[" in key:
            continue
        if st["ci95"]:
            _say(f"{key} {st['estimate']:.5g}, 95% interval {st['ci95'][0]:.5g} .. {st['ci95'][1]:.5g} "
                 f"({st.get('interval', 'laplace')})")
        else:
            _say(f"{key} {st['estimate']:.5g}: HELD AT THE PRIOR (not fitted; not identifiable: "
                 f"{st.get('reason', '')})")
    nrad = sum(1 for k in res.estimates if k.startswith("radius_m["))
    held_r = [k for k, st in res.estimates.items() if k.startswith("radius_m[") and not st["identifiable"]]
    if nrad:
        _say(f"radii: {nrad - len(held_r)} of {nrad} segments identifiable" +
             (f"; held at the nominal radius: {', '.join(k[9:-1] for k in held_r)} (reasons in the report and "
              "model.json)" if held_r else ""))
    for k, v in pb.not_identifiable.items():
        _say(f"not identifiable: {k}: {v}")
    cn = res.condition_number
    _say(f"condition number of the scaled J^T J of the {sum(1 for s in res.estimates.values() if s['identifiable'])} "
         f"kept parameters: {cn:.3g}" if math.isfinite(cn) else "condition number: infinite")
    if truth is not None:
        be_ = baseline_errors(pb, res, truth)
        if be_:
            _say(f"radius RMS error against the truth: calibrated {be_['calibrated_rms']:.2%}, uncalibrated "
                 f"(nominal) {be_['nominal_rms']:.2%}; 95% intervals cover {be_['covered']} of {be_['intervals']}")
    dg = res.diagnostics
    rb = dg.get("robust", {})
    if rb.get("method") == "huber":
        where = ""
        if rb.get("down_weighted"):
            lo, hi = rb.get("depth_range_m", [math.nan, math.nan])
            segs = ", ".join(str(k) for k in rb.get("segments", {}))
            where = (f"; {rb['below_half_weight']} below half weight, at depth {lo * 1e3:.1f}-{hi * 1e3:.1f} mm"
                     + (f" (segments {segs})" if segs else "") + f", in {len(rb.get('insertions', {}))} insertions")
        _say(f"robust fit (Huber, c = {rb['threshold_sd']:g} sd of {rb['noise_N']:.3g} N; {rb.get('why', '')}): "
             f"{rb['down_weighted']} of {rb['samples']} samples down-weighted (Gaussian noise alone: about "
             f"{rb['expected_down_weighted_gaussian']:.0f}){where}; intervals from the sandwich covariance")
    if dg.get("round_off_fit"):
        _say(f"note: {dg['note']}")
    for f in dg.get("flags", []):
        _say(f"misfit: {f}")
    for c in dg.get("likely_causes", []):
        _say(f"likely cause: {c}")
    _say(f"wrote {a.out}" + (f" and the report in {a.report}" if a.report else ""))
    if not res.converged:
        _say(f"warning: the fit did not converge: {res.hint}")
        return 3
    return 0


def cmd_serve(a):
    from vascsim.runtime.cli import serve_main

    return serve_main(a)


def cmd_console(a):
    from vascsim.hardware.cli import console_main

    return console_main(a)


def cmd_keygen(a):
    from vascsim.hardware.keys import write_new_key

    write_new_key(a.file, overwrite=a.overwrite)
    _say(f"wrote {a.file} (keep it private; give the same file to serve and console)")


def cmd_model_sign(a):
    from vascsim.hardware.keys import load_key
    from vascsim.runtime.modelload import key_id, sign_model_file

    key = load_key(a.key)
    out = sign_model_file(a.model, key, a.output)
    _say(f"signed {out} (key id {key_id(key)})")


def cmd_view(a):
    from vascsim.views.rerun_views import view_file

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
        print("benchmarks: " + ", ".join(scripts) + "  (vascsim bench NAME [args]; JSON to bench/results/)")
        return 0
    if a.name not in scripts:
        raise InputError(f"unknown benchmark {a.name!r}; choose one of {', '.join(scripts)}", field="NAME")
    return subprocess.call([sys.executable, str(root / f"{a.name}.py"), *a.args])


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
    p.add_argument("-v", "--verbose", action="store_true",
                   help="let Warp, JAX, Ray and rerun print their own messages; tracebacks of internal errors")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    v = sub.add_parser("vessel", help="build and inspect segmented vessel models")
    vs = v.add_subparsers(dest="vcmd", required=True, parser_class=_Parser)
    b = vs.add_parser("build", help="mesh (STL/OBJ/PLY/VTP/VTK), label volume (NIfTI/NRRD) or VMTK centreline "
                                    "(.vtp) -> vessel.json")
    b.add_argument("mesh")
    b.add_argument("--units", choices=["mm", "m"], help="units of the mesh coordinates (default: guessed, said)")
    b.add_argument("--segments", type=int, default=None, help="segment count (default 30, the paper's)")
    b.add_argument("--segment-length-m", type=float, default=None, help="segment length in metres instead")
    b.add_argument("--from", dest="from_", type=int, help="start opening index (see `vessel openings`)")
    b.add_argument("--to", type=int, help="end opening index")
    b.add_argument("-o", "--output", required=True, help="vessel.json to write")
    b.set_defaults(func=cmd_vessel_build, _segments_default=30)
    i = vs.add_parser("info", help="segment table of a vessel.json")
    i.add_argument("vessel")
    i.add_argument("--viscosity-Pa-s", type=float, default=3.5e-3, help="viscosity for the resistance column")
    i.set_defaults(func=cmd_vessel_info)
    o = vs.add_parser("openings", help="list the open ends of a mesh")
    o.add_argument("mesh")
    o.add_argument("--units", choices=["mm", "m"])
    o.set_defaults(func=cmd_vessel_openings)
    tr = vs.add_parser("tree", help="branch graph of a mesh: openings (inlet named), junctions, branches")
    tr.add_argument("mesh")
    tr.add_argument("--units", choices=["mm", "m"])
    tr.add_argument("--inlet", type=int, help="opening the tree starts from (default: the widest)")
    tr.set_defaults(func=cmd_vessel_tree)
    s = vs.add_parser("synth", help="synthetic vessel mesh with exact truth")
    s.add_argument("kind", help="straight, tapered, stenosis, curved, paper or bifurcation (a Y)")
    s.add_argument("-o", "--output", required=True, help="mesh file to write (.stl, .ply, .obj), in metres")
    s.add_argument("--ring-vertices", type=int, default=64)
    s.add_argument("--truth", help="truth JSON (default: beside the mesh)")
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
    ca.add_argument("--data", nargs="+", required=True, help="session CSV files (globs allowed)")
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
    ca.add_argument("--out", required=True, help="model.json to write")
    ca.add_argument("--report", help="folder for report.md, report.json and plots")
    ca.set_defaults(func=cmd_calibrate)

    mo = sub.add_parser("model", help="model files")
    ms = mo.add_subparsers(dest="mcmd", required=True, parser_class=_Parser)
    mb = ms.add_parser("build", help="a model.json from fixed parameters (no fit)")
    vp(mb)
    mb.add_argument("-o", "--output", required=True)
    mb.set_defaults(func=cmd_model_build)
    mg = ms.add_parser("sign", help="sign a model.json with a local key (HMAC-SHA256; serve --require-signature)")
    mg.add_argument("model")
    mg.add_argument("--key", required=True, help="key file (vascsim keygen)")
    mg.add_argument("-o", "--output", help="signed model to write (default: in place)")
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
    sv.add_argument("--key", help="key file (vascsim keygen): keyed link (HMAC tag per frame) and model signatures")
    sv.add_argument("--model-key", help="key file for model signatures only (default: --key)")
    sv.add_argument("--require-signature", action="store_true", help="refuse models (and hot swaps) not signed "
                    "with the key (vascsim model sign)")
    sv.add_argument("--insecure", action="store_true", help="allow a non-loopback address without --key")
    sv.add_argument("--session-timeout-s", type=float, default=1.0,
                    help="a silent peer's session ends after this many seconds; then a new console may bind")
    sv.add_argument("--rebind", action="store_true", help="let a HELLO from a new address take over the session")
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
    co.add_argument("--key", help="key file of the keyed link (the same file as the server's --key)")
    co.add_argument("--insecure", action="store_true", help="allow a non-loopback host without --key")
    co.add_argument("--sensor-noise-N", type=float, default=0.0)
    co.add_argument("--sensor-offset-N", type=float, default=0.0)
    co.add_argument("--hand", action="store_true",
                    help="closed loop: a mass-spring-damper hand follows the motion and yields to the rendered force")
    co.set_defaults(func=cmd_console)

    kg = sub.add_parser("keygen", help="write a new random key file (32 bytes, hex, mode 0600)")
    kg.add_argument("file")
    kg.add_argument("--overwrite", action="store_true")
    kg.set_defaults(func=cmd_keygen)

    vw = sub.add_parser("view", help="open any recording: vessel.json, model.json, forces.npz, a session CSV/Parquet, "
                                     "a .rrd or a calibration report folder",
                        description="Open any vascsim file in the rerun viewer (analytics off for that viewer only; "
                                    "your own rerun setting is not changed), or --save it as a .rrd. A calibration "
                                    "report folder (calibrate --report DIR) shows the fit: the calibrated vessel, the "
                                    "sessions with the model against the data, the residuals, the report and its plots.")
    vw.add_argument("file", help="vessel.json, model.json, forces.npz, session .csv/.parquet, .rrd or a report folder")
    vw.add_argument("--vessel", help="vessel.json (for forces.npz and session files)")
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

    be = sub.add_parser("bench", help="run a benchmark script of bench/ (JSON out)")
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
    parser = build_parser()
    a = parser.parse_args(argv)
    set_verbose(a.verbose)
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
