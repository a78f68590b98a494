"""Python API of the kernels: ``Simulator(vessel, params, device).rollout(depth_m, ...) -> Forces``."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import warp as wp

from vascsim.core.errors import InputError
from vascsim.core.forcemodel import PARAM_COLUMNS, curvature_grid, mode_id, pack_params
from vascsim.core.motion import motion_profile, velocity_from_depth
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel
from vascsim.kernels import forces as K
from vascsim.kernels import walk as W
from vascsim.kernels.walk import REC_WIDTH

wp.config.log_level = wp.LOG_WARNING

# the walking path's kernels in float32 and float64: their modules compile once
W.declare_overloads([K.segment_tables_kernel, K.pack_records_kernel, W.walk_force_kernel, W.walk_loss_grad_kernel,
                     W.sum_rows_kernel, W.sum_chunks_kernel, W.seed_records_kernel, W.add_direct_kernel])

TABLE_NAMES = ("radius", "eta", "rh", "u", "alpha", "beta", "cum_rh", "cum_rh0", "cum_alpha", "cum_beta")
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
        self.wp_dtype = {np.dtype(np.float32): wp.float32, np.dtype(np.float64): wp.float64}[self.np_dtype]
        v = vessel
        mid = v.segment_start_m + 0.5 * v.segment_length_m
        arr = lambda x: wp.array(np.ascontiguousarray(x, dtype=self.np_dtype), dtype=self.wp_dtype,  # noqa: E731
                                 device=self.device)
        # Model: static vessel arrays
        self.seg_edges = arr(v.segment_edges_m)
        self.seg_mid = arr(mid)
        self.seg_length = arr(v.segment_length_m)
        self.radius0 = arr(v.segment_radius_m)
        inv_ds, k1, k2 = curvature_grid(v)
        self.cl_inv_ds = self.wp_dtype(inv_ds)
        self.cl_k1 = arr(k1)
        self.cl_k2 = arr(k2)
        # curvature cells packed for the walking kernels: (k1[g], k1[g+1], k2[g], k2[g+1])
        self.cl_rec = arr(np.stack([k1[:-1], k1[1:], k2[:-1], k2[1:]], axis=1))

    # ---- parameters ---------------------------------------------------------------------------------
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

    # ---- launchers ----------------------------------------------------------------------------------
    def launch_tables(self, params_wp, correction_wp, requires_grad=False, rows: int | None = None) -> dict:
        """Run the per-segment table kernel: one thread per table row. ``rows`` (a multiple of P, default P)
        replicates the tables so that a backward pass accumulates into many addresses, not P."""
        P, n = params_wp.shape[0], self.vessel.segment_count
        if rows is not None:
            P = max(P, -(-rows // P) * P)
        carreau = int(self.params.viscosity_model == "carreau")
        tabs = {}
        for name in TABLE_NAMES:
            width = n + 1 if name.startswith("cum_") else n
            # every entry is written by the kernel: no need to clear the values (their gradients start at 0)
            tabs[name] = wp.empty((P, width), dtype=self.wp_dtype, device=self.device, requires_grad=requires_grad)
        wp.launch(K.segment_tables_kernel, dim=P,
                  inputs=[self.seg_length, self.radius0, self.mode_id, carreau, params_wp, correction_wp],
                  outputs=[tabs[k] for k in TABLE_NAMES], device=self.device)
        return tabs

    def launch_rollout(self, tabs, params_wp, depth_wp, velocity_wp, angle_wp, param_per_step=False,
                       requires_grad=False, force_only=False) -> dict:
        """Run the step kernel: one thread per (insertion, step); ``force_only`` writes the total alone."""
        B, T = depth_wp.shape
        if force_only:
            f = wp.zeros((B, T), dtype=self.wp_dtype, device=self.device, requires_grad=requires_grad)
            wp.launch(K.rollout_force_kernel, dim=(B, T),
                      inputs=[self.seg_edges, self.seg_mid, self.cl_inv_ds, self.cl_k1, self.cl_k2, self.mode_id,
                              int(param_per_step), params_wp] + [tabs[k] for k in TABLE_NAMES]
                             + [depth_wp, velocity_wp, angle_wp], outputs=[f], device=self.device)
            return {"force_N": f}
        out = {}
        for name in OUTPUT_NAMES:
            if name in ("segment", "flags"):
                out[name] = wp.zeros((B, T), dtype=wp.int32, device=self.device)
            else:
                out[name] = wp.zeros((B, T), dtype=self.wp_dtype, device=self.device, requires_grad=requires_grad)
        wp.launch(K.rollout_kernel, dim=(B, T),
                  inputs=[self.seg_edges, self.seg_mid, self.cl_inv_ds, self.cl_k1, self.cl_k2, self.mode_id,
                          int(param_per_step), params_wp] + [tabs[k] for k in TABLE_NAMES]
                         + [depth_wp, velocity_wp, angle_wp],
                  outputs=[out[k] for k in OUTPUT_NAMES], device=self.device)
        return out

    # ---- user API -----------------------------------------------------------------------------------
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

    def rollout(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                radius_correction=None) -> Forces:
        """Forces of B insertions. depth_m, velocity_m_s, angle_rad: (B, T) or (T,); params: P rows that
        broadcast over insertions (insertion b uses row b % P); radius_correction: (P, N) or (N,)."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)
        corr = self.correction(radius_correction, pk.shape[0])
        pw, cw = self.array(pk), self.array(corr)
        tabs = self.launch_tables(pw, cw)
        out = self.launch_rollout(tabs, pw, self.array(d), self.array(v), self.array(a))
        return Forces(**{k: out[k].numpy() for k in OUTPUT_NAMES})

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

    def tape_rollout(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                     radius_correction=None, param_per_step=False, force_only=False, replicas=None):
        """Taped forward pass for gradients. Returns (tape, params_wp, correction_wp, outputs dict)."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)
        corr = self.correction(radius_correction, pk.shape[0])
        pw = self.array(pk, requires_grad=True)
        cw = self.array(corr, requires_grad=True)
        dw, vw, aw = self.array(d), self.array(v), self.array(a)
        tape = wp.Tape()
        with tape:
            tabs = self.launch_tables(pw, cw, requires_grad=True, rows=replicas)
            out = self.launch_rollout(tabs, pw, dw, vw, aw, param_per_step=param_per_step, requires_grad=True,
                                      force_only=force_only)
        return tape, pw, cw, out

    def step_geometry(self, depth, velocity, angle):
        """What each step reads that does not depend on the parameters: segment i, midpoint interval j, the
        segment start, the midpoints, the in-range flag (-1: outside the route), the curvatures."""
        from vascsim.core.forcemodel import _interp_grid, curvature_grid

        v = self.vessel
        d = np.asarray(depth, dtype=np.float64)
        n = v.segment_count
        edges = v.segment_edges_m
        mid = v.segment_start_m + 0.5 * v.segment_length_m
        ok = (d >= 0) & (d <= v.route_length_m) & np.isfinite(velocity) & np.isfinite(angle)
        dd = np.where(ok, d, 0.0)
        i = np.clip(np.searchsorted(edges, dd, side="right") - 1, 0, n - 1)
        j = np.clip(np.searchsorted(mid, dd, side="right") - 1, 0, n - 2)
        w = (dd - mid[j]) / (mid[j + 1] - mid[j])
        inside = np.where(ok, ((w >= 0) & (w <= 1)).astype(np.int32), -1).astype(np.int32)
        inv_ds, g1, g2 = curvature_grid(v)
        return {"i": i, "j": j, "j1": j + 1, "seg_start": edges[i], "mid0": mid[j], "mid1": mid[j + 1],
                "inside": inside, "k1": _interp_grid(inv_ds, g1, dd), "k2": _interp_grid(inv_ds, g2, dd)}

    def step_jacobian(self, depth, velocity, angle, row, corr, geometry=None):
        """Exact d F_s / d(parameter row) (S, K) and d F_s / d(radius corrections) (S, N) of every step s at
        one parameter set, in two small reverse passes:
        (A) the step kernel on gathered table values, all outputs seeded with 1: each step's gradient with
            respect to the 8 table values and the parameter row it read (no shared address);
        (B) the table kernel with one copy of the parameters per table entry, each entry seeded with 1:
            d(table entry) / d(row, corr) for every entry (7 N rows of N-long loops).
        Then J_s = dF_s/drow + sum_k dF_s/dvalue_k * d value_k / d(row, corr). Cost O(S + N^2)."""
        d = np.asarray(depth, dtype=np.float64)
        B, T = d.shape
        S = B * T
        ncol, n = len(PARAM_COLUMNS), self.vessel.segment_count
        geo = geometry or self.step_geometry(d, velocity, angle)
        row = np.asarray(row, dtype=np.float64).reshape(1, ncol)
        corr = np.asarray(corr, dtype=np.float64).reshape(1, n)
        tabs = {k: v.numpy()[0] for k, v in self.launch_tables(self.array(row), self.array(corr)).items()}
        values = np.stack([tabs[t][geo[ix]] for t, ix in GATHERED], axis=-1)  # (B, T, 8)
        vw = wp.array(np.ascontiguousarray(values, dtype=self.np_dtype), dtype=self.wp_dtype, device=self.device,
                      requires_grad=True)
        pw = self.array(np.repeat(row, S, 0), requires_grad=True)
        f = wp.zeros((B, T), dtype=self.wp_dtype, device=self.device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            wp.launch(K.gathered_force_kernel, dim=(B, T),
                      inputs=[self.mode_id, self.array(geo["seg_start"]), self.array(geo["mid0"]),
                              self.array(geo["mid1"]), self.array(geo["inside"], dtype=np.int32),
                              self.array(geo["k1"]), self.array(geo["k2"]), pw, vw, self.array(d),
                              self.array(velocity), self.array(angle)], outputs=[f], device=self.device)
        tape.backward(grads={f: wp.array(np.ones((B, T)), dtype=self.wp_dtype, device=self.device)})
        g_values = vw.grad.numpy().reshape(S, len(GATHERED))
        jp = pw.grad.numpy().copy()
        # (B): one parameter copy per (table, segment) entry, that entry seeded
        names = sorted({t for t, _ in GATHERED})
        R = len(names) * n
        prow = self.array(np.repeat(row, R, 0), requires_grad=True)
        pcor = self.array(np.repeat(corr, R, 0), requires_grad=True)
        tape2 = wp.Tape()
        with tape2:
            tb = self.launch_tables(prow, pcor, requires_grad=True)
        seeds = {}
        for t in TABLE_NAMES:
            sd = np.zeros(tb[t].shape)
            if t in names:
                k = names.index(t)
                sd[k * n + np.arange(n), np.arange(n)] = 1.0
            seeds[tb[t]] = wp.array(sd, dtype=self.wp_dtype, device=self.device)
        tape2.backward(grads=seeds)
        from scipy.sparse import csr_matrix

        dpc = np.concatenate([prow.grad.numpy(), pcor.grad.numpy()], axis=1)   # (R, K + N), entry r = (table, segment)
        # W (S x R) holds each step's 8 value gradients at the entries it read: J = W @ dpc (sparse, in C)
        cols = np.stack([names.index(t) * n + geo[ix].ravel() for t, ix in GATHERED], axis=1)
        W = csr_matrix((g_values.ravel(), (np.repeat(np.arange(S), len(GATHERED)), cols.ravel())), shape=(S, R))
        j = W @ dpc
        jp += j[:, :ncol]
        jc = np.ascontiguousarray(j[:, ncol:])
        out = geo["inside"].ravel() < 0
        jp[out] = 0.0
        jc[out] = 0.0
        return jp, jc

    def reduce_sum(self, x):
        """Differentiable sum of a 1-D array in two chunked launches (no atomics, no shared address)."""
        n = x.shape[0]
        chunk = _chunks(n)
        count = -(-n // chunk)
        mid = wp.zeros(count, dtype=x.dtype, device=self.device, requires_grad=True)
        out = wp.zeros(1, dtype=x.dtype, device=self.device, requires_grad=True)
        wp.launch(K.chunk_sum_kernel, dim=count, inputs=[x, chunk], outputs=[mid], device=self.device)
        wp.launch(K.chunk_sum_kernel, dim=1, inputs=[mid, count], outputs=[out], device=self.device)
        return out

    def loss_and_grad(self, depth_m, measured_force_N, velocity_m_s=None, angle_rad=None, *, dt_s=None,
                      weight=None, params=None, radius_correction=None, replicas=None):
        """Squared-error loss sum w (F - F_meas)^2 and its gradients.

        Returns (loss, d loss / d packed params (P, K), d loss / d radius corrections (P, N)). ``replicas``:
        table rows for the backward's accumulation (default: 1 per parameter set on CPU, 4096 on a GPU).
        """
        if replicas is None and self.device.is_cuda:
            replicas = min(4096, np.shape(depth_m)[0] if np.ndim(depth_m) == 2 else 1)
        tape, pw, cw, out = self.tape_rollout(depth_m, velocity_m_s, angle_rad, dt_s=dt_s, params=params,
                                              radius_correction=radius_correction, force_only=True,
                                              replicas=replicas)
        B, T = out["force_N"].shape
        meas = np.broadcast_to(np.asarray(measured_force_N, dtype=np.float64), (B, T))
        w = np.ones((B, T)) if weight is None else np.broadcast_to(np.asarray(weight, dtype=np.float64), (B, T))
        partial = wp.zeros(B, dtype=self.wp_dtype, device=self.device, requires_grad=True)
        with tape:
            wp.launch(K.squared_error_kernel, dim=B, inputs=[out["force_N"], self.array(meas), self.array(w)],
                      outputs=[partial], device=self.device)
            loss = self.reduce_sum(partial)
        tape.backward(loss=loss)
        return float(loss.numpy()[0]), pw.grad.numpy().copy(), cw.grad.numpy().copy()

    # ---- walking kernels (kernels/walk.py): time-major [T, B] arrays, one thread per chunk of an insertion
    def launch_records(self, params_wp, correction_wp, requires_grad=False):
        """(tables, rec): the per-segment tables and their packed records (P, N, REC_WIDTH)."""
        tabs = self.launch_tables(params_wp, correction_wp, requires_grad=requires_grad)
        P, n = tabs["radius"].shape
        rec = wp.empty((P, n, REC_WIDTH), dtype=self.wp_dtype, device=self.device, requires_grad=requires_grad)
        wp.launch(K.pack_records_kernel, dim=(P, n),
                  inputs=[self.seg_edges, self.seg_mid] + [tabs[k] for k in REC_TABLES], outputs=[rec],
                  device=self.device)
        return tabs, rec

    @staticmethod
    def _per_set(B: int, P: int) -> int:
        if B % P:
            raise InputError(f"{B} insertions do not split into {P} parameter sets of equal size", field="params")
        return B // P

    def launch_walk_force(self, rec, params_wp, depth_tb, velocity_tb, angle_tb, chunk=None, out=None):
        """force [T, B] of B insertions (arrays [T, B]); insertion b uses parameter set b // (B / P)."""
        T, B = depth_tb.shape
        P = params_wp.shape[0]
        chunk = chunk or default_chunk(T, self.device)
        C = -(-T // chunk)
        f = out if out is not None else wp.empty((T, B), dtype=self.wp_dtype, device=self.device)
        wp.launch(W.walk_force_kernel, dim=(C, B),
                  inputs=[self.seg_edges, self.cl_rec, self.cl_inv_ds, self.mode_id, chunk, self._per_set(B, P),
                          params_wp, rec, depth_tb, velocity_tb, angle_tb], outputs=[f], device=self.device)
        return f

    def segmented_sum(self, x, sets: int):
        """[sets * m, W] -> [sets, W]: sums of each set's m rows, in launches of at most 256 rows a thread."""
        R, width = x.shape
        m = R // sets
        while m > 1:
            f = next((k for k in range(min(m, 256), 1, -1) if m % k == 0), m)
            y = wp.empty((x.shape[0] // f, width), dtype=x.dtype, device=self.device)
            wp.launch(W.sum_rows_kernel, dim=y.shape, inputs=[x, f], outputs=[y], device=self.device)
            x, m = y, m // f
        return x

    def walk_loss_grad(self, params_wp, correction_wp, depth_tb, velocity_tb, angle_tb, measured_tb, weight_tb=None,
                       chunk=None, groups=None):
        """Fused loss and exact gradient on the device: (loss (P,), d loss / d params (P, K), d loss / d
        corrections (Pc, N)) as Warp arrays. One walking pass over the steps plus O(P N) small launches."""
        T, B = depth_tb.shape
        P, n = params_wp.shape[0], self.vessel.segment_count
        per_set = self._per_set(B, P)
        chunk = chunk or default_chunk(T, self.device)
        C = -(-T // chunk)
        groups = min(per_set, groups or (1024 if self.device.is_cuda else 1))
        tape = wp.Tape()
        with tape:
            tabs, rec = self.launch_records(params_wp, correction_wp, requires_grad=True)
        direct = wp.empty((B * C, W.DIRECT_WIDTH), dtype=self.wp_dtype, device=self.device)
        seg = wp.zeros((P * groups, n, W.SEG_ADJ), dtype=self.wp_dtype, device=self.device)
        if weight_tb is None:
            weight_tb = wp.empty((0, B), dtype=self.wp_dtype, device=self.device)
        wp.launch(W.walk_loss_grad_kernel, dim=(C, B),
                  inputs=[self.seg_edges, self.cl_rec, self.cl_inv_ds, self.mode_id, chunk, per_set, groups,
                          params_wp, rec, depth_tb, velocity_tb, angle_tb, measured_tb, weight_tb],
                  outputs=[direct, seg], device=self.device)
        if C > 1:
            per_ins = wp.empty((B, W.DIRECT_WIDTH), dtype=self.wp_dtype, device=self.device)
            wp.launch(W.sum_chunks_kernel, dim=per_ins.shape, inputs=[direct, C], outputs=[per_ins], device=self.device)
            direct = per_ins
        dsum = self.segmented_sum(direct, P)
        ssum = self.segmented_sum(seg.reshape((P * groups, n * W.SEG_ADJ)), P)
        rec_grad = wp.zeros(rec.shape, dtype=self.wp_dtype, device=self.device)
        wp.launch(W.seed_records_kernel, dim=(P, n), inputs=[ssum], outputs=[rec_grad], device=self.device)
        tape.backward(grads={rec: rec_grad})
        loss = wp.empty(P, dtype=self.wp_dtype, device=self.device)
        wp.launch(W.add_direct_kernel, dim=P, inputs=[dsum, params_wp], outputs=[params_wp.grad, loss],
                  device=self.device)
        return loss, params_wp.grad, correction_wp.grad

    def time_major(self, x):
        return self.array(np.asarray(x, dtype=np.float64).T)

    def fused_forces(self, depth_m, velocity_m_s=None, angle_rad=None, *, dt_s=None, params=None,
                     radius_correction=None) -> np.ndarray:
        """Total force (B, T) by the walking kernel (same values as rollout(...).force_N); P parameter sets
        apply to consecutive blocks of B / P insertions."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        pk = self.pack(params)
        pw, cw = self.array(pk), self.array(self.correction(radius_correction, pk.shape[0]))
        _, rec = self.launch_records(pw, cw)
        return self.launch_walk_force(rec, pw, self.time_major(d), self.time_major(v), self.time_major(a)).numpy().T

    def fused_loss_and_grad(self, depth_m, measured_force_N, velocity_m_s=None, angle_rad=None, *, dt_s=None,
                            weight=None, params=None, radius_correction=None, per_set_loss=False):
        """As loss_and_grad (same values), by the fused walking kernel; P parameter sets apply to consecutive
        blocks of B / P insertions. per_set_loss: return the (P,) losses instead of their sum."""
        d, v, a = self.check_inputs(depth_m, velocity_m_s, angle_rad, dt_s)
        B, T = d.shape
        pk = self.pack(params)
        pw = self.array(pk, requires_grad=True)
        cw = self.array(self.correction(radius_correction, pk.shape[0]), requires_grad=True)
        meas = np.broadcast_to(np.asarray(measured_force_N, dtype=np.float64), (B, T))
        wt = None if weight is None else self.time_major(np.broadcast_to(np.asarray(weight, dtype=np.float64), (B, T)))
        loss, gp, gc = self.walk_loss_grad(pw, cw, self.time_major(d), self.time_major(v), self.time_major(a),
                                           self.time_major(meas), wt)
        ls = loss.numpy()
        return (ls if per_set_loss else float(ls.sum())), gp.numpy().copy(), gc.numpy().copy()


# the tables the packed records are built from, in pack_records_kernel's order
REC_TABLES = ("radius", "eta", "u", "alpha", "beta", "cum_alpha", "cum_beta")


def default_chunk(T: int, device) -> int:
    """Steps per thread of the walking kernels: whole insertions on CPU (one thread anyway), chunks of 64 on
    a GPU (more threads in flight; each starts with one binary search)."""
    return T if not device.is_cuda else min(T, 64)


# the table values one step reads, in the order gathered_force_kernel takes them: (table, index of)
GATHERED = (("eta", "i"), ("u", "i"), ("alpha", "i"), ("beta", "i"), ("cum_alpha", "i"), ("cum_beta", "i"),
            ("radius", "j"), ("radius", "j1"))


def _chunks(n: int) -> int:
    return max(1, int(np.ceil(np.sqrt(n))))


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
