"""Python API of the kernels: ``Simulator(vessel, params, device).rollout(depth_m, ...) -> Forces``, and the
fused calibration pieces (``gauss_newton``: J^T J and J^T r; ``fused_loss_and_grad``; ``jacobian`` where a
per-sample Jacobian is needed). Every path runs the walking kernels of kernels/walk.py."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import warp as wp

from vascsim.core.errors import InputError
from vascsim.core.forcemodel import PARAM_COLUMNS, curvature_grid, mode_id, pack_params
from vascsim.core.motion import motion_profile, velocity_from_depth
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels import jacobian as JC
from vascsim.kernels import walk as W
from vascsim.kernels.launch import nothing
from vascsim.kernels.tables import launch_pack_params, launch_pack_records, launch_tables
from vascsim.kernels.types import LOCAL, TYPES

wp.config.log_level = wp.LOG_WARNING

OUTPUT_NAMES = ("segment", "flags", "resistance_Pa_s_m3", "total_resistance_Pa_s_m3", "blood_velocity_m_s",
                "relative_velocity_m_s", "drag_N", "shear_N", "contact_N", "contact_normal_N", "force_N")


@dataclass
class Forces:
    """Per-step outputs, each (B, T). Forces in N, positive resisting insertion.

    flags: bit 0 depth outside the route (all forces 0), bit 1 tip touching the wall, bit 2 Reynolds
    number beyond the drag law's range (physical mode).
    """

    segment: np.ndarray
    flags: np.ndarray
    resistance_Pa_s_m3: np.ndarray
    total_resistance_Pa_s_m3: np.ndarray
    blood_velocity_m_s: np.ndarray
    relative_velocity_m_s: np.ndarray
    drag_N: np.ndarray
    shear_N: np.ndarray
    contact_N: np.ndarray
    contact_normal_N: np.ndarray
    force_N: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Records(NamedTuple):
    """What the walking kernels read of P parameter sets: ParamSets (P,) and SegmentRecords (P, N)."""
    params: wp.array
    segments: wp.array


class Simulator:
    """B catheter insertions of T steps through one vessel, on "cpu" or "cuda".

    Args:
      vessel: the segmented vessel. params: default parameter set. mode: "paper" or "physical".
      device: Warp device. dtype: np.float32 (simulation) or np.float64 (checks, calibration).
    """

    def __init__(self, vessel: VesselModel, params: Params | None = None, mode: str = "paper",
                 device: str | None = None, dtype=np.float32):
        wp.init()
        if device is not None and str(device).startswith("cuda") and not wp.is_cuda_available():
            raise InputError(f"device {device!r}: Warp finds no CUDA device on this machine (use cpu)", field="device")
        self.vessel = vessel
        self.params = params or Params()
        self.mode = mode
        self.mode_id = mode_id(mode)
        self.device = wp.get_device(device)
        self.np_dtype = np.dtype(dtype)
        self.types = TYPES[self.np_dtype]
        self.wp_dtype = self.types.scalar
        v = vessel
        inv_ds, k1, k2 = curvature_grid(v)
        cells = np.zeros(len(k1) - 1, dtype=self.types.CurvatureCell.numpy_dtype())
        cells["k1_lo"], cells["k1_hi"], cells["k2_lo"], cells["k2_hi"] = k1[:-1], k1[1:], k2[:-1], k2[1:]
        m = self.types.Model()
        m.seg_edges = self.array(v.segment_edges_m)
        m.seg_mid = self.array(v.segment_start_m + 0.5 * v.segment_length_m)
        m.seg_length = self.array(v.segment_length_m)
        m.radius0 = self.array(v.segment_radius_m)
        m.cells = wp.array(cells, dtype=self.types.CurvatureCell, device=self.device)
        m.inv_ds = inv_ds
        m.mode = self.mode_id
        m.carreau = int(self.params.viscosity_model == "carreau")
        self.model = m

    # ---- parameters and arrays ----------------------------------------------------------------------
    def pack(self, params=None) -> np.ndarray:
        """(P, K) packed parameter rows from None (default), a Params, a list of Params or an array."""
        if params is None:
            params = self.params
        if isinstance(params, Params):
            return pack_params(params)[None, :]
        if isinstance(params, (list, tuple)) and params and isinstance(params[0], Params):
            return np.stack([pack_params(p) for p in params])
        a = np.asarray(params, dtype=np.float64)
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] != len(PARAM_COLUMNS):
            raise InputError(f"packed parameters must be (P, {len(PARAM_COLUMNS)}), got {a.shape}", field="params")
        return a

    def array(self, x, requires_grad=False, dtype=None):
        return wp.array(np.ascontiguousarray(x, dtype=self.np_dtype if dtype is None else dtype),
                        dtype=self.wp_dtype if dtype is None else wp.int32, device=self.device,
                        requires_grad=requires_grad)

    def time_major(self, x):
        """(B, T) -> a device array [T, B]."""
        return self.array(np.asarray(x, dtype=np.float64).T)

    def correction(self, radius_correction, P: int) -> np.ndarray:
        n = self.vessel.segment_count
        if radius_correction is None:
            return np.zeros((1, n))
        c = np.asarray(radius_correction, dtype=np.float64)
        if c.ndim == 1:
            c = c[None, :]
        if c.ndim != 2 or c.shape[1] != n:
            raise InputError(f"radius_correction must be (P, {n}), got {c.shape}", field="radius_correction")
        if np.any(~np.isfinite(c)) or np.any(c <= -1.0):
            raise InputError("radius corrections must be finite and > -1 (a positive radius)",
                             field="radius_correction")
        return c

    def check_inputs(self, depth_m, velocity_m_s, angle_rad, dt_s):
        d = np.asarray(depth_m, dtype=np.float64)
        if d.ndim == 1:
            d = d[None, :]
        if d.ndim != 2:
            raise InputError(f"depth must be (B, T), got shape {d.shape}", field="depth_m")
        if velocity_m_s is None:
            if dt_s is None:
                raise InputError("give velocity_m_s or dt_s (to derive the velocity from depth)", field="dt_s")
            if not dt_s > 0:
                raise InputError(f"dt must be positive, got {dt_s!r}", field="dt_s")
            v = velocity_from_depth(np.nan_to_num(d), dt_s) if d.shape[1] > 1 else np.zeros_like(d)
        else:
            v = np.asarray(velocity_m_s, dtype=np.float64)
            if v.ndim == 1:
                v = v[None, :]
        a = np.zeros_like(d) if angle_rad is None else np.asarray(angle_rad, dtype=np.float64)
        if a.ndim == 1:
            a = a[None, :]
        for name, x in (("velocity_m_s", v), ("angle_rad", a)):
            if x.shape != d.shape:
                raise InputError(f"shape {x.shape} does not match depth {d.shape}", field=name)
        return d, v, a

    # ---- device-level pieces --------------------------------------------------------------------------
    def launch_tables(self, params_wp, correction_wp, requires_grad=False) -> dict:
        """Per-segment tables of P parameter rows (kernels/tables.py)."""
        return launch_tables(self.model, params_wp, correction_wp, requires_grad=requires_grad)

    def launch_records(self, params_wp, correction_wp):
        """(tables, Records) of P parameter rows (P, K) and corrections (P or 1, N) on the device."""
        tabs = self.launch_tables(params_wp, correction_wp)
        return tabs, Records(launch_pack_params(params_wp, self.types), launch_pack_records(self.model, tabs, self.types))

    def records(self, rows: np.ndarray, corr: np.ndarray) -> Records:
        return self.launch_records(self.array(rows), self.array(corr))[1]

    def steps(self, depth_tb, velocity_tb, angle_tb, measured_tb=None, weight_tb=None, per_set=1, chunk=None,
              block=None):
        """types.Steps of device arrays [T, B] (measured and weights only for the fit kernels); ``block`` (P,):
        the data block each of P sets reads (default: its own)."""
        T, B = depth_tb.shape
        s = self.types.Steps()
        s.depth_m, s.velocity_m_s, s.angle_rad = depth_tb, velocity_tb, angle_tb
        s.force_N = measured_tb if measured_tb is not None else nothing((0, B), self.wp_dtype, self.device)
        s.weight = weight_tb if weight_tb is not None else nothing((0, B), self.wp_dtype, self.device)
        s.active = nothing(0, wp.int32, self.device)
        s.block = (nothing(0, wp.int32, self.device) if block is None
                   else self.array(np.asarray(block), dtype=np.int32))
        s.per_set = int(per_set)
        s.chunk = int(chunk or W.default_chunk(T, self.device))
        return s

    def threads(self, steps):
        """(chunks, threads): one thread column per insertion of each set (P * per_set with Steps.block)."""
        T, B = steps.depth_m.shape
        if steps.block.shape[0]:
            B = steps.block.shape[0] * steps.per_set
        return W.threads(T, B, steps.chunk)

    def force_of(self, records: Records, steps, out=None):
        """Total force [T, threads] (device array) of the steps."""
        th = self.threads(steps)
        f = out if out is not None else wp.empty((steps.depth_m.shape[0], th[1]), dtype=self.wp_dtype,
                                                  device=self.device)
        W.launch_walk_force(self.model, records.params, records.segments, steps, f, self.threads(steps), self.types)
        return f

    def normal_of(self, rows: np.ndarray, corr: np.ndarray, steps, groups: int | None = None, sets=None):
        """Per-segment Gauss-Newton sums at P parameter sets on consecutive blocks of insertions, of the sets
        ``sets`` (default all): (loss, A (., N, LOCAL, LOCAL), h (., N, LOCAL), D (., N, LOCAL, K + N)); chain
        with jacobian.chain_normal."""
        P = rows.shape[0]
        sel = np.arange(P) if sets is None else np.asarray(sets)
        groups = groups or W.default_groups(steps.per_set, self.device)
        rec = self.records(rows, corr)
        jtj, jtr, loss = W.launch_walk_gauss_newton(self.model, rec.params, rec.segments, steps,
                                                    self.threads(steps), groups, self.types)
        n = self.vessel.segment_count
        A = jtj.numpy().reshape(P, groups, n, LOCAL, LOCAL)[sel].astype(np.float64).sum(axis=1)
        h = jtr.numpy().reshape(P, groups, n, LOCAL)[sel].astype(np.float64).sum(axis=1)
        ls = loss.numpy().astype(np.float64).sum(axis=0).reshape(P, -1).sum(axis=1)[sel]
        corr = np.broadcast_to(corr, (P, n))
        return ls, A, h, JC.local_jacobian(self, rows[sel], corr[sel])

    def _per_set(self, B: int, P: int) -> int:
        if B % P:
            raise InputError(f"{B} insertions do not split into {P} parameter sets of equal size", field="params")
        return B // P

    # ---- user API -------------------------------------------------------------------------------------
    def rollout(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                radius_correction=None) -> Forces:
        """Forces of B insertions. depth_m, velocity_m_s, angle_rad: (B, T) or (T,); params: P rows that
        broadcast over insertions (insertion b uses row b % P); radius_correction: (P, N) or (N,)."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)
        corr = self.correction(radius_correction, pk.shape[0])
        rows = max(pk.shape[0], corr.shape[0])
        pk = np.broadcast_to(pk, (rows, pk.shape[1])) if pk.shape[0] == 1 else pk
        rec = self.records(pk, corr)
        st = self.steps(self.time_major(d), self.time_major(v), self.time_major(a), per_set=1)
        out = self.types.StepOutputs()
        arrays = {}
        for name in OUTPUT_NAMES:
            dt = wp.int32 if name in ("segment", "flags") else self.wp_dtype
            arrays[name] = wp.zeros(st.depth_m.shape, dtype=dt, device=self.device)
            setattr(out, name, arrays[name])
        W.launch_walk_forces(self.model, rec.params, rec.segments, st, out, self.threads(st))
        return Forces(**{k: np.ascontiguousarray(arrays[k].numpy().T) for k in OUTPUT_NAMES})

    def fused_forces(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                     radius_correction=None) -> np.ndarray:
        """Total force (B, T) (the values of rollout(...).force_N); P parameter sets apply to consecutive
        blocks of B / P insertions."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)
        rec = self.records(pk, self.correction(radius_correction, pk.shape[0]))
        st = self.steps(self.time_major(d), self.time_major(v), self.time_major(a),
                        per_set=self._per_set(d.shape[0], pk.shape[0]))
        return self.force_of(rec, st).numpy().T

    def launch_walk_force(self, records, params_wp, depth_tb, velocity_tb, angle_tb, chunk=None, out=None):
        """force [T, B] of B insertions (arrays [T, B]) from ``launch_records``' Records; insertion b uses
        parameter set b // (B / P). (params_wp: unused, kept for the benchmark's calls.)"""
        T, B = depth_tb.shape
        st = self.steps(depth_tb, velocity_tb, angle_tb, per_set=self._per_set(B, records.params.shape[0]),
                        chunk=chunk)
        return self.force_of(records, st, out=out)

    def walk_loss_grad(self, params_wp, correction_wp, depth_tb, velocity_tb, angle_tb, measured_tb, weight_tb=None,
                       chunk=None, groups=None):
        """Fused loss and exact gradient of P parameter sets on consecutive blocks of insertions (arrays
        [T, B]): (loss (P,), d loss / d params (P, K), d loss / d corrections (P, N)) as Warp arrays. One
        walking pass over the steps plus O(P N) small launches (the tables' reverse pass)."""
        T, B = depth_tb.shape
        rows, corr = params_wp.numpy().astype(np.float64), correction_wp.numpy().astype(np.float64)
        P, n = rows.shape[0], self.vessel.segment_count
        per_set = self._per_set(B, P)
        groups = min(per_set, groups or W.default_groups(per_set, self.device))
        st = self.steps(depth_tb, velocity_tb, angle_tb, measured_tb, weight_tb, per_set=per_set, chunk=chunk)
        rec = self.records(rows, corr)
        grad, loss = W.launch_walk_loss_grad(self.model, rec.params, rec.segments, st, self.threads(st), groups,
                                             self.types)
        h = 2.0 * grad.numpy().astype(np.float64).reshape(P, groups, n, LOCAL).sum(axis=1)
        gr = JC.local_vjp(self, rows, corr, h)
        gc = gr[:, JC.PARAM_WIDTH:]
        if corr.shape[0] == 1:
            gc = gc.sum(axis=0, keepdims=True)
        ls = loss.numpy().astype(np.float64).sum(axis=0).reshape(P, per_set).sum(axis=1)
        return self.array(ls), self.array(gr[:, :JC.PARAM_WIDTH]), self.array(gc)

    def fused_loss_and_grad(self, depth_m, measured_force_N, velocity_m_s=None, angle_rad=None, *, dt_s=None,
                            weight=None, params=None, radius_correction=None, per_set_loss=False):
        """Squared-error loss sum w (F - F_meas)^2 and its gradients: (loss, d loss / d packed params (P, K),
        d loss / d radius corrections (P, N)); P parameter sets apply to consecutive blocks of B / P
        insertions. per_set_loss: the (P,) losses instead of their sum."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        B, T = d.shape
        pk = self.pack(params)
        cw = self.array(self.correction(radius_correction, pk.shape[0]))
        meas = np.broadcast_to(np.asarray(measured_force_N, dtype=np.float64), (B, T))
        wt = None if weight is None else self.time_major(np.broadcast_to(np.asarray(weight, dtype=np.float64), (B, T)))
        loss, gp, gc = self.walk_loss_grad(self.array(pk), cw, self.time_major(d), self.time_major(v),
                                           self.time_major(a), self.time_major(meas), wt)
        ls = loss.numpy()
        return (ls if per_set_loss else float(ls.sum())), gp.numpy().copy(), gc.numpy().copy()

    def gauss_newton(self, depth_m, measured_force_N, velocity_m_s=None, angle_rad=None, *, dt_s=None,
                     weight=None, params=None, radius_correction=None):
        """Gauss-Newton pieces of r = F - F_meas with weights w, in one walking pass: (loss sum w r^2 (P,),
        J^T W J (P, K + N, K + N), J^T W r (P, K + N)), J the Jacobian with respect to the packed parameters
        (K columns) and the radius corrections (N); P sets on consecutive blocks of B / P insertions."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        B, T = d.shape
        pk = self.pack(params)
        corr = np.broadcast_to(self.correction(radius_correction, pk.shape[0]), (pk.shape[0], self.vessel.segment_count))
        meas = np.broadcast_to(np.asarray(measured_force_N, dtype=np.float64), (B, T))
        wt = None if weight is None else self.time_major(np.broadcast_to(np.asarray(weight, dtype=np.float64), (B, T)))
        st = self.steps(self.time_major(d), self.time_major(v), self.time_major(a), self.time_major(meas), wt,
                        per_set=self._per_set(B, pk.shape[0]))
        groups = W.default_groups(st.per_set, self.device)
        loss, A, h, D = self.normal_of(pk, corr, st, groups)
        jtj, jtr = JC.chain_normal(D, A, h)
        return loss, jtj, jtr

    def jacobian(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                 radius_correction=None) -> np.ndarray:
        """Per-sample Jacobian d F / d (packed params, radius corrections) (B, T, K + N) at one parameter set
        (zero rows outside the route)."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)[:1]
        corr = self.correction(radius_correction, 1)[:1]
        st = self.steps(self.time_major(d), self.time_major(v), self.time_major(a), per_set=d.shape[0])
        return self.jacobian_of(pk, corr, st)

    def jacobian_of(self, rows, corr, steps, chain=None, time_major=False) -> np.ndarray:
        """As ``jacobian``, on prepared Steps of one parameter set: (B, T, K + N); with ``chain`` (K + N, n) the
        Jacobian chained to n parameters, (B, T, n) (each segment's D_i chain once, not every step's row);
        ``time_major``: (T, B, .), as the kernel writes the steps."""
        rec = self.records(rows, corr)
        g, seg = W.launch_walk_local_grad(self.model, rec.params, rec.segments, steps, self.threads(steps),
                                          self.types)
        T, B = steps.depth_m.shape
        if time_major:
            gl = g.numpy().astype(np.float64, copy=False).reshape(T * B, LOCAL)
            sg = seg.numpy().ravel()
        else:
            gl = np.swapaxes(g.numpy().astype(np.float64), 0, 1).reshape(B * T, LOCAL)
            sg = seg.numpy().T.ravel()
        D = JC.local_jacobian(self, rows, corr)
        if chain is not None:
            D = D @ np.asarray(chain, dtype=np.float64)
        J = JC.per_sample(D, gl, sg, np.zeros(B * T, dtype=np.int64))
        return J.reshape((T, B, -1) if time_major else (B, T, -1))


def motion_batch(kind: str, batch: int, steps: int, dt_s: float, vessel: VesselModel, seed: int = 0,
                 speed_m_s: float = 0.01):
    """(depth_m, angle_rad), each (B, T), of B generated insertions with varied speeds (seeded)."""
    rng = np.random.default_rng(seed)
    depth = np.empty((batch, steps))
    angle = np.empty((batch, steps))
    for b in range(batch):
        sp = speed_m_s * rng.uniform(0.5, 1.5)
        depth[b], angle[b] = motion_profile(kind, steps, dt_s, vessel.route_length_m, speed_m_s=sp,
                                            seed=seed * 100003 + b)
    return depth, angle


def declare_overloads():
    """Instantiate every kernel for float32 and float64 before its module first loads, so that each module
    compiles once (each new overload would otherwise recompile it: seconds on a GPU)."""
    from vascsim.kernels import tables as TB

    for ty in TYPES.values():
        s = ty.scalar
        a1, a2 = wp.array(dtype=s), wp.array2d(dtype=s)
        wp.overload(TB.segment_tables_kernel, [a1, a1, int, int, a2, a2] + [a2] * len(TB.TABLE_NAMES))
        wp.overload(TB.pack_records_kernel, [a1, a1] + [a2] * len(TB.TABLE_NAMES) + [wp.array2d(dtype=ty.SegmentRecord)])
        wp.overload(TB.pack_params_kernel, [a2, wp.array(dtype=ty.ParamSet)])
        common = [ty.Model, wp.array(dtype=ty.ParamSet), wp.array2d(dtype=ty.SegmentRecord), ty.Steps]
        wp.overload(W.walk_forces_kernel, common + [ty.StepOutputs])
        wp.overload(W.walk_record_kernel, common[:1] + [int] + common[1:] + [a2, a2])
        wp.overload(W.walk_lag_jacobian_kernel, common[:1] + [int] + common[1:] + [a2, wp.array3d(dtype=s), a2,
                                                                                  wp.array3d(dtype=s)])
        wp.overload(W.walk_window_jacobian_kernel, common[:1] + [int] + common[1:] + [
            a2, wp.array3d(dtype=s), wp.array2d(dtype=ty.local_vec), wp.array2d(dtype=wp.int32), wp.array3d(dtype=s)])
        wp.overload(W.walk_fit_kernel, common[:1] + [int] + common[1:] + [wp.array3d(dtype=s)] + [
            wp.array2d(dtype=ty.local_mat), wp.array2d(dtype=ty.local_vec), a2, wp.array2d(dtype=ty.local_vec),
            wp.array2d(dtype=wp.int32), wp.array3d(dtype=ty.local_vec)])


declare_overloads()
