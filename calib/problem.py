"""The least-squares problem: parameterisation, residuals, and the Warp force function with its VJP.

Fitted vector theta (names in ``Problem.names``):
  log_viscosity          viscosity_Pa_s = exp(theta)                  (always positive)
  radius[i]              R_i = a + (R0_i - a) exp(theta_i)            (always wider than the catheter a)
  log_pressure_drop / log_flow, log_contact_stiffness, force_offset_N (optional)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from vascsim.calib.data import Dataset
from vascsim.core.errors import InputError
from vascsim.core.forcemodel import COL, PARAM_COLUMNS, pack_params
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels.simulator import Simulator

FITTABLE = ("viscosity", "radius", "flow", "contact", "offset")
# scalar parameters of theta: (column in the packed row, fitted as a logarithm)
SCALARS = {"log_viscosity": ("viscosity_Pa_s", True), "log_pressure_drop": ("segment_pressure_drop_Pa", True),
           "log_flow": ("flow_m3_s", True), "log_contact_stiffness": ("contact_stiffness_N_m", True),
           "force_offset_N": ("force_offset_N", False)}
MIN_SAMPLES_PER_SEGMENT = 5


@dataclass
class Problem:
    vessel: VesselModel
    params: Params
    data: Dataset
    mode: str = "paper"
    fit: tuple[str, ...] = ("viscosity", "radius")
    smoothness: float = 0.0
    device: str = "cpu"
    names: list[str] = field(init=False)
    not_identifiable: dict[str, str] = field(init=False)

    def __post_init__(self):
        for f in self.fit:
            if f not in FITTABLE:
                raise InputError(f"cannot fit {f!r}; choose from {', '.join(FITTABLE)}", field="--fit")
        self.sim = Simulator(self.vessel, self.params, self.mode, device=self.device, dtype=np.float64)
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
        if "flow" in self.fit:
            self.names.append("log_pressure_drop" if self.mode == "paper" else "log_flow")
        if "contact" in self.fit:
            self.names.append("log_contact_stiffness")
        if "offset" in self.fit:
            self.names.append("force_offset_N")
        self.B, self.T = d.depth_m.shape
        self._geometry = None
        self.measured = d.force_N[d.mask]
        self.weight = d.mask.astype(np.float64)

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
        """Forces (B, T) for P parameter rows; P == B*T gives one row per step."""
        d, v, a = self.data.depth_m, self.data.velocity_m_s, self.data.angle_rad
        per_step = rows.shape[0] == self.B * self.T and self.B * self.T > 1
        if per_step and _all_equal(rows, corr):
            rows, corr, per_step = rows[:1], corr[:1], False  # one set copied per step: one row does
        if per_step:
            tape, pw, cw, out = self.sim.tape_rollout(d, v, a, params=rows, radius_correction=corr,
                                                      param_per_step=True)
            return out["force_N"].numpy()
        f = self.sim.rollout(d, v, a, params=rows, radius_correction=corr)
        return f.force_N

    def vjp_np(self, rows: np.ndarray, corr: np.ndarray, g: np.ndarray):
        """(d<g, F>/d rows, d<g, F>/d corr) through the Warp tape; rows may be one per step."""
        per_step = rows.shape[0] == self.B * self.T
        if per_step and _all_equal(rows, corr):
            # every step has the same copy (the Jacobian's case): exact per-step rows from the two small
            # reverse passes of Simulator.step_jacobian, O(S + N^2) instead of O(S N)
            if self._geometry is None:
                self._geometry = self.sim.step_geometry(self.data.depth_m, self.data.velocity_m_s, self.data.angle_rad)
            jp, jc = self.sim.step_jacobian(self.data.depth_m, self.data.velocity_m_s, self.data.angle_rad, rows[0],
                                            corr[0], geometry=self._geometry)
            gg = np.asarray(g, dtype=np.float64).reshape(-1, 1)
            return jp * gg, jc * gg
        tape, pw, cw, out = self.sim.tape_rollout(self.data.depth_m, self.data.velocity_m_s, self.data.angle_rad,
                                                  params=rows, radius_correction=corr, param_per_step=per_step)
        # a fresh tape and fresh arrays each call: their gradients start at zero (no tape.zero() needed)
        tape.backward(grads={out["force_N"]: wp.array(np.ascontiguousarray(g, dtype=np.float64),
                                                      dtype=wp.float64, device=self.sim.device)})
        return pw.grad.numpy().copy(), cw.grad.numpy().copy()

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


def _all_equal(rows: np.ndarray, corr: np.ndarray) -> bool:
    return bool(np.all(rows == rows[:1]) and np.all(corr == corr[:1]))
