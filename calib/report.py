"""Calibration outputs: the model file (vascsim.model) and a report (JSON, Markdown, PNG plots)."""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

import numpy as np

from vascsim import __version__
from vascsim.calib.diagnostics import lag1_autocorrelation
from vascsim.calib.fit import RADIUS_REL_SE_MAX, REL_SE_MAX, FitResult
from vascsim.calib.problem import Problem
from vascsim.core.jsonio import write_json
from vascsim.core.modelfile import CalibratedModel


STAT_KEYS = ("estimate", "std_error", "ci95", "identifiable", "held_at_prior", "reason", "interval")


def _stat(st: dict) -> dict:
    return {k: st[k] for k in STAT_KEYS if k in st}


def calibrated_model(pb: Problem, res: FitResult) -> CalibratedModel:
    """The model file: parameters the data could not constrain carry their prior value, labelled
    ``identifiable: false, held_at_prior: true`` with the reason."""
    row, corr = pb.rows_np(res.theta)
    fields = pb.params.to_dict()
    params = pb.params.replace(**{k: float(v["estimate"]) for k, v in res.estimates.items() if k in fields})
    vessel = pb.vessel.with_radii(pb.R0 * (1 + corr))
    stats = [None] * pb.vessel.segment_count
    for p, st in res.by_param():
        if p.kind == "radius":
            stats[p.segment] = _stat(st)
    vis = res.estimates.get("viscosity_Pa_s")
    fit = {
        "backend": res.backend, "method": res.method, "loss_N2": res.loss, "residual_std_N": res.residual_std_N,
        "dof": res.dof, "iterations": res.iterations, "evaluations": res.evaluations, "jacobians": res.jacobians,
        "converged": res.converged, "message": res.message, "hint": res.hint, "seconds": res.seconds,
        "starts": res.starts, "start_spread": res.start_spread,
        "parameters": res.names,
        "estimates": res.estimates,
        "held_at_prior": res.held,
        "interval_method": res.interval_method,
        "identifiability_rule": f"identifiable: relative standard error <= {REL_SE_MAX:g} (radii: <= the mesh's "
                                f"radius accuracy, {res.diagnostics.get('radius_accuracy', RADIUS_REL_SE_MAX):g}), "
                                "no (near-)null direction of the scaled Jacobian, a bounded profile path that agrees "
                                "with Laplace",
        "correlation": [[None if not math.isfinite(x) else float(x) for x in row_] for row_ in res.correlation],
        "condition_number": res.condition_number if math.isfinite(res.condition_number) else None,
        "condition_number_of": "column-scaled J^T J of the parameters kept (not held)",
        "jtj_eigenvalues_scaled": res.eigenvalues,
        "weakest_direction": res.weakest_direction,
        "not_identifiable": res.not_identifiable,
        "diagnostics": res.diagnostics,
        "contact": pb.contact,
        "notes": pb.notes,
        "provenance": {"data_sha256": pb.data.sha256, "code_version": __version__,
                       "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                       "mode": pb.mode, "samples": pb.data.sample_count},
    }
    return CalibratedModel(vessel, params, pb.mode, fit=fit, radius_stats=stats,
                           viscosity_stats=_stat(vis) if vis else None)


def baseline_errors(pb: Problem, res: FitResult, truth: dict) -> dict | None:
    """Radius errors against a synthetic truth: calibrated vs the uncalibrated nominal radii, and coverage."""
    if not truth or "radius_m" not in truth:
        return None
    tr = np.asarray(truth["radius_m"], dtype=np.float64)
    if tr.shape != pb.R0.shape:
        return None
    est = pb.R0.copy()
    covered, total = 0, 0
    for p, st in res.by_param():
        if p.kind == "radius":
            i = p.segment
            est[i] = st["estimate"]
            if st["ci95"]:
                total += 1
                covered += st["ci95"][0] <= tr[i] <= st["ci95"][1]
    true_p = truth.get("parameters", {})
    for p, st in res.by_param():
        if p.kind in ("radius", "drift") or not st["ci95"]:
            continue
        tv = truth.get("sensor", {}).get("offset_N", 0.0) if p.kind == "offset" else true_p.get(p.key)
        if tv is not None:
            total += 1
            covered += st["ci95"][0] <= tv <= st["ci95"][1]
    return {"calibrated_rms": float(np.sqrt(np.mean((est / tr - 1) ** 2))),
            "nominal_rms": float(np.sqrt(np.mean((pb.R0 / tr - 1) ** 2))),
            "calibrated_max": float(np.max(np.abs(est / tr - 1))), "nominal_max": float(np.max(np.abs(pb.R0 / tr - 1))),
            "covered": int(covered), "intervals": int(total)}


def _what_each_mode_identifies(pb: Problem, res: FitResult) -> list[str]:
    kc = res.diagnostics.get("viscosity_shear_confounding", {})
    lines = ["## What these data can identify", ""]
    if pb.mode == "paper":
        lines.append("- Paper mode: the shear force is k*eta*v*l along the catheter and the flow-driven part "
                     "k*dp*(R^2-a^2)/4 per segment; viscosity cancels in the flow-driven drag. Where shear dominates "
                     "the data see the product k*eta, not eta: fix the shear coefficient (params.json "
                     "`shear_coefficient`) to fit eta, or fix eta and fit k (`--fit shear` with `--fix viscosity`).")
    else:
        lines.append("- Physical mode: annular Poiseuille-Couette flow; the drag and the wall shear carry eta with "
                     "different radius dependences, so eta and k separate where both terms are above the noise.")
    if kc.get("one_minus_cos") is not None:
        lines.append(f"- Here: 1 - |cos| between the force's derivatives in log eta and log k = "
                     f"{kc['one_minus_cos']:.3g} ({kc['note']}).")
    if pb.contact["in_data"]:
        lines.append(f"- Wall contact in {pb.contact['model_contact_fraction']:.0%} of the samples (nominal model): "
                     "contact radii are fixed to micrometres by the contact force, the contact stiffness and friction "
                     "by its size and its change with the motion direction; the radii of segments without contact "
                     "and the viscosity only through the blood-flow force, which is compared with the noise.")
    return lines


def _protocol_lines(res: FitResult) -> list[str]:
    prop = res.diagnostics.get("proposals")
    if not prop:
        return []
    lines = ["", "## What more data would buy", "",
             "Expected standard error (relative) of each weak parameter under a proposed protocol, from the Fisher "
             "information of that protocol simulated at the fitted parameters (added to the data in hand):", "",
             "| parameter | now | " + " | ".join(p["name"] for p in prop["protocols"]) + " |",
             "|---|---|" + "---|" * len(prop["protocols"])]
    for name, now in prop["now"].items():
        cells = [f"{p['rel_se'][name]:.3g}" if p["rel_se"].get(name) is not None else "-" for p in prop["protocols"]]
        lines.append(f"| {name} | {now:.3g} | " + " | ".join(cells) + " |")
    return lines


def _input_entry(path, out: Path, sha256: str | None = None) -> dict:
    """A file the fit used: its path relative to the report folder (absolute where no relative path exists),
    its absolute path when the fit ran, and its sha256."""
    import os

    from vascsim.core.hashing import file_sha256

    ab = os.path.abspath(path)
    try:
        rel = Path(os.path.relpath(ab, os.path.abspath(out))).as_posix()
    except ValueError:  # another drive (Windows)
        rel = ab
    return {"path": rel, "absolute_path": ab, "sha256": sha256 or file_sha256(ab)}


def model_body_sha256(path) -> str | None:
    """sha256 of a model file's canonical JSON without its ``signature`` and ``content_sha256`` (what a
    signature covers: unchanged when the model is signed after the fit); None if it is not a JSON object."""
    import hashlib

    from vascsim.core.hashing import HASH_KEY, canonical_json
    from vascsim.core.jsonio import read_json

    try:
        doc = read_json(path)
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    return hashlib.sha256(canonical_json({k: v for k, v in doc.items() if k not in ("signature", HASH_KEY)})).hexdigest()


def inputs_block(pb: Problem, out_dir, model_path=None, vessel_path=None, params_path=None) -> dict:
    """report.json's ``inputs``: the model, vessel, params and session files of the fit (each path relative to
    the report folder, its absolute path and sha256; the model also ``body_sha256``, see model_body_sha256;
    sessions with their insertion count), so that
    ``vascsim view REPORT_DIR`` can show them and tell when one is missing or changed."""
    from vascsim.core.session import read_session

    out = Path(out_dir)
    doc = {"paths": "relative to this report folder; absolute_path: where the file was when the fit ran"}
    for key, p in (("model", model_path), ("vessel", vessel_path), ("params", params_path)):
        doc[key] = _input_entry(p, out) if p and Path(p).is_file() else None
    if doc["model"]:
        doc["model"]["body_sha256"] = model_body_sha256(model_path)
    doc["sessions"] = []
    for f in pb.data.files:
        e = _input_entry(f, out, pb.data.sha256.get(f))
        e["insertions"] = len(read_session(f, require_force=False).insertions())
        doc["sessions"].append(e)
    return doc


def _num(x, fmt: str) -> str:
    """A statistic for the text, 'n/a' where it does not exist (None or not finite)."""
    return format(x, fmt) if isinstance(x, (int, float)) and np.isfinite(x) else "n/a"


def write_report(pb: Problem, res: FitResult, model: CalibratedModel, out_dir, truth: dict | None = None, *,
                 model_path=None, vessel_path=None, params_path=None) -> Path:
    """report.md, report.json and the plots (calib/plots.py's write_plots where present). ``model_path``,
    ``vessel_path``, ``params_path``: the files of the fit, recorded in report.json's ``inputs`` block."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if "proposals" not in res.diagnostics:
        from vascsim.calib.protocol import protocol_gain

        res.diagnostics["proposals"] = protocol_gain(pb, res)
    from vascsim.calib.plots import write_plots

    plots = [Path(p).name for p in write_plots(pb, res, out, truth=truth)]
    r = res.residuals if res.residuals is not None else np.zeros(1)
    lag1 = lag1_autocorrelation(r)
    base = baseline_errors(pb, res, truth) if truth is not None else None
    summary = {"fit": model.fit, "residual_lag1_autocorrelation": lag1, "plots": plots, "trace": res.trace,
               "inputs": inputs_block(pb, out, model_path, vessel_path, params_path)}
    if truth is not None:
        summary["truth"] = truth
        summary["baseline"] = base
    write_json(out / "report.json", summary)
    dg = res.diagnostics
    lines = ["# vascsim calibration report", "",
             f"- backend {res.backend}, method {res.method}, {res.starts} starts, converged: {res.converged} "
             f"({res.message})" + (f"; {res.hint}" if res.hint else ""),
             f"- samples {pb.data.sample_count}, parameters {len(res.names)} ({len(res.names) - len(res.held)} kept, "
             f"{len(res.held)} held at the prior), loss {res.loss:.4e} N^2, residual sd {res.residual_std_N:.3e} N, "
             f"{res.seconds:.2f} s, {res.jacobians} Jacobians",
             f"- condition number of the scaled J^T J of the kept parameters: {res.condition_number:.3g}",
             f"- noise: {dg.get('noise_source', '?')}, {dg.get('noise_declared_N') or dg.get('noise_estimated_N'):.3g} N; "
             f"residual sd / noise {dg.get('residual_sd_over_noise', float('nan')):.3f}; runs test z "
             f"{_num(dg.get('runs', {}).get('z'), '.2f')}; lag-1 autocorrelation {_num(lag1, '.3f')}; depth structure "
             f"p = {dg.get('depth_structure', {}).get('p_value', float('nan')):.3g}"]
    rb = dg.get("robust", {})
    if rb.get("method") == "huber":
        line = (f"- robust fit: Huber M-estimate ({rb.get('why', '')}), weights min(1, c sigma / |r|) per sample and "
                f"min(1, c / |z|) per depth bin (bins beyond 5 standard errors left out), c = {rb['threshold_sd']:g}, "
                f"sigma = {rb['noise_N']:.3g} N, {rb['irls_rounds']} reweighting rounds; {rb['down_weighted']} of "
                f"{rb['samples']} samples down-weighted ({rb['below_half_weight']} below half weight; Gaussian noise "
                f"alone: about {rb['expected_down_weighted_gaussian']:.0f})")
        if "depth_range_m" in rb:
            line += (f", depth {rb['depth_range_m'][0] * 1e3:.1f}-{rb['depth_range_m'][1] * 1e3:.1f} mm, segments "
                     + ", ".join(f"{k} ({v:.0%})" for k, v in rb.get("segments", {}).items())
                     + f", {len(rb.get('insertions', {}))} insertions")
        lines.append(line + "; intervals from the sandwich covariance")
    elif rb.get("method") == "local":
        lines.append(f"- robust fit: local ({rb.get('why', '')}); {rb.get('left_out', 0)} of {rb['samples']} samples "
                     "left out, every other sample at weight 1; intervals from least squares on the samples kept")
    else:
        lines.append(f"- robust fit: {rb.get('method', 'off')}")
    sen = dg.get("sensor")
    if sen:
        lines.append(f"- force sensor: lag {sen['lag_s'] * 1e3:.3g} ms, sample averaging {sen['window_s'] * 1e3:.3g} ms, "
                     f"drift order {sen['drift_order']} (" + (", ".join(f"{k}: {v}" for k, v in sen['source'].items())
                                                               or "none declared, none found") + ")")
    cv = dg.get("covariance", {})
    if cv.get("method", "").startswith("Newey"):
        lines.append(f"- covariance: {cv['method']}: lag-1 autocorrelation {cv['lag1_autocorrelation']:.3f}, bandwidth "
                     f"{cv['bandwidth_samples']} samples, variances {cv['median_variance_ratio']:.2f}x least squares' "
                     "(median)")
    if dg.get("prior"):
        lines.append(f"- prior from {dg['prior']['source']}: " + ", ".join(
            f"{k} {v['estimate']:.4g} (95% {v['ci95'][0]:.4g} .. {v['ci95'][1]:.4g})"
            for k, v in dg["prior"]["parameters"].items()))
    if res.start_spread.get("start_losses_N2"):
        lines.append(f"- multi-start: best start losses {', '.join(f'{x:.4g}' for x in res.start_spread['start_losses_N2'])} N^2")
    if base:
        lines.append(f"- against the truth: radius RMS error calibrated {base['calibrated_rms']:.2%} vs uncalibrated "
                     f"(nominal) {base['nominal_rms']:.2%}; largest {base['calibrated_max']:.2%} vs "
                     f"{base['nominal_max']:.2%}; intervals cover the truth in {base['covered']} of {base['intervals']}")
    if dg.get("round_off_fit"):
        lines += ["", f"Note: {dg['note']}."]
    elif dg.get("misfit"):
        lines += ["", "## Misfit", ""] + [f"- {f}" for f in dg["flags"]] + [f"- likely cause: {c}" for c in dg["likely_causes"]]
    else:
        lines += ["", "No misfit flagged: the residuals match the noise (level, runs, depth structure, outliers)."]
    lines += ["", "| parameter | estimate | std error | 95% interval | method |", "|---|---|---|---|---|"]
    for k, st in res.estimates.items():
        ci = st["ci95"]
        se = "" if st["std_error"] is None else format(st["std_error"], ".3g")
        iv = "not identifiable: held at the prior" if ci is None else f"{ci[0]:.6g} .. {ci[1]:.6g}"
        lines.append(f"| {k} | {st['estimate']:.6g} | {se} | {iv} | {st.get('interval', '')} |")
    if res.not_identifiable:
        lines += ["", "## Not identifiable (held at the prior)", ""] + [f"- {k}: {v}" for k, v in res.not_identifiable.items()]
    lines += [""] + _what_each_mode_identifies(pb, res) + _protocol_lines(res)
    lines += [""] + [f"![{Path(p).stem}]({p})" for p in plots] + [""]
    (out / "report.md").write_text("\n".join(lines))
    return out


