"""The chain from a step's local gradient (kernels/forcelaw.py) to the packed parameters and radius
corrections: D[p, i] = d (LOCAL values of segment i) / d (row p (K), correction p (N)), shape (LOCAL, K + N).

The record values are table entries; their derivatives come from ONE adjoint launch of the (tiny) table kernel
with one copy of each parameter set per seeded entry (7 tables x N segments). The direct values are
parameter columns (the tip bend through its sine). Then, per parameter set,

  J^T W J = sum_i D_i^T (sum over the steps s in segment i of w_s g_s g_s^T) D_i,
  J^T W r = sum_i D_i^T (sum_s w_s r_s g_s),

so a fit never needs a per-step Jacobian; ``per_sample`` builds one where a caller does (sensor filters).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from vascsim.core.forcemodel import COL, PARAM_COLUMNS
from vascsim.kernels.tables import TABLE_NAMES, launch_tables, segment_tables_kernel
from vascsim.kernels.launch import launch
from vascsim.kernels.types import LOCAL, LOCAL_DIRECT, LOCAL_RECORD

# the tables the record values are entries of (LOCAL_RECORD order; the radii at i-1, i, i+1 from "radius")
REC_TABLES = ("eta", "u", "alpha", "beta", "cum_alpha", "cum_beta", "radius")


def local_jacobian(sim, rows: np.ndarray, corr: np.ndarray) -> np.ndarray:
    """D (P, N, LOCAL, K + N) at P parameter rows (P, K) and corrections (P or 1, N)."""
    P, K = rows.shape
    n = sim.vessel.segment_count
    corr = np.broadcast_to(corr, (P, n))
    E = len(REC_TABLES) * n
    prow = sim.array(np.repeat(rows, E, 0))
    pcor = sim.array(np.repeat(corr, E, 0))
    outs, seeds = _seeds(sim, P)
    # the adjoint launch itself (no wp.Tape: a tape would record launches of other threads, calib/batched.py)
    gp, gc = sim.array(np.zeros(prow.shape)), sim.array(np.zeros(pcor.shape))
    m = sim.model
    launch(segment_tables_kernel, dim=prow.shape[0], inputs=[m.seg_length, m.radius0, m.mode, m.carreau, prow, pcor],
           outputs=outs, adj_inputs=[None, None, 0, 0, gp, gc], adj_outputs=seeds, adjoint=True, device=prow.device)
    g = np.concatenate([gp.numpy(), gc.numpy()], axis=1).reshape(P, len(REC_TABLES), n, K + n)
    D = np.zeros((P, n, LOCAL, K + n))
    i = np.arange(n)
    for slot, name in enumerate(LOCAL_RECORD[:6]):
        D[:, :, slot] = g[:, slot]
    rad = g[:, REC_TABLES.index("radius")]
    D[:, :, LOCAL_RECORD.index("radius_prev_m")] = rad[:, np.maximum(i - 1, 0)]
    D[:, :, LOCAL_RECORD.index("radius_m")] = rad
    D[:, :, LOCAL_RECORD.index("radius_next_m")] = rad[:, np.minimum(i + 1, n - 1)]
    for j, name in enumerate(LOCAL_DIRECT):
        slot = len(LOCAL_RECORD) + j
        if name == "sin_tip_bend":
            D[:, :, slot, COL["tip_bend_rad"]] = np.cos(rows[:, COL["tip_bend_rad"]])[:, None]
        else:
            D[:, :, slot, COL[name]] = 1.0
    return D


def _seeds(sim, P: int):
    """(table arrays the adjoint launch replays its forward pass into, their seeds: entry (k, i) of table k of
    copy (p, k, i) set to 1) for P parameter sets, kept on the simulator: the seeds depend only on P and N and are
    only read; the tables' values are never read (every entry is written by the replay)."""
    cache = sim.__dict__.setdefault("_jacobian_seeds", {})
    if P not in cache:
        n = sim.vessel.segment_count
        E = len(REC_TABLES) * n
        outs, seeds = [], []
        base = np.arange(P)[:, None] * E
        for name in TABLE_NAMES:
            shape = (P * E, n + 1 if name.startswith("cum_") else n)
            outs.append(wp.empty(shape, dtype=sim.wp_dtype, device=sim.device))
            sd = np.zeros(shape)
            if name in REC_TABLES:
                k = REC_TABLES.index(name)
                sd[(base + k * n + np.arange(n)).ravel(), np.tile(np.arange(n), P)] = 1.0
            seeds.append(sim.array(sd))
        cache[P] = (outs, seeds)
    return cache[P]


def local_vjp(sim, rows: np.ndarray, corr: np.ndarray, h: np.ndarray) -> np.ndarray:
    """sum_i D_i^T h_i (P, K + N) without forming D: ONE adjoint launch of the table kernel over the P sets,
    seeded with the per-segment sums h (P, N, LOCAL) mapped onto the table entries (O(P N), where D is O(P N^2))."""
    P, K = rows.shape
    n = sim.vessel.segment_count
    corr = np.broadcast_to(corr, (P, n))
    prow, pcor = sim.array(rows), sim.array(corr)
    tabs = launch_tables(sim.model, prow, pcor)
    seed = {name: np.zeros(tabs[name].shape) for name in TABLE_NAMES}
    for slot, name in enumerate(REC_TABLES[:6]):
        seed[name][:, :n] = h[:, :, slot]
    i = np.arange(n)
    rad = seed["radius"]
    np.add.at(rad, (slice(None), np.maximum(i - 1, 0)), h[:, :, LOCAL_RECORD.index("radius_prev_m")])
    rad += h[:, :, LOCAL_RECORD.index("radius_m")]
    np.add.at(rad, (slice(None), np.minimum(i + 1, n - 1)), h[:, :, LOCAL_RECORD.index("radius_next_m")])
    gp, gc = sim.array(np.zeros(prow.shape)), sim.array(np.zeros(pcor.shape))
    m = sim.model
    launch(segment_tables_kernel, dim=P, inputs=[m.seg_length, m.radius0, m.mode, m.carreau, prow, pcor],
           outputs=[tabs[k] for k in TABLE_NAMES], adj_inputs=[None, None, 0, 0, gp, gc],
           adj_outputs=[sim.array(seed[k]) for k in TABLE_NAMES], adjoint=True, device=prow.device)
    g = np.concatenate([gp.numpy(), gc.numpy()], axis=1)
    hd = h[:, :, len(LOCAL_RECORD):].sum(axis=1)
    for j, name in enumerate(LOCAL_DIRECT):
        if name == "sin_tip_bend":
            g[:, COL["tip_bend_rad"]] += hd[:, j] * np.cos(rows[:, COL["tip_bend_rad"]])
        else:
            g[:, COL[name]] += hd[:, j]
    return g


def chain_normal(D: np.ndarray, A: np.ndarray, h: np.ndarray):
    """(J^T W J (P, M, M), J^T W r (P, M)) from D (P, N, LOCAL, M) and the per-segment sums A (P, N, LOCAL,
    LOCAL; its upper triangle, as the kernel accumulates it), h (P, N, LOCAL)."""
    A = np.triu(A) + np.swapaxes(np.triu(A, 1), -1, -2)
    X = np.einsum("pilm,pimb->pilb", A, D)
    return np.einsum("pila,pilb->pab", D, X), np.einsum("pila,pil->pa", D, h)


def per_sample(D: np.ndarray, g: np.ndarray, seg: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """Per-sample Jacobian (S, M) from local gradients g (S, LOCAL), segments seg (S,) (-1: outside, a zero
    row) and parameter sets (S,)."""
    J = np.zeros((g.shape[0], D.shape[-1]))
    rows = np.flatnonzero(seg >= 0)
    key = np.asarray(sets)[rows] * D.shape[1] + seg[rows]
    order = np.argsort(key, kind="stable")       # the samples of each (set, segment) together
    rows, key = rows[order], key[order]
    cut = np.concatenate([[0], np.flatnonzero(np.diff(key)) + 1, [key.size]])
    for a, b in zip(cut[:-1], cut[1:]):
        if b > a:
            p, i = divmod(int(key[a]), D.shape[1])
            s = rows[a:b]
            J[s] = g[s] @ D[p, i]
    return J


PARAM_WIDTH = len(PARAM_COLUMNS)
