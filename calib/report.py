"""Calibration outputs: the model file (vascsim.model) and a report (JSON, Markdown, PNG plots)."""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

import numpy as np

from vascsim import __version__
from vascsim.calib.fit import FitResult
from vascsim.calib.problem import Problem
from vascsim.core.jsonio import write_json
from vascsim.core.modelfile import CalibratedModel


def calibrated_model(pb: Problem, res: FitResult) -> CalibratedModel:
    row, corr = pb.rows_np(res.theta)
    params = pb.params.replace(**{k: float(v["estimate"]) for k, v in res.estimates.items() if "[" not in k})
    vessel = pb.vessel.with_radii(pb.R0 * (1 + corr))
    stats = [None] * pb.vessel.segment_count
    for k, st in res.estimates.items():
        if k.startswith("radius_m["):
            stats[int(k[9:-1])] = {kk: st[kk] for kk in ("estimate", "std_error", "ci95")}
    vis = res.estimates.get("viscosity_Pa_s")
    fit = {
        "backend": res.backend, "method": res.method, "loss_N2": res.loss, "residual_std_N": res.residual_std_N,
        "dof": res.dof, "iterations": res.iterations, "evaluations": res.evaluations, "jacobians": res.jacobians,
        "converged": res.converged, "message": res.message, "seconds": res.seconds, "starts": res.starts,
        "parameters": res.names,
        "estimates": res.estimates,
        "correlation": [[None if not math.isfinite(x) else float(x) for x in row_] for row_ in res.correlation],
        "condition_number": res.condition_number if math.isfinite(res.condition_number) else None,
        "jtj_eigenvalues_scaled": res.eigenvalues,
        "weakest_direction": res.weakest_direction,
        "not_identifiable": res.not_identifiable,
        "provenance": {"data_sha256": pb.data.sha256, "code_version": __version__,
                       "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                       "mode": pb.mode, "samples": pb.data.sample_count},
    }
    return CalibratedModel(vessel, params, pb.mode, fit=fit, radius_stats=stats,
                           viscosity_stats={kk: vis[kk] for kk in ("estimate", "std_error", "ci95")} if vis else None)


def write_report(pb: Problem, res: FitResult, model: CalibratedModel, out_dir, truth: dict | None = None) -> Path:
    from vascsim.calib.plots import write_plots

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = [p.name for p in write_plots(pb, res, out, truth)]
    r = res.residuals if res.residuals is not None else np.zeros(1)
    lag1 = float(np.corrcoef(r[:-1], r[1:])[0, 1]) if len(r) > 3 else float("nan")
    summary = {"fit": model.fit, "residual_lag1_autocorrelation": lag1,
               "plots": plots}
    if truth is not None:
        summary["truth"] = truth
    write_json(out / "report.json", summary)
    lines = ["# vascsim calibration report", "",
             f"- backend {res.backend}, method {res.method}, converged: {res.converged} ({res.message})",
             f"- samples {pb.data.sample_count}, parameters {len(res.names)}, loss {res.loss:.4e} N^2, "
             f"residual sd {res.residual_std_N:.3e} N, {res.seconds:.2f} s, {res.jacobians} Jacobians",
             f"- condition number of the scaled J^T J: {res.condition_number:.3g}",
             f"- lag-1 autocorrelation of the residuals: {lag1:.3f}" + (
                 " (autocorrelated residuals make the intervals too narrow)" if abs(lag1) > 0.3 else ""),
             "", "| parameter | estimate | std error | 95% interval |", "|---|---|---|---|"]
    for k, st in res.estimates.items():
        ci = st["ci95"]
        lines.append(f"| {k} | {st['estimate']:.6g} | {st['std_error'] if st['std_error'] is None else format(st['std_error'], '.3g')} | "
                     f"{'not identifiable' if ci is None else f'{ci[0]:.6g} .. {ci[1]:.6g}'} |")
    if res.not_identifiable:
        lines += ["", "## Not identifiable", ""] + [f"- {k}: {v}" for k, v in res.not_identifiable.items()]
    lines += [""] + [f"![{Path(p).stem}]({p})" for p in plots] + [""]
    (out / "report.md").write_text("\n".join(lines))
    return out
