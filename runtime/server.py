"""The real-time loop: STATE in -> depth, angle -> velocity -> forces -> haptic map -> safety -> FORCE out.

The link's session logic (binding one peer, rate limits, replay window, STATE checks) is the pure object
``vascsim.link.session.HostSession``; this module answers its Ticks with forces and runs the loop. Limits come
from the console profile; the model and the console's HELLO can only lower them; the slew limit steps on the
host's own clock, and after any gap the force starts again from 0 N.
Loop: at a real-time priority (``realtime="auto"``, `vascsim serve`'s default, where permitted) spin around each
expected frame and block between; at the ordinary priority (the class default) poll while frames flow where two
or more cores are usable (block when idle), else spin around each expected frame; gc frozen and disabled inside
the loop.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from array import array
from dataclasses import dataclass, field

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, FORCE_CLAMPED, FORCE_ENABLED, FORCE_FAULT, Force, ForceDetail
from vascsim.link.session import HostSession, LinkStats, Tick, fmt_source
from vascsim.link.transport import LinkLost
from vascsim.runtime.evaluator import OUT_OF_VESSEL, Evaluator
from vascsim.runtime import realtime as rt
from vascsim.runtime.haptics import HapticMap, HardLimits, Safety
from vascsim.runtime.velocity import VelocityFilter

from .recording import Recorder, model_identity

END_STOP_N_M = 200.0   # a virtual end stop beyond the route's end (N/m of overshoot), before the clamp
# Adaptive loop (default): the console sends at a steady rate, so the next STATE is expected one period after the
# last. Block (select) until SPIN_LEAD before that, then spin until it comes or SPIN_TAIL after the expected time
# has passed, then block again. A frame that comes early wakes the select at once. A core is busy only around
# each expected frame (a fraction of the period), not all the time.
SPIN_LEAD_S = 150e-6
SPIN_TAIL_S = 300e-6
BLOCK_TIMEOUT_S = 0.02
IDLE_S = 0.05           # no frame for this long: the session is idle, the default loop blocks
# datagrams a second beyond the session's own frames (a flood, wrong tags, other sources) above which the default
# loop stops spinning and waits in select: a loop spinning at a real-time priority keeps the kernel's softirq
# thread off its core, which then delivers the flood -- and the console's frame behind it -- late (40 kHz of
# wrong-tag datagrams: 97.8-99.2% of the console's frames answered spinning, 99.8% waiting; bench/RESULTS.md)
FLOOD_BLOCK_HZ = 2000.0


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
class Stats(LinkStats):
    """The session's drop counts (LinkStats) and what the server did with the frames it answered."""

    frames: int = 0
    faults: int = 0
    clamps: int = 0
    out_of_vessel: int = 0
    swaps: int = 0
    swaps_refused: int = 0
    latency_us: Ring = field(default_factory=Ring)       # user-space receive -> FORCE sent
    server_share_us: Ring = field(default_factory=Ring)  # kernel receive time stamp -> FORCE sent

    def bad(self, decoder_stats: dict) -> int:
        st = decoder_stats
        return (sum(v for k, v in st.items() if k != "frames") + self.foreign + self.replays + self.future)

    def line(self, decoder_stats: dict, elapsed_s: float, bad_rate: float | None = None) -> str:
        lat = self.latency_us.values()
        share = self.server_share_us.values()
        rate = f" ({bad_rate:.0f}/s now)" if bad_rate is not None else ""
        txt = (f"serve: {self.frames / max(elapsed_s, 1e-9):7.1f} frames/s  latency p50 {_pct(lat, 50):.1f} "
               f"p99 {_pct(lat, 99):.1f} max {max(lat) if lat else float('nan'):.1f} us")
        if share:
            txt += f" (from kernel receive p50 {_pct(share, 50):.1f} p99 {_pct(share, 99):.1f} us)"
        return (txt + f"  dup {self.duplicates} ooo {self.out_of_order} stale {self.stale} jump "
                f"{self.implausible}  bad "
                f"{self.bad(decoder_stats)}{rate} [crc {decoder_stats.get('crc', 0)} oversize "
                f"{decoder_stats.get('oversize', 0)} auth {decoder_stats.get('auth', 0)} foreign {self.foreign}"
                f" (limited {self.limited}) replay {self.replays} future {self.future}]  clamps {self.clamps} "
                f"faults {self.faults} outside {self.out_of_vessel} swaps {self.swaps}")


class Server:
    """``spin``: None (default) polls while frames flow where the process may use two or more cores (blocks when
    idle), else blocks until just before each expected frame and spins around it; True always spins; False
    always blocks. The transport gives raw datagrams (``recv_raw``) to ``self.session`` and sends the FORCE
    frames (``send``, keyed with its own key)."""

    def __init__(self, model: CalibratedModel, transport, profile: ConsoleProfile | None = None,
                 gain: float | None = None, record: str | None = None, model_path: str | None = None,
                 spin: bool | None = None, *, realtime: str = "off", rt_priority: int = rt.DEFAULT_PRIORITY,
                 session_timeout_s: float = 1.0, rebind: bool = False,
                 model_key: bytes | None = None, require_signature: bool = False, overwrite: bool = False,
                 log=None):
        self.tr = transport
        self.spin = spin
        self.realtime, self.rt_priority = realtime, rt_priority
        self.gain = gain
        self.model_key = model_key
        self.require_signature = require_signature
        key = getattr(transport, "key", None)
        self.keyed = key is not None
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.stats = Stats()
        self.session = HostSession(profile or ConsoleProfile(), key, stream=getattr(transport, "stream", False),
                                   session_timeout_s=session_timeout_s, rebind=rebind, log=self.log,
                                   stats=self.stats)
        if getattr(transport, "decoder", None) is not None:
            transport.decoder = self.session.decoder   # one set of counts (the transport counts oversize)
        self._limits_of = self.session.profile
        self.limits = HardLimits.from_profile(self._limits_of)
        self._install(model)
        self.model_path = model_path
        self._mtime = _mtime(model_path)
        self.vel = VelocityFilter()
        self.recorder = Recorder(record, {"source": "vascsim serve", **model_identity(model),
                                          "force_N": "physical model force at the catheter",
                                          "rendered_force_N": "force sent to the hand (gains, clamp, slew)"},
                                 overwrite=overwrite, log=self.log) if record else None
        self._pending = None
        self._swapping = False
        self.latest = None  # (time_s, depth_m, drag_N, shear_N, contact_N, rendered_N), for a live view
        self.link_lost: str | None = None   # why the loop ended early (a serial line that did not come back)

    # the session's view, for status and tests
    peer = property(lambda self: self.session.peer)
    bound = property(lambda self: self.session.bound)
    profile = property(lambda self: self.session.profile)
    detail = property(lambda self: self.session.detail)
    time_s = property(lambda self: self.session.time_s)

    def _install(self, model: CalibratedModel):
        self.evaluator = Evaluator(model)
        self._hmap_model = HapticMap.from_model(model.haptic, self.gain)
        self.hmap = self._hmap_model.limited(self.limits)
        self.safety = Safety(self.hmap)

    def _set_limits(self, profile: ConsoleProfile):
        self._limits_of = profile
        self.limits = HardLimits.from_profile(profile)
        self.hmap = self._hmap_model.limited(self.limits)
        self.safety.h = self.hmap

    # ---- input --------------------------------------------------------------------------------------
    def on_datagram(self, data, addr, t_recv: float, wall_s: float | None = None) -> None:
        """Bytes from ``addr`` (a datagram, or a chunk of the serial stream) received at host time t_recv."""
        for tick in self.session.receive(data, addr, t_recv, wall_s):
            self.answer(tick, t_recv)
        if self.session.profile is not self._limits_of:       # a HELLO (or a new binding) changed the profile
            self._set_limits(self.session.profile)

    def on_message(self, msg, addr, t_recv: float) -> None:
        """A decoded frame (tests, in-process benchmarks): the session's checks, then the answer."""
        tick = self.session.receive_frame(msg, addr, t_recv)
        if self.session.profile is not self._limits_of:
            self._set_limits(self.session.profile)
        if tick is not None:
            self.answer(tick, t_recv)

    handle = on_message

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
    def answer(self, tick: Tick, t_recv: float) -> None:
        """The FORCE (and, to a recording console, FORCE_DETAIL) for one accepted STATE."""
        if self._pending is not None:
            old_model = self.evaluator.model
            self.evaluator, self._hmap_model = self._pending
            self.hmap = self._hmap_model.limited(self.limits)
            self.safety.h = self.hmap
            self._pending = None
            self.stats.swaps += 1
            if self.recorder is not None:
                # the event names the last row of the old model
                self.recorder.swap(self.latest[0] if self.latest else 0.0, old_model, self.evaluator.model)
        s = self.stats
        st = tick.state
        addr = tick.source
        if tick.restart:
            self.vel.reset()
        if tick.gap or tick.restart:
            self.safety.last = 0.0   # the console's coil is at zero: the force comes back at the slew limit
        depth, angle = tick.depth_m, tick.angle_rad
        v = self.vel.update(depth, tick.time_s)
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
        out, clamped, fault = self.safety.apply(rendered, tick.host_dt_s)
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
        self.tr.send(Force(flags, st.seq, out, ma, h.max_slew_N_s, ctr=st.ctr), addr)
        if self.session.detail:
            self.tr.send(ForceDetail(1 if fl & OUT_OF_VESSEL else 0, st.seq, phys, drag, shear, contact, depth, v,
                                     ctr=st.ctr), addr)
        s.frames += 1
        s.latency_us.add((time.perf_counter() - t_recv) * 1e6)
        self.latest = (tick.time_s, depth, drag, shear, contact, out)  # one tuple store: no locking needed
        if self.recorder is not None:
            self.recorder.put((tick.time_s, depth, angle, v, phys, out, drag, shear, contact, seg, flags))

    def serve(self, duration_s: float | None = None, status_interval_s: float = 5.0, stop: threading.Event | None = None):
        pc = time.perf_counter
        wall = time.time
        tr = self.tr
        dec_stats = self.session.decoder.stats
        stamps = getattr(tr, "timestamps", False)
        t0 = pc()
        next_status = t0 + status_interval_s
        last_status, last_bad = t0, 0
        next_check = t0 + 1.0
        n_dgram, frames_at_check, t_check, flooded = 0, 0, t0, False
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
                elif never or flooded:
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
                try:
                    batch = tr.recv_raw(timeout)
                except LinkLost as e:      # logged by the transport; the loop ends and serve exits non-zero
                    self.link_lost = str(e)
                    break
                if batch:
                    n_dgram += len(batch)
                    t_recv = pc()
                    w = wall()
                    n_before = self.stats.frames
                    for data, addr in batch:
                        self.on_datagram(data, addr, t_recv, w)
                    if self.stats.frames != n_before:      # a STATE of the session was answered
                        gap = t_recv - last_frame
                        period = next_period(period, gap)
                        last_frame = t_recv
                        if stamps and len(batch) == 1 and tr.rx_ns:
                            self.stats.server_share_us.add((time.time_ns() - tr.rx_ns) * 1e-3)
                if status_interval_s > 0 and now >= next_status:
                    bad = self.stats.bad(dec_stats)
                    rate = (bad - last_bad) / max(now - last_status, 1e-9)
                    self.log(self.stats.line(dec_stats, now - t0, rate))
                    last_status, last_bad = now, bad
                    next_status = now + status_interval_s
                if now >= next_check:
                    extra_hz = (n_dgram - (self.stats.frames - frames_at_check)) / max(now - t_check, 1e-9)
                    if not (always or never) and (extra_hz > FLOOD_BLOCK_HZ) != flooded:
                        flooded = not flooded
                        self.log(f"serve: {extra_hz:.0f} datagrams/s besides the console's frames: the loop waits "
                                 "for each datagram instead of spinning" if flooded else
                                 "serve: the extra datagrams stopped: the loop spins around each frame again")
                    n_dgram, frames_at_check, t_check = 0, self.stats.frames, now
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


def next_period(period: float, gap: float) -> float:
    """The loop's estimate of the frame period (s) after one more gap between answered frames: each gap
    clipped to 0.7-1.3 periods, then a 0.1 step. A stall of the console or of this loop (a gap of 5 periods)
    must not stretch the estimate, or the next frames come before the spin starts and each costs a wake-up
    from select (measured on a loaded machine: every frame did, round trip p50 145 us; clipped, 69% of the
    frames were caught spinning, p50 65 us)."""
    if not 2e-5 < gap < 0.05:
        return period
    g = 0.7 * period if gap < 0.7 * period else (1.3 * period if gap > 1.3 * period else gap)
    return period + 0.1 * (g - period)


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


_fmt = fmt_source
