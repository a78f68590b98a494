"""`vascsim view REPORT_DIR`: one recording of a calibration report folder (``vascsim calibrate --report DIR``).

From report.json's ``inputs`` block (calib/report.py) it finds the files of the fit and checks their sha256:
the calibrated vessel and the calibration panels (rerun_views.log_vessel / log_calibration), the sessions
(log_session) with the calibrated model's force against the measured one per insertion (``/fit``, timelines
``time`` and ``depth_um``) and the residuals (fitted - measured, N), the first insertion's catheter in 3D
(log_trace), the report text (``/report/report_md``) and its PNG plots (``/plots/<name>``). A file that is
missing, or whose sha256 differs from the fit's (it is not what the fit used), is left out and named in one
stderr line; the rest is shown.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from vascsim.core.errors import InputError

from vascsim.views import rerun_views as rv

GREY, BLUE = [120, 120, 120], [31, 119, 180]


def check_report_folder(folder) -> dict:
    """report.json of a calibration report folder, or InputError naming the folder and what was expected."""
    from vascsim.core.jsonio import read_json

    f = Path(folder)
    rj = f / "report.json"
    if not rj.is_file():
        raise InputError("not a calibration report folder: no report.json (expected the folder written by "
                         "`vascsim calibrate ... --report DIR`)", file=str(f))
    doc = read_json(rj)
    if not isinstance(doc, dict) or not isinstance(doc.get("fit"), dict):
        raise InputError("not a vascsim calibration report (no \"fit\" object)", file=str(rj))
    return doc


def _entry(doc, field: str, rj: Path) -> dict | None:
    if doc is None:
        return None
    if (not isinstance(doc, dict) or not isinstance(doc.get("path"), str) or not isinstance(doc.get("sha256"), str)
            or not isinstance(doc.get("absolute_path", ""), str)):
        raise InputError("must be null or an object with \"path\" and \"sha256\" strings", file=str(rj), field=field)
    return doc


def resolve_inputs(folder, report: dict):
    """The input files of the fit that are here and unchanged: ``({kind: Path | None, "sessions": [(Path | None,
    entry)]}, problems)``; kinds model, vessel, params; each path is tried relative to the report folder, then
    absolute; ``problems``: short phrases for what is missing or changed."""
    from vascsim.core.hashing import file_sha256

    folder = Path(folder)
    rj = folder / "report.json"
    inp = report.get("inputs")
    if inp is None:
        return None, ["report.json has no inputs block (a report written before vascsim recorded its files): "
                      "showing the report text and plots only"]
    if not isinstance(inp, dict) or not isinstance(inp.get("sessions", []), list):
        raise InputError("must be an object with a \"sessions\" list", file=str(rj), field="inputs")
    problems: list[str] = []

    def find(e, what):
        if e is None:
            return None
        for cand in (folder / e["path"], e.get("absolute_path")):
            if cand and Path(cand).is_file():
                if file_sha256(cand) == e["sha256"]:
                    return Path(cand)
                if what == "model" and isinstance(e.get("body_sha256"), str):
                    from vascsim.calib.report import model_body_sha256

                    if model_body_sha256(cand) == e["body_sha256"]:
                        return Path(cand)  # the same model, signed (or resealed) after the fit
                problems.append(f"{what} {e['path']} changed since the fit (sha256 differs), not shown")
                return None
        problems.append(f"{what} {e['path']} missing")
        return None

    found = {k: find(_entry(inp.get(k), f"inputs.{k}", rj), k) for k in ("model", "vessel", "params")}
    found["sessions"] = []
    for i, e in enumerate(inp.get("sessions", [])):
        e = _entry(e, f"inputs.sessions[{i}]", rj)
        n = e.get("insertions")
        if not isinstance(n, int) or n < 0:
            raise InputError("must be a count >= 0", file=str(rj), field=f"inputs.sessions[{i}].insertions")
        found["sessions"].append((find(e, "session"), e))
    return found, problems


def _name(stem: str, used: set) -> str:
    base = re.sub(r"[^A-Za-z0-9_-]", "_", stem) or "session"
    name, k = base, 1
    while name in used:
        k += 1
        name = f"{base}_{k}"
    used.add(name)
    return name


def log_fit(model, data, insertion_ids):
    """Per insertion b of ``data`` (a calib Dataset): measured and model force (N) under
    ``/fit/insertion_<id>`` against time (s) and depth (um); returns the residuals (model - measured, N), in
    ``data.mask`` order, and the model's force components of each insertion."""
    from vascsim.core.forcemodel import forces

    rr = rv._rr()
    res, comps = [], []
    for b in range(data.mask.shape[0]):
        m = data.mask[b]
        c = forces(model.vessel, model.params, data.depth_m[b, m], data.velocity_m_s[b, m], data.angle_rad[b, m],
                   mode=model.mode)
        meas = data.force_N[b, m]
        idx = [rr.TimeColumn("time", duration=data.time_s[b, m]),
               rr.TimeColumn("depth_um", sequence=np.rint(data.depth_m[b, m] * 1e6).astype(np.int64))]
        base = f"fit/insertion_{int(insertion_ids[b])}"
        for name, val, col, size in (("measured_force_N", meas, GREY, 1.5), ("model_force_N", c["force_N"], BLUE, 1.0)):
            rr.log(f"{base}/{name}", rr.SeriesPoints(colors=[col], marker_sizes=[size], names=[name]), static=True)
            rr.send_columns(f"{base}/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=val))
        res.append(c["force_N"] - meas)
        comps.append(c)
    rv._mark("/fit")
    return (np.concatenate(res) if res else np.zeros(0)), comps


def log_report(folder, insertion: int = 0) -> list[str]:
    """Log a calibration report folder into the current recording (see the module docstring); the 3D view shows
    the catheter of ``insertion`` (the fit's 0-based number). Says what is missing or changed on stderr in one
    line and returns those phrases."""
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.session import read_session
    from vascsim.core.vessel import VesselModel

    rr = rv._rr()
    folder = Path(folder)
    report = check_report_folder(folder)
    found, problems = resolve_inputs(folder, report)
    found = found or {"model": None, "vessel": None, "params": None, "sessions": []}
    vessel = VesselModel.load(found["vessel"]) if found["vessel"] else None
    model = CalibratedModel.load(found["model"]) if found["model"] else None

    # the sessions that are here, numbered as in the fit (and in the report's plots)
    paths, ids, first = [], [], 0
    for p, e in found["sessions"]:
        if p is not None:
            paths.append(p)
            ids += list(range(first, first + e["insertions"]))
        first += e["insertions"]
    if found["sessions"] and not 0 <= insertion < first:
        raise InputError(f"insertion {insertion} does not exist (the fit has 0..{first - 1})", field="--insertion")
    data = None
    if paths:
        from vascsim.calib.data import load_sessions

        data = load_sessions(paths)
        if data.mask.shape[0] != len(ids):  # the counts of the inputs block do not match the files
            problems.append("the insertion counts of report.json do not match the session files: numbered from 0")
            ids = list(range(data.mask.shape[0]))

    truth = report.get("truth") if isinstance(report.get("truth"), dict) else None
    if model is not None:
        rv.log_vessel(model.vessel, model.params.viscosity_Pa_s, label="calibrated radius_m")
        nominal = (vessel.segment_radius_m if vessel is not None
                   and vessel.segment_count == model.vessel.segment_count else None)
        residuals = comps = None
        if data is not None:
            residuals, comps = log_fit(model, data, ids)
        if model.fit:
            rv.log_calibration(model, truth=truth, nominal_radius_m=nominal, residuals=residuals, data=data,
                               insertion_ids=ids)
        if comps:  # the catheter of one insertion, with the model's force components
            if insertion in ids:
                b = ids.index(insertion)
            else:  # its session file is missing or changed
                b = 0
                problems.append(f"insertion {insertion} is not here: the catheter shows insertion {ids[0]}")
            m = data.mask[b]
            rv.log_trace(model.vessel, data.time_s[b, m], data.depth_m[b, m],
                         {k: comps[b][k] for k in ("drag_N", "shear_N", "contact_N")})
    elif vessel is not None:
        rv.log_vessel(vessel, label="nominal radius_m (the calibrated model is not here)")
    used: set = set()
    for p in paths:
        rv.log_session(read_session(p, require_force=False), f"sessions/{_name(p.stem, used)}")

    md = folder / "report.md"
    if md.is_file():
        text = re.sub(r"!\[([^\]]*)\]\(([^)]*)\)", r"*plot \2: in the Report plots panel*", md.read_text())
        rr.log("report/report_md", rr.TextDocument(text, media_type="text/markdown"), static=True)
        rv._mark("/report")
    else:
        problems.append("report.md missing")
    plots = report.get("plots") if isinstance(report.get("plots"), list) else sorted(x.name for x in folder.glob("*.png"))
    used = set()
    for name in plots:
        name = str(name)
        png = folder / name
        if Path(name).name != name or png.suffix.lower() != ".png":  # only the report's own PNGs, in its folder
            problems.append(f"plot {name!r} is not a .png in the report folder, not shown")
            continue
        if not png.is_file():
            problems.append(f"plot {name} missing")
            continue
        ent = f"plots/{_name(png.stem, used)}"
        rr.log(ent, rr.EncodedImage(path=png), static=True)
        rv._mark("/" + ent)

    lines = [f"Calibration report {folder}", ""]
    inp = report.get("inputs") or {}
    for k in ("model", "vessel", "params"):
        lines.append(f"- {k}: {found[k] or ('left out (below)' if inp.get(k) else 'not recorded')}")
    lines.append(f"- sessions: {len(paths)} of {len(found['sessions'])} shown ({len(ids)} insertions)")
    lines += [f"- {x}" for x in problems]
    if model is None:
        lines.append("- without the model file: no calibrated vessel, model forces or residuals")
    rr.log("info/inputs", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    rv._mark("/info")
    if problems:
        print(f"note: {folder}: {'; '.join(problems)}; showing the rest", file=sys.stderr, flush=True)
    return problems
