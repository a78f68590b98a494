"""rerun recordings of vessels, models, simulations, sessions and calibrations, and a local viewer.

Entity paths: ``/vessel`` (3D mesh, centreline, segment points), ``/catheter`` (tip, body, depth),
``/events/contact``, ``/forces/physical/<component>``, ``/forces/rendered/force_N``, ``/<kind>/<column>``: every
column of a session file under the name of what wrote it (``/served`` a `serve --record` file, ``/console`` a
`console --record` file, ``/simulation`` a `simulate` CSV, ``/synthetic`` a `synth` session, ``/session`` any
other), ``/resistance`` (bar chart, Pa s/m^3), ``/calibration/radius_mm/<series>`` (bar
charts over the 0-based segment index: nominal, estimate, ci95_low, ci95_high, truth),
``/calibration/residual_N/insertion_<k>``, ``/info/<name>`` (text documents); a calibration report folder
(views/report_view.py) adds ``/fit/insertion_<k>/{measured_force_N, model_force_N}``, ``/sessions/<file>/<column>``,
``/report/report_md`` and ``/plots/<name>`` (the report's PNGs). Timeline ``time`` is a duration in seconds
everywhere; ``/fit`` also carries the timeline ``depth_um`` (the depth in micrometres, integer), to plot force
against depth. The blueprint shows only the panels that have data.

Nothing is sent anywhere: the SDK writes .rrd files; a viewer is a local process bound to 127.0.0.1 whose
analytics are off through a private config folder (vascsim._env.viewer_env); the user's rerun setting is
never read or changed.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Entity roots logged so far in this process's recording (the blueprint's panels follow them).
_LOGGED: set[str] = set()


def _rr():
    import rerun as rr

    return rr


def _mark(root: str) -> None:
    _LOGGED.add(root)


def colormap(x: np.ndarray) -> np.ndarray:
    """A blue -> green -> yellow ramp (viridis-like) of values scaled to [0, 1], as uint8 RGB."""
    x = np.clip(np.nan_to_num(x), 0.0, 1.0)
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)
    pos = x * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    w = (pos - i)[:, None]
    return (stops[i] * (1 - w) + stops[i + 1] * w).astype(np.uint8)


def tube_mesh(vessel, values=None, ring: int = 24, per_segment: int = 4):
    """Triangles of the segmented vessel (a cylinder per segment, on the centreline) and vertex colours."""
    v = vessel
    n = v.segment_count
    s = np.concatenate([[v.segment_start_m[i] + v.segment_length_m[i] * (k + 0.5) / per_segment
                         for k in range(per_segment)] for i in range(n)])
    seg = np.repeat(np.arange(n), per_segment)
    c = np.stack([np.interp(s, v.centreline_s_m, v.centreline_m[:, j]) for j in range(3)], 1)
    nn = np.stack([np.interp(s, v.centreline_s_m, v.normal[:, j]) for j in range(3)], 1)
    bb = np.stack([np.interp(s, v.centreline_s_m, v.binormal[:, j]) for j in range(3)], 1)
    phi = np.linspace(0, 2 * math.pi, ring, endpoint=False)
    r = v.segment_radius_m[seg]
    verts = c[:, None, :] + r[:, None, None] * (np.cos(phi)[None, :, None] * nn[:, None, :]
                                                + np.sin(phi)[None, :, None] * bb[:, None, :])
    k = len(s)
    idx = np.arange(k * ring).reshape(k, ring)
    a0, a1, b0, b1 = idx[:-1], np.roll(idx[:-1], -1, 1), idx[1:], np.roll(idx[1:], -1, 1)
    faces = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    vals = v.segment_radius_m if values is None else np.asarray(values, dtype=float)
    lo, hi = float(np.min(vals)), float(np.max(vals))
    col = colormap((vals[seg] - lo) / (hi - lo + 1e-30))
    return verts.reshape(-1, 3), faces, np.repeat(col, ring, axis=0)


PANELS = (
    # (root, kind, title)
    ("/forces/physical", "series", "Physical force components (N)"),
    ("/forces/rendered", "series", "Rendered force (N)"),
    ("/served", "series", "Served session (serve --record): force (N), depth (m), angle (rad), velocity (m/s)"),
    ("/console", "series", "Console recording (console --record): force (N), depth (m), angle (rad), velocity (m/s)"),
    ("/simulation", "series", "Simulation (vascsim simulate): force components (N), depth (m)"),
    ("/synthetic", "series", "Synthetic session (vascsim synth): force (N), depth (m), angle (rad), velocity (m/s)"),
    ("/session", "series", "Session: force (N), depth (m), angle (rad), velocity (m/s)"),
    ("/fit", "series", "Measured vs calibrated model force (N) per insertion; timeline time (s) or depth_um"),
    ("/sessions", "series", "Sessions of the fit: force (N), depth (m) against time (s)"),
    ("/calibration/residual_N", "series", "Residuals, fitted - measured (N), per insertion"),
    ("/resistance", "bars", "Resistance per segment (Pa s/m^3), segments 0-based"),
    ("/calibration/radius_mm", "bars", "Radius per segment (mm): nominal, estimate, 95% interval"),
    ("/info", "text", "Notes"),
    ("/report", "doc", "Calibration report (report.md)"),
)
# The panels only a calibration report folder fills (views/report_view.py), with ``/plots/<name>``.
REPORT_ROOTS = ("/fit", "/sessions", "/report")
# The panels of session files, one per kind of file (log_session fills the one of its file).
SESSION_PANEL_ROOTS = ("/served", "/console", "/simulation", "/synthetic", "/session")


def blueprint(roots=None):
    """The operator layout: the 3D view, then one panel per logged root (all panels if ``roots`` is None)."""
    import rerun.blueprint as rrb

    have = set(PANELS[i][0] for i in range(len(PANELS))) if roots is None else set(roots)
    series, bars, docs = [], [], []
    for root, kind, title in PANELS:
        if root not in have:
            continue
        if kind == "series":
            series.append(rrb.TimeSeriesView(name=title, origin=root))
        elif kind == "bars":
            bars.append(rrb.BarChartView(name=title, origin=root))
        elif kind == "doc":
            docs.append(rrb.TextDocumentView(name=title, origin=root))
        else:
            bars.append(rrb.TextDocumentView(name=title, origin=root))
    plots = sorted(r for r in have if r.startswith("/plots/"))
    if plots:  # the report's PNGs: one image per tab
        docs.append(rrb.Tabs(*[rrb.Spatial2DView(name=r[len("/plots/"):], origin=r) for r in plots],
                             name="Report plots (PNG)"))
    cols = []
    if roots is None or "/vessel" in have:
        cols.append(rrb.Spatial3DView(name="Vessel and catheter", origin="/",
                                      contents=["/vessel/**", "/catheter/tip", "/catheter/body", "/events/**"]))
    cols += [rrb.Vertical(*series)] if series else []
    cols += [rrb.Vertical(*bars)] if bars else []
    cols += [rrb.Vertical(*docs)] if docs else []
    parts = [rrb.Horizontal(*cols, column_shares=[3 if k == 0 else 2 for k in range(len(cols))])]
    if "/fit" in have:  # two timelines: start on time (s); depth_um is one click away
        parts.append(rrb.TimePanel(timeline="time", state="collapsed"))
    return rrb.Blueprint(*parts, collapse_panels=True)


def send_blueprint() -> None:
    """Send the blueprint of what was logged (call once at the end of a recording)."""
    _rr().send_blueprint(blueprint(_LOGGED), make_active=True, make_default=True)


def log_vessel(vessel, viscosity_Pa_s: float = 3.5e-3, values=None, label="radius_m"):
    rr = _rr()
    verts, faces, cols = tube_mesh(vessel, values)
    rr.log("vessel/mesh", rr.Mesh3D(vertex_positions=verts, triangle_indices=faces, vertex_colors=cols), static=True)
    rr.log("vessel/centreline", rr.LineStrips3D([vessel.centreline_m], colors=[[200, 200, 200]]), static=True)
    mids = vessel.segment_start_m + 0.5 * vessel.segment_length_m
    pts = np.stack([np.interp(mids, vessel.centreline_s_m, vessel.centreline_m[:, j]) for j in range(3)], 1)
    rr.log("vessel/segments", rr.Points3D(pts, radii=0.0004, labels=[f"segment {i}" for i in range(vessel.segment_count)],
                                           show_labels=False), static=True)
    rr.log("resistance", rr.BarChart(vessel.poiseuille_resistance(viscosity_Pa_s),
                                     abscissa=np.arange(vessel.segment_count)), static=True)
    vals = values if values is not None else vessel.segment_radius_m
    rr.log("info/vessel", rr.TextDocument(
        f"{vessel.segment_count} segments (0-based), route {vessel.route_length_m * 1e3:.1f} mm; resistance at "
        f"viscosity {viscosity_Pa_s:.4g} Pa s; tube colour: {label}, {np.min(vals):.4g} (blue) .. "
        f"{np.max(vals):.4g} (yellow)"), static=True)
    for root in ("/vessel", "/resistance", "/info"):
        _mark(root)


def _point_at(vessel, d):
    return np.stack([np.interp(d, vessel.centreline_s_m, vessel.centreline_m[:, j]) for j in range(3)], -1)


def log_trace(vessel, time_s, depth_m, components: dict, rendered=None, tip_radius_m=1.25e-3, max_points=5000):
    """One insertion over time (``time_s``, ``depth_m``: (T,)): tip ball, catheter body, each force component
    (N) of ``components``, the ``rendered`` force (N) if given, contact events."""
    rr = _rr()
    n = len(depth_m)
    stride = max(1, n // max_points)
    sel = np.arange(0, n, stride)
    t = np.asarray(time_s)[sel]
    d = np.clip(np.nan_to_num(np.asarray(depth_m)[sel]), 0, vessel.route_length_m)
    idx = [rr.TimeColumn("time", duration=t)]
    _mark("/catheter")
    if components:
        _mark("/forces/physical")
    if rendered is not None:
        _mark("/forces/rendered")
    for name, val in components.items():
        rr.send_columns(f"forces/physical/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(val)[sel]))
    if rendered is not None:
        rr.send_columns("forces/rendered/force_N", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(rendered)[sel]))
    tip = _point_at(vessel, d)
    rr.send_columns("catheter/tip", indexes=idx,
                    columns=rr.Points3D.columns(positions=tip, radii=np.full(len(sel), tip_radius_m)))
    rr.send_columns("catheter/depth_m", indexes=idx, columns=rr.Scalars.columns(scalars=d))
    if "contact_N" in components:
        c = np.asarray(components["contact_N"])[sel]
        on = np.flatnonzero(np.abs(c) > 0)
        if on.size:
            rr.send_columns("events/contact", indexes=[rr.TimeColumn("time", duration=t[on])],
                            columns=rr.Points3D.columns(positions=tip[on], radii=np.full(on.size, 2 * tip_radius_m),
                                                        colors=np.tile([[230, 60, 40]], (on.size, 1))))
    # the catheter body: the centreline up to the tip, at a bounded number of instants
    for k in np.linspace(0, len(sel) - 1, min(len(sel), 200)).astype(int):
        rr.set_time("time", duration=float(t[k]))
        s = np.linspace(0, d[k], 40)
        rr.log("catheter/body", rr.LineStrips3D([_point_at(vessel, s)], colors=[[240, 240, 255]], radii=0.0004))


# A session file's ``source`` (its metadata) -> the entity root its columns go under.
SESSION_ROOTS = {"vascsim serve": "served", "vascsim console": "console", "vascsim simulate": "simulation",
                 "vascsim synth": "synthetic"}


def session_root(session) -> str:
    """Where a session's columns are filed: after what wrote it (metadata ``source``, or ``kind``)."""
    md = session.metadata or {}
    if md.get("kind") == "simulation":
        return "simulation"
    return SESSION_ROOTS.get(str(md.get("source", "")), "session")


def log_session(session, prefix=None) -> None:
    """Every numeric column of a recorded session (depth, force, angle, velocity, insertion id and the rest)
    under ``/<prefix>/<column>`` against time (s); ``prefix`` default: :func:`session_root` (the panel is
    the first part of ``prefix``)."""
    rr = _rr()
    prefix = prefix or session_root(session)
    for rows in session.insertions():
        idx = [rr.TimeColumn("time", duration=session.time_s[rows])]
        cols = {"depth_m": session.depth_m, "force_N": session.force_N, "angle_rad": session.angle_rad,
                "velocity_m_s": session.velocity_m_s, **session.extra}
        for k, v in cols.items():
            if v is None or k in ("row_crc32",):
                continue
            name = k if len(session.insertions()) == 1 else f"insertion_{int(session.insertion_id[rows[0]])}/{k}"
            rr.send_columns(f"{prefix}/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(v)[rows]))
    _mark("/" + prefix.split("/")[0])


def log_calibration(model, truth=None, nominal_radius_m=None, residuals=None, data=None, insertion_ids=None) -> None:
    """Calibration results: radii per segment (mm) with 95% intervals (and the nominal radii and the truth
    where known), the viscosity with its interval, and residuals (fitted - measured, N) per insertion
    against time when ``residuals`` ((samples,), in ``data.mask`` order) and the ``data`` are given;
    ``insertion_ids`` ((B,) int): the insertions' numbers in the fit (default 0..B-1)."""
    rr = _rr()
    fit = model.fit or {}
    n = model.vessel.segment_count
    seg = np.arange(n)
    est = model.vessel.segment_radius_m * 1e3
    series = {"estimate": est}
    if nominal_radius_m is not None:
        series["nominal"] = np.asarray(nominal_radius_m) * 1e3
    if model.radius_stats:
        lo = np.array([st["ci95"][0] if st and st.get("ci95") else np.nan for st in model.radius_stats]) * 1e3
        hi = np.array([st["ci95"][1] if st and st.get("ci95") else np.nan for st in model.radius_stats]) * 1e3
        series["ci95_low"], series["ci95_high"] = lo, hi
    if truth is not None and "radius_m" in truth and len(truth["radius_m"]) == n:
        series["truth"] = np.asarray(truth["radius_m"]) * 1e3
    colours = {"nominal": [150, 150, 150], "estimate": [31, 119, 180], "ci95_low": [174, 199, 232],
               "ci95_high": [174, 199, 232], "truth": [214, 39, 40]}
    for k, v in series.items():
        rr.log(f"calibration/radius_mm/{k}", rr.BarChart(np.nan_to_num(v), abscissa=seg, color=colours[k]),
               static=True)
    _mark("/calibration/radius_mm")
    lines = ["Calibration", ""]
    vis = model.viscosity_stats
    if vis:
        ci = vis.get("ci95")
        lines.append(f"viscosity {vis['estimate']:.6g} Pa s, std error "
                     f"{vis['std_error'] if vis.get('std_error') is None else format(vis['std_error'], '.3g')}, "
                     f"95% interval {'not identifiable' if not ci else f'{ci[0]:.6g} .. {ci[1]:.6g}'}")
    else:
        lines.append(f"viscosity {model.params.viscosity_Pa_s:.6g} Pa s (not fitted)")
    if truth is not None and "parameters" in truth:
        lines.append(f"truth: viscosity {truth['parameters'].get('viscosity_Pa_s')} Pa s")
    if fit:
        lines.append(f"converged: {fit.get('converged')} ({fit.get('message')}); residual sd "
                     f"{fit.get('residual_std_N')} N; backend {fit.get('backend')}")
        for k, v in (fit.get("not_identifiable") or {}).items():
            lines.append(f"not identifiable: {k}: {v}")
    lines.append("radius bars: segment index 0-based; ci95_low/high bound the 95% interval")
    rr.log("info/calibration", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    _mark("/info")
    if residuals is not None and data is not None:
        r = np.asarray(residuals)
        k0 = 0
        for b in range(data.mask.shape[0]):
            m = data.mask[b]
            cnt = int(m.sum())
            if k0 + cnt > r.size:
                break
            k = b if insertion_ids is None else int(insertion_ids[b])
            rr.send_columns(f"calibration/residual_N/insertion_{k}", indexes=[rr.TimeColumn("time", duration=data.time_s[b, m])],
                            columns=rr.Scalars.columns(scalars=r[k0:k0 + cnt]))
            k0 += cnt
        _mark("/calibration/residual_N")


def build_recording(path, out_rrd, *, vessel_path=None, insertion=0) -> Path:
    """Write a .rrd recording of any vascsim file (vessel.json, model.json, forces.npz, session .csv or
    .parquet) or of a calibration report folder (views/report_view.py) to ``out_rrd``; returns its path."""
    rr = _rr()
    from vascsim.core.errors import InputError

    p = Path(path)
    if not p.exists():
        raise InputError("file not found", file=str(p))
    if p.is_dir():
        from vascsim.views.report_view import check_report_folder

        if vessel_path:
            raise InputError("a report folder names its own vessel (report.json inputs): leave out --vessel",
                             field="--vessel")
        check_report_folder(p)  # before anything is written
    _LOGGED.clear()
    Path(out_rrd).parent.mkdir(parents=True, exist_ok=True)
    rr.init("vascsim", spawn=False)
    rr.save(str(out_rrd))
    try:
        _log_any(p, vessel_path, insertion)
    except InputError:  # no half-written recording left behind
        rr.disconnect()
        Path(out_rrd).unlink(missing_ok=True)
        raise
    send_blueprint()
    rr.disconnect()
    return Path(out_rrd)


def _log_any(p: Path, vessel_path, insertion: int) -> None:
    """Log any vascsim file or report folder into the current recording (build_recording's body)."""
    from vascsim.core.errors import InputError
    from vascsim.core.jsonio import read_json
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.vessel import VesselModel

    vessel = VesselModel.load(vessel_path) if vessel_path else None
    if p.is_dir():
        from vascsim.views.report_view import log_report

        log_report(p, insertion=insertion)
    elif p.suffix == ".json":
        doc = read_json(p)
        fmt = doc.get("format") if isinstance(doc, dict) else None
        if fmt == "vascsim.vessel":
            vessel = VesselModel.from_dict(doc, file=str(p))
            log_vessel(vessel)
        elif fmt == "vascsim.model":
            m = CalibratedModel.from_dict(doc, file=str(p))
            log_vessel(m.vessel, m.params.viscosity_Pa_s)
            if m.fit:
                log_calibration(m)
        elif p.name == "report.json" and isinstance(doc, dict) and "fit" in doc and "inputs" in doc:
            from vascsim.views.report_view import check_report_folder, log_report

            check_report_folder(p.parent)
            log_report(p.parent, insertion=insertion)
        elif fmt is None and isinstance(doc, dict):  # truth.json, summary.json and other vascsim documents
            log_text(p, "```json\n" + json.dumps(doc, indent=1)[:200_000] + "\n```")
        else:
            raise InputError(f"not a vascsim vessel or model file (format {fmt!r})", file=str(p))
    elif p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:  # never unpickle
            if "depth_m" not in z:
                raise InputError("not a vascsim forces.npz (no depth_m array)", file=str(p))
            prov = npz_provenance(z, p)
            if vessel is None:
                vessel = _npz_vessel(z, p, prov)
            n_ins = z["depth_m"].shape[0]
            if not 0 <= insertion < n_ins:
                raise InputError(f"insertion {insertion} does not exist (0..{n_ins - 1})", field="--insertion")
            comps = {k: z[k][insertion] for k in ("drag_N", "shear_N", "contact_N", "force_N") if k in z}
            if "time_s" in z:
                t = z["time_s"][insertion]
            else:
                t = np.arange(z["depth_m"].shape[1]) * 1e-3
                print("note: this forces.npz has no time_s: time assumes 1 ms steps", file=sys.stderr)
            log_vessel(vessel, prov.get("params", {}).get("viscosity_Pa_s", 3.5e-3))
            log_trace(vessel, t, z["depth_m"][insertion], comps)
            if prov:
                _rr().log("info/simulation", _rr().TextDocument(
                    "Simulation provenance (forces.npz)\n\n" + "\n".join(
                        f"- {k}: {json.dumps(v) if isinstance(v, (dict, list)) else v}" for k, v in prov.items())),
                    static=True)
    elif p.suffix.lower() in MESH_SUFFIXES:
        log_mesh_file(p)
    elif p.suffix in (".csv", ".parquet"):
        from vascsim.core.session import read_session

        try:
            s = read_session(p, require_force=False)
        except InputError:
            head = _csv_header(p)
            if head is None or "time_s" in head:
                raise  # a broken session file: say what is wrong with it
            # a table vascsim writes that is not a session (sweep results.csv, resistance_per_segment.csv)
            log_text(p, "```\n" + "".join(_first_lines(p, 400)) + "\n```")
            return
        for w in s.warnings:
            print(f"note: {w}", file=sys.stderr)
        if vessel is None:
            vessel = _session_vessel(s, p)
        if vessel is not None:
            comps = {k: s.extra[k] for k in ("drag_N", "shear_N", "contact_N", "physical_force_N") if k in s.extra}
            rows = s.insertions()[min(max(insertion, 0), len(s.insertions()) - 1)]
            rendered = s.extra.get("rendered_force_N")
            log_vessel(vessel)
            log_trace(vessel, s.time_s[rows], s.depth_m[rows], {k: v[rows] for k, v in comps.items()} or
                      ({"force_N": s.force_N[rows]} if s.force_N is not None else {}),
                      None if rendered is None else rendered[rows])
        log_session(s)
    else:
        raise InputError("view reads vessel.json, model.json, forces.npz, a session .csv/.parquet, a mesh, a .rrd or "
                         "a calibration report folder", file=str(p))


MESH_SUFFIXES = (".stl", ".obj", ".ply", ".vtp", ".vtk", ".nii", ".gz", ".nrrd")


def log_text(p: Path, body: str) -> None:
    """A document (a JSON file, a table) in the text panel ``/info/<file stem>``."""
    rr = _rr()
    rr.log(f"info/{p.stem.replace('.', '_')}", rr.TextDocument(f"{p.name}\n\n{body}", media_type="text/markdown"),
           static=True)
    _mark("/info")


def log_mesh_file(p: Path) -> None:
    """A surface mesh (or a label volume's surface) as vascsim reads it (in metres), with its openings."""
    from vascsim.geometry.build import load_mesh, pick_inlet

    rr = _rr()
    m = load_mesh(p)
    rr.log("vessel/mesh", rr.Mesh3D(vertex_positions=np.asarray(m.mesh.vertices),
                                    triangle_indices=np.asarray(m.mesh.faces)), static=True)
    inlet = pick_inlet(m) if m.openings else None
    if m.openings:
        rr.log("vessel/openings", rr.Points3D(np.array([o.centroid_m for o in m.openings]),
                                              radii=np.array([o.radius_m for o in m.openings]) * 0.2,
                                              labels=[f"opening {o.index}" + (" (inlet)" if o.index == inlet else "")
                                                      for o in m.openings]), static=True)
    lines = [f"{p.name}: {len(m.mesh.vertices)} vertices, {len(m.mesh.faces)} faces, units {m.units}, "
             f"{len(m.openings)} openings"] + [o.describe() for o in m.openings] + [f"note: {r}" for r in m.repairs]
    rr.log("info/mesh", rr.TextDocument("\n".join(lines)), static=True)
    _mark("/vessel")
    _mark("/info")


def _csv_header(p: Path):
    try:
        with open(p, encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.strip() and not line.startswith("#"):
                    return [c.strip() for c in line.split(",")]
    except OSError:
        return None
    return None


def _first_lines(p: Path, n: int) -> list[str]:
    out = []
    with open(p, encoding="utf-8", errors="replace") as f:
        for k, line in enumerate(f):
            if k >= n:
                out.append("...\n")
                break
            out.append(line)
    return out


def npz_provenance(z, p) -> dict:
    """The provenance block of a forces.npz (vascsim.api.forces_npz): {} for a file without one."""
    from vascsim.core.errors import InputError

    if "provenance_json" not in z:
        return {}
    try:
        doc = json.loads(str(z["provenance_json"][()]))
    except (ValueError, TypeError) as e:
        raise InputError(f"unreadable provenance_json ({e})", file=str(p), field="provenance_json") from None
    if not isinstance(doc, dict):
        raise InputError("provenance_json is not a JSON object", file=str(p), field="provenance_json")
    return doc


def _npz_vessel(z, p, prov):
    """The vessel of a forces.npz without --vessel: the embedded vessel_json, else the vessel file the
    provenance names (beside the npz or at its recorded path) when its content hash matches."""
    from vascsim.core.errors import InputError
    from vascsim.core.hashing import HASH_KEY
    from vascsim.core.jsonio import read_json
    from vascsim.core.vessel import VesselModel

    if "vessel_json" in z:
        try:
            doc = json.loads(str(z["vessel_json"][()]))
        except ValueError as e:
            raise InputError(f"unreadable vessel_json ({e})", file=str(p), field="vessel_json") from None
        return VesselModel.from_dict(doc, file=f"{p} (vessel_json)")
    want = prov.get("vessel_sha256")
    cands = []
    if prov.get("vessel_path"):
        vp = Path(prov["vessel_path"])
        cands += [vp, p.parent / vp.name] if vp.is_absolute() else [p.parent / vp, vp, p.parent / vp.name]
    for c in cands:
        if c.is_file():
            try:
                doc = read_json(c)
            except InputError:
                continue
            if isinstance(doc, dict) and (want is None or doc.get(HASH_KEY) == want):
                return VesselModel.from_dict(doc, file=str(c))
    raise InputError("this forces.npz holds no vessel and names none that is here: pass --vessel vessel.json",
                     field="--vessel")


def _arrow_values(col):
    """One column of a rerun chunk as numpy: durations and timestamps in seconds (float64, ns kept), one number
    a row as (n,), else a list of each row's values."""
    import pyarrow as pa
    import pyarrow.compute as pc

    t = col.type
    if pa.types.is_duration(t) or pa.types.is_timestamp(t):
        scale = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[t.unit]
        return col.cast(pa.int64()).to_numpy(zero_copy_only=False).astype(np.float64) * scale
    if pa.types.is_integer(t) or pa.types.is_floating(t):
        return col.to_numpy(zero_copy_only=False)
    if (pa.types.is_list(t) or pa.types.is_large_list(t)) and col.null_count == 0:
        inner = col.type.value_type
        lengths = np.asarray(pc.list_value_length(col).to_numpy(zero_copy_only=False))
        if lengths.size and np.all(lengths == 1) and (pa.types.is_integer(inner) or pa.types.is_floating(inner)):
            return col.flatten().to_numpy(zero_copy_only=False)
        v = col.to_pylist()
        return [x[0] if isinstance(x, list) and len(x) == 1 else x for x in v]
    v = col.to_pylist()
    return [x[0] if isinstance(x, list) and len(x) == 1 else x for x in v]


def read_recording(path, entities=None) -> dict:
    """Read a saved .rrd back into numpy: ``{entity_path: {"time_s": (n,) or absent for static data,
    <component>: (n,) for one value a row (scalars, text) or (n, k) / a list for more}}``, rows sorted by time.
    ``entities``: entity paths or path prefixes to keep (e.g. ``["/forces"]``; None: all but the recording's
    properties). Uses rerun-sdk's chunk reader (``rerun.chunk.RrdReader``, rerun-sdk >= 0.46, no datafusion
    needed); a truncated file is read up to its last complete message.

        rec = read_recording("demo.rrd", ["/forces/physical"])
        t, f = rec["/forces/physical/force_N"]["time_s"], rec["/forces/physical/force_N"]["Scalars:scalars"]
    """
    from vascsim.core.errors import InputError

    p = Path(path)
    if not p.is_file():
        raise InputError("file not found", file=str(p))
    try:
        from rerun.chunk import RrdReader
    except ImportError as e:  # an older rerun-sdk
        raise InputError(f"reading a .rrd needs rerun-sdk >= 0.46 (rerun.chunk): {e}", file=str(p)) from None
    try:
        chunks = list(RrdReader(str(p)).stream())
    except Exception as e:  # noqa: BLE001 - the reader's own errors: not a .rrd, unreadable
        raise InputError(f"not a readable .rrd recording ({type(e).__name__}: {e})", file=str(p)) from None
    parts: dict[str, list[dict]] = {}
    for ch in chunks:
        ent = ch.entity_path
        if ent.startswith("/__") or (entities is not None and not any(
                ent == e or ent.startswith(e.rstrip("/") + "/") for e in entities)):
            continue
        rb = ch.to_record_batch()
        row = {}
        for k, col in zip(rb.schema.names, rb.columns):
            if k == "rerun.controls.RowId":
                continue
            row["time_s" if k == "time" else k] = _arrow_values(col)
        parts.setdefault(ent, []).append(row)
    out = {}
    for ent, rows in parts.items():
        keys = dict.fromkeys(k for r in rows for k in r)
        merged = {}
        for k in keys:
            got = [r[k] if k in r else [None] * len(next(iter(r.values()))) for r in rows]
            if all(isinstance(g, np.ndarray) and g.dtype != object for g in got):
                merged[k] = np.concatenate(got)
                continue
            vals = [x for g in got for x in (list(g) if isinstance(g, np.ndarray) else g)]
            arr = np.empty(len(vals), dtype=object)
            arr[:] = vals
            merged[k] = arr
        if "time_s" in merged and merged["time_s"].dtype != object:
            order = np.argsort(merged["time_s"], kind="stable")
            merged = {k: v[order] for k, v in merged.items()}
        out[ent] = merged
    return out


def _session_vessel(s, p):
    """The vessel a session file's metadata names (``vessel_path``, as `vascsim simulate` writes), when that
    file is there and its sha256 matches ``vessel_sha256``; else None (the session is shown without 3D)."""
    from vascsim.core.hashing import file_sha256
    from vascsim.core.vessel import VesselModel

    md = s.metadata or {}
    vp = md.get("vessel_path")
    if not vp:
        return None
    for c in (Path(vp), p.parent / Path(vp).name) if Path(vp).is_absolute() else (p.parent / vp, Path(vp),
                                                                                    p.parent / Path(vp).name):
        if c.is_file() and (not md.get("vessel_sha256") or file_sha256(c) == md["vessel_sha256"]):
            try:
                return VesselModel.load(c)
            except Exception:  # noqa: BLE001 - a file that does not load is not the vessel
                continue
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc, timeout_s: float = 20.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s and proc.poll() is None:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


class _Signalled(Exception):
    """SIGTERM or SIGHUP arrived while a viewer ran (raised in the main thread by the handler)."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _stop_viewer(proc) -> None:
    """End the viewer process and its process group (it runs in its own session)."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except (ProcessLookupError, PermissionError):
        proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        proc.wait(5)


def open_viewer(rrd, *, web=False, web_port=9090, grpc_port=0, shown_name=None) -> int:
    """Open a .rrd in a local rerun viewer (native window, or ``web``: served on 127.0.0.1 until Ctrl-C),
    with analytics off for that viewer only. Returns the viewer's exit code (128 + the signal number when
    SIGTERM or SIGHUP ended it). The viewer is stopped on Ctrl-C, SIGTERM and SIGHUP; a busy port is refused
    before anything starts."""
    import threading

    from vascsim._env import has_display, is_verbose, rerun_executable, viewer_env
    from vascsim.core.errors import InputError

    name = shown_name or str(rrd)
    if not web and not has_display():
        raise InputError(f"no display here (DISPLAY and WAYLAND_DISPLAY are unset): run `vascsim view {name} --web` "
                         f"and open http://127.0.0.1:{web_port} in a browser, or --save a .rrd", field="view")
    if web and not _port_free(web_port):
        raise InputError(f"port {web_port} on 127.0.0.1 is in use (another viewer?): choose a free one with "
                         f"--web-port", field="--web-port")
    if grpc_port and not _port_free(grpc_port):
        raise InputError(f"port {grpc_port} on 127.0.0.1 is in use: choose a free one with --port (0: any)",
                         field="--port")
    exe = rerun_executable()
    grpc_port = grpc_port or _free_port()
    args = [exe, str(rrd), "--bind", "127.0.0.1", "--port", str(grpc_port)]
    if web:
        args += ["--web-viewer", "--web-viewer-port", str(web_port)]
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        def _raise(signum, frame):
            raise _Signalled(signum)

        for sig in (signal.SIGTERM, signal.SIGHUP):
            handlers[sig] = signal.signal(sig, _raise)
    try:
        with tempfile.TemporaryDirectory(prefix="vascsim-viewer-") as priv:
            env = viewer_env(priv)
            if web:
                env["BROWSER"] = env.get("BROWSER", "true")  # print the address instead of opening a browser
            log = open(Path(priv) / "viewer.log", "wb")
            proc = subprocess.Popen(args, env=env, stdout=None if is_verbose() else log,
                                    stderr=None if is_verbose() else subprocess.STDOUT, start_new_session=True)
            try:
                if web:
                    if not _wait_port(web_port, proc):
                        _stop_viewer(proc)
                        raise InputError(f"the web viewer did not start ({_last_line(priv)})", field="--web")
                    url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy")
                    print(url, flush=True)
                    print(f"serving {name} at {url} (127.0.0.1 only) until Ctrl-C", file=sys.stderr, flush=True)
                rc = proc.wait()
            except KeyboardInterrupt:
                rc = 0
            except _Signalled as e:
                rc = 128 + int(e.signum)
            finally:
                _stop_viewer(proc)
                log.close()
            if rc not in (0, None) and rc < 128 and not web:
                raise InputError(f"the viewer exited with code {rc} ({_last_line(priv)})", field="view")
            return int(rc or 0)
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)


def _last_line(priv) -> str:
    try:
        lines = [x for x in (Path(priv) / "viewer.log").read_text(errors="replace").splitlines() if x.strip()]
        return lines[-1].strip()[:200] if lines else "no output"
    except OSError:
        return "no output"


def view_file(path, *, vessel_path=None, save=None, insertion=0, web=False, web_port=9090, grpc_port=0,
              overwrite=False, serve_web=None):
    """Record any vascsim file (or take a .rrd as is); write it to ``save``, or open a local viewer on it.
    Returns the saved path (None when a viewer was opened)."""
    from vascsim.core.errors import InputError

    web = web or bool(serve_web)
    p = Path(path)
    if save:
        if Path(save).exists() and not overwrite:
            raise InputError(f"{save} exists; pass --overwrite", field="--save")
        if p.suffix == ".rrd":
            raise InputError("already a .rrd recording: open it without --save", file=str(p))
        return build_recording(p, save, vessel_path=vessel_path, insertion=insertion)
    if p.suffix == ".rrd":
        if not p.exists():
            raise InputError("file not found", file=str(p))
        rc = open_viewer(p, web=web, web_port=web_port, grpc_port=grpc_port)
        if rc >= 128:
            raise SystemExit(rc)
        return None
    with tempfile.TemporaryDirectory(prefix="vascsim-view-") as d:
        rrd = build_recording(p, Path(d) / (p.stem + ".rrd"), vessel_path=vessel_path, insertion=insertion)
        rc = open_viewer(rrd, web=web, web_port=web_port, grpc_port=grpc_port, shown_name=str(p))
    if rc >= 128:
        raise SystemExit(rc)  # ended by SIGTERM/SIGHUP: the viewer is stopped, the exit code says why
    return None


def spawn_live_viewer(blueprint_) -> None:
    """A native viewer process for a live stream, bound to 127.0.0.1 with analytics off (private config
    folder, left in the temporary directory), then connect the current recording to it."""
    from vascsim._env import is_verbose, rerun_executable, viewer_env

    port = _free_port()
    priv = tempfile.mkdtemp(prefix="vascsim-viewer-")
    subprocess.Popen([rerun_executable(), "--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"],
                     env=viewer_env(priv), stdout=None if is_verbose() else subprocess.DEVNULL,
                     stderr=None if is_verbose() else subprocess.DEVNULL, start_new_session=True)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        for _ in range(100):
            if s.connect_ex(("127.0.0.1", port)) == 0:
                break
            time.sleep(0.1)
    _rr().connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy", default_blueprint=blueprint_)


def _live_process(shared, vessel_doc, period, save):
    """The viewer side of LiveView, in its own process: rerun's logging never holds the server's GIL."""
    import time

    from vascsim.core.vessel import VesselModel

    try:
        os.nice(10)  # the view yields the CPU to the real-time loop
    except OSError:
        pass
    from vascsim._env import has_display

    if not save and not has_display():
        print("vascsim: no display here: the live view is off (use --view-save live.rrd, then vascsim view "
              "live.rrd --web)", file=sys.stderr, flush=True)
        return
    rr = _rr()
    vessel = VesselModel.from_dict(vessel_doc, verify=False)
    rr.init("vascsim_serve", spawn=False)
    live_roots = ("/forces/physical", "/forces/rendered", "/resistance", "/info")
    if save:
        rr.save(str(save), default_blueprint=blueprint(live_roots))
    else:
        spawn_live_viewer(blueprint(live_roots))
    log_vessel(vessel)
    last = -1.0
    while shared[7] == 0.0:
        time.sleep(period)
        count, t, depth, drag, shear, contact, rendered = shared[:7]
        if count == last:
            continue
        last = count
        rr.set_time("time", duration=t)
        rr.log("forces/physical/drag_N", rr.Scalars(drag))
        rr.log("forces/physical/shear_N", rr.Scalars(shear))
        rr.log("forces/physical/contact_N", rr.Scalars(contact))
        rr.log("forces/rendered/force_N", rr.Scalars(rendered))
        d = min(max(depth, 0.0), vessel.route_length_m)
        rr.log("catheter/tip", rr.Points3D([_point_at(vessel, d)], radii=0.00125))
    rr.disconnect()


class LiveView:
    """Streams the served state to a viewer at a bounded rate, outside the 1 kHz path: a light thread copies
    the server's latest state into shared memory at ``rate_hz``; a separate process does the rerun logging."""

    def __init__(self, server, vessel, rate_hz: float = 30.0, save=None):
        import multiprocessing as mp
        import threading

        ctx = mp.get_context("spawn")
        self.shared = ctx.Array("d", 8, lock=False)  # count, time, depth, drag, shear, contact, rendered, stop
        self.server = server
        self.period = 1.0 / rate_hz
        self.stop = threading.Event()
        self.proc = ctx.Process(target=_live_process, args=(self.shared, vessel.to_dict(), self.period, save),
                                daemon=True)
        self.proc.start()
        self.thread = threading.Thread(target=self._copy, daemon=True)
        self.thread.start()

    def _copy(self):
        n = 0
        while not self.stop.wait(self.period):
            st = self.server.latest
            if st is not None:
                n += 1
                self.shared[1:7] = st
                self.shared[0] = n

    def close(self):
        self.stop.set()
        self.thread.join(timeout=1)
        self.shared[7] = 1.0
        self.proc.join(timeout=10)
