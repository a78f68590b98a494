"""The virtual console: plays the master manipulator at 1 kHz over UDP or serial.

Motion from a script (push, pull, strokes with re-grip, rotate, random), a recorded session (its depth_m and
angle_rad replayed in time), or a hand model (mass-spring-damper pulled towards a target and pushed by the
rendered force, for closed-loop tests). Sends STATE, applies FORCE frames through the coil model and its
watchdog, logs what the trainee would feel, and can record a session with a force-sensor model.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.motion import PROFILES, motion_profile
from vascsim.core.session import FAULT_BIT, BackgroundWriter, read_session
from vascsim.hardware.coil import Coil
from vascsim.hardware.encoders import Clutch
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, Force, ForceDetail, State
from vascsim.link.transport import LinkLost


class Motion:
    """Catheter depth (m), angle (rad) and grip over time; depth may exceed the slide (strokes)."""

    def __init__(self, kind: str, duration_s: float, rate_hz: float = 1000.0, speed_m_s: float = 0.01,
                 route_m: float = 0.045, seed: int = 0):
        if kind not in PROFILES:
            raise InputError(f"unknown motion {kind!r}; choose {', '.join(PROFILES)} or a session CSV",
                             field="--motion")
        n = max(2, int(duration_s * rate_hz) + 1)
        self.t = np.arange(n) / rate_hz
        self.depth, self.angle = motion_profile(kind, n, 1.0 / rate_hz, route_m, speed_m_s=speed_m_s, seed=seed)

    @classmethod
    def from_session(cls, path) -> "Motion":
        s = read_session(path, require_force=False)
        m = cls.__new__(cls)
        m.t = s.time_s - s.time_s[0]
        m.depth = s.depth_m
        m.angle = s.angle_rad if s.angle_rad is not None else np.zeros(len(s))
        return m

    def at(self, t: float) -> tuple[float, float]:
        return float(np.interp(t, self.t, self.depth)), float(np.interp(t, self.t, self.angle))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])


class HandModel:
    """A hand holding the catheter: mass-spring-damper towards the scripted depth, pushed back by the coil."""

    def __init__(self, mass_kg=0.3, stiffness_N_m=300.0, damping_N_s_m=15.0):
        self.m, self.k, self.c = mass_kg, stiffness_N_m, damping_N_s_m
        self.x = 0.0
        self.v = 0.0

    def step(self, target_m: float, force_N: float, dt: float) -> float:
        a = (self.k * (target_m - self.x) - self.c * self.v - force_N) / self.m
        self.v += a * dt
        self.x += self.v * dt
        return self.x


@dataclass
class ConsoleLog:
    sent: int = 0
    received: int = 0
    answered_seq: list = field(default_factory=list)
    rtt_s: list = field(default_factory=list)
    out_of_order: int = 0
    watchdog_ticks: int = 0
    zero_after_stop_s: float | None = None
    foreign: int = 0        # FORCE frames from an address other than the host: dropped
    unsolicited: int = 0    # FORCE answering no recent STATE of ours (or, keyed, with the wrong counter)
    corrupt: int = 0        # FORCE beyond physical limits or not finite: rejected, not clamped
    stale: int = 0          # FORCE older than max_force_age_s (from our own send time of its STATE): dropped
    host_lost: bool = False  # no valid FORCE during the last HOST_LOST_S of the run (or none at all)
    link_lost: str | None = None  # the serial line hung up and did not come back: the run ended there
    recording: bool = False
    recorded: int = 0       # rows written (each with the host's physical force for its own STATE)
    unrecorded: int = 0     # ticks whose FORCE_DETAIL never came (host lost, frame lost): not written
    recording_failed: dict | None = None  # the recording stopped early: {row, time_s, error} (the run went on)

    def summary(self) -> str:
        rec = (f"; recorded {self.recorded} rows ({self.unrecorded} ticks without the host's physical force not "
               f"written)") if self.recording else ""
        if self.recording_failed:
            f = self.recording_failed
            rec += f"; the recording stopped after row {f['row']} (time_s {f['time_s']}): {f['error']}"
        return (f"sent {self.sent} STATE, got {self.received} FORCE ({self.sent - self.received} missing), "
                f"{self.out_of_order} out of order, watchdog active {self.watchdog_ticks} ticks; dropped "
                f"{self.foreign} foreign, {self.unsolicited} unsolicited, {self.corrupt} corrupt, {self.stale} stale"
                + rec)


HOST_LOST_S = 0.25
RECORD_COLUMNS = ("time_s", "depth_m", "angle_rad", "velocity_m_s", "force_N", "drag_N", "shear_N", "contact_N",
                  "flags", "hand_depth_m", "rendered_force_N", "sensor_force_N", "coil_current_A", "watchdog")
ANSWER_WINDOW = 64  # a FORCE must answer one of our last 64 STATE frames


class VirtualConsole:
    def __init__(self, transport, profile: ConsoleProfile | None = None, motion: Motion | None = None,
                 hand: HandModel | None = None, record: str | None = None, sensor_noise_N: float = 0.0,
                 sensor_offset_N: float = 0.0, seed: int = 0, overwrite: bool = False,
                 max_force_age_s: float | None = None):
        self.tr = transport
        self.keyed = getattr(transport, "key", None) is not None
        # keyed mode: a u64 frame counter that never repeats, started from the wall clock in microseconds
        self.ctr = time.time_ns() // 1000
        self.p = profile or ConsoleProfile()
        # a FORCE answering a STATE we sent longer ago than this is stale (a stall's backlog): dropped, counted
        self.max_force_age_s = self.p.watchdog_timeout_s if max_force_age_s is None else float(max_force_age_s)
        self.motion = motion
        self.hand = hand
        self.coil = Coil(self.p)
        self.clutch = Clutch(self.p.slide_length_m)
        self.rng = np.random.default_rng(seed)
        self.noise, self.offset = sensor_noise_N, sensor_offset_N
        self.log = ConsoleLog()
        self.seq = 0
        self.sent_at: dict[int, tuple[float, int]] = {}   # seq -> (our send time, perf_counter s; ctr)
        self.last_answer = -1
        self.writer = None
        # recording: a row per tick waits (in tick order) for the host's FORCE_DETAIL of its own STATE, which
        # carries the physical force behind the rendered one; rows whose detail never comes are not written
        self._rows: deque = deque()       # [seq, ctr, row (column -> value), filled]
        self._row_of: dict[int, list] = {}
        if record:
            self.writer = BackgroundWriter(record, list(RECORD_COLUMNS),
                                        {"source": "vascsim console", "sample_rate_hz": f"{self.p.frame_rate_hz:g}",
                                         "sensor_force_noise_N": f"{sensor_noise_N:g}",
                                         "sensor_force_offset_N": f"{sensor_offset_N:g}",
                                         "force_N": "model force at the catheter for this row's STATE "
                                                    "(the host's FORCE_DETAIL; what vascsim calibrate fits)",
                                         "depth_m": "depth the host computed the force at (encoder counts)",
                                         "velocity_m_s": "the host's filtered velocity behind the force",
                                         "hand_depth_m": "the console's own catheter depth (before the encoder)",
                                         "flags": "bit0: beyond the vessel's route (end stop)",
                                         "rendered_force_N": "force the coil renders into the hand at this tick",
                                         "sensor_force_N": "handle force sensor model: rendered + offset + noise"},
                                        overwrite=overwrite, fault_flag=("flags", FAULT_BIT))
            self.log.recording = True
        self.trace: list[tuple] = []

    def run(self, duration_s: float, stop_host_at_s: float | None = None, on_tick=None) -> ConsoleLog:
        """Play for duration_s at the profile's frame rate (busy-waits the last 0.3 ms of each period)."""
        period = 1.0 / self.p.frame_rate_hz
        t0 = time.perf_counter()
        n = int(round(duration_s * self.p.frame_rate_hz))
        prev_depth = 0.0
        feel = 0.0
        self.ctr += 1
        self.tr.send(replace(self.p.hello(), ctr=self.ctr, detail=self.writer is not None))
        for k in range(n):
            target = t0 + k * period
            # wait for the tick, taking every answer the moment it arrives (select), spinning the last 0.15 ms
            while True:
                now = time.perf_counter()
                rem = target - now
                if rem <= 0:
                    break
                if rem > 2.5e-4:
                    for msg, addr in self._recv(rem - 1.5e-4):
                        self._on_msg(msg, addr, t0)
            now = time.perf_counter()
            t = k * period
            depth_cmd, angle = self.motion.at(t) if self.motion else (0.0, 0.0)
            depth = self.hand.step(depth_cmd, feel, period) if self.hand else depth_cmd
            vel = (depth - prev_depth) / period if k else 0.0
            prev_depth = depth
            counts_t = int(round(self.p.translation_direction * depth * self.p.counts_per_m))
            counts_r = int(round(self.p.rotation_direction * angle * self.p.counts_per_rev / (2 * math.pi)))
            self.ctr += 1
            st = State(CLUTCH, self.seq, int(t * 1e6), counts_t, counts_r, ctr=self.ctr)
            if on_tick is not None:
                on_tick(self, k, t)
            if self.writer is not None:   # registered before sending: the host's detail may come back at once
                item = [st.seq, st.ctr, {"time_s": t, "angle_rad": angle, "hand_depth_m": depth}, False]
                self._rows.append(item)
                self._row_of[st.seq] = item
            self.tr.send(st)
            self.sent_at[self.seq & 0xFFFF] = (now, self.ctr)
            self.sent_at.pop((self.seq - ANSWER_WINDOW) & 0xFFFF, None)
            self.seq = (self.seq + 1) & 0xFFFF
            self.log.sent += 1
            # answers that came back since the last tick
            for msg, addr in self._recv(0.0):
                self._on_msg(msg, addr, t0)
            if self.log.link_lost:   # the serial line hung up and did not come back: the run ends here
                n = k + 1
                break
            out = self.coil.step(t, period, vel)
            if out.watchdog:
                self.log.watchdog_ticks += 1
            feel = out.force_N
            sensed = feel + self.offset + (self.rng.normal(0, self.noise) if self.noise > 0 else 0.0)
            self.trace.append((t, depth, out.current_A, out.watchdog))
            if self.writer is not None:
                item[2].update(rendered_force_N=feel, sensor_force_N=sensed, coil_current_A=out.current_A,
                               watchdog=int(out.watchdog))
                self._flush_rows()
            if stop_host_at_s is not None and t >= stop_host_at_s and self.log.zero_after_stop_s is None \
                    and abs(out.current_A) == 0.0 and self.coil.last_valid_s is not None:
                # time from the last valid FORCE frame to a zero coil command
                self.log.zero_after_stop_s = t - self.coil.last_valid_s
        end_t = n * period
        lv = self.coil.last_valid_s
        self.log.host_lost = n > 0 and (lv is None or end_t - lv > max(HOST_LOST_S, 2 * self.p.watchdog_timeout_s))
        # collect stragglers
        for msg, addr in self._recv(0.01):
            self._on_msg(msg, addr, t0)
        if self.writer is not None:
            self._flush_rows(final=True)
            self.writer.close()
            self.log.recording_failed = self.writer.failure
        return self.log

    def _recv(self, timeout_s: float) -> list:
        """The transport's frames; a serial line that hung up and did not come back (LinkLost, logged by the
        transport) gives none and ends the run (``log.link_lost``)."""
        try:
            return self.tr.recv(timeout_s)
        except LinkLost as e:
            self.log.link_lost = str(e)
            return []

    def _from_host(self, addr) -> bool:
        """A frame from the host's address (else counted as foreign)."""
        peer = getattr(self.tr, "peer", None)
        if addr is not None and peer is not None and addr != peer:
            self.log.foreign += 1
            return False
        return True

    def _on_msg(self, msg, addr, t0: float) -> None:
        if isinstance(msg, Force):
            self._on_force(msg, time.perf_counter() - t0, addr)
        elif isinstance(msg, ForceDetail):
            self._on_detail(msg, addr)

    def _on_detail(self, msg: ForceDetail, addr=None) -> None:
        """The physical force behind a FORCE: only from the host, for one of our waiting rows, finite."""
        if not self._from_host(addr):
            return
        item = self._row_of.get(msg.seq)
        if item is None or item[3] or (self.keyed and item[1] != msg.ctr):
            self.log.unsolicited += 1
            return
        vals = (msg.force_N, msg.drag_N, msg.shear_N, msg.contact_N, msg.depth_m, msg.velocity_m_s)
        if not all(math.isfinite(v) and abs(v) < 1e6 for v in vals):
            self.log.corrupt += 1
            return
        item[2].update(force_N=msg.force_N, drag_N=msg.drag_N, shear_N=msg.shear_N, contact_N=msg.contact_N,
                       flags=msg.flags & 1, depth_m=msg.depth_m, velocity_m_s=msg.velocity_m_s)
        item[3] = True

    def _flush_rows(self, final: bool = False) -> None:
        """Write waiting rows in tick order: filled ones; unfilled ones once ANSWER_WINDOW ticks old (or at the
        end) are dropped and counted."""
        q = self._rows
        while q and (q[0][3] or final or len(q) > ANSWER_WINDOW):
            item = q.popleft()
            seq, _ctr, row, filled = item
            if self._row_of.get(seq) is item:
                del self._row_of[seq]
            if filled:
                self.writer.put([row[c] for c in RECORD_COLUMNS])  # a thread writes: the loop never waits
                self.log.recorded += 1
            else:
                self.log.unrecorded += 1

    def _on_force(self, msg: Force, now_rel: float, addr=None):
        """Only the host's answer to one of our recent STATE frames, within physical limits, feeds the coil."""
        if not self._from_host(addr):
            return
        sent = self.sent_at.get(msg.seq)
        if sent is None or (self.keyed and sent[1] != msg.ctr):
            self.log.unsolicited += 1
            return
        if not self.coil.plausible(msg.force_N, msg.current_mA):
            self.log.corrupt += 1
            return
        del self.sent_at[msg.seq]
        age = time.perf_counter() - sent[0]
        if age > self.max_force_age_s:   # measured on our own clock: a late answer is never rendered
            self.log.stale += 1
            return
        self.log.received += 1
        self.log.rtt_s.append(age)
        if self.last_answer >= 0 and ((msg.seq - self.last_answer) & 0xFFFF) > 0x8000:
            self.log.out_of_order += 1
            return
        self.last_answer = msg.seq
        self.log.answered_seq.append(msg.seq)
        self.coil.command(msg.force_N if msg.flags & 1 else 0.0, now_rel, msg.current_mA, msg.slew_N_s)
