"""Misfit detection after a fit: goodness of fit against the sensor noise, residual runs per insertion,
structure against depth, unmodelled contact, coherent radius shifts, and the viscosity / shear-coefficient
confounding. ``diagnose`` returns a JSON-ready dict whose ``likely_causes`` name what to change."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats

from vascsim.calib import params as P
from vascsim.core.forcemodel import COL

# residuals below this fraction of the RMS recorded force are arithmetic, not noise: no force sensor resolves a
# part per million of its signal. A fit there (data that are a model's own output, e.g. `serve --record`) takes
# this as its noise floor for every identifiability test and interval (calib/fit.py), so that round-off is
# never read as information (or its lack)
ROUND_OFF_REL = 1e-6


def s2_floor(problem) -> float:
    """The residual variance (N^2) of round-off: (ROUND_OFF_REL x the RMS recorded force)^2."""
    meas = getattr(problem, "measured", None)
    if meas is None or not np.size(meas):
        return 0.0
    return float((ROUND_OFF_REL * np.sqrt(np.mean(np.square(meas)))) ** 2)

# the mesh's radii are trusted to this relative accuracy as a group: a common shift of the fitted radii
# beyond it (and significant) says the model's force scale is off, not the mesh
MESH_SHIFT_TOL = 0.05
# whole blood's high-shear viscosity (haematocrit 20-60%), Pa s
BLOOD_VISCOSITY_RANGE = (2.0e-3, 6.0e-3)
Z_FLAG = 5.0          # a statistic this many standard deviations from its null expectation is flagged
P_FLAG = 1e-6
# --robust auto refits with Huber weights when the excess of samples > 3 sd above the model has z above this
# (and they outnumber those below by 2:1)
Z_ROBUST = 3.0
# ... or when at least 2, and at most this fraction, of the depth bins are beyond 5 standard errors (a local bump;
# structure everywhere is a model-scale misfit, which reweighting cannot fix)
BIN_MINORITY = 0.2


def noise_estimate(problem) -> float:
    """Sensor noise sd (N) from the data alone: MAD of second differences within each insertion / sqrt(6)
    (a smooth force cancels; white noise gives sd * sqrt(6))."""
    d = problem.data
    parts = []
    for b in range(d.mask.shape[0]):
        f = d.force_N[b, d.mask[b]]
        if f.size > 3:
            parts.append(np.diff(f, 2))
    if not parts:
        return math.nan
    x = np.concatenate(parts)
    return float(1.4826 * np.median(np.abs(x - np.median(x))) / math.sqrt(6.0))


def depth_bins(problem) -> np.ndarray:
    """(samples,) bin of each sample (mask order): quarter segment x motion direction, key (seg * 4 + q) * 2 + dir."""
    d = problem.data
    m = d.mask
    seg = problem.vessel.segment_index(np.where(m, d.depth_m, -1.0))[m]
    start = problem.vessel.segment_start_m[np.maximum(seg, 0)]
    q = np.clip(((d.depth_m[m] - start) / problem.vessel.segment_length_m[np.maximum(seg, 0)] * 4).astype(int), 0, 3)
    sgn = (d.velocity_m_s[m] >= 0).astype(int)
    return (np.maximum(seg, 0) * 4 + q) * 2 + sgn


# the local refit: a depth bin is "off" when its mean residual is beyond LOCAL_Z standard errors (of the residual
# sd outside the off bins); the structure is local when 2 or more, and at most BIN_MINORITY, of the bins are off
# and the other bins' chi^2 is what the noise gives (p above LOCAL_REST_P): least squares' residuals are within
# the noise model everywhere else, and there its estimates stand
LOCAL_Z = 5.0
LOCAL_REST_P = 1e-4
LOCAL_SHARE = 0.9     # ... or the off segments hold at least this share of the excess chi^2


def local_structure(problem, r, keep=None) -> dict | None:
    """Force the model does not produce, localised in depth: {"drop": (samples,) bool, "bins", "segments",
    "why"} or None when the residuals are within the noise model (white, any tail shape: only the bins' means are
    tested) or the structure is everywhere (a model-scale or sensor misfit, which leaving data out does not fix).
    A segment with an off bin is left out whole (a bump's shoulders below the threshold still bias its radius);
    ``keep``: samples still in the fit (the others are not tested again)."""
    r = np.asarray(r, dtype=np.float64)
    keep = np.ones(r.size, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    key = depth_bins(problem)
    seg_of = key // 8
    nbin = int(key.max()) + 1 if key.size else 0
    cnt = np.bincount(key[keep], minlength=nbin)
    use = cnt >= 10
    if use.sum() < 5:
        return None
    bin_seg = np.arange(nbin) // 8
    off_seg = np.zeros(int(bin_seg.max()) + 1 if nbin else 0, dtype=bool)
    rc = r - np.median(r[keep])
    off = np.zeros(nbin, dtype=bool)
    for _ in range(4):
        sel = keep & ~off[key]          # the scale from the samples outside the off bins
        s = float(np.sqrt(np.mean(rc[sel] ** 2))) if sel.any() else 0.0
        if not s > 0:
            return None
        zb = np.bincount(key[keep], weights=rc[keep], minlength=nbin) / (s * np.sqrt(np.maximum(cnt, 1)))
        new = use & (np.abs(zb) > LOCAL_Z)
        if np.array_equal(new, off):
            break
        off = new
        off_seg = np.zeros_like(off_seg)
        off_seg[bin_seg[off]] = True
    nb, nbad = int(use.sum()), int(off.sum())
    gone = use & off_seg[bin_seg]
    if nbad < 2 or nbad > BIN_MINORITY * nb or gone.sum() > 2 * BIN_MINORITY * nb:
        return None
    rest = use & ~gone
    chi = float(zb[rest] @ zb[rest])
    p_rest = float(stats.chi2.sf(chi, max(1, int(rest.sum()))))
    # local: the other bins are within the noise, or nearly all the excess chi^2 sits in the off segments
    ex_off = float(zb[gone] @ zb[gone]) - float(gone.sum())
    ex_rest = max(0.0, chi - float(rest.sum()))
    if p_rest < LOCAL_REST_P and not ex_off > LOCAL_SHARE / (1 - LOCAL_SHARE) * ex_rest:
        return None
    # leave out the contiguous run of off segments around the worst bin first (the others may be the fit bending
    # to it; the caller refits and tests again)
    worst = int(bin_seg[np.argmax(np.where(off, np.abs(zb), -np.inf))])
    lo = hi = worst
    while lo - 1 >= 0 and off_seg[lo - 1]:
        lo -= 1
    while hi + 1 < off_seg.size and off_seg[hi + 1]:
        hi += 1
    run = np.zeros_like(off_seg)
    run[lo:hi + 1] = True
    segs = [int(k) for k in np.flatnonzero(run)]
    return {"drop": run[seg_of] & keep, "off_segments": [int(k) for k in np.flatnonzero(off_seg)], "bins": [int(k) for k in np.flatnonzero(off)], "segments": segs,
            "rest_p_value": p_rest, "excess_chi2_share": ex_off / max(ex_off + ex_rest, 1e-300),
            "why": (f"{nbad} of {nb} depth bins (quarter segment x direction) have a mean residual beyond "
                    f"{LOCAL_Z:g} standard errors, in segments {', '.join(map(str, np.flatnonzero(off_seg)))}, holding "
                    f"{ex_off / max(ex_off + ex_rest, 1e-300):.0%} of the excess chi^2: force the model does not "
                    f"produce, localised in depth; segments {', '.join(map(str, segs))} are left out")}


def lag1_autocorrelation(r: np.ndarray) -> float | None:
    """Lag-1 autocorrelation of the residuals; None where it does not exist (fewer than 4, or constant)."""
    r = np.asarray(r)
    if r.size <= 3 or not (np.std(r[:-1]) > 0 and np.std(r[1:]) > 0):
        return None
    return float(np.corrcoef(r[:-1], r[1:])[0, 1])


def runs_test(r: np.ndarray, mask: np.ndarray) -> dict:
    """Wald-Wolfowitz runs of the residual signs, summed over insertions: z < 0 means too few runs
    (residuals that stay on one side: structure the model does not explain)."""
    R, E, V = 0.0, 0.0, 0.0
    k = 0
    for b in range(mask.shape[0]):
        nb = int(mask[b].sum())
        x = r[k:k + nb]
        k += nb
        s = x > 0
        n1, n2 = int(s.sum()), int((~s).sum())
        n = n1 + n2
        if n < 3 or n1 == 0 or n2 == 0:
            continue
        R += 1 + int(np.count_nonzero(s[1:] != s[:-1]))
        E += 1 + 2 * n1 * n2 / n
        V += 2 * n1 * n2 * (2 * n1 * n2 - n) / (n * n * (n - 1))
    z = (R - E) / math.sqrt(V) if V > 0 else None   # None: no insertion has residuals of both signs
    return {"runs": R, "expected": E, "z": z}


def diagnose(problem, res, J) -> dict:
    d = problem.data
    m = d.mask
    r = np.asarray(res.residuals)
    n = r.size
    declared = d.noise_N[np.isfinite(d.noise_N)] if getattr(d, "noise_N", None) is not None else np.zeros(0)
    sigma_decl = float(np.median(declared)) if declared.size else math.nan
    sigma_est = noise_estimate(problem)
    sigma = sigma_decl if math.isfinite(sigma_decl) else sigma_est
    out = {"noise_declared_N": sigma_decl if math.isfinite(sigma_decl) else None,
           "noise_estimated_N": sigma_est, "noise_source": "declared in the session metadata"
           if math.isfinite(sigma_decl) else "estimated from the data (second differences)",
           "residual_sd_N": float(res.residual_std_N)}
    causes: list[str] = []
    flags: list[str] = []
    # 1. goodness of fit against the noise
    if sigma > 0 and n > 0:
        chi2 = float(r @ r) / sigma ** 2
        dof = res.dof
        z = (chi2 - dof) / math.sqrt(2 * dof)
        out["chi2_per_dof"] = chi2 / dof
        out["chi2_z"] = z
        out["residual_sd_over_noise"] = float(res.residual_std_N / sigma)
        if z > Z_FLAG and res.residual_std_N > 1.05 * sigma:
            flags.append(f"residual sd {res.residual_std_N:.3g} N is {res.residual_std_N / sigma:.3g} times the "
                         f"noise ({out['noise_source']}, {sigma:.3g} N): the model does not explain the data")
    # 2. runs of residual signs per insertion, lag-1 autocorrelation
    rt = runs_test(r, m)
    out["runs"] = rt
    out["lag1_autocorrelation"] = lag1_autocorrelation(r)
    if rt["z"] is not None and rt["z"] < -Z_FLAG:
        flags.append(f"residuals keep their sign in long runs (runs test z = {rt['z']:.1f}): structure the model "
                     "does not explain; the intervals are too narrow")
    # 3. structure against depth: residual means in bins of depth (quarter segments) and motion direction
    key = depth_bins(problem)
    cnt = np.bincount(key)
    sm = np.bincount(key, weights=r)
    use = cnt >= 10
    s_ref = res.residual_std_N if res.residual_std_N > 0 else 1.0
    zb = sm[use] / (s_ref * np.sqrt(cnt[use]))
    nb = int(use.sum())
    chi_b = float(zb @ zb)
    p_b = float(stats.chi2.sf(chi_b, max(1, nb - len(res.names) // 2))) if nb else math.nan
    above = int(np.count_nonzero(zb < -Z_FLAG))   # r = model - measured: bins where the data lie far above the model
    below = int(np.count_nonzero(zb > Z_FLAG))
    out["depth_structure"] = {"bins": nb, "chi2": chi_b, "p_value": p_b, "worst_bin_z": float(np.max(np.abs(zb))) if nb else None,
                              "bins_above_model_5se": above, "bins_below_model_5se": below}
    if nb and p_b < P_FLAG:
        flags.append(f"residuals vary with depth and direction (chi2 {chi_b:.0f} over {nb} bins, p = {p_b:.1e})")
    # 4. unmodelled contact: force spikes above the model beyond the noise's tail
    if n > 0 and s_ref > 0:
        hi = int(np.count_nonzero(r < -3 * s_ref))   # r = model - measured: measured above the model
        lo = int(np.count_nonzero(r > 3 * s_ref))
        p3 = stats.norm.sf(3.0)
        ez, sz = n * p3, math.sqrt(n * p3 * (1 - p3))
        out["measured_above_model_3sd"] = hi
        out["measured_below_model_3sd"] = lo
        out["expected_beyond_3sd_each_side"] = ez
        # what --robust auto acts on, from the residuals less their median, in units of the noise level (declared,
        # or from second differences: a constant misfit such as an unfitted offset is not a spike, and the spikes
        # do not inflate the scale as they inflate the residual sd): samples above
        # the model beyond 3 sd (unmodelled contact; a lower bar than the flag's, since a false alarm costs only
        # a robust refit), a minority of depth bins beyond 5 standard errors (a local force bump), or spikes on
        # both sides (outliers)
        rc = r - np.median(r)
        s_c = sigma if math.isfinite(sigma) and sigma > 0 else s_ref
        hc, lc = int(np.count_nonzero(rc < -3 * s_c)), int(np.count_nonzero(rc > 3 * s_c))
        z_hi, z_both = (hc - ez) / sz, (hc + lc - 2 * ez) / (math.sqrt(2.0) * sz)
        zc = np.bincount(key, weights=rc)[use] / (s_c * np.sqrt(cnt[use]))
        nbad = int(np.count_nonzero(np.abs(zc) > Z_FLAG))
        out["spikes_z"] = {"above": z_hi, "both": z_both, "bins_beyond_5se": nbad}
        if z_hi > Z_ROBUST and hc > 2 * lc:
            out["spikes"] = (f"{hc} samples more than 3 sd above the model (noise alone: {ez:.0f}; z = {z_hi:.1f}): "
                             "force spikes the model does not produce")
        elif 2 <= nbad <= BIN_MINORITY * nb:
            out["spikes"] = (f"{nbad} of {nb} depth bins (quarter segment x direction) have a mean residual beyond 5 "
                             "standard errors: force the model does not produce, localised in depth")
        elif z_both > Z_FLAG:
            out["spikes"] = (f"{hc + lc} samples more than 3 sd from the model (noise alone: {2 * ez:.0f}; z = "
                             f"{z_both:.1f}): outliers")
            flags.append(out["spikes"])
        if (hi - ez) / sz > Z_FLAG and hi > 2 * lo:
            flags.append(f"{hi} samples lie more than 3 sd above the model (noise alone: {ez:.0f}): force spikes "
                         "the model does not produce")
            causes.append("contact: the recording holds wall contact the model's tip geometry does not produce "
                          "(force spikes above the fit); set tip_radius_m / tip_bend_rad / tip_bend_length_m to the "
                          "catheter's, or remove the contact samples")
    # 5. offset: if it was not fitted, a mean residual beyond the noise says so
    if P.find(problem.spec, "offset") is None:
        zm = float(np.mean(r) / (s_ref / math.sqrt(max(n, 1)))) if n else 0.0
        out["mean_residual_z"] = zm
        if abs(zm) > Z_FLAG:
            causes.append(f"offset: the residuals average {-np.mean(r):+.3g} N (z = {zm:.1f}); fit the sensor offset "
                          "(drop --fix offset)")
    # 6. coherent shift of the identifiable radii from the mesh
    rad = [(j, p) for j, p in enumerate(problem.spec) if p.kind == "radius" and p.name not in res.held
           and np.isfinite(res.std_error[j])]
    if len(rad) >= 3:
        idx = [j for j, _ in rad]
        segs = [p.segment for _, p in rad]
        R0 = problem.R0[segs]
        a = problem.a
        R = a + (R0 - a) * np.exp(res.theta[idx])
        g = (R - a) / R / len(idx)                         # d mean(log R/R0) / d theta_i
        shift = float(np.mean(np.log(R / R0)))
        Cd = res.covariance_data if getattr(res, "covariance_data", None) is not None else res.covariance
        C = Cd[np.ix_(idx, idx)]     # the data's own uncertainty: did the data move the radii together?
        se_shift = float(math.sqrt(max(g @ C @ g, 0.0)))
        out["radius_shift"] = {"mean_log_ratio": shift, "std_error": se_shift, "segments": len(idx),
                               "tolerance": MESH_SHIFT_TOL}
        if abs(shift) > MESH_SHIFT_TOL and abs(shift) > 3 * se_shift:
            flags.append(f"the {len(idx)} identifiable radii moved together by {math.expm1(shift):+.1%} from the mesh "
                         f"(standard error {se_shift:.2%}); a mesh is not that far off as a whole")
            causes.append("shear coefficient / flow scale: the blood-flow force scale of the model is off, and the radii "
                          "absorb it (in paper mode the force sees k*eta and k*dp*(R^2-a^2)): check shear_coefficient, "
                          "segment_pressure_drop_Pa / flow_m3_s (--fit flow), or the --mode (paper vs physical)")
    # 7. viscosity against blood's range, and the k*eta confounding
    if P.find(problem.spec, "viscosity") is not None and P.scalar("viscosity").name not in res.held:
        eta = float(res.estimates["viscosity_Pa_s"]["estimate"])
        lo, hi = BLOOD_VISCOSITY_RANGE
        if not lo <= eta <= hi:
            flags.append(f"viscosity {eta:.3g} Pa s is outside whole blood's range {lo:g}-{hi:g} Pa s")
            if not any(c.startswith("shear") for c in causes):
                causes.append("shear coefficient: the fitted viscosity stands in for k*eta; fix shear_coefficient "
                              "to the catheter's (params.json) or fit --fit shear with the viscosity fixed")
    kc = _k_eta(problem, res)
    dk = kc.pop("_dk", None)
    out["viscosity_shear_confounding"] = kc
    # 7b. score (Lagrange multiplier) tests of what the fit left out: z^2 ~ the chi^2 a free extra parameter
    # would gain, after the kept parameters re-adjust (projection off their Jacobian columns)
    score = _score_tests(problem, res, J, dk)
    out["score_tests_z"] = score
    for name, z in sorted(score.items(), key=lambda kv: -abs(kv[1])):
        if abs(z) > Z_FLAG:
            flags.append(f"adding the {name} would explain the residuals (score test z = {z:.1f})")
            causes.insert(0, SCORE_CAUSES[name])
            break
    # 7c. the other --mode: the residuals along (its force - this mode's force) at the fit, after the kept
    # parameters re-adjust; named when a coefficient near 1 explains most of the misfit
    mt = _mode_test(problem, res, J)
    out["other_mode_test"] = mt
    excess = (out.get("chi2_per_dof", 1.0) - 1.0) * res.dof
    if mt and abs(mt["z"]) > Z_FLAG and 0.3 < mt["coefficient"] < 3.0 and mt["z"] ** 2 > 0.5 * excess and flags:
        causes.insert(0, f"wrong --mode: the residuals are {mt['coefficient']:.2f} times the difference between the "
                         f"{mt['mode']}-mode and the {problem.mode}-mode force (score z = {mt['z']:.1f}; it explains "
                         f"{min(1.0, mt['z'] ** 2 / max(excess, 1e-300)):.0%} of the excess chi^2): fit with --mode "
                         f"{mt['mode']}")
    # 7d. the noise's shape: heavy tails (kurtosis) and quantisation (a lattice of values), which least squares
    # handles (its estimates stand; no refit), named so that the flags above are not misread
    ns = noise_shape(problem, r)
    out["noise_shape"] = ns
    if ns.get("beyond_2sd_z", 0) > Z_FLAG and ns["beyond_2sd_fraction"] > 1.5 * ns["beyond_2sd_gaussian"]:
        causes.append(f"heavy-tailed noise: {ns['beyond_2sd_fraction']:.1%} of the residuals lie beyond 2 robust sd "
                      f"(Gaussian: {ns['beyond_2sd_gaussian']:.1%}; z = {ns['beyond_2sd_z']:.1f}; excess kurtosis "
                      f"{ns.get('excess_kurtosis', math.nan):.3g}) throughout, not in a few places: the noise's shape, "
                      "not force the model lacks; least squares' estimates and intervals stand (the noise has a "
                      "finite variance)")
    if ns.get("quantum_N") and sigma > 0 and ns["quantum_N"] > 0.1 * sigma:
        causes.append(f"quantisation: force_N takes values on a lattice of {ns['quantum_N']:.3g} N "
                      f"({ns['quantum_N'] / sigma:.2f} noise sd): it adds q^2/12 to the noise variance; the estimates "
                      "stand")
    # 8. force scale: recorded against the nominal model's (a rendered force with a haptic gain?)
    nom = problem.nominal_force[m]
    meas = d.force_N[m]
    if nom.size > 10:
        sp = lambda x: float(np.percentile(x, 99) - np.percentile(x, 1))  # noqa: E731
        ratio = sp(meas) / max(sp(nom), 1e-300)
        out["recorded_over_nominal_spread"] = ratio
        ro = getattr(problem, "other_mode_scale_ratio", None)
        if ro is not None and 1 / 2 < ro < 2 and not 1 / 2 < ratio < 2 and flags:
            causes.insert(0, f"wrong --mode: the recorded force spans {ratio:.3g} times the nominal {problem.mode}-mode "
                             f"model's but {ro:.3g} times the {problem.other_mode}-mode model's: fit with --mode "
                             f"{problem.other_mode}")
        elif ratio > 10 or ratio < 0.1:
            causes.insert(0, f"force scale: the recorded force spans {ratio:.3g} times the nominal model's; is force_N "
                             "the physical force in N? (a recording of the rendered force, with a haptic gain, is not)")
            if not flags:
                flags.append(f"the recorded force spans {ratio:.3g} times the nominal model's")
    # a recording of the model's own output (`serve --record`, or `console --record` through float32 on the
    # wire: force_N is the model force) fits to round-off: structure at that level is arithmetic, not misfit. No
    # force sensor resolves a part per million of its signal's RMS.
    floor2 = s2_floor(problem)
    if floor2 > 0 and res.residual_std_N ** 2 < floor2:
        out["round_off_fit"] = True
        out["note"] = (f"the residuals are at round-off ({ROUND_OFF_REL * res.residual_std_N / math.sqrt(floor2):.1e} of the RMS force): the data "
                       "are a model's own output (e.g. `serve --record`), not a measurement; the estimates "
                       "reproduce that model, and the intervals say only what this protocol could resolve")
        flags, causes = [], []
    if flags and not causes:
        causes.append("unknown: the residuals show structure none of the checks attributes; try --mode "
                      + ("physical" if problem.mode == "paper" else "paper") + ", or fit flow/contact parameters")
    # force spikes above the model are the most specific sign: unmodelled contact first
    causes.sort(key=lambda c: 0 if c.startswith(("force scale", "contact:")) else 1)
    out["flags"] = flags
    out["likely_causes"] = causes
    out["misfit"] = bool(flags)
    return out


def noise_shape(problem, r) -> dict:
    """Excess kurtosis of the residuals (with its z under Gaussian noise) and the lattice step of the recorded
    force, if its values lie on one (quantisation)."""
    r = np.asarray(r, dtype=np.float64)
    out = {}
    if r.size > 30:
        rc = r - r.mean()
        v = float(np.mean(rc ** 2))
        if v > 0:
            k = float(np.mean(rc ** 4) / v ** 2 - 3.0)
            out["excess_kurtosis"] = k
            out["excess_kurtosis_z"] = k / math.sqrt(24.0 / r.size)
        # a broad tail (t-like noise) moves the fraction beyond 2 robust sd; a few outliers do not
        sr = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        if sr > 0:
            g = float(2 * stats.norm.sf(2.0))
            f2 = float(np.mean(np.abs(r - np.median(r)) > 2 * sr))
            out.update(beyond_2sd_fraction=f2, beyond_2sd_gaussian=g,
                       beyond_2sd_z=(f2 - g) / math.sqrt(g * (1 - g) / r.size))
    q = lattice_step(problem.measured)
    if q:
        out["quantum_N"] = q
    return out


def lattice_step(x) -> float | None:
    """The step q of a lattice the values x lie on (|x / q - round(x / q)| < 1e-3 for 99.5%), or None."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 50:
        return None
    u = np.unique(x)
    if u.size < 3 or u.size > 0.5 * x.size:
        return None
    dif = np.diff(u)
    q = float(np.min(dif[dif > 1e-12 * max(float(np.max(np.abs(u))), 1e-300)]))
    frac = x / q - np.round(x / q)
    return q if np.mean(np.abs(frac) < 1e-3) > 0.995 else None


def _mode_test(problem, res, J) -> dict | None:
    """Score of the residuals along the other mode's force minus this mode's at the fit (the kept parameters'
    columns projected out): z, the coefficient that explains them (1: the other mode exactly)."""
    from vascsim.kernels.simulator import Simulator

    other = "physical" if problem.mode == "paper" else "paper"
    r = np.asarray(res.residuals)
    kept = [j for j in range(len(res.names)) if res.names[j] not in res.held]
    s = res.residual_std_N
    if not kept or r.size == 0 or not s > 0:
        return None
    try:
        row, corr = problem.rows_np(res.theta)
        d = problem.data
        sim = Simulator(problem.vessel, problem.params, other, device=problem.device, dtype=np.float64)
        fo = sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad, params=row[None, :],
                         radius_correction=corr[None, :]).force_N
        ft = problem.sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad, params=row[None, :],
                                 radius_correction=corr[None, :]).force_N
    except Exception:       # the other mode cannot run these parameters: no test
        return None
    c = problem.sensor_filter(fo - ft)[d.mask] if hasattr(problem, "sensor_filter") else (fo - ft)[d.mask]
    Q, _ = np.linalg.qr(J[:r.size][:, kept])
    cp = c - Q @ (Q.T @ c)
    nc = float(cp @ cp)
    if not nc > 0:
        return None
    return {"mode": other, "z": float(cp @ r) / (s * math.sqrt(nc)), "coefficient": -float(cp @ r) / nc}


def robust_summary(problem, w, c, sigma, rounds) -> dict:
    """Which samples a Huber fit down-weighted (weight < 1) and where: count, fraction, depth range,
    segments and insertions (Dataset rows, with their file where one file holds one insertion)."""
    d = problem.data
    m = d.mask
    w = np.asarray(w, dtype=np.float64)
    down = w < 1.0
    depth = d.depth_m[m]
    row = np.broadcast_to(np.arange(m.shape[0])[:, None], m.shape)[m]
    seg = problem.vessel.segment_index(depth)
    out = {"method": "huber", "threshold_sd": float(c), "threshold_N": float(c * sigma), "noise_N": float(sigma),
           "irls_rounds": int(rounds), "samples": int(w.size), "down_weighted": int(down.sum()),
           "down_weighted_fraction": float(down.mean()) if w.size else 0.0,
           "below_half_weight": int((w < 0.5).sum()),
           "expected_down_weighted_gaussian": float(2 * stats.norm.sf(c) * w.size),
           "covariance": "sandwich A^-1 B A^-1 (A: the inliers' J^T J; B: their mean square times A plus "
                         "(c sigma)^2 times the clipped samples' J^T J)"}
    if down.any():
        strong = w < 0.5
        sel = strong if strong.sum() >= 10 else down
        out["depth_range_m"] = [float(np.percentile(depth[sel], 5)), float(np.percentile(depth[sel], 95))]
        segs, cnt = np.unique(seg[sel], return_counts=True)
        tot = np.bincount(seg[seg >= 0], minlength=problem.vessel.segment_count)
        out["segments"] = {int(k): round(float(c_ / max(tot[k], 1)), 3) for k, c_ in zip(segs, cnt) if k >= 0
                           and c_ >= 0.05 * max(tot[k], 1)}
        rows, rc = np.unique(row[sel], return_counts=True)
        names = d.files if len(d.files) == m.shape[0] else None
        out["insertions"] = {(names[k] if names else str(int(k))): int(c_) for k, c_ in zip(rows, rc)}
        out["selection"] = "weight < 0.5" if sel is strong else "weight < 1"
    return out


SCORE_CAUSES = {
    "sensor offset": "offset: the recording has a sensor offset the fit did not free (drop --fix offset)",
    "shear coefficient": "shear coefficient: the shear force scale is off (fix shear_coefficient in params.json to the "
                         "catheter's, or --fit shear with the viscosity fixed)",
    "flow scale": "flow scale: the pressure drop / flow rate is off (--fit flow), or the wrong --mode",
    "contact stiffness": "contact: the wall contact is stiffer or softer than params.json says (--fit contact)",
}


def _score_tests(problem, res, J, dk) -> dict:
    m = problem.data.mask
    r = np.asarray(res.residuals)
    kept = [j for j in range(len(res.names)) if res.names[j] not in res.held]
    if not kept or r.size == 0:
        return {}
    Jk = np.ascontiguousarray(J[:r.size][:, kept].T)
    G = np.linalg.pinv(Jk @ Jk.T)     # the projection onto the kept columns by normal equations (a QR costs 20x)
    s = res.residual_std_N
    cols = {}
    # only for what the user fixed: a held parameter was held because the data cannot determine it
    if P.find(problem.spec, "offset") is None:
        cols["sensor offset"] = np.ones(r.size)
    if dk is not None and P.find(problem.spec, "shear") is None:
        cols["shear coefficient"] = dk
    key = "segment_pressure_drop_Pa" if problem.mode == "paper" else "flow_m3_s"
    if not any(p.group == "flow" for p in problem.spec):
        row, corr = problem.rows_np(res.theta)
        rows = np.stack([row, row])
        rows[1, COL[key]] *= math.exp(1e-4)
        f0 = problem.forces_np(rows[:1], corr[None, :])[m]
        f1 = problem.forces_np(rows[1:], corr[None, :])[m]
        cols["flow scale"] = (f1 - f0) / 1e-4
    out = {}
    for name, c in cols.items():
        cp = c - Jk.T @ (G @ (Jk @ c))
        nc = float(np.linalg.norm(cp))
        if nc > 1e-12 * max(float(np.linalg.norm(c)), 1e-300) and s > 0:
            out[name] = float(cp @ r) / (s * nc)
    return out


def _k_eta(problem, res) -> dict:
    """How far the data tell viscosity from the shear coefficient: 1 - |cos| of the angle between the force's
    derivatives in log eta and log k at the fit (0: they act as one product k*eta)."""
    row, corr = problem.rows_np(res.theta)
    eps = 1e-4
    rows = np.stack([row, row, row])
    rows[1, COL["viscosity_Pa_s"]] *= math.exp(eps)
    rows[2, COL["shear_coefficient"]] *= math.exp(eps)
    m = problem.data.mask
    f = [problem.forces_np(rows[k:k + 1], corr[None, :])[m] for k in range(3)]
    dv, dk = (f[1] - f[0]) / eps, (f[2] - f[0]) / eps
    nv, nk = float(np.linalg.norm(dv)), float(np.linalg.norm(dk))
    if nv == 0 or nk == 0:
        return {"one_minus_cos": None, "note": "the force does not depend on one of them here", "_dk": dk if nk else None}
    omc = 1.0 - abs(float(dv @ dk)) / (nv * nk)
    note = ("viscosity and the shear coefficient act as one product k*eta in these data: fit one, fix the other"
            if omc < 1e-3 else "the data separate viscosity from the shear coefficient (drag and flow terms differ)")
    return {"one_minus_cos": omc, "note": note, "_dk": dk}
