"""The host's session logic as a pure object (issue 21 items 3-5, 9): bytes and times in, Ticks out; no socket,
thread or clock. The attacks of the issue are played against it directly."""

import pytest

from vascsim.link import session as S
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, Hello, LinkKey, State, encode
from vascsim.link.session import HostSession
from vascsim.runtime.haptics import HardLimits

KEY = bytes(range(32))
TX = LinkKey(KEY, b"C")
A, B, C = ("127.0.0.1", 1001), ("127.0.0.1", 1002), ("127.0.0.1", 1003)
WALL = 1.8e9            # the host's wall clock, s (2027)


def keyed(**kw):
    lines = []
    return HostSession(ConsoleProfile(), LinkKey(KEY, b"H"), log=lines.append, **kw), lines


def state(k, ctr, count=4000):
    return encode(State(CLUTCH, k & 0xFFFF, k * 1000, count, 0, ctr=ctr), TX)


def test_session_binds_answers_and_checks_without_sockets():
    s, lines = keyed()
    ticks = []
    for k in range(10):
        ticks += s.receive(state(k, 5000 + k, 4000 + k), A, k * 1e-3, WALL)
    assert len(ticks) == 10 and s.peer == A and "bound to 127.0.0.1:1001 (first valid STATE)" in lines[0]
    assert ticks[0].restart and ticks[0].gap and not ticks[1].restart and not ticks[1].gap
    assert ticks[1].host_dt_s == pytest.approx(1e-3) and ticks[5].depth_m == pytest.approx(4005 / 2e5)
    assert s.receive(state(9, 5009), A, 0.0101, WALL) == [] and s.stats.replays == 1    # a replayed frame
    assert s.receive(state(9, 6000), A, 0.0102, WALL) == [] and s.stats.duplicates == 1  # a duplicate seq
    assert s.receive(b"\x00garbage\x00", A, 0.011, WALL) == [] and s.decoder.bad() >= 1
    other = LinkKey(bytes(32), b"C")                    # another key: refused, said once with its reason
    for k in range(5):
        assert s.receive(encode(State(CLUTCH, 20 + k, 0, 0, 0, ctr=7000 + k), other), B, 0.02 + k * 1e-3, WALL) == []
    assert sum("(auth: its tag does not verify" in x and "127.0.0.1:1002" in x for x in lines) == 1


def test_counter_near_wrap_is_refused_and_cannot_hold_the_session():
    s, lines = keyed()
    near = 2**64 - 10
    for k in range(5):
        assert s.receive(state(k, near + k), A, k * 1e-3, WALL) == []
    assert not s.bound and s.stats.future == 5
    assert sum("future" in x for x in lines) == 1 and "ahead of this host's clock" in lines[0]
    fresh = int(WALL * 1e6)
    assert s.receive(state(0, fresh), B, 0.01, WALL) and s.peer == B
    # without a wall clock the near-wrap counter binds; once it stops, a fresh console (counting lower) is kept
    # out no longer than the session timeout
    s, _ = keyed(session_timeout_s=0.5)
    for k in range(5):
        s.receive(state(k, near + k), A, k * 1e-3)
    assert s.peer == A
    t_last = 4e-3
    for t in (0.01, 0.2, t_last + 0.49):
        assert s.receive(state(0, fresh), B, t) == []
    assert s.receive(state(1, fresh + 1), B, t_last + 0.501) and s.peer == B


def test_a_replayed_capture_cannot_keep_the_real_console_out():
    s, lines = keyed(session_timeout_s=1.0)
    capture = [state(k, 1_000_000 + k) for k in range(2000)]   # recorded from an earlier session
    fresh = int(WALL * 1e6)
    got_real = 0
    for k in range(2000):                       # a restarted host: the replayer binds first...
        s.receive(capture[k], C, k * 1e-3, WALL)
        if k >= 100:                            # ...the real console starts 0.1 s later, from its own address
            got_real += len(s.receive(state(k - 100, fresh + k), A, k * 1e-3 + 1e-4, WALL))
    assert s.peer == A and got_real == 1900     # taken at its first frame, answered from then on
    assert any("counting above the session's counter" in x for x in lines)
    assert s.stats.foreign >= 1899              # the rest of the capture: dropped
    # the same capture from the real console's own address (spoofed): replays within the session, refused
    for k in range(50):
        assert s.receive(capture[k], A, 2.0 + k * 1e-3, WALL) == []
    assert s.stats.replays == 50 and sum("(replay:" in x for x in lines) == 1


def test_an_old_counter_from_the_same_address_locks_nothing_out_after_the_timeout():
    s, _ = keyed(session_timeout_s=0.2)
    for k in range(5):
        s.receive(state(k, 10_000 + k), A, k * 1e-3, WALL)
    # the console restarts on the same address with its clock set back: refused while the session is alive...
    assert s.receive(state(0, 5000), A, 0.1, WALL) == []
    # ...and a new session after the timeout
    assert s.receive(state(0, 5001), A, 0.3, WALL) and s.receive(state(1, 5002), A, 0.301, WALL)


def test_foreign_datagrams_cost_no_tag_check_and_are_rate_limited():
    s, _ = keyed()
    for k in range(3):
        s.receive(state(k, 10 + k), A, k * 1e-3, WALL)
    junk = state(0, 99)[:-3] + b"\x01\x01\x00"           # a wrong tag (and CRC): whatever it is, from elsewhere
    n, answered = 40_000, 0
    checked0 = sum(s.decoder.stats.values())
    for i in range(n):                                   # 40,000 a second from 4,000 source addresses
        t = 0.01 + i / n
        s.receive(junk, ("127.0.0.%d" % (2 + i % 200), 2000 + i % 20), t, WALL)
        if i % 40 == 0:
            k = 3 + i // 40
            answered += len(s.receive(state(k, 13 + i // 40), A, t + 1e-5, WALL))
    decoded = sum(s.decoder.stats.values()) - checked0 - answered
    assert answered == n // 40                           # every frame of the console answered
    assert decoded <= S.GLOBAL_RATE_HZ * 1.0 + S.GLOBAL_BURST + 1   # the rest dropped before any decoding
    assert s.stats.limited >= n - decoded - 1
    # unkeyed, a live session cannot change hands: nothing from elsewhere is decoded at all
    u = HostSession(ConsoleProfile())
    u.receive(encode(State(CLUTCH, 0, 0, 100, 0)), A, 0.0)
    before = dict(u.decoder.stats)
    for i in range(1000):
        u.receive(encode(State(CLUTCH, 1, 1000, 100, 0)), B, 1e-4 * i)
    assert u.decoder.stats == before and u.stats.foreign == 1000


@pytest.mark.parametrize("k,force,current,watchdog_us", [(20.0, 10.0, 5.0, 100_000), (1e6, 2.5, 1.5, 3000),
                                                         (0.1, 2.5, 1.5, 3000), (2.0, 100.0, 100.0, 10**9)])
def test_a_hello_can_only_lower_the_hosts_limits(k, force, current, watchdog_us):
    base = ConsoleProfile()
    s = HostSession(base)
    s.receive(encode(State(CLUTCH, 0, 0, 100, 0)), A, 0.0)
    s.receive(encode(Hello(2e5, 4096, 0.1, k, current, force, watchdog_us)), A, 1e-3)
    lo, hi = HardLimits.from_profile(s.profile), HardLimits.from_profile(base)
    assert s.profile is not base and s.profile.coil_N_per_A == pytest.approx(k, rel=1e-6)   # f32 on the wire
    assert lo.max_force_N <= hi.max_force_N and lo.max_slew_N_s <= hi.max_slew_N_s + 1e-9
    assert lo.max_current_A <= hi.max_current_A and s.profile.watchdog_timeout_s <= base.watchdog_timeout_s


def test_slew_step_uses_the_hosts_clock_and_restarts_after_a_gap(paper_vessel):
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.params import Params
    from vascsim.runtime.server import Server

    class Sink:
        def __init__(self):
            self.sent = []

        def send(self, msg, to=None):
            self.sent.append(msg)
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), Sink(), ConsoleProfile())
    slew = srv.hmap.max_slew_N_s
    # console stamps 10 ms apart (forged or odd), host clock 1 ms apart: steps of slew * 1 ms, not 10 ms
    for k in range(30):
        srv.handle(State(CLUTCH, k, k * 10_000, 40_000, 0), None, k * 1e-3)
    f = [m.force_N for m in srv.tr.sent]
    steps = [b - a for a, b in zip(f, f[1:])]
    assert f[0] == 0.0 and max(steps) <= slew * 1e-3 + 1e-9 and f[-1] > 1.0
    assert all(m.slew_N_s == pytest.approx(slew) for m in srv.tr.sent)   # the coil is told the limit too
    # a gap longer than the console's watchdog timeout (its coil has ramped to 0): the force comes back from 0
    srv.handle(State(CLUTCH, 30, 300_000, 40_000, 0), None, 29e-3 + 0.02)
    srv.handle(State(CLUTCH, 31, 310_000, 40_000, 0), None, 29e-3 + 0.021)
    assert srv.tr.sent[-2].force_N == 0.0 and srv.tr.sent[-1].force_N == pytest.approx(slew * 1e-3)
