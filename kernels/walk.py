"""Walking kernels: one thread walks a chunk of one insertion's steps (docs/model.md, "Kernels").

Per-step arrays are time-major ``[T, B]`` (types.Steps): at every step the threads of a warp read consecutive
addresses. A thread keeps its segment's SegmentRecord and its curvature cell in registers and walks the
segment index from the previous step (depth is continuous), reloading only at a crossing: a step reads
12 bytes (depth, velocity, angle) and, in a forward pass, writes 4 (the force).

Two kernels, each with its launchers below it:
  walk_forces_kernel  through forcelaw.force_law: the total force per step, or every component (views, simulate)
  walk_fit_kernel     through forcelaw.force_law_grad, with r = F - F_measured and the step's local gradient g:
                      per segment sum w r g (J^T W r; the loss gradient is twice it) and, when asked, sum w g g^T
                      (J^T W J; both chained to the parameters outside: jacobian.py), the loss sum w r^2 per
                      thread, and, when asked, g and the segment of every step (a per-sample Jacobian)
Per-segment sums go to row ``p * groups + (b % per_set) % groups`` of a buffer (atomic adds only at segment
crossings; ``groups`` rows (default_groups) spread the threads of a warp over distinct addresses on a GPU).
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout

from vascsim.kernels.forcelaw import curvature_cell, force_law, force_law_grad, in_route, walk_segment  # noqa: E402
from vascsim.kernels.launch import launch, nothing  # noqa: E402
from vascsim.kernels.types import FLAG_OUT_OF_VESSEL, LOCAL  # noqa: E402

wp.set_module_options({"enable_backward": False})


@wp.func
def thread_start(m: Any, ps_in: wp.array(dtype=Any), rec_in: wp.array2d(dtype=Any), steps: Any, p: int, c: int):
    """A thread's start: (ParamSet, record, curvature cell, segment -1 and cell -1 (none loaded yet), segment
    count, route length, first and end step of chunk c)."""
    n = rec_in.shape[1]
    t0 = c * steps.chunk
    return (ps_in[p], rec_in[p, 0], m.cells[0], int(-1), int(-1), n, m.seg_edges[n], t0,
            wp.min(t0 + steps.chunk, steps.depth_m.shape[0]))


@wp.func
def advance(m: Any, rec_in: wp.array2d(dtype=Any), p: int, d: Any, n: int, seg: int, rec: Any, g_cur: int,
            cell: Any):
    """Walk to depth d: (segment, its record, curvature cell index, cell, k1, k2); the record and the cell are
    reloaded only when d left the cached ones."""
    i = walk_segment(d, m.seg_edges, n, seg)
    r = rec
    if i != seg:
        r = rec_in[p, i]
    g, wg = curvature_cell(d, m.inv_ds, m.cells.shape[0])
    cl = cell
    if g != g_cur:
        cl = m.cells[g]
    return i, r, g, cl, cl.k1_lo + wg * (cl.k1_hi - cl.k1_lo), cl.k2_lo + wg * (cl.k2_hi - cl.k2_lo)


@wp.func
def set_of(steps: Any, b: int, sets: int):
    """Parameter set of insertion b."""
    return (b // steps.per_set) % sets


@wp.func
def column(steps: Any, b: int, p: int):
    """The data column thread b of set p reads (Steps.block)."""
    if steps.block.shape[0] == 0:
        return b
    return steps.block[p] * steps.per_set + b % steps.per_set


@wp.func
def idle(steps: Any, p: int):
    """Set p is left out of this launch."""
    return steps.active.shape[0] > 0 and steps.active[p] == 0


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
    """Outputs of steps t of chunk c of insertion b (thread (c, b)): out.force_N[t, b] always, every other
    component when out.segment has rows (a full rollout). Outside the route: 0, flagged."""
    c, b = wp.tid()
    p = set_of(steps, b, ps_in.shape[0])
    if idle(steps, p):
        return
    full = out.segment.shape[0] > 0
    col = column(steps, b, p)
    ps, rec, cell, seg, g_cur, n, length, t0, t1 = thread_start(m, ps_in, rec_in, steps, p, c)
    for t in range(t0, t1):
        d = steps.depth_m[t, col]
        v = steps.velocity_m_s[t, col]
        ang = steps.angle_rad[t, col]
        if not in_route(d, v, ang, length):
            out.force_N[t, b] = type(length)(0.0)
            if full:
                out.segment[t, b] = -1
                out.flags[t, b] = FLAG_OUT_OF_VESSEL
        else:
            seg, rec, g_cur, cell, k1, k2 = advance(m, rec_in, p, d, n, seg, rec, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law(m.mode, ps, rec, seg, n, d, v, ang, k1, k2)
            out.force_N[t, b] = f
            if full:
                out.segment[t, b] = seg
                out.flags[t, b] = flags
                out.resistance_Pa_s_m3[t, b] = rec.resistance_Pa_s_m3
                out.total_resistance_Pa_s_m3[t, b] = rec.total_resistance_Pa_s_m3
                out.blood_velocity_m_s[t, b] = rec.blood_velocity_m_s
                out.relative_velocity_m_s[t, b] = vrel
                out.drag_N[t, b] = drag
                out.shear_N[t, b] = shear
                out.contact_N[t, b] = contact
                out.contact_normal_N[t, b] = fn


def launch_walk_forces(m, ps, rec, steps, out, threads):
    """Every output into the StepOutputs ``out`` (arrays [T, B], zeroed) over ``threads`` = (chunks, B)."""
    launch(walk_forces_kernel, dim=threads, inputs=[m, ps, rec, steps], outputs=[out], device=ps.device)


def launch_walk_force(m, ps, rec, steps, force, threads, types):
    """The total force alone into ``force`` [T, B] (16 bytes a step)."""
    out = types.StepOutputs()
    B = force.shape[1]
    for name in ("segment", "flags"):
        setattr(out, name, nothing((0, B), wp.int32, force.device))
    for name in ("resistance_Pa_s_m3", "total_resistance_Pa_s_m3", "blood_velocity_m_s", "relative_velocity_m_s",
                 "drag_N", "shear_N", "contact_N", "contact_normal_N"):
        setattr(out, name, nothing((0, B), types.scalar, force.device))
    out.force_N = force
    launch_walk_forces(m, ps, rec, steps, out, threads)


# the sample averaging's taps a thread of walk_record_kernel keeps in registers (a longer window: on the host)
RECORD_TAPS = 16


@wp.kernel
def walk_record_kernel(
    # Model:
    m: Any,
    every: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    sensor_in: wp.array2d(dtype=Any),
    # Data out:
    force_out: wp.array2d(dtype=Any),
):
    """What a force sensor records of insertion b (thread (0, b); Steps.chunk the whole insertion): the model
    force F at ``every`` steps per sample interval through a first-order lag (first-order hold: z_t = b0 F_t +
    (b1 F_{t-1} + a z_{t-1}), settled at the start) and sample averaging (y = sum_k h_k z_{t-k}, before the
    first step its value), written at every ``every``-th step: force_out[t // every, b]. sensor_in[b] = (b0, b1,
    a, h_0 .. h_{RECORD_TAPS - 1}); no lag: (1, 0, 0); no averaging: h = (1, 0, ...). The same arithmetic as
    calib/sensor.py's apply_filter."""
    c, b = wp.tid()
    p = set_of(steps, b, ps_in.shape[0])
    col = column(steps, b, p)
    ps, rec, cell, seg, g_cur, n, length, t0, t1 = thread_start(m, ps_in, rec_in, steps, p, c)
    zero = type(length)(0.0)
    b0 = sensor_in[b, 0]
    b1 = sensor_in[b, 1]
    a = sensor_in[b, 2]
    ring = wp.vector(length=wp.static(RECORD_TAPS), dtype=type(length))
    x_prev = zero
    z = zero
    for t in range(t0, t1):
        d = steps.depth_m[t, col]
        v = steps.velocity_m_s[t, col]
        ang = steps.angle_rad[t, col]
        f = zero
        if in_route(d, v, ang, length):
            seg, rec, g_cur, cell, k1, k2 = advance(m, rec_in, p, d, n, seg, rec, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law(m.mode, ps, rec, seg, n, d, v, ang, k1, k2)
        if t == t0:      # settled: every earlier value equals the first
            x_prev = f
            z = f
            for k in range(wp.static(RECORD_TAPS)):
                ring[k] = f
        z = b0 * f + (b1 * x_prev + a * z)
        x_prev = f
        pos = t % wp.static(RECORD_TAPS)
        ring[pos] = z
        if t % every == every - 1:
            acc = sensor_in[b, 3] * z
            for k in range(1, wp.static(RECORD_TAPS)):
                hk = sensor_in[b, 3 + k]
                if hk != zero:
                    acc = acc + hk * ring[(pos - k + wp.static(RECORD_TAPS)) % wp.static(RECORD_TAPS)]
            force_out[t // every, b] = acc


def launch_walk_record(m, ps, rec, steps, sensor, every, out, threads):
    """The recorded force at the samples into ``out`` [T, threads] (walk_record_kernel) over ``threads`` =
    (1, B): the inputs [T every, B], ``sensor`` [B, 3 + RECORD_TAPS]."""
    launch(walk_record_kernel, dim=threads, inputs=[m, every, ps, rec, steps, sensor], outputs=[out],
           device=ps.device)


@wp.func
def chain_row(u: Any, dm_in: wp.array3d(dtype=Any), i: int, j: int):
    """Component j of the local vector u chained to the fitted parameters by segment i's dm_in[i] (LOCAL, n);
    the zero entries of u skipped."""
    zero = type(u[0])(0.0)
    acc = zero
    for l in range(wp.static(LOCAL)):
        if u[l] != zero:
            acc = acc + u[l] * dm_in[i, l, j]
    return acc


@wp.kernel
def walk_lag_jacobian_kernel(
    # Model:
    m: Any,
    every: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    sensor_in: wp.array2d(dtype=Any),
    dm_in: wp.array3d(dtype=Any),
    # Data out:
    carry_out: wp.array2d(dtype=Any),
    jac_out: wp.array3d(dtype=Any),
):
    """The Jacobian of what a lagged sensor records, forward mode, of insertion b (thread (0, b); Steps.chunk
    the whole insertion): the model force's local gradients g at ``every`` steps per sample interval through
    the first-order lag z_t = b0 x_t + (b1 x_{t-1} + a z_{t-1}) (sensor_in[b] = (b0, b1, a, ...), settled at the
    start), chained to the n fitted parameters by dm_in [N, LOCAL, n] (the segments' D_i times d rows / d theta)
    and written at the samples: jac_out[t // every, b, :]. The state is kept in the local basis of the segment
    the tip is in (u: 20 values a step) plus, in the fitted basis, what earlier segments left (carry_out[b],
    decaying by a a step: updated only at the samples and at segment changes)."""
    c, b = wp.tid()
    p = set_of(steps, b, ps_in.shape[0])
    col = column(steps, b, p)
    ps, rec, cell, seg, g_cur, n, length, t0, t1 = thread_start(m, ps_in, rec_in, steps, p, c)
    zero = type(length)(0.0)
    b0 = sensor_in[b, 0]
    b1 = sensor_in[b, 1]
    a = sensor_in[b, 2]
    nfit = dm_in.shape[2]
    u = wp.vector(length=wp.static(LOCAL), dtype=type(length))
    g_prev = wp.vector(length=wp.static(LOCAL), dtype=type(length))
    cur = int(-1)           # the segment of u's basis
    t_carry = t0            # the step the carry was last brought up to date at
    for j in range(nfit):
        carry_out[b, j] = zero
    for t in range(t0, t1):
        d = steps.depth_m[t, col]
        v = steps.velocity_m_s[t, col]
        ang = steps.angle_rad[t, col]
        g = wp.vector(length=wp.static(LOCAL), dtype=type(length))
        i = int(-1)
        if in_route(d, v, ang, length):
            seg, rec, g_cur, cell, k1, k2 = advance(m, rec_in, p, d, n, seg, rec, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, seg, n, d, v, ang, k1,
                                                                         k2)
            i = seg
        if t == t0:         # settled: every earlier value equals the first
            u = g
            g_prev = g
            cur = i
        if i >= 0 and i != cur:
            # a new segment: what u holds (its last step included) moves to the carry in the fitted basis
            w_ = b1 * g_prev + a * u
            fac = wp.pow(a, type(length)(t - 1 - t_carry))
            for j in range(nfit):
                x = fac * carry_out[b, j] * a
                if cur >= 0:
                    x = x + chain_row(w_, dm_in, cur, j)
                carry_out[b, j] = x
            t_carry = t
            u = b0 * g
            cur = i
        else:
            u = b0 * g + (b1 * g_prev + a * u)
        g_prev = g
        if t % every == every - 1:
            fac = wp.pow(a, type(length)(t - t_carry))
            for j in range(nfit):
                x = fac * carry_out[b, j]
                carry_out[b, j] = x
                if cur >= 0:
                    x = x + chain_row(u, dm_in, cur, j)
                jac_out[t // every, b, j] = x
            t_carry = t


@wp.kernel
def walk_window_jacobian_kernel(
    # Model:
    m: Any,
    every: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    sensor_in: wp.array2d(dtype=Any),
    dm_in: wp.array3d(dtype=Any),
    # Data out:
    ring_out: wp.array2d(dtype=Any),
    ring_segment_out: wp.array2d(dtype=wp.int32),
    jac_out: wp.array3d(dtype=Any),
):
    """The Jacobian of what an averaging sensor records (no lag), forward mode, of insertion b (thread (0, b);
    Steps.chunk the whole insertion): at each sample, sum_k h_k g_{t-k} over the last RECORD_TAPS steps' local
    gradients (sensor_in[b, 3 + k] = h_k; before the first step its value), the taps of one segment summed in
    its local basis and chained once by dm_in [N, LOCAL, n]: jac_out[t // every, b, :]. ring_out /
    ring_segment_out [B, RECORD_TAPS]: the last steps' gradients and segments (scratch)."""
    c, b = wp.tid()
    p = set_of(steps, b, ps_in.shape[0])
    col = column(steps, b, p)
    ps, rec, cell, seg, g_cur, n, length, t0, t1 = thread_start(m, ps_in, rec_in, steps, p, c)
    zero = type(length)(0.0)
    nfit = dm_in.shape[2]
    for t in range(t0, t1):
        d = steps.depth_m[t, col]
        v = steps.velocity_m_s[t, col]
        ang = steps.angle_rad[t, col]
        g = wp.vector(length=wp.static(LOCAL), dtype=type(length))
        i = int(-1)
        if in_route(d, v, ang, length):
            seg, rec, g_cur, cell, k1, k2 = advance(m, rec_in, p, d, n, seg, rec, g_cur, cell)
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, seg, n, d, v, ang, k1,
                                                                         k2)
            i = seg
        if t == t0:      # settled: every earlier value equals the first
            for k in range(wp.static(RECORD_TAPS)):
                ring_out[b, k] = g
                ring_segment_out[b, k] = i
        pos = t % wp.static(RECORD_TAPS)
        ring_out[b, pos] = g
        ring_segment_out[b, pos] = i
        if t % every == every - 1:
            row = t // every
            for j in range(nfit):
                jac_out[row, b, j] = zero
            acc = wp.vector(length=wp.static(LOCAL), dtype=type(length))
            run = int(-1)
            for k in range(wp.static(RECORD_TAPS)):
                hk = sensor_in[b, 3 + k]
                if hk != zero:
                    q = (pos - k + wp.static(RECORD_TAPS)) % wp.static(RECORD_TAPS)
                    sk = ring_segment_out[b, q]
                    if sk != run:
                        if run >= 0:
                            for j in range(nfit):
                                jac_out[row, b, j] = jac_out[row, b, j] + chain_row(acc, dm_in, run, j)
                        acc = wp.vector(length=wp.static(LOCAL), dtype=type(length))
                        run = sk
                    acc = acc + hk * ring_out[b, q]
            if run >= 0:
                for j in range(nfit):
                    jac_out[row, b, j] = jac_out[row, b, j] + chain_row(acc, dm_in, run, j)


def launch_walk_window_jacobian(m, ps, rec, steps, sensor, dm, every, ring, ring_segment, out, threads):
    """The averaging sensor's Jacobian at the samples into ``out`` [T, threads, n] (walk_window_jacobian_kernel)
    over ``threads`` = (1, B): inputs [T every, B], ``sensor`` [B, 3 + RECORD_TAPS], ``dm`` [N, LOCAL, n],
    ``ring`` / ``ring_segment`` [B, RECORD_TAPS] scratch."""
    launch(walk_window_jacobian_kernel, dim=threads, inputs=[m, every, ps, rec, steps, sensor, dm],
           outputs=[ring, ring_segment, out], device=ps.device)


def launch_walk_lag_jacobian(m, ps, rec, steps, sensor, dm, every, carry, out, threads):
    """The lagged sensor's Jacobian at the samples into ``out`` [T, threads, n] (walk_lag_jacobian_kernel) over
    ``threads`` = (1, B): inputs [T every, B], ``sensor`` [B, 3 + ...], ``dm`` [N, LOCAL, n], ``carry`` [B, n]
    scratch."""
    launch(walk_lag_jacobian_kernel, dim=threads, inputs=[m, every, ps, rec, steps, sensor, dm],
           outputs=[carry, out], device=ps.device)


@wp.kernel
def walk_fit_kernel(
    # Model:
    m: Any,
    groups: int,
    # Data in:
    ps_in: wp.array(dtype=Any),
    rec_in: wp.array2d(dtype=Any),
    steps: Any,
    extra_in: wp.array3d(dtype=Any),
    # Data out:
    jtj_out: wp.array2d(dtype=Any),
    jtr_out: wp.array2d(dtype=Any),
    loss_out: wp.array2d(dtype=Any),
    grad_out: wp.array2d(dtype=Any),
    segment_out: wp.array2d(dtype=wp.int32),
    jtx_out: wp.array3d(dtype=Any),
):
    """The fit's pieces of chunk c of insertion b, r = F - F_measured (0 without a measured force), g the step's
    local gradient: jtr_out[row, i] += sum w r g and, if jtj_out has rows, jtj_out[row, i] += sum w g g^T over
    its steps in segment i; loss_out[c, b] = sum w r^2; if grad_out has rows, grad_out[t, b] = g and
    segment_out[t, b] = i (-1 outside the route, where F = 0 and g = 0); for each of the Q per-step columns
    extra_in [Q, T, B] (columns of the residual's Jacobian outside the model force, e.g. a sensor's offset
    drift), jtx_out[b, i, q] += sum w x_q g over the steps in segment i (their products with the model's)."""
    c, b = wp.tid()
    p = b // steps.per_set
    row = p * groups + (b % steps.per_set) % groups
    col = column(steps, b, p)
    ps, rec, cell, seg, g_cur, n, length, t0, t1 = thread_start(m, ps_in, rec_in, steps, p, c)
    zero = type(length)(0.0)
    A = wp.matrix(shape=(wp.static(LOCAL), wp.static(LOCAL)), dtype=type(length))
    h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
    loss = zero
    normal = jtj_out.shape[0] > 0
    per_step = grad_out.shape[0] > 0
    measured = steps.force_N.shape[0] > 0
    weighted = steps.weight.shape[0] > 0
    if idle(steps, p):
        t1 = t0
    for t in range(t0, t1):
        d = steps.depth_m[t, col]
        v = steps.velocity_m_s[t, col]
        ang = steps.angle_rad[t, col]
        fm = zero
        if measured:
            fm = steps.force_N[t, col]
        wt = type(length)(1.0)
        if weighted:
            wt = steps.weight[t, col]
        if not in_route(d, v, ang, length):
            loss = loss + wt * fm * fm
            if per_step:
                segment_out[t, b] = -1
        else:
            prev = seg
            seg, rec, g_cur, cell, k1, k2 = advance(m, rec_in, p, d, n, seg, rec, g_cur, cell)
            if seg != prev and prev >= 0:
                wp.atomic_add(jtr_out, row, prev, h)
                h = wp.vector(length=wp.static(LOCAL), dtype=type(length))
                if normal:
                    wp.atomic_add(jtj_out, row, prev, A)
                    A = wp.matrix(shape=(wp.static(LOCAL), wp.static(LOCAL)), dtype=type(length))
            f, drag, shear, contact, fn, vrel, flags, g = force_law_grad(m.mode, ps, rec, seg, n, d, v, ang, k1, k2)
            r = f - fm
            loss = loss + wt * r * r
            h = h + (wt * r) * g
            if normal:   # the upper triangle, rows of zero derivative skipped (most steps touch no wall)
                for ia in range(wp.static(LOCAL)):
                    ga = wt * g[ia]
                    if ga != zero:
                        for ib in range(ia, wp.static(LOCAL)):
                            A[ia, ib] = A[ia, ib] + ga * g[ib]
            if per_step:
                grad_out[t, b] = g
                segment_out[t, b] = seg
            for q in range(extra_in.shape[0]):
                xq = extra_in[q, t, col]
                if xq != zero:
                    wp.atomic_add(jtx_out, b, seg, q, (wt * xq) * g)
    if seg >= 0:
        wp.atomic_add(jtr_out, row, seg, h)
        if normal:
            wp.atomic_add(jtj_out, row, seg, A)
    loss_out[c, b] = loss


def _fit_launch(m, ps, rec, steps, threads, groups, types, normal, per_step, extra=None):
    P, n = rec.shape
    dev = ps.device
    T, B = steps.depth_m.shape[0], threads[1]
    if extra is None:
        extra = nothing((0, T, steps.depth_m.shape[1]), types.scalar, dev)
    Q = extra.shape[0]
    jtx = (wp.zeros((B, n, Q), dtype=types.local_vec, device=dev) if Q
           else nothing((0, n, 0), types.local_vec, dev))
    jtj = (wp.zeros((P * groups, n), dtype=types.local_mat, device=dev) if normal
           else nothing((0, n), types.local_mat, dev))
    jtr = wp.zeros((P * groups, n), dtype=types.local_vec, device=dev)
    loss = wp.empty(threads, dtype=types.scalar, device=dev)
    g = wp.zeros((T, B), dtype=types.local_vec, device=dev) if per_step else nothing((0, B), types.local_vec, dev)
    seg = wp.empty((T, B), dtype=wp.int32, device=dev) if per_step else nothing((0, B), wp.int32, dev)
    launch(walk_fit_kernel, dim=threads, inputs=[m, groups, ps, rec, steps, extra],
           outputs=[jtj, jtr, loss, g, seg, jtx], device=dev)
    return jtj, jtr, loss, g, seg, jtx


def launch_walk_gauss_newton(m, ps, rec, steps, threads, groups, types, extra=None):
    """(J^T W J sums (P * groups, N) local matrices, J^T W r sums (P * groups, N) local vectors, loss (chunks, B));
    with ``extra`` [Q, T, B] per-step columns also their sums (threads, N, Q) local vectors (walk_fit_kernel)."""
    out = _fit_launch(m, ps, rec, steps, threads, groups, types, True, False, extra)
    return out[:3] if extra is None else (*out[:3], out[5])


def launch_walk_loss_grad(m, ps, rec, steps, threads, groups, types):
    """(loss gradient sums 2 sum w r g (P * groups, N) local vectors, loss (chunks, B))."""
    _, jtr, loss, _, _, _ = _fit_launch(m, ps, rec, steps, threads, groups, types, False, False)
    return jtr, loss


def launch_walk_local_grad(m, ps, rec, steps, threads, types):
    """(local gradients [T, B] (zero outside the route), segments [T, B])."""
    return _fit_launch(m, ps, rec, steps, threads, 1, types, False, True)[3:5]


def default_groups(per_set: int, device) -> int:
    """Buffer rows per parameter set for the per-segment sums: one on CPU; 32 on a GPU (the threads of a warp,
    consecutive insertions, add into distinct rows; other warps meet them only at segment crossings), few
    enough that the sums come back to the host in a few MB."""
    return min(per_set, 32) if device.is_cuda else 1


def default_chunk(T: int, device) -> int:
    """Steps per thread: whole insertions on CPU (one thread anyway), chunks of 64 on a GPU (more threads in
    flight; each starts with one binary search)."""
    return T if not device.is_cuda else min(T, 64)


def threads(T: int, B: int, chunk: int) -> tuple[int, int]:
    """(chunks, threads along the insertions) of a launch."""
    return -(-T // chunk), B

