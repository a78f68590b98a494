"""rerun recordings of vessels, models, simulations and sessions (entity paths below ``/vessel``,
``/catheter``, ``/forces``, ``/resistance``, ``/events``; timelines ``step`` (sequence) and ``time``
(console time, a duration)). Nothing is sent anywhere: recordings are saved to .rrd files or shown in a
locally spawned viewer whose analytics are switched off first."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("RERUN_TELEMETRY", "0")


def _rr():
    import rerun as rr

    return rr


def disable_viewer_analytics() -> None:
    """rerun's viewer collects anonymous usage data unless told not to: tell it (once per user)."""
    try:
        subprocess.run([sys.executable, "-m", "rerun", "analytics", "disable"], capture_output=True, timeout=20)
    except Exception:
        pass


def colormap(x: np.ndarray) -> np.ndarray:
    """A blue -> green -> yellow ramp (viridis-like) of values scaled to [0, 1], as uint8 RGB."""
    x = np.clip(np.nan_to_num(x), 0.0, 1.0)
    stops = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)
    pos = x * (len(stops) - 1)
    i = np.minimum(pos.astype(int), len(stops) - 2)
    w = (pos - i)[:, None]
    return (stops[i] * (1 - w) + stops[i + 1] * w).astype(np.uint8)


def tube_mesh(vessel, values=None, ring: int = 24, per_segment: int = 4):
    """Triangles of the segmented vessel (a cylinder per segment, on the centreline) and vertex colours."""
    v = vessel
    n = v.segment_count
    s = np.concatenate([[v.segment_start_m[i] + v.segment_length_m[i] * (k + 0.5) / per_segment
                         for k in range(per_segment)] for i in range(n)])
    seg = np.repeat(np.arange(n), per_segment)
    c = np.stack([np.interp(s, v.centreline_s_m, v.centreline_m[:, j]) for j in range(3)], 1)
    nn = np.stack([np.interp(s, v.centreline_s_m, v.normal[:, j]) for j in range(3)], 1)
    bb = np.stack([np.interp(s, v.centreline_s_m, v.binormal[:, j]) for j in range(3)], 1)
    phi = np.linspace(0, 2 * math.pi, ring, endpoint=False)
    r = v.segment_radius_m[seg]
    verts = c[:, None, :] + r[:, None, None] * (np.cos(phi)[None, :, None] * nn[:, None, :]
                                                + np.sin(phi)[None, :, None] * bb[:, None, :])
    k = len(s)
    idx = np.arange(k * ring).reshape(k, ring)
    a0, a1, b0, b1 = idx[:-1], np.roll(idx[:-1], -1, 1), idx[1:], np.roll(idx[1:], -1, 1)
    faces = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    vals = v.segment_radius_m if values is None else np.asarray(values, dtype=float)
    lo, hi = float(np.min(vals)), float(np.max(vals))
    col = colormap((vals[seg] - lo) / (hi - lo + 1e-30))
    return verts.reshape(-1, 3), faces, np.repeat(col, ring, axis=0)


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="Vessel and catheter", origin="/", contents=["/vessel/**", "/catheter/**",
                                                                                   "/events/**"]),
            rrb.Vertical(
                rrb.TimeSeriesView(name="Physical force components (N)", origin="/forces/physical"),
                rrb.TimeSeriesView(name="Rendered force (N)", origin="/forces/rendered"),
                rrb.BarChartView(name="Resistance per segment (Pa s/m^3)", origin="/resistance"),
                row_shares=[3, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def log_vessel(vessel, viscosity_Pa_s: float = 3.5e-3, values=None, label="radius_m"):
    rr = _rr()
    verts, faces, cols = tube_mesh(vessel, values)
    rr.log("vessel/mesh", rr.Mesh3D(vertex_positions=verts, triangle_indices=faces, vertex_colors=cols), static=True)
    rr.log("vessel/centreline", rr.LineStrips3D([vessel.centreline_m], colors=[[200, 200, 200]]), static=True)
    mids = vessel.segment_start_m + 0.5 * vessel.segment_length_m
    pts = np.stack([np.interp(mids, vessel.centreline_s_m, vessel.centreline_m[:, j]) for j in range(3)], 1)
    rr.log("vessel/segments", rr.Points3D(pts, radii=0.0004, labels=[f"S{i + 1}" for i in range(vessel.segment_count)],
                                           show_labels=False), static=True)
    rr.log("resistance", rr.BarChart(vessel.poiseuille_resistance(viscosity_Pa_s)), static=True)
    rr.log("vessel/info", rr.TextDocument(
        f"{vessel.segment_count} segments, route {vessel.route_length_m * 1e3:.1f} mm; colour: {label}, "
        f"{np.min(values if values is not None else vessel.segment_radius_m):.4g} (blue) .. "
        f"{np.max(values if values is not None else vessel.segment_radius_m):.4g} (yellow)"), static=True)


def _point_at(vessel, d):
    return np.stack([np.interp(d, vessel.centreline_s_m, vessel.centreline_m[:, j]) for j in range(3)], -1)


def log_trace(vessel, time_s, depth_m, components: dict, rendered=None, tip_radius_m=1.25e-3, max_points=5000):
    """One insertion over time: tip ball, catheter, each force component, contact events."""
    rr = _rr()
    n = len(depth_m)
    stride = max(1, n // max_points)
    sel = np.arange(0, n, stride)
    t = np.asarray(time_s)[sel]
    d = np.clip(np.nan_to_num(np.asarray(depth_m)[sel]), 0, vessel.route_length_m)
    idx = [rr.TimeColumn("step", sequence=sel), rr.TimeColumn("time", duration=t)]
    for name, val in components.items():
        rr.send_columns(f"forces/physical/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(val)[sel]))
    if rendered is not None:
        rr.send_columns("forces/rendered/force_N", indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(rendered)[sel]))
    tip = _point_at(vessel, d)
    rr.send_columns("catheter/tip", indexes=idx,
                    columns=rr.Points3D.columns(positions=tip, radii=np.full(len(sel), tip_radius_m)))
    rr.send_columns("catheter/depth_m", indexes=idx, columns=rr.Scalars.columns(scalars=d))
    if "contact_N" in components:
        c = np.asarray(components["contact_N"])[sel]
        on = np.flatnonzero(np.abs(c) > 0)
        if on.size:
            rr.send_columns("events/contact", indexes=[rr.TimeColumn("step", sequence=sel[on]),
                                                       rr.TimeColumn("time", duration=t[on])],
                            columns=rr.Points3D.columns(positions=tip[on], radii=np.full(on.size, 2 * tip_radius_m),
                                                        colors=np.tile([[230, 60, 40]], (on.size, 1))))
    # the catheter body: the centreline up to the tip, at a bounded number of instants
    for k in np.linspace(0, len(sel) - 1, min(len(sel), 200)).astype(int):
        rr.set_time("step", sequence=int(sel[k]))
        rr.set_time("time", duration=float(t[k]))
        s = np.linspace(0, d[k], 40)
        rr.log("catheter/body", rr.LineStrips3D([_point_at(vessel, s)], colors=[[240, 240, 255]], radii=0.0004))


def view_file(path, *, vessel_path=None, save=None, insertion=0, serve_web=False):
    """Build a recording from any vascsim file; save it (``save``) or show it in a local viewer."""
    rr = _rr()
    from vascsim.core.errors import InputError
    from vascsim.core.jsonio import read_json
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.vessel import VesselModel

    p = Path(path)
    rr.init("vascsim", spawn=False)
    if save:
        rr.save(str(save), default_blueprint=blueprint())
    else:
        disable_viewer_analytics()
        if serve_web:
            rr.serve_web_viewer(open_browser=False)
        else:
            rr.spawn(default_blueprint=blueprint())
    vessel = VesselModel.load(vessel_path) if vessel_path else None
    if p.suffix == ".json":
        doc = read_json(p)
        fmt = doc.get("format") if isinstance(doc, dict) else None
        if fmt == "vascsim.vessel":
            vessel = VesselModel.from_dict(doc, file=str(p))
            log_vessel(vessel)
        elif fmt == "vascsim.model":
            m = CalibratedModel.from_dict(doc, file=str(p))
            vessel = m.vessel
            log_vessel(vessel, m.params.viscosity_Pa_s)
            if m.fit:
                rr.log("vessel/fit", rr.TextDocument(
                    "\n".join(f"{k}: {v['estimate']:.5g} +- {v['std_error'] if v['std_error'] is None else format(v['std_error'], '.3g')}"
                              for k, v in m.fit["estimates"].items())), static=True)
        else:
            raise InputError(f"not a vascsim vessel or model file (format {fmt!r})", file=str(p))
    elif p.suffix == ".npz":
        if vessel is None:
            raise InputError("a simulation output needs --vessel vessel.json", field="--vessel")
        with np.load(p, allow_pickle=False) as z:  # never unpickle
            b = min(insertion, z["depth_m"].shape[0] - 1)
            comps = {k: z[k][b] for k in ("drag_N", "shear_N", "contact_N", "force_N") if k in z}
            t = z["time_s"][b] if "time_s" in z else np.arange(z["depth_m"].shape[1]) * 1e-3
            log_vessel(vessel)
            log_trace(vessel, t, z["depth_m"][b], comps)
    elif p.suffix == ".csv":
        from vascsim.core.session import read_session

        s = read_session(p, require_force=False)
        comps = {k: s.extra[k] for k in ("drag_N", "shear_N", "contact_N", "physical_force_N") if k in s.extra}
        rendered = s.force_N
        if vessel is not None:
            log_vessel(vessel)
            log_trace(vessel, s.time_s, s.depth_m, comps or {"force_N": s.force_N}, rendered if comps else None)
        else:
            idx = [rr.TimeColumn("step", sequence=np.arange(len(s))), rr.TimeColumn("time", duration=s.time_s)]
            if s.force_N is not None:
                rr.send_columns("forces/rendered/force_N", indexes=idx, columns=rr.Scalars.columns(scalars=s.force_N))
            rr.send_columns("catheter/depth_m", indexes=idx, columns=rr.Scalars.columns(scalars=s.depth_m))
            for k, val in comps.items():
                rr.send_columns(f"forces/physical/{k}", indexes=idx, columns=rr.Scalars.columns(scalars=val))
    else:
        raise InputError("view reads vessel.json, model.json, forces.npz or a session CSV", file=str(p))
    rr.disconnect() if hasattr(rr, "disconnect") else None
    return save


def _live_process(shared, vessel_doc, period, save):
    """The viewer side of LiveView, in its own process: rerun's logging never holds the server's GIL."""
    import time

    from vascsim.core.vessel import VesselModel

    try:
        os.nice(10)  # the view yields the CPU to the real-time loop
    except OSError:
        pass
    rr = _rr()
    vessel = VesselModel.from_dict(vessel_doc, verify=False)
    rr.init("vascsim_serve", spawn=False)
    if save:
        rr.save(str(save), default_blueprint=blueprint())
    else:
        disable_viewer_analytics()
        rr.spawn(default_blueprint=blueprint())
    log_vessel(vessel)
    last = -1.0
    while shared[7] == 0.0:
        time.sleep(period)
        count, t, depth, drag, shear, contact, rendered = shared[:7]
        if count == last:
            continue
        last = count
        rr.set_time("time", duration=t)
        rr.log("forces/physical/drag_N", rr.Scalars(drag))
        rr.log("forces/physical/shear_N", rr.Scalars(shear))
        rr.log("forces/physical/contact_N", rr.Scalars(contact))
        rr.log("forces/rendered/force_N", rr.Scalars(rendered))
        d = min(max(depth, 0.0), vessel.route_length_m)
        rr.log("catheter/tip", rr.Points3D([_point_at(vessel, d)], radii=0.00125))
    rr.disconnect() if hasattr(rr, "disconnect") else None


class LiveView:
    """Streams the served state to a viewer at a bounded rate, outside the 1 kHz path: a light thread copies
    the server's latest state into shared memory at ``rate_hz``; a separate process does the rerun logging."""

    def __init__(self, server, vessel, rate_hz: float = 30.0, save=None):
        import multiprocessing as mp
        import threading

        ctx = mp.get_context("spawn")
        self.shared = ctx.Array("d", 8, lock=False)  # count, time, depth, drag, shear, contact, rendered, stop
        self.server = server
        self.period = 1.0 / rate_hz
        self.stop = threading.Event()
        self.proc = ctx.Process(target=_live_process, args=(self.shared, vessel.to_dict(), self.period, save),
                                daemon=True)
        self.proc.start()
        self.thread = threading.Thread(target=self._copy, daemon=True)
        self.thread.start()

    def _copy(self):
        n = 0
        while not self.stop.wait(self.period):
            st = self.server.latest
            if st is not None:
                n += 1
                self.shared[1:7] = st
                self.shared[0] = n

    def close(self):
        self.stop.set()
        self.thread.join(timeout=1)
        self.shared[7] = 1.0
        self.proc.join(timeout=10)
