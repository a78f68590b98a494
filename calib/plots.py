"""Report plots of a calibration (PNG, matplotlib with the Agg backend). Segments are numbered from 0.

``write_plots(problem, result, out_dir, truth=None) -> list[Path]`` writes:
  radius.png       radius per segment: nominal, calibrated with 95% intervals, truth where known
  resistance.png   Poiseuille resistance per segment with calibrated vs nominal radii at the same (fitted)
                   viscosity, truth where known, intervals from the radius intervals
  force.png  force against depth per insertion, measured points with the calibrated model on top
  residuals.png    residuals (fitted - measured) per insertion and against depth, and their histogram
  qq.png           normal Q-Q plot of the standardised residuals
  correlation.png  the parameters' correlation matrix as a heat map
  convergence.png  the fit's cost per residual evaluation (``result.trace``), when the fit recorded one
"""

from __future__ import annotations

import math
from pathlib import Path
from statistics import NormalDist

import numpy as np

from vascsim.core.forcemodel import forces

MAX_INSERTION_PANELS = 12


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def calibrated_radii(problem, result):
    """(estimate, ci95 low, ci95 high) radius per segment in m; nominal and NaN where not fitted."""
    n = problem.vessel.segment_count
    est = problem.vessel.segment_radius_m.astype(float).copy()
    lo, hi = np.full(n, np.nan), np.full(n, np.nan)
    for p, st in result.by_param():
        if p.kind == "radius":
            i = p.segment
            est[i] = st["estimate"]
            if st.get("ci95"):
                lo[i], hi[i] = st["ci95"]
    return est, lo, hi


def _calibrated_params(problem, result):
    fitted = {p.key: float(v["estimate"]) for p, v in result.by_param() if p.kind not in ("radius", "drift")}
    return problem.params.replace(**{k: v for k, v in fitted.items() if hasattr(problem.params, k)})


def _force_unit(values):
    """(scale, unit) that shows forces of this size readably: N, mN or uN."""
    m = float(np.nanmax(np.abs(values))) if np.size(values) else 1.0
    return (1.0, "N") if m >= 1 else (1e3, "mN") if m >= 1e-3 else (1e6, "uN")


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def write_plots(problem, result, out_dir, truth=None) -> list[Path]:
    """Write the report plots into ``out_dir``; returns their paths (see the module docstring)."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    v0 = problem.vessel
    n = v0.segment_count
    seg = np.arange(n)
    est, lo, hi = calibrated_radii(problem, result)
    true_r = np.asarray(truth["radius_m"], dtype=float) if truth and len(truth.get("radius_m", [])) == n else None
    params = _calibrated_params(problem, result)
    eta = params.viscosity_Pa_s
    paths = []

    # radius per segment
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(seg, v0.segment_radius_m * 1e3, "o-", color="0.6", ms=4, label="nominal (from the mesh)")
    ok = np.isfinite(lo)
    ax.errorbar(seg[ok], est[ok] * 1e3, yerr=[(est - lo)[ok] * 1e3, (hi - est)[ok] * 1e3], fmt="s", color="C0",
                ms=4, capsize=2, label="calibrated, 95% interval")
    if (~ok).any():
        ax.plot(seg[~ok], est[~ok] * 1e3, "s", mfc="none", color="C0", ms=4, label="not fitted (nominal)")
    if true_r is not None:
        ax.plot(seg, true_r * 1e3, "x", color="C3", label="truth (synthetic)")
    ax.set(xlabel="segment (0-based)", ylabel="radius (mm)", title="Vessel radius per segment")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "radius.png"))

    # resistance per segment, every curve at the fitted viscosity
    def res_of(r):
        return 8.0 * eta * v0.segment_length_m / (math.pi * np.asarray(r) ** 4)

    fig, ax = plt.subplots(figsize=(8, 4))
    w = 0.4 if true_r is None else 0.28
    ax.bar(seg - w, res_of(v0.segment_radius_m), width=w, color="0.65", label="nominal radii")
    r_est = res_of(est)
    err = np.where(ok, [r_est - res_of(hi), res_of(lo) - r_est], 0.0)
    ax.bar(seg, r_est, width=w, color="C0", yerr=np.nan_to_num(err), capsize=1.5, label="calibrated radii, 95% interval")
    if true_r is not None:
        ax.bar(seg + w, res_of(true_r), width=w, color="C3", label="true radii")
    ax.set(xlabel="segment (0-based)", ylabel="8 eta L / (pi R^4) (Pa s / m^3)",
           title=f"Blood-flow resistance per segment, all at the "
                 f"{'fitted' if (result.estimates.get('viscosity_Pa_s') or {}).get('ci95') else 'prior (held)'} "
                 f"viscosity {eta:.4g} Pa s")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "resistance.png"))

    # force against depth per insertion, model on top
    d = problem.data
    B = d.mask.shape[0]
    shown = min(B, MAX_INSERTION_PANELS)
    cols = min(3, shown)
    rows_ = math.ceil(shown / cols)
    vcal = v0.with_radii(est)
    fs, fu = _force_unit(d.force_N[d.mask])
    fig, axs = plt.subplots(rows_, cols, figsize=(4 * cols, 2.8 * rows_), squeeze=False, sharey=True)
    for b in range(shown):
        ax = axs[b // cols][b % cols]
        m = d.mask[b]
        dep = d.depth_m[b, m]
        comp = forces(vcal, params, dep, d.velocity_m_s[b, m], d.angle_rad[b, m], mode=problem.mode)
        ax.plot(dep * 1e3, d.force_N[b, m] * fs, ".", ms=1.5, color="0.55", label="measured")
        ax.plot(dep * 1e3, comp["force_N"] * fs, color="C0", lw=0.8, label="calibrated model")
        ax.set(title=f"insertion {b}", xlabel="depth (mm)")
        if b % cols == 0:
            ax.set_ylabel(f"axial force ({fu})")
    for k in range(shown, rows_ * cols):
        axs[k // cols][k % cols].axis("off")
    axs[0][0].legend(fontsize=7, loc="best")
    if B > shown:
        fig.suptitle(f"first {shown} of {B} insertions", fontsize=9)
    paths.append(_save(fig, out / "force.png"))

    # residuals per insertion and against depth
    r = np.asarray(result.residuals if result.residuals is not None else np.zeros(0), dtype=float)
    ins = np.concatenate([np.full(int(d.mask[b].sum()), b) for b in range(B)]) if B else np.zeros(0, int)
    dep_all = d.depth_m[d.mask]
    m_ = min(len(r), len(ins))
    r, ins, dep_all = r[:m_], ins[:m_], dep_all[:m_]
    rs, ru = _force_unit(r)
    fig, axs = plt.subplots(1, 3, figsize=(13, 3.6))
    if m_:
        axs[0].boxplot([r[ins == b] * rs for b in range(B)], positions=np.arange(B), widths=0.6, showfliers=False)
        axs[1].plot(dep_all * 1e3, r * rs, ".", ms=1.2, color="C0", alpha=0.5)
        axs[2].hist(r * rs, bins=60, color="C0")
    axs[0].set(xlabel="insertion (0-based)", ylabel=f"residual, fitted - measured ({ru})",
               title="Residuals per insertion")
    axs[1].axhline(0, color="0.3", lw=0.6)
    axs[1].set(xlabel="depth (mm)", ylabel=f"residual ({ru})", title="Residuals against depth")
    axs[2].set(xlabel=f"residual ({ru})", ylabel="count", title="Residual histogram")
    paths.append(_save(fig, out / "residuals.png"))

    # Q-Q plot
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    if m_ > 2:
        z = np.sort((r - r.mean()) / (r.std(ddof=1) or 1.0))
        nd = NormalDist()
        q = np.array([nd.inv_cdf((k + 0.5) / m_) for k in range(m_)])
        ax.plot(q, z, ".", ms=2, color="C0")
        lim = max(abs(q).max(), abs(z).max())
        ax.plot([-lim, lim], [-lim, lim], color="0.3", lw=0.8)
    ax.set(xlabel="normal quantile", ylabel="standardised residual", title="Q-Q plot of the residuals")
    paths.append(_save(fig, out / "qq.png"))

    # correlation heat map
    c = np.asarray(result.correlation, dtype=float)
    names = list(result.names)
    fig, ax = plt.subplots(figsize=(max(4.5, 0.25 * len(names) + 2), max(4, 0.25 * len(names) + 1.5)))
    if c.ndim == 2 and c.size:
        im = ax.imshow(np.ma.masked_invalid(c), cmap="RdBu_r", vmin=-1, vmax=1)
        fig.colorbar(im, ax=ax, shrink=0.8, label="correlation")
        ticks = np.arange(len(names))
        ax.set_xticks(ticks, names, rotation=90, fontsize=6)
        ax.set_yticks(ticks, names, fontsize=6)
    ax.set_title("Correlation of the fitted parameters (grey: not identifiable)")
    paths.append(_save(fig, out / "correlation.png"))

    # convergence
    trace = getattr(result, "trace", None)
    if trace:
        ev = np.array([t["evaluation"] for t in trace], dtype=float)
        cost = np.array([t["cost"] for t in trace], dtype=float)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.semilogy(ev, np.where(cost > 0, cost, np.nan), ".-", ms=3, color="C0")
        ax.set(xlabel="residual evaluation", ylabel="cost", title="Convergence of the fit")
        paths.append(_save(fig, out / "convergence.png"))
    return paths
