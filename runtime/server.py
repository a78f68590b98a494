"""The real-time loop: STATE in -> depth, angle -> velocity -> forces -> haptic map -> safety -> FORCE out."""

from __future__ import annotations

import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.session import SessionWriter
from vascsim.hardware.profile import ConsoleProfile
from vascsim.hardware.protocol import (CLUTCH, FORCE_CLAMPED, FORCE_ENABLED, FORCE_FAULT, Force, Hello,
                                       State)
from vascsim.runtime.evaluator import OUT_OF_VESSEL, Evaluator
from vascsim.runtime.haptics import HapticMap, Safety
from vascsim.runtime.velocity import VelocityFilter

END_STOP_N_M = 200.0   # a virtual end stop beyond the route's end (N/m of overshoot), before the clamp


@dataclass
class Stats:
    frames: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    stale: int = 0
    faults: int = 0
    clamps: int = 0
    out_of_vessel: int = 0
    restarts: int = 0
    swaps: int = 0
    latency_us: list = field(default_factory=list)

    def line(self, decoder_stats: dict, elapsed_s: float) -> str:
        lat = np.array(self.latency_us[-20000:]) if self.latency_us else np.zeros(1)
        return (f"serve: {self.frames / max(elapsed_s, 1e-9):7.1f} frames/s  latency p50 {np.percentile(lat, 50):.1f} "
                f"p99 {np.percentile(lat, 99):.1f} max {lat.max():.1f} us  dup {self.duplicates} ooo "
                f"{self.out_of_order} stale {self.stale}  crc {decoder_stats.get('crc', 0)} bad "
                f"{sum(v for k, v in decoder_stats.items() if k != 'frames' and k != 'crc')}  clamps {self.clamps} "
                f"faults {self.faults} outside {self.out_of_vessel} swaps {self.swaps}")


class Recorder:
    """Session CSV written by a thread from a queue, so the loop never waits on the disk."""

    COLUMNS = ["time_s", "depth_m", "angle_rad", "velocity_m_s", "force_N", "drag_N", "shear_N", "contact_N",
               "physical_force_N", "segment", "flags"]

    def __init__(self, path: str, metadata: dict):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.writer = SessionWriter(path, self.COLUMNS, metadata, block_rows=1000)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, row) -> None:
        self.q.put(row)

    def _run(self):
        while True:
            row = self.q.get()
            if row is None:
                break
            self.writer.write_row(row)
        self.writer.close()

    def close(self):
        self.q.put(None)
        self.thread.join(timeout=5)


class Server:
    def __init__(self, model: CalibratedModel, transport, profile: ConsoleProfile | None = None,
                 gain: float | None = None, record: str | None = None, model_path: str | None = None,
                 spin: bool = False):
        self.tr = transport
        self.spin = spin  # poll without sleeping: lower latency, one core kept busy
        self.profile = profile or ConsoleProfile()
        self.gain = gain
        self._install(model)
        self.stats = Stats()
        self.model_path = model_path
        self._mtime = os.path.getmtime(model_path) if model_path else None
        self.vel = VelocityFilter()
        self.last_seq: int | None = None
        self.last_time_us: int | None = None
        self.time_s = 0.0
        self.recorder = Recorder(record, {"source": "vascsim serve", "model_sha256":
                                          model.to_dict()["content_sha256"][:16]}) if record else None
        self._pending: CalibratedModel | None = None
        self._older = 0
        self.latest = None  # (time_s, depth_m, drag_N, shear_N, contact_N, rendered_N), for a live view

    def _restart(self):
        self.vel.reset()
        self.safety.last = 0.0
        self.last_time_us = None

    def _install(self, model: CalibratedModel):
        self.evaluator = Evaluator(model)
        self.hmap = HapticMap.from_model(model.haptic, self.gain)
        self.safety = Safety(self.hmap)

    # ---- model swap ---------------------------------------------------------------------------------
    def request_swap(self, model: CalibratedModel) -> None:
        """Prepare a new model's tables off the loop; the loop switches to it between two frames."""
        ev = Evaluator(model)
        hm = HapticMap.from_model(model.haptic, self.gain)
        self._pending = (ev, hm)

    def _check_model_file(self):
        if not self.model_path:
            return
        try:
            m = os.path.getmtime(self.model_path)
        except OSError:
            return
        if m != self._mtime:
            self._mtime = m
            threading.Thread(target=self._load_changed_model, daemon=True).start()  # off the 1 kHz loop

    def _load_changed_model(self):
        try:
            self.request_swap(CalibratedModel.load(self.model_path))
            print(f"serve: new model {self.model_path} verified and loaded; switching between frames", file=sys.stderr)
        except InputError as e:
            print(f"serve: refused the changed model, still serving the old one: {e}", file=sys.stderr)

    # ---- one frame ----------------------------------------------------------------------------------
    def handle(self, st: State, addr, t_recv: float) -> None:
        if self._pending is not None:
            self.evaluator, self.hmap = self._pending
            last = self.safety.last
            self.safety = Safety(self.hmap)
            self.safety.last = last
            self._pending = None
            self.stats.swaps += 1
        s = self.stats
        if self.last_seq is not None:
            ds = (st.seq - self.last_seq) & 0xFFFF
            if ds == 0:
                s.duplicates += 1
                return
            if ds > 0x8000:
                # an older frame: late (drop it), unless older frames keep coming: the console restarted
                self._older += 1
                if self._older < 3:
                    s.out_of_order += 1
                    return
                s.restarts += 1
                self._restart()
            elif ds > 1000:
                s.restarts += 1
                self._restart()
        self._older = 0
        if self.last_time_us is not None:
            dtu = (st.time_us - self.last_time_us) & 0xFFFFFFFF
            if dtu > 0x80000000:
                s.stale += 1
                return
            if dtu > 100_000:  # a gap of more than 0.1 s: a stale link came back
                dtu = 1000
            self.time_s += dtu * 1e-6
            dt = dtu * 1e-6
        else:
            dt = 1e-3
        self.last_seq, self.last_time_us = st.seq, st.time_us
        p = self.profile
        depth = p.depth_m(st.translation_count)
        angle = p.angle_rad(st.rotation_count)
        v = self.vel.update(depth, self.time_s)
        drag, shear, contact, phys, seg, fl = self.evaluator.evaluate(depth, v, angle)
        h = self.hmap
        flags = FORCE_ENABLED
        if fl & OUT_OF_VESSEL:
            s.out_of_vessel += 1
            over = depth - self.evaluator.length
            rendered = END_STOP_N_M * over if over > 0 and math.isfinite(over) else 0.0
        else:
            rendered = h.drag_gain * drag + h.shear_gain * shear + h.contact_gain * contact + h.offset_N
        if not st.flags & CLUTCH:
            rendered = 0.0  # the catheter is released: nothing to push against
            flags = 0
        out, clamped, fault = self.safety.apply(rendered, dt)
        if clamped:
            s.clamps += 1
            flags |= FORCE_CLAMPED
        if fault:
            s.faults += 1
            flags = FORCE_FAULT
        ma = int(round(out / p.coil_N_per_A * 1000.0))
        self.tr.send(Force(flags, st.seq, out, ma), addr)
        s.frames += 1
        s.latency_us.append((time.perf_counter() - t_recv) * 1e6)
        if len(s.latency_us) > 200_000:
            del s.latency_us[:100_000]
        self.latest = (self.time_s, depth, drag, shear, contact, out)  # one tuple store: no locking needed
        if self.recorder is not None:
            self.recorder.put((self.time_s, depth, angle, v, out, drag, shear, contact, phys, seg, flags))

    def serve(self, duration_s: float | None = None, status_interval_s: float = 5.0, stop: threading.Event | None = None):
        t0 = time.perf_counter()
        next_status = t0 + status_interval_s
        next_check = t0 + 1.0
        try:
            while True:
                now = time.perf_counter()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                if stop is not None and stop.is_set():
                    break
                for msg, addr in self.tr.recv(0.0 if self.spin else 0.05):
                    t_recv = time.perf_counter()
                    if isinstance(msg, State):
                        self.handle(msg, addr, t_recv)
                    elif isinstance(msg, Hello):
                        self.profile = _profile_from_hello(self.profile, msg)
                if now >= next_status and status_interval_s > 0:
                    print(self.stats.line(self.tr.decoder.stats, now - t0), file=sys.stderr, flush=True)
                    next_status = now + status_interval_s
                if now >= next_check:
                    self._check_model_file()
                    next_check = now + 1.0
        finally:
            if self.recorder is not None:
                self.recorder.close()
        return self.stats


def _profile_from_hello(p: ConsoleProfile, h: Hello) -> ConsoleProfile:
    """The console says what it is: adopt its encoder resolutions and directions."""
    try:
        return ConsoleProfile(counts_per_m=h.counts_per_m, counts_per_rev=h.counts_per_rev,
                              translation_direction=-1 if h.translation_reversed else 1,
                              rotation_direction=-1 if h.rotation_reversed else 1,
                              slide_length_m=h.slide_length_m, coil_N_per_A=h.coil_N_per_A,
                              max_current_A=h.max_current_A, max_force_N=h.max_force_N,
                              watchdog_timeout_s=max(h.watchdog_timeout_us, 1) * 1e-6,
                              max_slew_A_s=p.max_slew_A_s, max_velocity_m_s=p.max_velocity_m_s,
                              watchdog_ramp_s=p.watchdog_ramp_s, frame_rate_hz=p.frame_rate_hz)
    except InputError:
        return p

