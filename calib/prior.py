"""Gaussian priors from an earlier fit (two-stage calibration): the estimates and covariance of the parameters
an earlier model.json identified, for the properties of blood and catheter that carry from one set-up to the
next (viscosity, shear coefficient, contact stiffness, friction). Radii, flow and the sensor offset belong to
that vessel and those sessions and are not carried.

A prior enters the least-squares problem as extra residual rows sigma L (theta - mu), L^T L = C^-1 (theta
units; sigma the sensor noise level, so that its rows weigh like chi^2 against the data's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vascsim.calib import params as P
from vascsim.core.errors import InputError

# the parameter kinds carried (calib.params; all fitted as logarithms)
CARRIED_KINDS = ("viscosity", "shear", "contact_stiffness", "friction")
# theta name -> the SI key of model.json's fit.estimates
CARRIED = {P.scalar(k).name: P.scalar(k).key for k in CARRIED_KINDS}


@dataclass
class Prior:
    names: list[str]                 # theta names
    mean: np.ndarray                 # (q,) theta units
    cov: np.ndarray                  # (q, q) theta units
    source: str = ""
    mode: str | None = None
    skipped: dict = field(default_factory=dict)   # SI key -> why not carried

    def sd(self, name: str) -> float:
        k = self.names.index(name)
        return float(math.sqrt(self.cov[k, k]))

    def physical(self) -> dict:
        """SI key -> {mean, sd (physical units), ci95} of each carried parameter."""
        out = {}
        for k, nm in enumerate(self.names):
            mu, sd = float(self.mean[k]), float(math.sqrt(self.cov[k, k]))
            out[CARRIED[nm]] = {"estimate": math.exp(mu), "std_error": math.exp(mu) * sd,
                                "ci95": [math.exp(mu - 1.959963984540054 * sd), math.exp(mu + 1.959963984540054 * sd)],
                                "from": self.source}
        return out


def load_prior(source) -> Prior:
    """A Prior from a model.json path (or its parsed dict, or a CalibratedModel): the identifiable carried
    parameters with their standard errors and correlations."""
    from vascsim.core.modelfile import CalibratedModel

    name = str(source) if not isinstance(source, (dict, CalibratedModel)) else "<model>"
    if isinstance(source, CalibratedModel):
        model = source
    elif isinstance(source, dict):
        model = CalibratedModel.from_dict(source, file=name)
    else:
        model = CalibratedModel.load(source)
    fit = model.fit or {}
    est = fit.get("estimates") or {}
    params = list(fit.get("parameters") or [])
    corr = fit.get("correlation")
    if not est or not params:
        raise InputError("the model holds no fit (fit.estimates, fit.parameters): calibrate it first to use it as a "
                         "prior", file=name, field="fit")
    names, mean, se, idx, skipped = [], [], [], [], {}
    for th, key in CARRIED.items():
        st = est.get(key)
        if st is None:
            continue
        if not st.get("identifiable") or st.get("std_error") in (None, 0):
            skipped[key] = "not identified by that fit (held at its prior): nothing to carry"
            continue
        val, sd = float(st["estimate"]), float(st["std_error"])
        if not (val > 0 and math.isfinite(sd) and sd > 0):
            skipped[key] = f"estimate {val!r} / standard error {sd!r} unusable"
            continue
        names.append(th)
        mean.append(math.log(val))
        se.append(sd / val)
        idx.append(params.index(th) if th in params else -1)
    if not names:
        raise InputError("the model identified none of " + ", ".join(CARRIED.values()) + ": nothing to carry as a "
                         "prior (" + "; ".join(f"{k}: {v}" for k, v in skipped.items()) + ")", file=name,
                         field="fit.estimates")
    se = np.array(se)
    R = np.eye(len(names))
    if isinstance(corr, list) and all(i >= 0 for i in idx):
        for a, i in enumerate(idx):
            for b, j in enumerate(idx):
                try:
                    c = corr[i][j]
                except (IndexError, TypeError):
                    c = None
                if a != b and isinstance(c, (int, float)) and math.isfinite(c):
                    R[a, b] = c
    cov = R * np.outer(se, se)
    w, V = np.linalg.eigh((cov + cov.T) / 2)
    cov = (V * np.maximum(w, 1e-12 * w.max())) @ V.T     # positive definite
    return Prior(names, np.array(mean), cov, source=name, mode=getattr(model, "mode", None), skipped=skipped)
