"""Walking kernels: one thread walks a chunk of one insertion's steps (docs/model.md, "Kernels").

Per-step arrays are time-major ``[T, B]`` (types.Steps): at every step the threads of a warp read consecutive
addresses. A thread keeps its segment's SegmentRecord and its curvature cell in registers and walks the
segment index from the previous step (depth is continuous), reloading only at a crossing: a step reads
12 bytes (depth, velocity, angle) and, in a forward pass, writes 4 (the force).

Kernels (each with its launcher below it), all through forcelaw.force_law / force_law_grad:
  walk_forces_kernel        every force component per step (views, simulate, diagnostics)
  walk_force_kernel         the total force alone (calibration residuals, benchmarks)
  walk_gauss_newton_kernel  per segment: sum w g g^T and sum w r g of the steps' local gradients g, and the
                            loss sum w r^2 per thread (J^T J and J^T r of a fit, chained outside: jacobian.py)
  walk_loss_grad_kernel     per segment: sum 2 w r g (the loss gradient), and the loss per thread
  walk_local_grad_kernel    each step's local gradient and segment (a per-sample Jacobian where one is needed)
Per-segment sums go to row ``p * groups + (b % per_set) % groups`` of a buffer (atomic adds only at segment
crossings; ``groups`` rows spread the threads of a warp over distinct addresses on a GPU).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout

from vascsim.kernels.forcelaw import curvature_cell, force_law, force_law_grad, in_route, walk_segment  # noqa: E402
from vascsim.kernels.types import FLAG_OUT_OF_VESSEL, LOCAL  # noqa: E402

wp.set_module_options({"enable_backward": False})


@wp.func
def curvature(m: Any, d: Any, g_cur: int, cell: Any):
    """(cell index, cell, k1, k2) at depth d: the cell is reloaded only when d left the cached one."""
    g, wg = curvature_cell(d, m.inv_ds, m.cells.shape[0])
    c = cell
    if g != g_cur:
        c = m.cells[g]
    return g, c, c.k1_lo + wg * (c.k1_hi - c.k1_lo), c.k2_lo + wg * (c.k2_hi - c.k2_lo)


@wp.func
def chunk_of(steps: Any, c: int):
    """First and end step of chunk c."""
    t0 = c * steps.chunk
    return t0, wp.min(t0 + steps.chunk, steps.depth_m.shape[0])


@wp.func
def set_of(steps: Any, b: int, sets: int):
    """Parameter set of insertion b."""
    return (b // steps.per_set) % sets


@wp.func
def idle(steps: Any, p: int):
    """Set p is left out of this launch."""
    return steps.active.shape[0] > 0 and steps.active[p] == 0


@wp.func
def buffer_row(steps: Any, b: int, p: int, groups: int):
    """Row of the per-segment buffers that insertion b of set p adds into."""
    return p * groups + (b % steps.per_set) % groups


@wp.kernel
def walk_forces_kernel(
    # Model:
    m: Any,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    # Data out:
    out: Any,
):
    """Every output of steps t of chunk c of insertion b (thread (c, b))."""
    c, b = wp.tid()
    n = rec_in.shape[1]
    p = set_of(steps, b, ps_in.shape[0])
    ps = ps_in[p]
    length = m.seg_edges[n]
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    rec = rec_in[p, 0]
    cell = m.cells[0]
    t0, t1 = chunk_of(steps, c)
    for t in range(t0, t1):
        d = steps.depth_m[t, b]
        v = steps.velocity_m_s[t, b]
        ang = steps.angle_rad[t, b]
        if in_route(d, v, ang, length):
            i = walk_segment(d, m.seg_edges, n, i)
            if i != cur:
                cur = i
                rec = rec_in[p, i]
            g_cur, cell, k1, k2 = curvature(m, d, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law(m.mode, ps, rec, i, n, d, v, ang, k1, k2)
            out.segment[t, b] = i
            out.flags[t, b] = flags
            out.resistance_Pa_s_m3[t, b] = rec.resistance_Pa_s_m3
            out.total_resistance_Pa_s_m3[t, b] = rec.total_resistance_Pa_s_m3
            out.blood_velocity_m_s[t, b] = rec.blood_velocity_m_s
            out.relative_velocity_m_s[t, b] = vrel
            out.drag_N[t, b] = drag
            out.shear_N[t, b] = shear
            out.contact_N[t, b] = contact
            out.contact_normal_N[t, b] = fn
            out.force_N[t, b] = f
        else:   # outside the route or NaN input: zeros (the output arrays start zeroed), flagged
            out.segment[t, b] = -1
            out.flags[t, b] = FLAG_OUT_OF_VESSEL


def launch_walk_forces(m, ps, rec, steps, out, threads):
    """Run walk_forces_kernel over ``threads`` = (chunks, B)."""
    wp.launch(walk_forces_kernel, dim=threads, inputs=[m, ps, rec, steps], outputs=[out], device=ps.device)


@wp.kernel
def walk_force_kernel(
    # Model:
    m: Any,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    # Data out:
    force_out: wp.array2d(dtype=Any),
):
    """force_out[t, b], the total force, for steps t of chunk c of insertion b (16 bytes a step)."""
    c, b = wp.tid()
    n = rec_in.shape[1]
    p = set_of(steps, b, ps_in.shape[0])
    if idle(steps, p):
        return
    ps = ps_in[p]
    length = m.seg_edges[n]
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    rec = rec_in[p, 0]
    cell = m.cells[0]
    t0, t1 = chunk_of(steps, c)
    for t in range(t0, t1):
        d = steps.depth_m[t, b]
        v = steps.velocity_m_s[t, b]
        ang = steps.angle_rad[t, b]
        f = type(length)(0.0)
        if in_route(d, v, ang, length):
            i = walk_segment(d, m.seg_edges, n, i)
            if i != cur:
                cur = i
                rec = rec_in[p, i]
            g_cur, cell, k1, k2 = curvature(m, d, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law(m.mode, ps, rec, i, n, d, v, ang, k1, k2)
        force_out[t, b] = f


def launch_walk_force(m, ps, rec, steps, force, threads):
    """Run walk_force_kernel over ``threads`` = (chunks, B)."""
    wp.launch(walk_force_kernel, dim=threads, inputs=[m, ps, rec, steps], outputs=[force], device=ps.device)


@wp.func
def fit_step(m: Any, steps: Any, t: int, b: int, length: Any):
    """(depth, velocity, angle, measured force, weight, in route) of step t of insertion b."""
    d = steps.depth_m[t, b]
    v = steps.velocity_m_s[t, b]
    ang = steps.angle_rad[t, b]
    wt = type(length)(1.0)
    if steps.weight.shape[0] > 0:
        wt = steps.weight[t, b]
    return d, v, ang, steps.force_N[t, b], wt, in_route(d, v, ang, length)


@wp.kernel
def walk_gauss_newton_kernel(
    # Model:
    m: Any,
    groups: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    # Data out:
    jtj_out: wp.array2d(dtype=Any),
    jtr_out: wp.array2d(dtype=Any),
    loss_out: wp.array2d(dtype=Any),
):
    """Gauss-Newton pieces of chunk c of insertion b, r = F - F_measured: jtj_out[row, i] += sum w g g^T and
    jtr_out[row, i] += sum w r g over its steps in segment i (g the local gradient), loss_out[c, b] = sum w r^2
    (a step outside the route has F = 0 and g = 0)."""
    c, b = wp.tid()
    n = rec_in.shape[1]
    p = b // steps.per_set
    row = buffer_row(steps, b, p, groups)
    ps = ps_in[p]
    length = m.seg_edges[n]
    zero = type(length)(0.0)
    if idle(steps, p):
        loss_out[c, b] = zero
        return
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    rec = rec_in[p, 0]
    cell = m.cells[0]
    A = wp.matrix(shape=(wp.static(LOCAL), wp.static(LOCAL)), dtype=type(length))
    h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
    loss = zero
    t0, t1 = chunk_of(steps, c)
    for t in range(t0, t1):
        d, v, ang, fm, wt, ok = fit_step(m, steps, t, b, length)
        if not ok:
            loss = loss + wt * fm * fm
        else:
            i = walk_segment(d, m.seg_edges, n, i)
            if i != cur:
                if cur >= 0:
                    wp.atomic_add(jtj_out, row, cur, A)
                    wp.atomic_add(jtr_out, row, cur, h)
                cur = i
                rec = rec_in[p, i]
                A = wp.matrix(shape=(wp.static(LOCAL), wp.static(LOCAL)), dtype=type(length))
                h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
            g_cur, cell, k1, k2 = curvature(m, d, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, i, n, d, v, ang, k1, k2)
            r = f - fm
            loss = loss + wt * r * r
            A = A + wt * wp.outer(g, g)
            h = h + (wt * r) * g
    if cur >= 0:
        wp.atomic_add(jtj_out, row, cur, A)
        wp.atomic_add(jtr_out, row, cur, h)
    loss_out[c, b] = loss


def launch_walk_gauss_newton(m, ps, rec, steps, threads, groups, types):
    """(jtj (P * groups, N) local matrices, jtr (P * groups, N) local vectors, loss (chunks, B))."""
    P, n = rec.shape
    dev = ps.device
    jtj = wp.zeros((P * groups, n), dtype=types.local_mat, device=dev)
    jtr = wp.zeros((P * groups, n), dtype=types.local_vec, device=dev)
    loss = wp.empty(threads, dtype=types.scalar, device=dev)
    wp.launch(walk_gauss_newton_kernel, dim=threads, inputs=[m, groups, ps, rec, steps], outputs=[jtj, jtr, loss],
              device=dev)
    return jtj, jtr, loss


@wp.kernel
def walk_loss_grad_kernel(
    # Model:
    m: Any,
    groups: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    # Data out:
    grad_out: wp.array2d(dtype=Any),
    loss_out: wp.array2d(dtype=Any),
):
    """Loss sum w (F - F_measured)^2 of chunk c of insertion b (loss_out[c, b]) and its gradient with respect
    to the local values, grad_out[row, i] += sum 2 w r g over its steps in segment i."""
    c, b = wp.tid()
    n = rec_in.shape[1]
    p = b // steps.per_set
    row = buffer_row(steps, b, p, groups)
    ps = ps_in[p]
    length = m.seg_edges[n]
    zero = type(length)(0.0)
    two = type(length)(2.0)
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    rec = rec_in[p, 0]
    cell = m.cells[0]
    h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
    loss = zero
    t0, t1 = chunk_of(steps, c)
    for t in range(t0, t1):
        d, v, ang, fm, wt, ok = fit_step(m, steps, t, b, length)
        if not ok:
            loss = loss + wt * fm * fm
        else:
            i = walk_segment(d, m.seg_edges, n, i)
            if i != cur:
                if cur >= 0:
                    wp.atomic_add(grad_out, row, cur, h)
                cur = i
                rec = rec_in[p, i]
                h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
            g_cur, cell, k1, k2 = curvature(m, d, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, i, n, d, v, ang, k1, k2)
            r = f - fm
            loss = loss + wt * r * r
            h = h + (two * wt * r) * g
    if cur >= 0:
        wp.atomic_add(grad_out, row, cur, h)
    loss_out[c, b] = loss


def launch_walk_loss_grad(m, ps, rec, steps, threads, groups, types):
    """(grad (P * groups, N) local vectors, loss (chunks, B))."""
    P, n = rec.shape
    dev = ps.device
    grad = wp.zeros((P * groups, n), dtype=types.local_vec, device=dev)
    loss = wp.empty(threads, dtype=types.scalar, device=dev)
    wp.launch(walk_loss_grad_kernel, dim=threads, inputs=[m, groups, ps, rec, steps], outputs=[grad, loss], device=dev)
    return grad, loss


@wp.kernel
def walk_local_grad_kernel(
    # Model:
    m: Any,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    # Data out:
    grad_out: wp.array2d(dtype=Any),
    segment_out: wp.array2d(dtype=wp.int32),
):
    """Each step's local gradient grad_out[t, b] and segment segment_out[t, b] (-1 outside the route)."""
    c, b = wp.tid()
    n = rec_in.shape[1]
    p = set_of(steps, b, ps_in.shape[0])
    ps = ps_in[p]
    length = m.seg_edges[n]
    i = int(-1)
    cur = int(-1)
    g_cur = int(-1)
    rec = rec_in[p, 0]
    cell = m.cells[0]
    t0, t1 = chunk_of(steps, c)
    for t in range(t0, t1):
        d = steps.depth_m[t, b]
        v = steps.velocity_m_s[t, b]
        ang = steps.angle_rad[t, b]
        segment_out[t, b] = -1
        if in_route(d, v, ang, length):
            i = walk_segment(d, m.seg_edges, n, i)
            if i != cur:
                cur = i
                rec = rec_in[p, i]
            g_cur, cell, k1, k2 = curvature(m, d, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, i, n, d, v, ang, k1, k2)
            grad_out[t, b] = g
            segment_out[t, b] = i


def launch_walk_local_grad(m, ps, rec, steps, threads, types):
    """(local gradients [T, B] (zero outside the route), segments [T, B])."""
    T, B = steps.depth_m.shape
    dev = ps.device
    g = wp.zeros((T, B), dtype=types.local_vec, device=dev)
    seg = wp.empty((T, B), dtype=wp.int32, device=dev)
    wp.launch(walk_local_grad_kernel, dim=threads, inputs=[m, ps, rec, steps], outputs=[g, seg], device=dev)
    return g, seg


def default_chunk(T: int, device) -> int:
    """Steps per thread: whole insertions on CPU (one thread anyway), chunks of 64 on a GPU (more threads in
    flight; each starts with one binary search)."""
    return T if not device.is_cuda else min(T, 64)


def threads(T: int, B: int, chunk: int) -> tuple[int, int]:
    return -(-T // chunk), B


def empty_weights(B: int, types, device):
    return wp.empty((0, B), dtype=types.scalar, device=device)
