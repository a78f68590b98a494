"""The least-squares problem: parameterisation, residuals, and the Warp force function with its VJP.

Fitted vector theta (``Problem.spec``: a calib.params.Param per entry; their names in ``Problem.names``):
  log_viscosity          viscosity_Pa_s = exp(theta)                  (always positive)
  radius[i]              R_i = a + (R0_i - a) exp(theta_i)            (always wider than the catheter a)
  log_pressure_drop / log_flow, log_contact_stiffness, log_friction_coefficient, log_shear_coefficient,
  force_offset_N (optional)

``fit=("auto",)`` (the default) fits viscosity, radii and the sensor offset, plus the contact stiffness and
friction when the data hold contact (see ``Problem.contact``); ``fix`` removes groups from that list.

The force sensor (calib/sensor.py) sits between the model force and the data: ``sensor`` (a Sensor or a dict
with ``lag_s``, ``window_s``, ``drift_order``; default: what the sessions' metadata declare, else none) filters
the model force and its Jacobian columns per insertion (``sensor_filter``), and a drift of order p adds the
nuisance parameters ``drift[s,k]`` (N, per session s and Legendre order k = 1..p, added after the filter,
outside the kernels). ``prior`` (a model.json path, dict or calib.prior.Prior) adds Gaussian prior rows for the
blood and catheter properties an earlier fit identified (calib/prior.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vascsim.calib.data import Dataset
from vascsim.calib import params as P
from vascsim.calib import sensor as _sensor
from vascsim.core.errors import InputError
from vascsim.core.forcemodel import COL, PARAM_COLUMNS, pack_params
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels.simulator import Simulator

FITTABLE = ("viscosity", "radius", "flow", "contact", "offset", "shear", "friction", "stiffness")


def parse_groups(x) -> tuple[str, ...]:
    """Parameter groups from a comma list ("auto,shear") or a sequence; None or "" -> ()."""
    if x is None or isinstance(x, str):
        return tuple(y.strip() for y in (x or "").split(",") if y.strip())
    return tuple(x)
# groups of --fit -> parameter kinds (calib.params; radius expands per segment)
GROUPS = {"viscosity": ("viscosity",), "flow": None, "contact": ("contact_stiffness", "friction"),
          "stiffness": ("contact_stiffness",), "friction": ("friction",), "shear": ("shear",), "offset": ("offset",)}
# the recorded force is "far above the blood-flow scale" when its spread exceeds this many times the largest
# blood-flow force the nominal model predicts
CONTACT_SCALE_FACTOR = 20.0
MIN_SAMPLES_PER_SEGMENT = 5


@dataclass
class Problem:
    vessel: VesselModel
    params: Params
    data: Dataset
    mode: str = "paper"
    fit: tuple[str, ...] = ("auto",)
    smoothness: float = 0.0
    device: str = "cpu"
    fix: tuple[str, ...] = ()
    sensor: object = None
    prior: object = None
    spec: tuple = field(init=False)          # of calib.params.Param: what each entry of theta is
    not_identifiable: dict[str, str] = field(init=False)

    def __post_init__(self):
        if isinstance(self.fit, str):
            self.fit = tuple(x.strip() for x in self.fit.split(",") if x.strip())
        for f in tuple(self.fit) + tuple(self.fix):
            if f not in FITTABLE + ("auto",):
                raise InputError(f"cannot fit {f!r}; choose from auto, {', '.join(FITTABLE)}",
                                 field="--fix" if f in self.fix else "--fit")
        self.notes: list[str] = []
        self._setup_prior()
        self.sim = Simulator(self.vessel, self.params, self.mode, device=self.device, dtype=np.float64)
        self.contact = self._detect_contact()
        fit = []
        for f in self.fit:
            if f == "auto":
                fit += ["viscosity", "radius", "offset"] + (["contact"] if self.contact["in_data"] else [])
            else:
                fit.append(f)
        self.fit = tuple(f for f in dict.fromkeys(fit) if f not in self.fix
                         and not (f == "contact" and "stiffness" in self.fix and "friction" in self.fix))
        if "contact" in self.fix:
            self.fit = tuple(f for f in self.fit if f not in ("stiffness", "friction"))
        self.base_row = pack_params(self.params)
        self.R0 = self.vessel.segment_radius_m.copy()
        self.a = self.params.catheter_radius_m
        if np.any(self.R0 <= self.a):
            i = int(np.flatnonzero(self.R0 <= self.a)[0])
            raise InputError(f"segment {i}: radius {self.R0[i]:.4g} m is not wider than the catheter "
                             f"({self.a:.4g} m)", field="catheter_radius_m")
        d = self.data
        seg = self.vessel.segment_index(np.where(d.mask, d.depth_m, -1.0))
        counts = np.bincount(seg[seg >= 0], minlength=self.vessel.segment_count)
        self.segment_samples = counts
        self.B, self.T = d.depth_m.shape
        self._geometry = None
        self.measured = d.force_N[d.mask]
        self.weight = d.mask.astype(np.float64)
        self._setup_sensor()
        self._build_names()

    def _build_names(self):
        """The fitted parameters ``spec`` (calib.params.Param, theta's order), built here only; ``names``,
        ``radius_index``, ``drift_names`` and ``sensor_names`` follow from it."""
        counts = self.segment_samples
        self._lay = None
        spec, self.not_identifiable = [], {}
        if "viscosity" in self.fit:
            spec.append(P.scalar("viscosity"))
        if "radius" in self.fit:
            for i, c in enumerate(counts):
                if c >= MIN_SAMPLES_PER_SEGMENT:
                    spec.append(P.radius(i))
                else:
                    self.not_identifiable[P.radius(i).name] = (f"the tip spent {c} samples in segment {i} "
                                                              f"(needs {MIN_SAMPLES_PER_SEGMENT}): kept at nominal")
        for g in ("flow", "contact", "stiffness", "friction", "shear", "offset"):
            if g not in self.fit:
                continue
            kinds = (("pressure_drop" if self.mode == "paper" else "flow"),) if g == "flow" else GROUPS[g]
            for kind in kinds:
                if g == "contact" and kind == "contact_stiffness" and "stiffness" in self.fix:
                    continue
                if g == "contact" and kind == "friction" and "friction" in self.fix:
                    continue
                if P.scalar(kind) not in spec:
                    spec.append(P.scalar(kind))
        if not spec:
            raise InputError("nothing left to fit (check --fit and --fix)", field="--fit")
        if self.sensor.drift_order > 0:
            for si in range(self.sessions.size):
                for k in range(1, self.sensor.drift_order + 1):
                    spec.append(P.drift(si, k))
        spec += [P.sensor(k) for k in self.sensor.fitted]
        self.spec = tuple(spec)
        self._derive_names()
        self._drift_basis = _sensor.drift_basis(self.data.time_s, self.data.mask, self.session_of,
                                                self.sensor.drift_order)

    def _derive_names(self):
        self.radius_index = [p.segment for p in self.spec if p.kind == "radius"]
        self.drift_names = [p.name for p in self.spec if p.kind == "drift"]
        self.sensor_names = [p.name for p in self.spec if p.sensor_key]

    @property
    def names(self) -> list[str]:
        """theta's names ("log_viscosity", "radius[3]", ...: the on-disk strings), from ``spec``."""
        cache = self.__dict__.get("_names")
        if cache is None or cache[0] is not self.spec:
            cache = self._names = (self.spec, [p.name for p in self.spec])
        return cache[1]

    # ---- the force sensor -----------------------------------------------------------------------------
    def _setup_sensor(self):
        d = self.data
        self.session_of = (np.asarray(d.session) if getattr(d, "session", None) is not None
                           else np.zeros(self.B, dtype=int))
        self.sessions = np.unique(self.session_of)
        self.sample_dt = _sensor.sample_interval(d.time_s, d.mask)
        given = self.sensor
        if isinstance(given, _sensor.Sensor):
            self.sensor = _sensor.Sensor(given.lag_s, given.window_s, given.drift_order, dict(given.source),
                                         list(given.fitted))
            return
        given = dict(given or {})
        for k in given:
            if k not in ("lag_s", "window_s", "drift_order"):
                raise InputError(f"unknown sensor setting {k!r}; choose lag_s, window_s, drift_order", field="sensor")
        sen = _sensor.Sensor()
        for key, flag in (("lag_s", "--sensor-lag-s"), ("window_s", "--sensor-window-s")):
            v = given.get(key)
            decl = getattr(d, key, None)
            decl = decl[np.isfinite(decl)] if decl is not None else np.zeros(0)
            if v is not None:
                if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v < 10):
                    raise InputError(f"must be a time in s (0 <= x < 10), not {v!r}", field=flag)
                setattr(sen, key, float(v))
                sen.source[key] = f"given ({flag})"
            elif decl.size:
                setattr(sen, key, float(np.median(decl)))
                sen.source[key] = "declared in the session metadata"
        order = given.get("drift_order")
        if order is not None:
            if not (isinstance(order, int) and 0 <= order <= _sensor.MAX_DRIFT_ORDER):
                raise InputError(f"must be an integer 0..{_sensor.MAX_DRIFT_ORDER}, not {order!r}",
                                 field="--drift-order")
            sen.drift_order = int(order)
            sen.source["drift_order"] = "given (--drift-order)"
        self.sensor = sen

    def set_sensor(self, *, lag_s=None, window_s=None, drift_order=None, fit=None, source: str = "estimated"):
        """Change the sensor (the fit's estimates of lag, averaging, drift order; ``fit``: which of "lag_s",
        "window_s" to fit from now on, starting at the given values); rebuilds the parameter list."""
        for key, v in (("lag_s", lag_s), ("window_s", window_s), ("drift_order", drift_order)):
            if v is not None:
                setattr(self.sensor, key, v)
                self.sensor.source[key] = source
        self._fine_cache = None
        if fit is not None:
            self.sensor.fitted = [k for k in ("lag_s", "window_s") if k in fit]
            for k in self.sensor.fitted:
                setattr(self.sensor, k, max(getattr(self.sensor, k), 1e-4))
        self._build_names()

    @property
    def sensor_is_identity(self) -> bool:
        """No lag, no averaging, no drift terms: the model force is what the sensor records."""
        return self.sensor.is_identity

    def sensor_filter(self, force: np.ndarray) -> np.ndarray:
        """The sensor's lag and averaging applied per insertion to model force samples: (B, T), (B*T,) or
        (B*T, k) in row order, or (samples,) / (samples, k) in mask order. Linear and causal."""
        f = np.asarray(force, dtype=np.float64)
        if not self.sensor.filters:
            return f
        m = self.data.mask
        S = self.B * self.T
        if f.shape[:2] == (self.B, self.T):
            return self._filter_rows(f, self.sample_dt)
        if f.shape[0] == S:
            return self._filter_rows(f.reshape((self.B, self.T) + f.shape[1:]), self.sample_dt).reshape(f.shape)
        if f.shape[0] == int(m.sum()):
            full = np.zeros((self.B, self.T) + f.shape[1:])
            full[m] = f
            return self._filter_rows(full, self.sample_dt)[m]
        raise ValueError(f"sensor_filter: {f.shape[0]} rows is neither the sample count nor B*T")

    def _filter_rows(self, F: np.ndarray, dts: np.ndarray, adjoint: bool = False, lags=None, wins=None,
                     every: int = 1) -> np.ndarray:
        """Filter (R, T) or (R, T, k) along T, row r at sample interval dts[r] (and lag / window lags[r] /
        wins[r]; default the sensor's); ``every`` > 1: only every ``every``-th output, from every - 1 (not with
        ``adjoint``). Rows with the same interval, lag and window are filtered together, in one call along the
        time axis of all of them (the same per-row arithmetic)."""
        if lags is None and wins is None and not self.sensor.filters:
            return F if every == 1 else F[:, every - 1::every]
        R = F.shape[0]
        lag_r = np.full(R, self.sensor.lag_s) if lags is None else np.asarray(lags, dtype=np.float64)
        win_r = np.full(R, self.sensor.window_s) if wins is None else np.asarray(wins, dtype=np.float64)
        if adjoint:
            out = np.empty_like(F, dtype=np.float64)
            for r in range(R):
                out[r] = _sensor.filter_adjoint(F[r], dts[r], lag_r[r], win_r[r]) if dts[r] > 0 else F[r]
            return out
        out = np.empty((R, len(range(every - 1, F.shape[1], every))) + F.shape[2:])
        groups: dict = {}
        for r in range(R):
            groups.setdefault((float(dts[r]), float(lag_r[r]), float(win_r[r])), []).append(r)
        for (dt, lag, win), idx in groups.items():
            sel = slice(idx[0], idx[-1] + 1) if idx[-1] - idx[0] == len(idx) - 1 else np.asarray(idx)
            out[sel] = _sensor.apply_filter(F[sel], dt, lag, win, axis=1, every=every)
        return out

    def _sensor_values(self, sens) -> tuple[float, float]:
        """(lag_s, window_s) from a tail of fitted sensor values (None: the sensor's own)."""
        lag, win = self.sensor.lag_s, self.sensor.window_s
        if sens is not None:
            for k, v in zip(self.sensor.fitted, np.asarray(sens).ravel()):
                if k == "lag_s":
                    lag = float(v)
                else:
                    win = float(v)
        return lag, win

    def _filter_rows_with(self, F: np.ndarray, lag_s: float, window_s: float) -> np.ndarray:
        """What the sensor records (B, T) of the fine model force F (B, T SUBSTEPS) with a trial lag / window
        (the sensor's own unchanged)."""
        return self._record(F, np.full(self.B, lag_s), np.full(self.B, window_s), U=self.SUBSTEPS)

    def _split_drift(self, corr: np.ndarray):
        """(corr (P, N), drift coefficients (P, D) or None, fitted sensor values (P, E) or None) from a
        correction block that may carry the drift and sensor tail."""
        N, D, E = self.vessel.segment_count, len(self.drift_names), len(self.sensor_names)
        if corr.shape[-1] > N:
            return (corr[..., :N], corr[..., N:N + D] if D else None, corr[..., N + D:N + D + E] if E else None)
        return corr, None, None

    def _drift_blocks(self):
        """[(sample indices in the mask's order, drift columns, basis (samples, order))] per session: a session's
        drift terms reach its own samples only (the basis is block sparse)."""
        cache = getattr(self, "_drift_blocks_cache", None)
        if cache is None or cache[0] is not self._drift_basis:
            m = self.data.mask
            Cm = self._drift_basis[m]
            ins = np.broadcast_to(np.arange(self.B)[:, None], m.shape)[m]
            p = Cm.shape[-1] // max(len(self.sessions), 1)
            blocks = []
            for si, sv in enumerate(self.sessions):
                idx = np.flatnonzero(self.session_of[ins] == sv)
                cols = slice(si * p, (si + 1) * p)
                if idx.size and p:
                    blocks.append((idx, cols, np.ascontiguousarray(Cm[idx, cols])))
            self._drift_blocks_cache = cache = (self._drift_basis, blocks)
        return cache[1]

    def _drift_samples(self, c) -> np.ndarray:
        """(samples,) the drift of coefficients c (D,) at the samples, in the mask's order."""
        out = np.zeros(self.data.sample_count)
        c = np.asarray(c, dtype=np.float64)
        for idx, cols, Cs in self._drift_blocks():
            out[idx] = Cs @ c[cols]
        return out

    def _add_drift(self, f: np.ndarray, c) -> np.ndarray:
        """f (B, T) plus the drift of coefficients c (D,) (after the filter: an offset in the sensor's output)."""
        if c is None or self._drift_basis.shape[-1] == 0:
            return f
        out = np.array(f, dtype=np.float64)
        out[self.data.mask] += self._drift_samples(c)
        return out

    # ---- priors from an earlier fit -------------------------------------------------------------------
    def _setup_prior(self):
        from vascsim.calib.prior import CARRIED, Prior, load_prior

        self.prior_info = None
        if self.prior is None:
            return
        pr = self.prior if isinstance(self.prior, Prior) else load_prior(self.prior)
        self.prior_info = pr
        self.params = self.params.replace(**{CARRIED[nm]: float(math.exp(mu)) for nm, mu in zip(pr.names, pr.mean)})
        if pr.mode and pr.mode != self.mode:
            self.notes.append(f"the prior ({pr.source}) was fitted in {pr.mode} mode, this fit is in {self.mode} mode: "
                              "the parameters mean the same physics only if both modes model it alike")
        for k, why in pr.skipped.items():
            self.notes.append(f"prior: {k} not carried: {why}")

    def _prior_rows_layout(self):
        """(mu (n,), L (q, n)) of the prior rows on the fitted names, L^T L = C^-1 on those carried and fitted."""
        pr = self.prior_info
        if pr is None:
            return None
        idx = [(a, self.names.index(nm)) for a, nm in enumerate(pr.names) if nm in self.names]
        if not idx:
            return None
        a_, j_ = zip(*idx)
        C = pr.cov[np.ix_(a_, a_)]
        L = np.linalg.cholesky(np.linalg.inv(C)).T        # L^T L = C^-1
        Lf = np.zeros((len(a_), len(self.names)))
        Lf[:, list(j_)] = L
        mu = np.zeros(len(self.names))
        mu[list(j_)] = pr.mean[list(a_)]
        return mu, Lf

    def prior_sigma(self) -> float:
        """The noise level (N) that scales the prior rows: the declared noise, else the data's estimate."""
        if getattr(self, "_prior_sigma", None) is None:
            from vascsim.calib.diagnostics import noise_estimate

            d = self.data
            decl = d.noise_N[np.isfinite(d.noise_N)] if getattr(d, "noise_N", None) is not None else np.zeros(0)
            s = float(np.median(decl)) if decl.size else float(noise_estimate(self))
            self._prior_sigma = s if math.isfinite(s) and s > 0 else 1.0
        return self._prior_sigma

    def prior_rows(self, theta) -> np.ndarray:
        lay = self._prior_rows_layout()
        if lay is None:
            return np.zeros(0)
        mu, L = lay
        return self.prior_sigma() * (L @ (np.asarray(theta, dtype=np.float64) - mu))

    def prior_jac(self) -> np.ndarray:
        lay = self._prior_rows_layout()
        if lay is None:
            return np.zeros((0, len(self.names)))
        return self.prior_sigma() * lay[1]

    def _detect_contact(self) -> dict:
        """Does the recording hold tip-wall contact? From a flags/contact column (bit 1 = touching), from the
        nominal model (its tip touches the wall where the data go), or from a recorded force far above the
        blood-flow forces the nominal model predicts."""
        d = self.data
        m = d.mask
        f = self.sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad)
        model_contact = float(np.mean(((f.flags[m] & 2) > 0))) if m.any() else 0.0
        blood = np.abs(f.drag_N + f.shear_N)[m]
        blood_max = float(blood.max()) if blood.size else 0.0
        meas = d.force_N[m]
        spread = float(np.percentile(meas, 99.5) - np.percentile(meas, 0.5)) if meas.size else 0.0
        flagged = float(np.mean(d.contact_flag[m])) if getattr(d, "contact_flag", None) is not None else None
        far = spread > CONTACT_SCALE_FACTOR * max(blood_max, 1e-300)
        in_data = bool(model_contact > 0.001 or (flagged or 0) > 0.001 or far)
        info = {"in_data": in_data, "model_contact_fraction": model_contact, "flagged_fraction": flagged,
                "recorded_spread_N": spread, "blood_flow_max_N": blood_max, "far_above_blood_flow": bool(far)}
        if far and model_contact <= 0.001:
            self.notes.append(f"the recorded force spans {spread:.3g} N, {spread / max(blood_max, 1e-300):.3g} times "
                              f"the largest blood-flow force of the nominal model ({blood_max:.3g} N), but the "
                              "model's tip does not touch the wall at the nominal radii: contact the tip geometry "
                              "(tip_radius_m, tip_bend_rad, tip_bend_length_m) does not produce, or force_N is "
                              "not the physical force (a rendered force with a haptic gain?)")
        nom = f.force_N[m]
        sp = lambda x: float(np.percentile(x, 99) - np.percentile(x, 1)) if x.size else 0.0  # noqa: E731
        self.force_scale_ratio = sp(meas) / max(sp(nom), 1e-300)
        self.other_mode, self.other_mode_scale_ratio = ("physical" if self.mode == "paper" else "paper"), None
        if self.force_scale_ratio > 3 or self.force_scale_ratio < 1 / 3:
            try:     # does the other --mode's nominal force have the recording's scale?
                fo = Simulator(self.vessel, self.params, self.other_mode, device=self.device,
                               dtype=np.float64).rollout(d.depth_m, d.velocity_m_s, d.angle_rad).force_N[m]
                self.other_mode_scale_ratio = sp(meas) / max(sp(fo), 1e-300)
            except Exception:   # the other mode cannot run these parameters: no hint
                self.other_mode_scale_ratio = None
            if self.other_mode_scale_ratio is not None and 1 / 2 < self.other_mode_scale_ratio < 2:
                self.notes.append(f"the recorded force spans {self.force_scale_ratio:.3g} times what the nominal "
                                  f"{self.mode}-mode model predicts but {self.other_mode_scale_ratio:.3g} times the "
                                  f"{self.other_mode}-mode model's: wrong --mode? (fit with --mode {self.other_mode})")
        if self.force_scale_ratio > 10 or self.force_scale_ratio < 0.1:
            self.notes.append(f"the recorded force spans {self.force_scale_ratio:.3g} times what the nominal model "
                              "predicts: is force_N the physical force in N? (a recording of the rendered force, "
                              "with a haptic gain, is not; re-record with a current `serve --record`, which keeps "
                              "the physical force in force_N)")
        self.nominal_force = f.force_N
        self.nominal_contact = (f.flags & 2) > 0
        return info

    def batch_losses(self, thetas: np.ndarray) -> np.ndarray:
        """Sum of (``self.weight``-weighted: robust fits) squared residuals (N^2) of P parameter vectors (P, n),
        all in ONE kernel launch (set k on the k-th copy of the insertions)."""
        th = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
        P = th.shape[0]
        with np.errstate(over="ignore", invalid="ignore"):
            rows, corrs, drifts, sens = zip(*(self._rows4(t) for t in th))
        rows, corrs, drifts, sens = np.stack(rows), np.stack(corrs), np.stack(drifts), np.stack(sens)
        # a point out of range (exp overflow: a radius or a scale at infinity) is not launched: its loss is inf
        bad = ~(np.isfinite(rows).all(axis=1) & np.isfinite(corrs).all(axis=1) & (corrs > -1).all(axis=1)
                & np.isfinite(sens).all(axis=1) & (sens < 10).all(axis=1))
        if "window_s" in self.sensor.fitted and np.any(self.sample_dt > 0):   # a window beyond any sensor's
            dt_fine = float(np.min(self.sample_dt[self.sample_dt > 0])) / max(self.substeps, 1)
            bad |= ~(sens[:, self.sensor.fitted.index("window_s")] <= _sensor.MAX_WINDOW_SAMPLES * dt_fine)
        if bad.any():
            ok = np.flatnonzero(~bad)
            if ok.size == 0:
                return np.full(P, np.inf)
            rows[bad], corrs[bad], sens[bad] = rows[ok[0]], corrs[ok[0]], sens[ok[0]]
        d = self.data
        if self.sensor_is_identity:
            if getattr(self, "_batcher", None) is not None:   # many fits at once (calib/batched.py): one launch for all
                f = self._batcher.forces_of_sets(self, rows, corrs)
            else:   # P sets over the one copy of the data: one walking launch
                f = self.sim.force_of(self.sim.records(rows, corrs), self.fit_steps(P)).numpy().T.reshape(P, self.B, self.T)
        else:   # the sensor's lag, averaging and drift act on the force at sub-sample resolution
            lw = np.array([self._sensor_values(sens[k] if sens.shape[1] else None) for k in range(P)])
            f = self.recorded_forces(rows, corrs, lw[:, 0], lw[:, 1]) if self.sensor.filters else None
            if f is None:    # the model force at sub-sample resolution, filtered on the host
                f = self.fine_forces(rows, corrs, time_major=True)    # [T U, P B], column k B + j: set k, insertion j
                if self.sensor.filters:
                    f = self._record_time_major(f, np.repeat(lw[:, 0], self.B), np.repeat(lw[:, 1], self.B))
                f = f.T.reshape(P, self.B, self.T)
        w = self.weight if getattr(self, "weight", None) is not None else d.mask
        with np.errstate(over="ignore", invalid="ignore"):
            e = f[:, d.mask] - self.measured[None, :]       # the samples only
            if not self.sensor_is_identity and drifts.shape[1]:
                for idx, cols, Cs in self._drift_blocks():   # each session's samples and its own columns
                    e[:, idx] += drifts[:, cols] @ Cs.T
            loss = (e * e) @ np.asarray(w, dtype=np.float64)[d.mask]
        sm = np.array([float(np.sum(self.smooth_rows(t) ** 2)) for t in th])
        return np.where(np.isfinite(loss) & ~bad, loss + sm, np.inf)

    # ---- parameterisation (numpy version; the backends have their own differentiable copies) --------
    def theta0(self) -> np.ndarray:
        th = []
        for p in self.spec:
            if p.kind == "viscosity":
                th.append(math.log(self.params.viscosity_Pa_s))
            elif p.kind == "radius":
                th.append(0.0)
            elif p.kind == "pressure_drop":
                th.append(math.log(self.params.segment_pressure_drop_Pa))
            elif p.kind == "flow":
                th.append(math.log(self.params.flow_m3_s))
            elif p.kind == "contact_stiffness":
                th.append(math.log(max(self.params.contact_stiffness_N_m, 1e-9)))
            elif p.kind == "friction":
                th.append(math.log(max(self.params.friction_coefficient, 1e-6)))
            elif p.kind == "shear":
                th.append(math.log(max(self.params.shear_coefficient, 1e-9)))
            elif p.kind == "offset":
                th.append(self.params.force_offset_N)
            elif p.kind == "drift":
                th.append(0.0)
            elif p.sensor_key:
                th.append(math.log(max(getattr(self.sensor, p.sensor_key), 1e-6)))
        return np.array(th)

    def _layout(self):
        """Constant matrices of the map theta -> (row, corr), shared by every backend."""
        if getattr(self, "_lay", None) is None:
            K, N, n = len(PARAM_COLUMNS), self.vessel.segment_count, len(self.spec)
            place = np.zeros((K, n))          # scalar parameters into their columns
            is_log = np.zeros(n, dtype=bool)
            keep = np.ones(K)
            seg = np.zeros((N, n))            # radius parameters into their segments
            dsel = np.zeros((len(self.drift_names), n))   # drift coefficients (after the radius block)
            ssel = np.zeros((len(self.sensor_names), n))  # log sensor lag / window (after the drift)
            for k, p in enumerate(self.spec):
                if p.kind == "radius":
                    seg[p.segment, k] = 1.0
                elif p.kind == "drift":
                    dsel[self.drift_names.index(p.name), k] = 1.0
                elif p.sensor_key:
                    ssel[self.sensor_names.index(p.name), k] = 1.0
                else:
                    place[COL[p.column], k] = 1.0
                    keep[COL[p.column]] = 0.0
                    is_log[k] = p.is_log
            is_radius = seg.sum(axis=0) > 0
            r0 = seg.T @ self.R0 + ~is_radius  # R0 of each radius parameter (1 elsewhere, unused)
            self._lay = (place, is_log, keep, seg, is_radius, r0)
            self._lay_tail = (dsel, ssel)
        return self._lay

    def _layout_tail(self):
        """(drift selection (D, n), sensor selection (E, n)): the tail of rows() beyond the correction row."""
        self._layout()
        return self._lay_tail

    def rows(self, theta, xp=np):
        """theta -> concatenated (packed parameter row (K,), radius correction row (N,), drift coefficients
        (D,): only with a drift model), written once with array operations only (exp, where, matmul), so that
        numpy, torch and jax evaluate and differentiate the same code: ``xp`` is the array namespace."""
        place, is_log, keep, seg, is_radius, r0 = (xp.asarray(x) for x in self._layout())
        dsel, ssel = (xp.asarray(x) for x in self._layout_tail())
        base = xp.asarray(self.base_row)
        e = xp.exp(theta)
        scalars = xp.where(is_log, e, theta)
        scalars = xp.where(is_radius, 0.0 * theta, scalars)
        row = base * keep + place @ scalars
        rel = (self.a + (r0 - self.a) * e) / r0 - 1.0
        corr = seg @ xp.where(is_radius, rel, 0.0 * theta)
        if self.drift_names or self.sensor_names:
            return xp.concatenate([row, corr, dsel @ theta, xp.exp(ssel @ theta)])
        return xp.concatenate([row, corr])

    def rows_jacobian(self, theta) -> np.ndarray:
        """d rows(theta) / d theta, (K + N, n), in closed form (the map is elementwise exp and placement)."""
        place, is_log, keep, seg, is_radius, r0 = self._layout()
        dsel, ssel = self._layout_tail()
        th = np.asarray(theta, dtype=np.float64)
        e = np.exp(th)
        ds = np.where(is_log, e, 1.0) * ~is_radius
        dr = np.where(is_radius, (r0 - self.a) * e / r0, 0.0)
        return np.concatenate([place * ds[None, :], seg * dr[None, :], dsel, ssel * e[None, :]], axis=0)

    def rows_np(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """theta -> (packed parameter row (K,), radius correction row (N,)) (the drift: ``_rows3``)."""
        row, corr, _ = self._rows3(theta)
        return row, corr

    def _rows3(self, theta):
        row, corr, drift, _ = self._rows4(theta)
        return row, corr, drift

    def _rows4(self, theta):
        """(row (K,), corr (N,), drift (D,), fitted sensor values (E,), s) at theta."""
        x = self.rows(np.asarray(theta, dtype=np.float64))
        K, N, D = len(PARAM_COLUMNS), self.vessel.segment_count, len(self.drift_names)
        return x[:K], x[K:K + N], x[K + N:K + N + D], x[K + N + D:]

    def physical(self, theta) -> dict[str, float]:
        """Fitted values in SI units, by name."""
        row, corr = self.rows_np(theta)
        out = {}
        for j, p in enumerate(self.spec):
            if p.kind == "radius":
                out[p.key] = self.R0[p.segment] * (1 + corr[p.segment])
            elif p.kind == "drift":
                out[p.key] = float(np.asarray(theta)[j])
            elif p.sensor_key:
                out[p.key] = float(math.exp(np.asarray(theta)[j]))
            else:
                out[p.key] = row[COL[p.column]]
        return out

    # ---- the Warp force function -----------------------------------------------------------------
    # Between samples the sensor integrates the continuous force (a friction flip or a contact onset inside a
    # sample interval moves a lagged or averaged sample by a part of the jump): with a lag or averaging, the
    # model force is evaluated at SUBSTEPS points per sample interval (depth, velocity, angle interpolated
    # linearly), filtered at that rate and read at the samples.
    SUBSTEPS = 4

    @property
    def substeps(self) -> int:
        return self.SUBSTEPS if self.sensor.filters else 1

    def _inputs(self, U=None):
        """(depth, velocity, angle) (B, T U) at U points per sample interval, the last one at the sample."""
        U = self.substeps if U is None else U
        d = self.data
        if U == 1:
            return d.depth_m, d.velocity_m_s, d.angle_rad
        cache = getattr(self, "_fine_cache", None)
        if cache is None or cache[0] != U or cache[4] is not d:   # (a copy of the problem on other data: its own)
            w = (np.arange(U) + 1.0) / U

            def up(x):
                prev = np.concatenate([x[:, :1], x[:, :-1]], axis=1)
                return (prev[..., None] * (1 - w) + x[..., None] * w).reshape(self.B, self.T * U)

            self._fine_cache = cache = (U, up(d.depth_m), up(d.velocity_m_s), up(d.angle_rad), d)
        return cache[1], cache[2], cache[3]

    def _record(self, F, lags=None, wins=None, adjoint=False, U=None):
        """Fine model force (R, T U[, k]) -> what the sensor records at the samples (R, T[, k]); ``adjoint``:
        the transpose, (R, T[, k]) -> (R, T U[, k])."""
        U = self.substeps if U is None else U
        R = F.shape[0]
        dts = np.resize(self.sample_dt, R) / U
        if adjoint:
            G = np.zeros((R, self.T * U) + F.shape[2:])
            G[:, U - 1::U] = F
            return self._filter_rows(G, dts, adjoint=True, lags=lags, wins=wins)
        return self._filter_rows(F, dts, lags=lags, wins=wins, every=U)

    def _per_thread(self, x: np.ndarray):
        """A device array [T, B] of x (B, T): time-major on a GPU (a warp's threads read consecutive addresses at
        every step); on a CPU, where a thread walks its whole insertion after the one before, a transposed view of
        the insertion-major copy (each thread's steps consecutive in memory). The kernels index either alike."""
        if self.sim.device.is_cuda:
            return self.sim.time_major(x)
        return self.sim.array(np.ascontiguousarray(x)).transpose()

    def _thread_array(self, shape):
        """An output [T, R(, k)] the walking kernels write per thread (column r): time-major on a GPU, on a CPU a
        view of an [R, T(, k)] array (a thread's writes consecutive)."""
        import warp as wp

        sim = self.sim
        if sim.device.is_cuda:
            return wp.empty(shape, dtype=sim.wp_dtype, device=sim.device)
        a = wp.empty((shape[1], shape[0]) + tuple(shape[2:]), dtype=sim.wp_dtype, device=sim.device)
        return a.transpose((1, 0) + tuple(range(2, len(shape))))

    def _fine_steps(self, copies: int = 1, U=None):
        """kernels.types.Steps over the inputs at U points per sample interval (``_inputs``; uploaded once per
        U), ``copies`` parameter sets reading the one copy (Steps.block)."""
        U = self.substeps if U is None else U
        cache = getattr(self, "_fine_device", None)
        if cache is None or cache[0] is not self.data:
            self._fine_device = cache = (self.data, {})
        if U not in cache[1]:
            cache[1][U] = tuple(self._per_thread(np.asarray(x, dtype=np.float64)) for x in self._inputs(U))
        dw, vw, aw = cache[1][U]
        if dw.shape != (self.T * U, self.B):    # the kernels write [T, B] outputs from these: never past them
            raise ValueError(f"sub-sample inputs {dw.shape} do not match the data ({self.T} x {U}, {self.B})")
        return self.sim.steps(dw, vw, aw, per_set=self.B, block=np.zeros(copies) if copies > 1 else None)

    def fine_forces(self, rows: np.ndarray, corr: np.ndarray, U=None, time_major: bool = False) -> np.ndarray:
        """The model force before the sensor (P, B, T U) of P parameter sets (rows (P, K), corrections (P or 1,
        N)) at U points per sample interval: ONE force-only walking launch, the sets sharing one copy of the
        inputs (the values of ``Simulator.rollout(...).force_N``); ``time_major``: as the kernel writes it,
        [T U, P B] (column k B + j: set k, insertion j)."""
        rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
        corr = np.atleast_2d(np.asarray(corr, dtype=np.float64))
        P = max(rows.shape[0], corr.shape[0])
        rows = np.broadcast_to(rows, (P, rows.shape[1])) if rows.shape[0] == 1 else rows
        corr = self.sim.correction(corr, P)
        st = self._fine_steps(P, U)
        out = self._thread_array((st.depth_m.shape[0], P * self.B))
        f = self.sim.force_of(self.sim.records(rows, corr), st, out=out).numpy()      # [T U, P B]
        if time_major:
            return f.astype(np.float64, copy=False)
        return np.ascontiguousarray(f.T.reshape(P, self.B, -1), dtype=np.float64)

    def _sensor_rows(self, lags, wins):
        """(P B, 3 + RECORD_TAPS) per walking thread (set k, insertion j: row k B + j) of P lags / windows: the
        lag's (b0, b1, a) at the insertion's sub-sample interval (no lag: (1, 0, 0)), then the averaging's taps
        (none: 1, 0, ...); None where a window has more taps than a thread keeps."""
        from vascsim.kernels.walk import RECORD_TAPS

        U = self.substeps
        coef: dict = {}
        out = np.zeros((len(lags) * self.B, 3 + RECORD_TAPS))
        for k in range(len(lags)):
            for j in range(self.B):
                key = (float(self.sample_dt[j]) / U, float(lags[k]), float(wins[k]))
                if key not in coef:
                    dt, lag, win = key
                    c = np.zeros(3 + RECORD_TAPS)
                    c[:3] = _sensor.lag_coefficients(dt, lag) if dt > 0 and lag > 0 else (1.0, 0.0, 0.0)
                    h = _sensor.window_taps(dt, win) if dt > 0 and win > 0 else np.ones(1)
                    if h.size > RECORD_TAPS:
                        return None
                    c[3:3 + h.size] = h
                    coef[key] = c
                out[k * self.B + j] = coef[key]
        return out

    def recorded_forces(self, rows: np.ndarray, corr: np.ndarray, lags, wins):
        """What the sensor records (P, B, T) (before the drift) of P parameter sets with lag lags[k] and window
        wins[k] (s): ONE walking launch that filters as it walks (kernels.walk.walk_record_kernel: the lag and
        the averaging as a recursive state per thread, written at the samples only); None where an averaging
        window has more taps than a thread keeps (then ``fine_forces`` and the host filter)."""
        import warp as wp

        from vascsim.kernels import walk as W

        U = self.substeps
        rows = np.atleast_2d(np.asarray(rows, dtype=np.float64))
        P = rows.shape[0]
        corr = self.sim.correction(np.atleast_2d(np.asarray(corr, dtype=np.float64)), P)
        sensor = self._sensor_rows(lags, wins)
        if sensor is None:
            return None
        st = self._fine_steps(P)
        st.chunk = int(st.depth_m.shape[0])       # a thread walks its whole insertion (the filter's state)
        sim = self.sim
        rec = sim.records(rows, corr)
        out = self._thread_array((self.T, P * self.B))
        W.launch_walk_record(sim.model, rec.params, rec.segments, st, sim.array(sensor), U, out, sim.threads(st))
        return out.numpy().astype(np.float64, copy=False).T.reshape(P, self.B, self.T)

    def _record_time_major(self, f: np.ndarray, lags: np.ndarray, wins: np.ndarray) -> np.ndarray:
        """What the sensor records [T, R(, k)] of fine model forces [T U, R(, k)] (column r: insertion r % B, lag
        lags[r], window wins[r]): the columns of one interval, lag and window filtered together along time."""
        U = self.substeps
        R = f.shape[1]
        dts = np.resize(self.sample_dt, R) / U
        out = np.empty((len(range(U - 1, f.shape[0], U)), R) + f.shape[2:])
        groups: dict = {}
        for r in range(R):
            groups.setdefault((float(dts[r]), float(lags[r]), float(wins[r])), []).append(r)
        for (dt, lag, win), idx in groups.items():
            sel = slice(idx[0], idx[-1] + 1) if idx[-1] - idx[0] == len(idx) - 1 else np.asarray(idx)
            out[:, sel] = _sensor.apply_filter(f[:, sel], dt, lag, win, axis=0, every=U)
        return out

    def raw_force(self, row, corr, U=None) -> np.ndarray:
        """The model force before the sensor (B, T U) at one parameter row (read-only; the last one is kept: a
        residual, the Jacobian's sensor columns and the Gauss-Newton pieces ask for the same point)."""
        U = self.substeps if U is None else U
        key = (np.asarray(row, dtype=np.float64).tobytes(), np.asarray(corr, dtype=np.float64).tobytes(), U)
        memo = getattr(self, "_raw_memo", None)
        if memo is None or memo[0] != key or memo[1] is not self.data:
            f = self.fine_forces(row, corr, U)[0]
            f.setflags(write=False)
            self._raw_memo = memo = (key, self.data, f)
        return memo[2]

    def forces_np(self, rows: np.ndarray, corr: np.ndarray) -> np.ndarray:
        """Model forces (B, T) as the sensor records them, for P parameter rows (insertion b uses row b % P):
        without sensor dynamics the fused force kernel on the cached data (0 outside the mask); with them the
        force at sub-sample resolution through the lag and averaging, plus the drift where ``corr`` carries its
        coefficients after the N radius corrections."""
        if self.sensor_is_identity:
            if rows.shape[0] == 1 and corr.shape[0] == 1:
                return self.sim.force_of(self.sim.records(rows, corr), self.fit_steps(1)).numpy().T.copy()
            d = self.data
            return self.sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad, params=rows, radius_correction=corr).force_N
        corr, drift, sens = self._split_drift(np.asarray(corr))
        lag, win = self._sensor_values(None if sens is None else sens[0])
        lags, wins = np.full(self.B, lag), np.full(self.B, win)
        if np.atleast_2d(rows).shape[0] == 1 and np.atleast_2d(corr).shape[0] == 1:
            F = self.raw_force(rows, corr)
        else:    # insertion b with row b % P
            d, v, a = self._inputs()
            F = self.sim.rollout(d, v, a, params=rows, radius_correction=corr).force_N
        f = self._record(F, lags, wins)
        return self._add_drift(f, None if drift is None else drift[0])


    # ---- the data on the device, for the walking kernels (time-major [T, B]) --------------------------
    def _host_steps(self):
        """(data, host arrays [T, B], device cache) of the data in hand; ``_geometry`` is reset with the data."""
        if self._geometry is None or self._geometry[0] is not self.data:
            d, m = self.data, self.data.mask
            z = lambda x, fill: np.ascontiguousarray(np.where(m, x, fill).T)  # noqa: E731
            # a sample outside the mask sits outside the route (force 0) with weight 0
            host = (z(d.depth_m, -1.0), z(d.velocity_m_s, 0.0), z(d.angle_rad, 0.0), z(d.force_N, 0.0),
                    np.ascontiguousarray(m.T.astype(np.float64)))
            self._geometry = (d, host, {})
        return self._geometry

    def weight_tb(self, w=None) -> np.ndarray:
        """Per-sample weights (samples,) in the mask's order (None: self.weight) -> [T, B], 0 off the mask."""
        full = np.zeros(self.data.mask.shape)
        if w is None:
            full[self.data.mask] = self.weight[self.data.mask]
        else:
            full[self.data.mask] = w
        return np.ascontiguousarray(full.T)

    def fit_steps(self, copies: int = 1, weights=None):
        """kernels.types.Steps of ``copies`` parameter sets over the data (each reads the one copy on the device,
        Steps.block), with weights [T, B] (None: the mask's; the same for every set)."""
        _, host, cache = self._host_steps()
        if "device" not in cache:
            cache["device"] = [self.sim.array(x) for x in host]
        dw, vw, aw, fw, mw = cache["device"]
        ww = mw if weights is None else self.sim.array(np.asarray(weights[0]) if len(weights) == 1
                                                       else np.concatenate(list(weights), axis=1))
        if weights is not None and len(weights) > 1:   # a weight array per set: their own columns
            dw, vw, aw, fw = (self.sim.array(np.tile(x, (1, copies))) for x in host[:4])
            return self.sim.steps(dw, vw, aw, fw, ww, per_set=self.B)
        return self.sim.steps(dw, vw, aw, fw, ww, per_set=self.B, block=np.zeros(copies) if copies > 1 else None)

    def _sensor_columns(self, row, corr, lag, win, g=None):
        """d recorded force / d log(lag or window) (B, T) for each fitted sensor value (central differences of
        the filter on the exact fine force); with ``g`` (B, T): their inner products with g instead."""
        F = self.raw_force(row, corr)
        out = []
        for key in self.sensor.fitted:
            val = lag if key == "lag_s" else win
            eps = 1e-4
            hi = {"lag_s": lag, "window_s": win}
            lo = dict(hi)
            hi[key], lo[key] = val * math.exp(eps), val * math.exp(-eps)
            yh = self._record(F, np.full(self.B, hi["lag_s"]), np.full(self.B, hi["window_s"]))
            yl = self._record(F, np.full(self.B, lo["lag_s"]), np.full(self.B, lo["window_s"]))
            col = (yh - yl) / (2 * eps)
            out.append(col if g is None else col * g)
        return out

    def step_jacobian_np(self, theta) -> np.ndarray:
        """Exact Jacobian d F_s / d theta (B*T, n) of every step at one parameter vector: the steps' local
        gradients chained with the closed-form d rows / d theta and through the sensor (its lag and averaging act
        on each column like on the force: forward mode in the walking kernel, ``_sensor_jacobian``, or the host
        filter of the sub-sample Jacobian), plus the drift and sensor columns."""
        row, corr = self.rows_np(theta)
        M = self.rows_jacobian(theta)
        KN = len(PARAM_COLUMNS) + self.vessel.segment_count
        D = len(self.drift_names)
        _, _, _, sens = self._rows4(theta)
        lag, win = self._sensor_values(sens if sens.size else None)
        lags, wins = np.full(self.B, lag), np.full(self.B, win)
        J = None
        if (lag > 0) != (win > 0):      # forward mode in the walking kernel, written at the samples only
            J = self._sensor_jacobian(row, corr, M[:KN], lag, win)
        if J is None:
            # the steps' local gradients chained per segment straight to theta (D_i M, not per step), on the
            # inputs already on the device, then the host filter
            J = self.sim.jacobian_of(np.atleast_2d(row), np.atleast_2d(corr), self._fine_steps(1), chain=M[:KN],
                                     time_major=True)                    # (T U, B, n)
            J = self._record_time_major(J, lags, wins)
        J = J.transpose(1, 0, 2).reshape(self.B * self.T, -1)
        if D:
            J = J + self._drift_basis.reshape(self.B * self.T, -1) @ M[KN:KN + D]
        if self.sensor_names:
            for nm, col in zip(self.sensor_names, self._sensor_columns(row, corr, lag, win)):
                J[:, self.names.index(nm)] = col.ravel()
        return J

    def _sensor_jacobian(self, row, corr, chain, lag_s, window_s):
        """(T, B, n) d recorded / d theta of the model force through a first-order lag or sample averaging (not
        both) at one parameter row, ``chain`` (K + N, n) = d rows / d theta: ONE walking launch in forward mode
        (kernels.walk.walk_lag_jacobian_kernel: the lag's state per thread in its segment's local basis;
        walk_window_jacobian_kernel: the averaging's taps summed per segment); None where the window has more
        taps than a thread keeps."""
        import warp as wp

        from vascsim.kernels import jacobian as JC
        from vascsim.kernels import walk as W

        U = self.substeps
        sim = self.sim
        sensor = self._sensor_rows([lag_s], [window_s])
        if sensor is None:
            return None
        rows, corrs = np.atleast_2d(row), np.atleast_2d(corr)
        dm = JC.local_jacobian(sim, rows, corrs)[0] @ np.asarray(chain, dtype=np.float64)    # (N, LOCAL, n)
        dm = wp.array(np.ascontiguousarray(dm, dtype=sim.np_dtype), dtype=sim.wp_dtype, device=sim.device)
        st = self._fine_steps(1)
        st.chunk = int(st.depth_m.shape[0])       # a thread walks its whole insertion (the filter's state)
        rec = sim.records(rows, corrs)
        n = dm.shape[-1]
        out = self._thread_array((self.T, self.B, n))
        if lag_s > 0:
            carry = wp.zeros((self.B, n), dtype=sim.wp_dtype, device=sim.device)
            W.launch_walk_lag_jacobian(sim.model, rec.params, rec.segments, st, sim.array(sensor), dm, U, carry, out,
                                       sim.threads(st))
        else:
            ring = wp.zeros((self.B, W.RECORD_TAPS), dtype=sim.types.local_vec, device=sim.device)
            ring_seg = wp.zeros((self.B, W.RECORD_TAPS), dtype=wp.int32, device=sim.device)
            W.launch_walk_window_jacobian(sim.model, rec.params, rec.segments, st, sim.array(sensor), dm, U, ring,
                                          ring_seg, out, sim.threads(st))
        return out.numpy().astype(np.float64, copy=False)

    def recorded(self, theta) -> np.ndarray:
        """What the sensor records at theta, (samples,) in the mask's order: the model force through the
        sensor's lag and averaging (evaluated between samples), plus the drift. For a fit backend whose own
        force path does not know the sensor (``sensor_is_identity`` False)."""
        x = self.rows(np.asarray(theta, dtype=np.float64))
        K = len(PARAM_COLUMNS)
        return self.forces_np(x[None, :K], x[None, K:])[self.data.mask]

    def drift_normal(self, theta, weight) -> tuple[float, np.ndarray, np.ndarray]:
        """(sum w r^2, J^T W J (n, n), J^T W r (n,)) of the recorded force's data rows with an offset drift and
        no lag or averaging (``sensor.filters`` False), from ONE fused walking pass: the drift is linear in its
        coefficients, J = [J_model, C] with C the drift basis, so the kernel fits the model force to the
        recording minus the drift (J_model^T W J_model, J_model^T W r per segment) and sums w C g per segment
        (J_model^T W C); C^T W C and C^T W r are closed-form. ``weight`` (samples,) in the mask's order."""
        from vascsim.kernels import jacobian as JC
        from vascsim.kernels import walk as W
        from vascsim.kernels.types import LOCAL

        th = np.asarray(theta, dtype=np.float64)
        w = np.asarray(weight, dtype=np.float64)
        row, corr, drift, _ = self._rows4(th)
        K, N, Dn = len(PARAM_COLUMNS), self.vessel.segment_count, len(self.drift_names)
        KN, m = K + N, self.data.mask
        M = self.rows_jacobian(th)
        Mk, Md = M[:KN], M[KN:KN + Dn]
        self.fit_steps(1)                                         # the inputs on the device
        dw, vw, aw, _, _ = self._geometry[2]["device"]
        p = self.sensor.drift_order
        sess = np.searchsorted(self.sessions, self.session_of)   # column block of each insertion
        sim = self.sim
        cache = getattr(self, "_drift_extra", None)
        if cache is None or cache[0] is not self._drift_basis or cache[1] is not self.data:
            C = self._drift_basis                                 # (B, T, Dn), 0 off the mask
            X = np.stack([C[b, :, sess[b] * p:(sess[b] + 1) * p] for b in range(self.B)], axis=1)   # (T, B, p)
            X = sim.array(np.ascontiguousarray(X.transpose(2, 0, 1)))                            # [p, T, B]
            self._drift_extra = cache = (self._drift_basis, self.data, X)
        fm = np.zeros(m.shape)
        fm[m] = self.measured - self._drift_samples(drift)        # the recording minus the drift
        st = sim.steps(dw, vw, aw, sim.time_major(fm), sim.array(self.weight_tb(w)), per_set=self.B)
        rec = sim.records(row[None, :], corr[None, :])
        groups = W.default_groups(st.per_set, sim.device)
        jtj, jtr, _, jtx = W.launch_walk_gauss_newton(sim.model, rec.params, rec.segments, st, sim.threads(st),
                                                      groups, sim.types, extra=cache[2])
        A = jtj.numpy().astype(np.float64).reshape(1, groups, N, LOCAL, LOCAL).sum(axis=1)
        h = jtr.numpy().astype(np.float64).reshape(1, groups, N, LOCAL).sum(axis=1)
        D = JC.local_jacobian(sim, row[None, :], corr[None, :])
        A_kn, h_kn = (x[0] for x in JC.chain_normal(D, A, h))
        xg = np.einsum("ilk,biql->bqk", D[0], jtx.numpy().astype(np.float64))     # (B, p, K + N)
        X_kn = np.zeros((KN, Dn))
        for b in range(self.B):
            X_kn[:, sess[b] * p:(sess[b] + 1) * p] += xg[b].T
        r = self.recorded(th) - self.measured
        wr = w * r
        CtWC, CtWr = np.zeros((Dn, Dn)), np.zeros(Dn)
        for idx, cols, Cs in self._drift_blocks():                # block diagonal: a session's own columns
            CtWC[cols, cols] = Cs.T @ (Cs * w[idx, None])
            CtWr[cols] = Cs.T @ wr[idx]
        cross = Mk.T @ X_kn @ Md
        JtJ = Mk.T @ A_kn @ Mk + cross + cross.T + Md.T @ CtWC @ Md
        Jtr = Mk.T @ h_kn + Md.T @ CtWr
        return float(w @ (r * r)), JtJ, Jtr

    def recorded_jacobian(self, theta) -> np.ndarray:
        """d recorded / d theta (samples, n) in the mask's order (drift and fitted sensor columns included)."""
        return self.step_jacobian_np(theta)[self.data.mask.ravel()]


    def smooth_rows(self, theta) -> np.ndarray:
        """Extra residual rows after the data's: the smoothness penalty sqrt(lambda) (theta_{i+1} - theta_i)
        between adjacent fitted segments, then the prior rows (``prior_rows``)."""
        return np.concatenate([self._smooth_rows(theta), self.prior_rows(theta)])

    def smooth_jac(self) -> np.ndarray:
        return np.concatenate([self._smooth_jac(), self.prior_jac()], axis=0)

    def _smooth_rows(self, theta) -> np.ndarray:
        if self.smoothness <= 0 or len(self.radius_index) < 2:
            return np.zeros(0)
        k0 = P.find(self.spec, "radius")
        r = theta[k0:k0 + len(self.radius_index)]
        return math.sqrt(self.smoothness) * np.diff(r)

    def _smooth_jac(self) -> np.ndarray:
        m = len(self.radius_index)
        if self.smoothness <= 0 or m < 2:
            return np.zeros((0, len(self.names)))
        k0 = P.find(self.spec, "radius")
        J = np.zeros((m - 1, len(self.names)))
        for j in range(m - 1):
            J[j, k0 + j], J[j, k0 + j + 1] = -1.0, 1.0
        return math.sqrt(self.smoothness) * J

