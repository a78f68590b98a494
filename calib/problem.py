"""The least-squares problem: parameterisation, residuals, and the Warp force function with its VJP.

Fitted vector theta (names in ``Problem.names``):
  log_viscosity          viscosity_Pa_s = exp(theta)                  (always positive)
  radius[i]              R_i = a + (R0_i - a) exp(theta_i)            (always wider than the catheter a)
  log_pressure_drop / log_flow, log_contact_stiffness, log_friction_coefficient, log_shear_coefficient,
  force_offset_N (optional)

``fit=("auto",)`` (the default) fits viscosity, radii and the sensor offset, plus the contact stiffness and
friction when the data hold contact (see ``Problem.contact``); ``fix`` removes groups from that list.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vascsim.calib.data import Dataset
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
# groups of --fit -> parameter names (radius expands per segment)
GROUPS = {"viscosity": ("log_viscosity",), "flow": None, "contact": ("log_contact_stiffness", "log_friction_coefficient"),
          "stiffness": ("log_contact_stiffness",), "friction": ("log_friction_coefficient",),
          "shear": ("log_shear_coefficient",), "offset": ("force_offset_N",)}
# the recorded force is "far above the blood-flow scale" when its spread exceeds this many times the largest
# blood-flow force the nominal model predicts
CONTACT_SCALE_FACTOR = 20.0
# scalar parameters of theta: (column in the packed row, fitted as a logarithm)
SCALARS = {"log_viscosity": ("viscosity_Pa_s", True), "log_pressure_drop": ("segment_pressure_drop_Pa", True),
           "log_flow": ("flow_m3_s", True), "log_contact_stiffness": ("contact_stiffness_N_m", True),
           "log_friction_coefficient": ("friction_coefficient", True),
           "log_shear_coefficient": ("shear_coefficient", True),
           "force_offset_N": ("force_offset_N", False)}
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
    names: list[str] = field(init=False)
    not_identifiable: dict[str, str] = field(init=False)

    def __post_init__(self):
        if isinstance(self.fit, str):
            self.fit = tuple(x.strip() for x in self.fit.split(",") if x.strip())
        for f in tuple(self.fit) + tuple(self.fix):
            if f not in FITTABLE + ("auto",):
                raise InputError(f"cannot fit {f!r}; choose from auto, {', '.join(FITTABLE)}",
                                 field="--fix" if f in self.fix else "--fit")
        self.sim = Simulator(self.vessel, self.params, self.mode, device=self.device, dtype=np.float64)
        self.notes: list[str] = []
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
        self.names, self.not_identifiable = [], {}
        self.radius_index = []
        if "viscosity" in self.fit:
            self.names.append("log_viscosity")
        if "radius" in self.fit:
            for i, c in enumerate(counts):
                if c >= MIN_SAMPLES_PER_SEGMENT:
                    self.names.append(f"radius[{i}]")
                    self.radius_index.append(i)
                else:
                    self.not_identifiable[f"radius[{i}]"] = (f"the tip spent {c} samples in segment {i} "
                                                            f"(needs {MIN_SAMPLES_PER_SEGMENT}): kept at nominal")
        for g in ("flow", "contact", "stiffness", "friction", "shear", "offset"):
            if g not in self.fit:
                continue
            names = (("log_pressure_drop" if self.mode == "paper" else "log_flow"),) if g == "flow" else GROUPS[g]
            for nm in names:
                if g == "contact" and nm.endswith("stiffness") and "stiffness" in self.fix:
                    continue
                if g == "contact" and nm.endswith("friction_coefficient") and "friction" in self.fix:
                    continue
                if nm not in self.names:
                    self.names.append(nm)
        if not self.names:
            raise InputError("nothing left to fit (check --fit and --fix)", field="--fit")
        self.B, self.T = d.depth_m.shape
        self._geometry = None
        self.measured = d.force_N[d.mask]
        self.weight = d.mask.astype(np.float64)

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
            rows, corrs = zip(*(self.rows_np(t) for t in th))
        rows, corrs = np.stack(rows), np.stack(corrs)
        # a point out of range (exp overflow: a radius or a scale at infinity) is not launched: its loss is inf
        bad = ~(np.isfinite(rows).all(axis=1) & np.isfinite(corrs).all(axis=1) & (corrs > -1).all(axis=1))
        if bad.any():
            ok = np.flatnonzero(~bad)
            if ok.size == 0:
                return np.full(P, np.inf)
            rows[bad], corrs[bad] = rows[ok[0]], corrs[ok[0]]
        d = self.data
        if getattr(self, "_batcher", None) is not None:   # many fits at once (calib/batched.py): one launch for all
            f = self._batcher.forces_of_sets(self, rows, corrs)
        else:   # P sets over the one copy of the data: one walking launch
            f = self.sim.force_of(self.sim.records(rows, corrs), self.fit_steps(P)).numpy().T.reshape(P, self.B, self.T)
        w = self.weight if getattr(self, "weight", None) is not None else d.mask
        with np.errstate(over="ignore", invalid="ignore"):
            err = np.where(d.mask[None], (f - np.where(d.mask, d.force_N, 0.0)[None]) ** 2 * w[None], 0.0)
            loss = err.reshape(P, -1).sum(axis=1)
        sm = np.array([float(np.sum(self.smooth_rows(t) ** 2)) for t in th])
        return np.where(np.isfinite(loss) & ~bad, loss + sm, np.inf)

    # ---- parameterisation (numpy version; the backends have their own differentiable copies) --------
    def theta0(self) -> np.ndarray:
        th = []
        for n in self.names:
            if n == "log_viscosity":
                th.append(math.log(self.params.viscosity_Pa_s))
            elif n.startswith("radius["):
                th.append(0.0)
            elif n == "log_pressure_drop":
                th.append(math.log(self.params.segment_pressure_drop_Pa))
            elif n == "log_flow":
                th.append(math.log(self.params.flow_m3_s))
            elif n == "log_contact_stiffness":
                th.append(math.log(max(self.params.contact_stiffness_N_m, 1e-9)))
            elif n == "log_friction_coefficient":
                th.append(math.log(max(self.params.friction_coefficient, 1e-6)))
            elif n == "log_shear_coefficient":
                th.append(math.log(max(self.params.shear_coefficient, 1e-9)))
            elif n == "force_offset_N":
                th.append(self.params.force_offset_N)
        return np.array(th)

    def _layout(self):
        """Constant matrices of the map theta -> (row, corr), shared by every backend."""
        if getattr(self, "_lay", None) is None:
            K, N, n = len(PARAM_COLUMNS), self.vessel.segment_count, len(self.names)
            place = np.zeros((K, n))          # scalar parameters into their columns
            is_log = np.zeros(n, dtype=bool)
            keep = np.ones(K)
            seg = np.zeros((N, n))            # radius parameters into their segments
            for k, name in enumerate(self.names):
                if name.startswith("radius["):
                    seg[int(name[7:-1]), k] = 1.0
                else:
                    col, log = SCALARS[name]
                    place[COL[col], k] = 1.0
                    keep[COL[col]] = 0.0
                    is_log[k] = log
            is_radius = seg.sum(axis=0) > 0
            r0 = seg.T @ self.R0 + ~is_radius  # R0 of each radius parameter (1 elsewhere, unused)
            self._lay = (place, is_log, keep, seg, is_radius, r0)
        return self._lay

    def rows(self, theta, xp=np):
        """theta -> concatenated (packed parameter row (K,), radius correction row (N,)), written once with
        array operations only (exp, where, matmul), so that numpy, torch and jax evaluate and differentiate
        the same code: ``xp`` is the array namespace."""
        place, is_log, keep, seg, is_radius, r0 = (xp.asarray(x) for x in self._layout())
        base = xp.asarray(self.base_row)
        e = xp.exp(theta)
        scalars = xp.where(is_log, e, theta)
        scalars = xp.where(is_radius, 0.0 * theta, scalars)
        row = base * keep + place @ scalars
        rel = (self.a + (r0 - self.a) * e) / r0 - 1.0
        corr = seg @ xp.where(is_radius, rel, 0.0 * theta)
        return xp.concatenate([row, corr])

    def rows_jacobian(self, theta) -> np.ndarray:
        """d rows(theta) / d theta, (K + N, n), in closed form (the map is elementwise exp and placement)."""
        place, is_log, keep, seg, is_radius, r0 = self._layout()
        th = np.asarray(theta, dtype=np.float64)
        e = np.exp(th)
        ds = np.where(is_log, e, 1.0) * ~is_radius
        dr = np.where(is_radius, (r0 - self.a) * e / r0, 0.0)
        return np.concatenate([place * ds[None, :], seg * dr[None, :]], axis=0)

    def rows_np(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """theta -> (packed parameter row (K,), radius correction row (N,))."""
        x = self.rows(np.asarray(theta, dtype=np.float64))
        return x[:len(PARAM_COLUMNS)], x[len(PARAM_COLUMNS):]

    def physical(self, theta) -> dict[str, float]:
        """Fitted values in SI units, by name."""
        row, corr = self.rows_np(theta)
        out = {}
        for name in self.names:
            if name.startswith("radius["):
                i = int(name[7:-1])
                out[f"radius_m[{i}]"] = self.R0[i] * (1 + corr[i])
            else:
                col = SCALARS[name][0]
                out[col] = row[COL[col]]
        return out

    # ---- the Warp force function -----------------------------------------------------------------
    def forces_np(self, rows: np.ndarray, corr: np.ndarray) -> np.ndarray:
        """Model forces (B, T) for P parameter rows (insertion b uses row b % P); one row: the fused force
        kernel on the cached data (0 outside the mask)."""
        if rows.shape[0] == 1 and corr.shape[0] == 1:
            return self.sim.force_of(self.sim.records(rows, corr), self.fit_steps(1)).numpy().T.copy()
        d = self.data
        return self.sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad, params=rows, radius_correction=corr).force_N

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

    def smooth_rows(self, theta) -> np.ndarray:
        """Smoothness penalty residuals sqrt(lambda) (theta_{i+1} - theta_i) between adjacent fitted segments."""
        if self.smoothness <= 0 or len(self.radius_index) < 2:
            return np.zeros(0)
        k0 = self.names.index(f"radius[{self.radius_index[0]}]")
        r = theta[k0:k0 + len(self.radius_index)]
        return math.sqrt(self.smoothness) * np.diff(r)

    def smooth_jac(self) -> np.ndarray:
        m = len(self.radius_index)
        if self.smoothness <= 0 or m < 2:
            return np.zeros((0, len(self.names)))
        k0 = self.names.index(f"radius[{self.radius_index[0]}]")
        J = np.zeros((m - 1, len(self.names)))
        for j in range(m - 1):
            J[j, k0 + j], J[j, k0 + j + 1] = -1.0, 1.0
        return math.sqrt(self.smoothness) * J

