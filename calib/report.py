"""Calibration outputs: the model file (vascsim.model) and a report (JSON, Markdown, PNG plots)."""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

import numpy as np

from vascsim import __version__
from vascsim.calib.fit import FitResult
from vascsim.calib.problem import Problem
from vascsim.core.forcemodel import forces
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    v0, v1 = pb.vessel, model.vessel
    idx = np.arange(1, v0.segment_count + 1)
    # 1. radius per segment with 95% intervals
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(idx, v0.segment_radius_m * 1e3, "o-", color="0.6", label="nominal (from the mesh)")
    est = v1.segment_radius_m * 1e3
    lo = np.array([(st or {}).get("ci95", [np.nan, np.nan])[0] if st and st.get("ci95") else np.nan
                   for st in (model.radius_stats or [None] * len(idx))]) * 1e3
    hi = np.array([(st or {}).get("ci95", [np.nan, np.nan])[1] if st and st.get("ci95") else np.nan
                   for st in (model.radius_stats or [None] * len(idx))]) * 1e3
    ax.errorbar(idx, est, yerr=[np.nan_to_num(est - lo), np.nan_to_num(hi - est)], fmt="s", color="C0", ms=4,
                capsize=2, label="calibrated, 95% interval")
    if truth is not None and "radius_m" in truth:
        ax.plot(idx, np.array(truth["radius_m"]) * 1e3, "x", color="C3", label="truth (synthetic)")
    ax.set(xlabel="segment", ylabel="radius (mm)", title="Vessel radius per segment")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "radius.png", dpi=120)
    plt.close(fig)
    # 2. resistance per segment (paper Fig. 7)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.bar(idx - 0.2, v0.poiseuille_resistance(pb.params.viscosity_Pa_s), width=0.4, color="0.6",
           label="nominal")
    ax.bar(idx + 0.2, v1.poiseuille_resistance(model.params.viscosity_Pa_s), width=0.4, color="C0",
           label="calibrated")
    ax.set(xlabel="segment", ylabel="resistance 8 eta L / (pi R^4) (Pa s / m^3)",
           title="Blood-flow resistance per segment")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "resistance.png", dpi=120)
    plt.close(fig)
    # 3. measured vs fitted force along the first insertion, with components (paper Fig. 8)
    d = pb.data
    m0 = d.mask[0]
    comp = forces(v1, model.params, d.depth_m[0, m0], d.velocity_m_s[0, m0], d.angle_rad[0, m0], mode=pb.mode,
                  radius_correction=None)
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t = d.time_s[0, m0]
    axs[0].plot(t, d.force_N[0, m0] * 1e3, ".", ms=1.5, color="0.5", label="measured")
    axs[0].plot(t, comp["force_N"] * 1e3, color="C0", lw=1, label="fitted total")
    axs[0].set(ylabel="axial force (mN)", title="Insertion 1: measured and fitted force (positive resists)")
    axs[0].legend(loc="upper right")
    for k, c in (("drag_N", "C1"), ("shear_N", "C2"), ("contact_N", "C3")):
        axs[1].plot(t, comp[k] * 1e3, color=c, lw=1, label=k.replace("_N", ""))
    axs[1].set(xlabel="time (s)", ylabel="component (mN)", title="Force components of the calibrated model")
    axs[1].legend(loc="best", framealpha=0.8)
    fig.tight_layout()
    fig.savefig(out / "force.png", dpi=120)
    plt.close(fig)
    # 4. residuals
    r = res.residuals if res.residuals is not None else np.zeros(1)
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.5))
    axs[0].plot(r * 1e3, ",", color="C0")
    axs[0].set(xlabel="sample", ylabel="residual (mN)", title="Residuals")
    axs[1].hist(r * 1e3, bins=60, color="C0")
    axs[1].set(xlabel="residual (mN)", ylabel="count", title="Residual histogram")
    fig.tight_layout()
    fig.savefig(out / "residuals.png", dpi=120)
    plt.close(fig)
    lag1 = float(np.corrcoef(r[:-1], r[1:])[0, 1]) if len(r) > 3 else float("nan")
    summary = {"fit": model.fit, "residual_lag1_autocorrelation": lag1,
               "plots": ["radius.png", "resistance.png", "force.png", "residuals.png"]}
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
    lines += ["", "![radius](radius.png)", "![resistance](resistance.png)", "![force](force.png)",
              "![residuals](residuals.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    return out
