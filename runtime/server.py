"""The real-time loop: STATE in -> depth, angle -> velocity -> forces -> haptic map -> safety -> FORCE out.

One bound peer per session (the first HELLO, or the first valid STATE); frames from anyone else are dropped,
counted and logged with their address. Limits come from the console profile; the model can only lower them.
Loop: at a real-time priority (``realtime="auto"``, `vascsim serve`'s default, where permitted) spin around each
expected frame and block between; at the ordinary priority (the class default) poll while frames flow where two
or more cores are usable (block when idle), else spin around each expected frame; gc frozen and disabled inside
the loop.
"""

from __future__ import annotations

import gc
import math
import os
import queue
import sys
import threading
import time
from array import array
from dataclasses import dataclass, field

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.session import SessionWriter
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import (CLUTCH, FORCE_CLAMPED, FORCE_ENABLED, FORCE_FAULT, Force, ForceDetail,
                                       Heartbeat, Hello, State)
from vascsim.runtime.evaluator import OUT_OF_VESSEL, Evaluator
from vascsim.runtime import realtime as rt
from vascsim.runtime.haptics import HapticMap, HardLimits, Safety
from vascsim.runtime.velocity import VelocityFilter

END_STOP_N_M = 200.0   # a virtual end stop beyond the route's end (N/m of overshoot), before the clamp
# Adaptive loop (default): the console sends at a steady rate, so the next STATE is expected one period after the
# last. Block (select) until SPIN_LEAD before that, then spin until it comes or SPIN_TAIL after the expected time
# has passed, then block again. A frame that comes early wakes the select at once. A core is busy only around
# each expected frame (a fraction of the period), not all the time.
SPIN_LEAD_S = 150e-6
SPIN_TAIL_S = 300e-6
BLOCK_TIMEOUT_S = 0.02
IDLE_S = 0.05           # no frame for this long: the session is idle, the default loop blocks
MAX_HAND_SPEED_M_S = 2.0   # 4x the console's force cut-off speed: no catheter is pushed faster


class Ring:
    """The last ``n`` floats, preallocated (no allocation per sample)."""

    def __init__(self, n: int = 20000):
        self.a = array("d", bytes(8 * n))
        self.n = n
        self.i = 0
        self.count = 0

    def add(self, x: float) -> None:
        self.a[self.i] = x
        self.i = (self.i + 1) % self.n
        self.count += 1

    def values(self) -> list:
        return list(self.a[:min(self.count, self.n)])

    def __len__(self):
        return min(self.count, self.n)


def _pct(vals: list, q: float) -> float:
    if not vals:
        return float("nan")
    s = sorted(vals)
    return s[min(len(s) - 1, int(round(q / 100.0 * (len(s) - 1))))]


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
    swaps_refused: int = 0
    foreign: int = 0        # frames from an address other than the bound peer
    replays: int = 0        # keyed mode: a frame counter that did not advance
    implausible: int = 0    # STATE frames whose depth jumped faster than a hand can move
    bindings: int = 0
    latency_us: Ring = field(default_factory=Ring)       # user-space receive -> FORCE sent
    server_share_us: Ring = field(default_factory=Ring)  # kernel receive time stamp -> FORCE sent

    def bad(self, decoder_stats: dict) -> int:
        st = decoder_stats
        return (sum(v for k, v in st.items() if k != "frames") + self.foreign + self.replays)

    def line(self, decoder_stats: dict, elapsed_s: float, bad_rate: float | None = None) -> str:
        lat = self.latency_us.values()
        share = self.server_share_us.values()
        rate = f" ({bad_rate:.0f}/s now)" if bad_rate is not None else ""
        txt = (f"serve: {self.frames / max(elapsed_s, 1e-9):7.1f} frames/s  latency p50 {_pct(lat, 50):.1f} "
               f"p99 {_pct(lat, 99):.1f} max {max(lat) if lat else float('nan'):.1f} us")
        if share:
            txt += f" (from kernel receive p50 {_pct(share, 50):.1f} p99 {_pct(share, 99):.1f} us)"
        return (txt + f"  dup {self.duplicates} ooo {self.out_of_order} stale {self.stale}  bad "
                f"{self.bad(decoder_stats)}{rate} [crc {decoder_stats.get('crc', 0)} oversize "
                f"{decoder_stats.get('oversize', 0)} auth {decoder_stats.get('auth', 0)} foreign {self.foreign}"
                f" replay {self.replays}]  clamps {self.clamps} faults {self.faults} outside {self.out_of_vessel} "
                f"swaps {self.swaps}")


class Recorder:
    """Session CSV written by a thread from a queue, so the loop never waits on the disk.

    ``force_N`` is the physical model force at the catheter (what ``vascsim calibrate`` fits);
    ``rendered_force_N`` the force sent to the hand (after haptic gains, clamp and slew limit)."""

    COLUMNS = ["time_s", "depth_m", "angle_rad", "velocity_m_s", "force_N", "rendered_force_N", "drag_N", "shear_N",
               "contact_N", "segment", "flags"]

    def __init__(self, path: str, metadata: dict, overwrite: bool = False, log=None):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.writer = SessionWriter(path, self.COLUMNS, metadata, overwrite=overwrite)
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.failed = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, row) -> None:
        if not self.failed:
            self.q.put(row)

    def _run(self):
        try:
            while True:
                row = self.q.get()
                if row is None:
                    break
                self.writer.write_row(row)
            self.writer.close()
        except Exception as e:  # a full disk must not stop the loop; say so once
            self.failed = True
            self.log(f"serve: recording stopped: {type(e).__name__}: {e}")

    def close(self):
        self.q.put(None)
        self.thread.join(timeout=5)


class Server:
    """``spin``: None (default) polls while frames flow where the process may use two or more cores (blocks when
    idle), else blocks until just before each expected frame and spins around it; True always spins; False
    always blocks."""

    def __init__(self, model: CalibratedModel, transport, profile: ConsoleProfile | None = None,
                 gain: float | None = None, record: str | None = None, model_path: str | None = None,
                 spin: bool | None = None, *, realtime: str = "off", rt_priority: int = rt.DEFAULT_PRIORITY,
                 session_timeout_s: float = 1.0, rebind: bool = False,
                 model_key: bytes | None = None, require_signature: bool = False, overwrite: bool = False,
                 log=None):
        self.tr = transport
        self.spin = spin
        self.realtime, self.rt_priority = realtime, rt_priority
        self.detail = False   # the bound console's HELLO asked for FORCE_DETAIL (it records the physical force)
        self.base_profile = profile or ConsoleProfile()
        self.profile = self.base_profile
        self.gain = gain
        self.session_timeout_s = session_timeout_s
        self.rebind = rebind
        self.model_key = model_key
        self.require_signature = require_signature
        self.keyed = getattr(transport, "key", None) is not None
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.limits = HardLimits.from_profile(self.profile)
        self._install(model)
        self.stats = Stats()
        self.model_path = model_path
        self._mtime = _mtime(model_path)
        self.vel = VelocityFilter()
        self.last_seq: int | None = None
        self.last_time_us: int | None = None
        self.time_s = 0.0
        self.recorder = Recorder(record, {"source": "vascsim serve", "model_sha256":
                                          model.to_dict()["content_sha256"][:16],
                                          "force_N": "physical model force at the catheter",
                                          "rendered_force_N": "force sent to the hand (gains, clamp, slew)"},
                                 overwrite=overwrite, log=self.log) if record else None
        self._pending = None
        self._swapping = False
        self._older = 0
        self._stale_run = 0
        self._jump_run = 0
        self._last_depth = None
        # session binding
        self.bound = False
        self.peer = None
        self.peer_seen = 0.0
        self.peer_ctr = -1
        self.ctr_floor = -1            # keyed: the highest counter ever accepted (a new session must exceed it)
        self._foreign_seen: dict = {}
        self._foreign_logged_at = -1e9
        self._last_rx = -1e9
        self.latest = None  # (time_s, depth_m, drag_N, shear_N, contact_N, rendered_N), for a live view

    def _restart(self):
        self._last_depth = None
        self.vel.reset()
        self.safety.last = 0.0
        self.last_time_us = None

    def _install(self, model: CalibratedModel):
        self.evaluator = Evaluator(model)
        self._hmap_model = HapticMap.from_model(model.haptic, self.gain)
        self.hmap = self._hmap_model.limited(self.limits)
        self.safety = Safety(self.hmap)

    def _set_limits(self, profile: ConsoleProfile):
        self.profile = profile
        self.limits = HardLimits.from_profile(profile)
        self.hmap = self._hmap_model.limited(self.limits)
        self.safety.h = self.hmap

    # ---- session binding -----------------------------------------------------------------------------
    def _bind(self, addr, msg, now: float, why: str) -> None:
        old = self.peer if self.bound else None
        self.bound, self.peer, self.peer_seen = True, addr, now
        self.peer_ctr = msg.ctr - 1 if self.keyed else -1
        self.stats.bindings += 1
        self.last_seq = None
        self._older = self._stale_run = 0
        self._restart()
        if self.profile is not self.base_profile:
            self._set_limits(self.base_profile)
        self.detail = False
        if addr is not None:
            self.log(f"serve: session bound to {_fmt(addr)} ({why})" + (f"; was {_fmt(old)}" if old else ""))

    def admit(self, msg, addr, now: float) -> bool:
        """True if ``msg`` from ``addr`` belongs to the session (binding it if none is bound)."""
        if self.bound and addr == self.peer:
            if self.keyed:
                if msg.ctr <= self.peer_ctr:
                    self.stats.replays += 1
                    return False
                self.peer_ctr = msg.ctr
                if msg.ctr > self.ctr_floor:
                    self.ctr_floor = msg.ctr
            self.peer_seen = now
            return True
        if not isinstance(msg, (State, Hello)):
            self._foreign(addr, now)
            return False
        if self.keyed and msg.ctr <= self.ctr_floor:
            self.stats.replays += 1   # an old frame of an earlier session, replayed
            return False
        if not self.bound:
            self._bind(addr, msg, now, "first HELLO" if isinstance(msg, Hello) else "first valid STATE")
        elif now - self.peer_seen > self.session_timeout_s:
            self._bind(addr, msg, now, f"the previous peer was silent for more than {self.session_timeout_s:g} s")
        elif self.rebind and isinstance(msg, Hello):
            self._bind(addr, msg, now, "HELLO with --rebind")
        else:
            self._foreign(addr, now)
            return False
        if self.keyed:
            self.peer_ctr = self.ctr_floor = msg.ctr
        return True

    def _foreign(self, addr, now: float) -> None:
        self.stats.foreign += 1
        seen = self._foreign_seen
        new = addr not in seen and len(seen) < 256   # past 256 addresses: only the once-a-second line
        if new or addr in seen:
            seen[addr] = seen.get(addr, 0) + 1
        if new or now - self._foreign_logged_at >= 1.0:  # each new address, then at most one line a second
            self._foreign_logged_at = now
            bound = _fmt(self.peer) if self.bound else "nobody yet"
            self.log(f"serve: dropped a frame from {_fmt(addr)} (session bound to {bound}; "
                     f"{self.stats.foreign} foreign so far)")

    def on_message(self, msg, addr, t_recv: float) -> None:
        if not self.admit(msg, addr, t_recv):
            return
        if isinstance(msg, State):
            self.handle(msg, addr, t_recv)
        elif isinstance(msg, Hello):
            self._set_limits(_profile_from_hello(self.base_profile, msg))
            self.detail = msg.detail

    # ---- model swap ---------------------------------------------------------------------------------
    def request_swap(self, model: CalibratedModel) -> None:
        """Prepare a new model's tables off the loop; the loop switches to it between two frames."""
        ev = Evaluator(model)
        hm = HapticMap.from_model(model.haptic, self.gain)
        self._pending = (ev, hm)

    def _check_model_file(self):
        if not self.model_path or self._swapping:
            return
        m = _mtime(self.model_path)
        if m is not None and m != self._mtime:
            self._mtime = m
            self._swapping = True
            threading.Thread(target=self._load_changed_model, daemon=True).start()  # off the 1 kHz loop

    def _load_changed_model(self):
        from vascsim.runtime.modelload import load_model

        rt.leave()  # this thread inherited the loop's real-time policy: loading runs at ordinary priority
        try:
            self.request_swap(load_model(self.model_path, self.model_key, self.require_signature))
            self.log(f"serve: new model {self.model_path} verified and loaded; switching between frames")
        except InputError as e:
            self.stats.swaps_refused += 1
            self.log(f"serve: refused the changed model, still serving the old one: {e}")
        except Exception as e:  # noqa: BLE001 - nothing in this thread may crash the server or print a traceback
            self.stats.swaps_refused += 1
            self.log(f"serve: refused the changed model, still serving the old one: {self.model_path}: "
                     f"{type(e).__name__}: {str(e)[:160]}")
        finally:
            self._swapping = False

    # ---- one frame ----------------------------------------------------------------------------------
    def handle(self, st: State, addr, t_recv: float) -> None:
        if self._pending is not None:
            self.evaluator, self._hmap_model = self._pending
            self.hmap = self._hmap_model.limited(self.limits)
            self.safety.h = self.hmap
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
                # behind the last time stamp: stale, unless it keeps happening (the last one was a far jump)
                self._stale_run += 1
                if self._stale_run < 3:
                    s.stale += 1
                    return
                s.restarts += 1
                self._restart()
                dt, adv = 1e-3, 0.0
            else:
                if dtu > 100_000:  # a gap of more than 0.1 s: a stale link came back
                    dtu = 1000
                dt = adv = dtu * 1e-6
        else:
            dt, adv = 1e-3, 0.0
        self._stale_run = 0
        p = self.profile
        depth = p.depth_m(st.translation_count)
        # a jump no hand can make (faster than MAX_HAND_SPEED_M_S): a corrupt frame that passed the CRC-16
        # (1 in 65536 corrupted frames does), dropped unless it persists (then the console re-zeroed: follow it)
        if self._last_depth is not None and abs(depth - self._last_depth) > max(1e-3, MAX_HAND_SPEED_M_S * dt):
            self._jump_run += 1
            if self._jump_run < 3:
                s.implausible += 1
                return
            self._restart()
        self._jump_run = 0
        self._last_depth = depth
        self.time_s += adv
        self.last_seq, self.last_time_us = st.seq, st.time_us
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
        lim = self.limits
        ma = out / lim.coil_N_per_A * 1000.0
        ima = lim.max_current_A * 1000.0
        ma = int(round(ima if ma > ima else (-ima if ma < -ima else ma)))
        self.tr.send(Force(flags, st.seq, out, ma, ctr=st.ctr), addr)
        if self.detail:
            self.tr.send(ForceDetail(1 if fl & OUT_OF_VESSEL else 0, st.seq, phys, drag, shear, contact, depth, v,
                                     ctr=st.ctr), addr)
        s.frames += 1
        s.latency_us.add((time.perf_counter() - t_recv) * 1e6)
        self.latest = (self.time_s, depth, drag, shear, contact, out)  # one tuple store: no locking needed
        if self.recorder is not None:
            self.recorder.put((self.time_s, depth, angle, v, phys, out, drag, shear, contact, seg, flags))

    def serve(self, duration_s: float | None = None, status_interval_s: float = 5.0, stop: threading.Event | None = None):
        pc = time.perf_counter
        tr = self.tr
        stamps = getattr(tr, "timestamps", False)
        t0 = pc()
        next_status = t0 + status_interval_s
        last_status, last_bad = t0, 0
        next_check = t0 + 1.0
        # default: spin where a core can be spared (a blocked thread's wake-up costs 50-150 us on a loaded
        # machine, more than the whole frame budget); on one core, block until just before each expected frame
        restore_rt, rt_what = rt.enter(self.realtime, self.rt_priority)
        if self.realtime != "off":
            self.log(f"serve: real-time priority: {rt_what}")
        always = self.spin is True
        never = self.spin is False
        rt_on = rt.active()
        if always and rt_on:
            self.log("serve: --spin at a real-time priority: Linux throttles a real-time thread that never sleeps "
                     "(it stops 50 ms of every second); the default loop spins only around each frame")
        # at a real-time priority the loop must not spin all the time: Linux throttles a real-time thread that
        # runs for more than sched_rt_runtime_us of every second (95%), which stops it for the last 50 ms of each
        # second (5% of the frames lost, measured); spin only around each expected frame instead
        poll = self.spin is None and _usable_cores() >= 2 and not rt_on
        period = 1e-3          # estimated frame period (s), an average of the last intervals
        last_frame = -1e9
        gc.collect()
        gc.freeze()          # everything built so far is never scanned again
        gc_was = gc.isenabled()
        gc.disable()         # no collector pauses inside the loop (a young collection once a second instead)
        try:
            while True:
                now = pc()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                if stop is not None and stop.is_set():
                    break
                if always:
                    timeout = 0.0
                elif never:
                    timeout = BLOCK_TIMEOUT_S
                elif poll:
                    # frames flowing: poll; idle (no frame for IDLE_S): block, so an idle server costs no core
                    timeout = 0.0 if now - last_frame < IDLE_S else BLOCK_TIMEOUT_S
                else:
                    expect = last_frame + period
                    wait = expect - SPIN_LEAD_S - now
                    if wait > 0.0:
                        timeout = wait if wait < BLOCK_TIMEOUT_S else BLOCK_TIMEOUT_S
                    elif now < expect + SPIN_TAIL_S:
                        timeout = 0.0                      # spin around the expected arrival
                    else:
                        timeout = BLOCK_TIMEOUT_S          # late or idle: block
                batch = tr.recv(timeout)
                if batch:
                    t_recv = pc()
                    n_before = self.stats.frames
                    for msg, addr in batch:
                        self.on_message(msg, addr, t_recv)
                    if self.stats.frames != n_before:      # a STATE of the session was answered
                        gap = t_recv - last_frame
                        if 2e-5 < gap < 0.05:
                            period += 0.1 * (gap - period)
                        last_frame = t_recv
                        if stamps and len(batch) == 1 and tr.rx_ns:
                            self.stats.server_share_us.add((time.time_ns() - tr.rx_ns) * 1e-3)
                if status_interval_s > 0 and now >= next_status:
                    bad = self.stats.bad(tr.decoder.stats)
                    rate = (bad - last_bad) / max(now - last_status, 1e-9)
                    self.log(self.stats.line(tr.decoder.stats, now - t0, rate))
                    last_status, last_bad = now, bad
                    next_status = now + status_interval_s
                if now >= next_check:
                    self._check_model_file()
                    gc.collect(0)
                    next_check = now + 1.0
        finally:
            restore_rt()
            if gc_was:
                gc.enable()
            gc.unfreeze()
            if self.recorder is not None:
                self.recorder.close()
        return self.stats


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _mtime(path):
    if not path:
        return None
    try:
        return os.stat(path).st_mtime_ns
    except OSError:
        return None


def _fmt(addr) -> str:
    if addr is None:
        return "the serial line"
    return f"[{addr[0]}]:{addr[1]}" if ":" in str(addr[0]) else f"{addr[0]}:{addr[1]}"


def _profile_from_hello(p: ConsoleProfile, h: Hello) -> ConsoleProfile:
    """The bound console says what it is: adopt its encoder resolutions and directions; its limits can only
    lower the profile's (a HELLO never raises a force, current or slew limit)."""
    try:
        return ConsoleProfile(counts_per_m=h.counts_per_m, counts_per_rev=h.counts_per_rev,
                              translation_direction=-1 if h.translation_reversed else 1,
                              rotation_direction=-1 if h.rotation_reversed else 1,
                              slide_length_m=h.slide_length_m, coil_N_per_A=h.coil_N_per_A,
                              max_current_A=min(h.max_current_A, p.max_current_A),
                              max_force_N=min(h.max_force_N, p.max_force_N),
                              watchdog_timeout_s=max(h.watchdog_timeout_us, 1) * 1e-6,
                              max_slew_A_s=p.max_slew_A_s, max_velocity_m_s=p.max_velocity_m_s,
                              watchdog_ramp_s=p.watchdog_ramp_s, frame_rate_hz=p.frame_rate_hz)
    except InputError:
        return p
