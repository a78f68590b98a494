"""The host's side of a link session as a pure object: datagrams (or serial bytes) in, ``Tick`` events out.

No sockets, threads or clocks inside: every call is given ``now`` (the host's monotonic clock, s) and, for the
keyed counter check, ``wall_s`` (the host's wall clock, s). The server feeds it what its transport received and
answers each ``Tick`` (an accepted STATE, with depth and angle) with a FORCE; tests drive it with bytes alone.

Per datagram, cheapest first (docs/runtime.md, "Session binding"):
1. the source: the bound peer's datagrams are decoded; anyone else's are dropped before any decoding or tag
   check while the session is alive and cannot change hands (unkeyed, no ``rebind``), else pass a per-source
   and a global token bucket first (``limited`` when over), so a flood costs a dict lookup per datagram;
2. decoding (COBS, CRC-16, and keyed the HMAC tag);
3. keyed: the frame counter must advance within the session (``replay``) and may not be ahead of this host's
   wall clock by more than ``FUTURE_SLACK_S`` (``future``: a counter near 2^64 could otherwise hold a session);
4. binding: the first HELLO or valid STATE binds; a new peer binds once the session ended (silent for
   ``session_timeout_s``), with ``rebind`` by a HELLO, and keyed by an authenticated frame whose counter is
   above the session's (a console started later counts higher: a replayed capture can never keep the real
   console out);
5. STATE checks: duplicates, late frames, stale time stamps, impossible depth jumps (each dropped unless three
   come in a row, then followed as a restart).
Each refusal is logged once per reason and source (then at most one line a second), with its reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vascsim.core.errors import InputError
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import Hello, LinkKey, State, StreamDecoder

MAX_HAND_SPEED_M_S = 2.0   # 4x the console's force cut-off speed: no catheter is pushed faster
FUTURE_SLACK_S = 86400.0   # keyed: a counter (the console's wall clock, us) more than a day ahead is refused
PER_SOURCE_RATE_HZ = 20.0  # non-peer datagrams decoded per source and second (a console binding needs one)
PER_SOURCE_BURST = 10.0
GLOBAL_RATE_HZ = 1000.0    # non-peer datagrams decoded per second, all sources together
GLOBAL_BURST = 100.0
MAX_SOURCES = 4096         # per-source buckets kept (past this the table starts again; the global bucket holds)
LOGGED_MAX = 256           # (reason, source) pairs logged once each; past this one line a second
_LIMITED = (f"over the rate limit for sources other than the bound console ({PER_SOURCE_RATE_HZ:g}/s each, "
            f"{GLOBAL_RATE_HZ:g}/s in all): dropped undecoded")


@dataclass
class LinkStats:
    """What the session dropped, by reason (the server's status line shows them)."""

    duplicates: int = 0
    out_of_order: int = 0
    stale: int = 0
    restarts: int = 0
    foreign: int = 0        # datagrams from a source other than the bound peer, dropped
    limited: int = 0        # of those, dropped by the rate limits before any decoding
    replays: int = 0        # keyed: a frame counter that did not advance
    future: int = 0         # keyed: a counter far ahead of this host's clock
    implausible: int = 0    # STATE frames whose depth jumped faster than a hand can move
    bindings: int = 0


class Tick:
    """An accepted STATE, ready for the model. ``restart``: the kinematics start again (new session, console
    restart, re-zeroed encoder, jump in the time base); ``gap``: the force must start again from 0 N (a new
    binding, or no STATE answered for longer than the console's watchdog timeout on the host's clock, so the
    console's coil has ramped to zero); ``host_dt_s``: host-clock time since the last answered STATE (the slew
    limit's step); ``dt_s``: console time step (velocity)."""

    __slots__ = ("state", "source", "depth_m", "angle_rad", "time_s", "dt_s", "host_dt_s", "restart", "gap")

    def __init__(self, state, source, depth_m, angle_rad, time_s, dt_s, host_dt_s, restart, gap):
        self.state, self.source = state, source
        self.depth_m, self.angle_rad, self.time_s, self.dt_s = depth_m, angle_rad, time_s, dt_s
        self.host_dt_s, self.restart, self.gap = host_dt_s, restart, gap


class HostSession:
    """One bound console at a time. ``key``: a LinkKey (direction b"H") or None (unkeyed); ``stream``: the
    bytes are a serial stream (the line is the peer; source None) rather than one frame per datagram."""

    def __init__(self, profile: ConsoleProfile | None = None, key: LinkKey | None = None, *, stream: bool = False,
                 session_timeout_s: float = 1.0, rebind: bool = False, log=None, stats=None):
        self.base_profile = profile or ConsoleProfile()
        self.profile = self.base_profile
        self.key = key
        self.keyed = key is not None
        self.stream = stream
        self.decoder = StreamDecoder(key=key)
        self.session_timeout_s = float(session_timeout_s)
        self.rebind = rebind
        self.log = log or (lambda s: None)
        self.stats = stats if stats is not None else LinkStats()
        self.detail = False          # the bound console's HELLO asked for FORCE_DETAIL
        self.hello: Hello | None = None
        self.bound = False
        self.peer = None
        self.peer_seen = -math.inf   # host time of the peer's last accepted frame
        self.peer_ctr = -1
        self.time_s = 0.0            # the console's time line (s)
        self.last_seq: int | None = None
        self.last_time_us: int | None = None
        self._last_depth: float | None = None
        self._last_answer = -math.inf  # host time of the last Tick
        self._restart_pending = True
        self._gap_pending = True
        self._older = self._stale_run = self._jump_run = 0
        self._buckets: dict = {}
        self._global = [GLOBAL_BURST, None]
        self._logged: set = set()
        self._log_at = -math.inf

    # ---- input ---------------------------------------------------------------------------------------
    def receive(self, data, source, now: float, wall_s: float | None = None) -> list:
        """Bytes received from ``source`` (an address, or None for a serial line) at host time ``now`` ->
        the list of Ticks to answer (at most one for a datagram)."""
        if not self.stream and not (self.bound and source == self.peer) and not self._may_decode(source, now):
            return []
        st = self.decoder.stats
        auth = st["auth"]
        frames = self.decoder.feed(data) if self.stream else self.decoder.decode_datagram(data)
        if st["auth"] != auth:
            self._refused("auth", source, now, lambda: "its tag does not verify: another key, or an unkeyed "
                          "sender (--insecure at one end only)" if self.keyed else "not a frame of this link")
        out = []
        for msg in frames:
            t = self.receive_frame(msg, source, now, wall_s)
            if t is not None:
                out.append(t)
        return out

    def receive_frame(self, msg, source, now: float, wall_s: float | None = None):
        """A decoded (and, keyed, authenticated) frame -> a Tick, or None."""
        if self.keyed and wall_s is not None and msg.ctr > (wall_s + FUTURE_SLACK_S) * 1e6:
            self.stats.future += 1
            self._refused("future", source, now, lambda: f"its frame counter {msg.ctr} is more than "
                          f"{FUTURE_SLACK_S / 3600:g} h ahead of this host's clock (a counter near wrap?)")
            return None
        alive = self.bound and now - self.peer_seen <= self.session_timeout_s
        # the bound peer goes on (after a silence too); keyed, a counter that did not advance is a replay while
        # the session is alive, and after it ended a new session (so an old counter never locks the line out)
        if self.bound and source == self.peer and (alive or not self.keyed or msg.ctr > self.peer_ctr):
            if self.keyed:
                if msg.ctr <= self.peer_ctr:
                    self.stats.replays += 1
                    ctr, last = msg.ctr, self.peer_ctr
                    self._refused("replay", source, now, lambda: f"frame counter {ctr} not above the session's "
                                  f"{last} (a replayed frame)")
                    return None
                self.peer_ctr = msg.ctr
            self.peer_seen = now
            return self._accepted(msg, source, now)
        if not isinstance(msg, (State, Hello)):
            self._foreign(source, now)
            return None
        if not self.bound:
            why = "first HELLO" if isinstance(msg, Hello) else "first valid STATE"
        elif not alive:
            why = f"the previous peer was silent for more than {self.session_timeout_s:g} s"
        elif self.rebind and isinstance(msg, Hello):
            why = "HELLO with --rebind"
        elif self.keyed and msg.ctr > self.peer_ctr:
            why = "an authenticated console counting above the session's counter (started later)"
        else:
            self._foreign(source, now)
            return None
        self._bind(source, msg, now, why)
        return self._accepted(msg, source, now)

    # ---- the cheap gate before any decoding ----------------------------------------------------------
    def _may_decode(self, source, now: float) -> bool:
        """A datagram not from the bound peer: may it be decoded (and its tag checked)?"""
        if (self.bound and not self.keyed and not self.rebind
                and now - self.peer_seen <= self.session_timeout_s):
            self._foreign(source, now)       # nothing it could do: the session cannot change hands now
            return False
        g = self._global
        if g[1] is not None:
            g[0] = min(GLOBAL_BURST, g[0] + (now - g[1]) * GLOBAL_RATE_HZ)
        g[1] = now
        b = self._buckets.get(source)
        if b is None:
            if len(self._buckets) >= MAX_SOURCES:
                self._buckets.clear()
            b = self._buckets[source] = [PER_SOURCE_BURST, now]
        else:
            b[0] = min(PER_SOURCE_BURST, b[0] + (now - b[1]) * PER_SOURCE_RATE_HZ)
            b[1] = now
        if b[0] < 1.0 or g[0] < 1.0:
            self.stats.limited += 1
            self.stats.foreign += 1
            self._refused("limited", source, now, _LIMITED)
            return False
        b[0] -= 1.0
        g[0] -= 1.0
        return True

    # ---- binding -------------------------------------------------------------------------------------
    def _bind(self, source, msg, now: float, why: str) -> None:
        old = self.peer if self.bound else None
        was = self.bound
        self.bound, self.peer, self.peer_seen = True, source, now
        self.peer_ctr = msg.ctr if self.keyed else -1
        self.stats.bindings += 1
        self.last_seq = None
        self.last_time_us = None
        self._last_depth = None
        self._older = self._stale_run = self._jump_run = 0
        self._restart_pending = self._gap_pending = True
        self.profile = self.base_profile
        self.detail = False
        self.hello = None
        if source is not None or was:
            self.log(f"serve: session bound to {fmt_source(source)} ({why})"
                     + (f"; was {fmt_source(old)}" if was and old != source else ""))

    def _foreign(self, source, now: float) -> None:
        self.stats.foreign += 1
        self._refused("foreign", source, now, lambda: f"session bound to "
                      f"{fmt_source(self.peer) if self.bound else 'nobody yet'}; {self.stats.foreign} foreign so far",
                      prefix="dropped a frame from")

    def _refused(self, reason: str, source, now: float, text, prefix: str = "refused a frame from") -> None:
        """Log a refusal: each new (reason, source) once, then at most one line a second. ``text``: the reason's
        words, or a function making them (built only when a line is written: a flood pays no formatting)."""
        k = (reason, source)
        new = k not in self._logged and len(self._logged) < LOGGED_MAX
        if new:
            self._logged.add(k)
        if new or now - self._log_at >= 1.0:   # each new (reason, source) once, then at most a line a second
            self._log_at = now
            self.log(f"serve: {prefix} {fmt_source(source)} ({reason}: {text() if callable(text) else text})")

    # ---- accepted frames -----------------------------------------------------------------------------
    def _accepted(self, msg, source, now: float):
        if isinstance(msg, Hello):
            self.hello = msg
            self.profile = profile_from_hello(self.base_profile, msg)
            self.detail = msg.detail
            return None
        if isinstance(msg, State):
            return self._state(msg, source, now)
        return None

    def _restart(self) -> None:
        self._restart_pending = True
        self._last_depth = None
        self.last_time_us = None

    def _state(self, st: State, source, now: float):
        s = self.stats
        if self.last_seq is not None:
            ds = (st.seq - self.last_seq) & 0xFFFF
            if ds == 0:
                s.duplicates += 1
                return None
            if ds > 0x8000:
                # an older frame: late (drop it), unless older frames keep coming: the console restarted
                self._older += 1
                if self._older < 3:
                    s.out_of_order += 1
                    return None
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
                    return None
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
                return None
            self._restart()
        self._jump_run = 0
        self._last_depth = depth
        self.time_s += adv
        self.last_seq, self.last_time_us = st.seq, st.time_us
        host_dt = now - self._last_answer
        gap = self._gap_pending or host_dt > p.watchdog_timeout_s
        if gap or host_dt < 0.0:
            host_dt = 0.0
        self._last_answer = now
        t = Tick(st, source, depth, p.angle_rad(st.rotation_count), self.time_s, dt, host_dt,
                 self._restart_pending, gap)
        self._restart_pending = self._gap_pending = False
        return t


def fmt_source(addr) -> str:
    if addr is None:
        return "the serial line"
    return f"[{addr[0]}]:{addr[1]}" if ":" in str(addr[0]) else f"{addr[0]}:{addr[1]}"


def profile_from_hello(p: ConsoleProfile, h: Hello) -> ConsoleProfile:
    """The bound console says what it is: adopt its encoder resolutions, directions and coil constant; every
    limit the host derives can only go lower than the profile's (force, current, slew in N/s, watchdog), whatever
    the HELLO's coil constant (a larger one would otherwise raise the slew limit in N/s)."""
    try:
        k = float(h.coil_N_per_A)
        if not (math.isfinite(k) and k > 0.0):
            return p
        force = min(h.max_force_N, p.max_force_N, p.max_current_A * p.coil_N_per_A)
        slew_N_s = p.max_slew_A_s * p.coil_N_per_A
        return ConsoleProfile(counts_per_m=h.counts_per_m, counts_per_rev=h.counts_per_rev,
                              translation_direction=-1 if h.translation_reversed else 1,
                              rotation_direction=-1 if h.rotation_reversed else 1,
                              slide_length_m=h.slide_length_m, coil_N_per_A=k,
                              max_current_A=min(h.max_current_A, p.max_current_A),
                              max_force_N=force, max_slew_A_s=min(p.max_slew_A_s, slew_N_s / k),
                              watchdog_timeout_s=min(max(h.watchdog_timeout_us, 1) * 1e-6, p.watchdog_timeout_s),
                              max_velocity_m_s=p.max_velocity_m_s, watchdog_ramp_s=p.watchdog_ramp_s,
                              frame_rate_hz=p.frame_rate_hz)
    except (InputError, TypeError, ValueError, OverflowError):
        return p
