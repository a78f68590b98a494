"""The attacks of issue 14, reproduced against a real server/console over UDP loopback, then required to fail."""

import socket
import threading
import time

import pytest

from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, FORCE_ENABLED, Force, Hello, State, encode
from vascsim.link.transport import UdpTransport
from vascsim.runtime.server import Server


def _serve(srv, seconds=10.0):
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": seconds, "status_interval_s": 0, "stop": stop},
                          daemon=True)
    th.start()
    return th, stop


def _attacker():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _collect(tr, n, timeout_s=1.0):
    got = []
    t0 = time.monotonic()
    while len(got) < n and time.monotonic() - t0 < timeout_s:
        got += [m for m, _ in tr.recv(0.02) if isinstance(m, Force)]
    return got


@pytest.fixture
def served(paper_vessel):
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), host, ConsoleProfile())
    th, stop = _serve(srv)
    yield srv, host
    stop.set()
    th.join()
    host.close()


def test_second_peer_hello_does_not_take_the_session(served):
    srv, host = served
    con = UdpTransport(("127.0.0.1", 0), host.address)
    con.send(ConsoleProfile().hello())
    for k in range(20):
        con.send(State(CLUTCH, k, k * 1000, 4000, 0))
    base = _collect(con, 20)
    assert len(base) == 20
    evil = _attacker()
    evil.sendto(encode(Hello(1.0, 4096, 0.1, 2.0, 1.5, 2.5, 3000)), host.address)           # 1 count/m
    evil.sendto(encode(Hello(2e5, 4096, 0.1, 2.0, 1.5, 2.5, 3000, True, True)), host.address)  # reversed
    time.sleep(0.05)
    for k in range(20, 40):
        con.send(State(CLUTCH, k, k * 1000, 4000, 0))
    after = _collect(con, 20)
    assert len(after) == 20
    # the forged HELLOs changed nothing: the host still maps 4000 counts through the bound console's profile (the
    # rendered force itself ramps on the host's clock, so it depends on how fast the frames came)
    assert srv.latest[1] == pytest.approx(4000 / ConsoleProfile().counts_per_m, rel=1e-12)
    assert all(abs(f.force_N) <= ConsoleProfile().max_force_N for f in base + after)
    assert srv.profile.counts_per_m == ConsoleProfile().counts_per_m
    assert srv.stats.foreign == 2 and srv.peer == con.address
    con.close()
    evil.close()


def test_spoofed_far_ahead_state_does_not_stall_the_real_console(served):
    srv, host = served
    con = UdpTransport(("127.0.0.1", 0), host.address)
    evil = _attacker()
    got = []
    for k in range(300):
        con.send(State(CLUTCH, k, k * 1000, 4000 + k, 0))
        if k % 50 == 10:
            evil.sendto(encode(State(CLUTCH, (k + 1) & 0xFFFF, 0x7FFFFFFF, 0, 0)), host.address)
        got += [m for m, _ in con.recv(0.002) if isinstance(m, Force)]
    got += _collect(con, 300 - len(got))
    assert len(got) == 300
    assert srv.stats.stale == 0 and srv.stats.foreign == 6
    con.close()
    evil.close()


def test_first_valid_state_binds_without_hello(served):
    srv, host = served
    a = UdpTransport(("127.0.0.1", 0), host.address)
    b = UdpTransport(("127.0.0.1", 0), host.address)
    a.send(State(CLUTCH, 0, 0, 100, 0))
    assert len(_collect(a, 1)) == 1
    b.send(State(CLUTCH, 1, 1000, 100, 0))
    assert _collect(b, 1, 0.2) == []
    assert srv.peer == a.address and srv.stats.foreign == 1
    a.close()
    b.close()


def test_new_peer_only_after_the_session_timed_out(paper_vessel):
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), host, ConsoleProfile(), session_timeout_s=0.2)
    th, stop = _serve(srv)
    a = UdpTransport(("127.0.0.1", 0), host.address)
    b = UdpTransport(("127.0.0.1", 0), host.address)
    a.send(State(CLUTCH, 0, 0, 100, 0))
    assert len(_collect(a, 1)) == 1
    b.send(State(CLUTCH, 0, 0, 100, 0))
    assert _collect(b, 1, 0.1) == []
    time.sleep(0.3)                   # a went silent: the session ended
    b.send(State(CLUTCH, 1, 1000, 100, 0))
    assert len(_collect(b, 1)) == 1 and srv.peer == b.address
    stop.set()
    th.join()
    for t in (a, b, host):
        t.close()


def test_explicit_rebind_flag_lets_a_new_hello_take_over(paper_vessel):
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), host, ConsoleProfile(), rebind=True)
    th, stop = _serve(srv)
    a = UdpTransport(("127.0.0.1", 0), host.address)
    b = UdpTransport(("127.0.0.1", 0), host.address)
    a.send(State(CLUTCH, 0, 0, 100, 0))
    assert len(_collect(a, 1)) == 1
    b.send(ConsoleProfile().hello())
    b.send(State(CLUTCH, 0, 0, 100, 0))
    assert len(_collect(b, 1)) == 1 and srv.peer == b.address
    stop.set()
    th.join()
    for t in (a, b, host):
        t.close()


def test_forged_force_from_elsewhere_never_feeds_the_console_watchdog():
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # the host: bound, never answers
    dead.bind(("127.0.0.1", 0))
    tr = UdpTransport(("127.0.0.1", 0), dead.getsockname())
    evil = _attacker()
    p = ConsoleProfile()
    con = VirtualConsole(tr, p, Motion("push", 0.3))

    def tick(c, k, t):               # a forged FORCE at the coil limit answering every STATE
        evil.sendto(encode(Force(FORCE_ENABLED, (c.seq - 1) & 0xFFFF, 2.4, 1200)), tr.address)
        evil.sendto(encode(Force(FORCE_ENABLED, c.seq & 0xFFFF, 2.4, 1200)), tr.address)
    con.run(0.3, on_tick=tick)
    assert con.coil.last_valid_s is None
    assert max(abs(x[2]) for x in con.trace) == 0.0
    assert con.log.host_lost
    for s in (tr, dead, evil):
        s.close()


def test_zero_flood_is_dropped_unread_and_the_console_is_still_answered(served):
    srv, host = served
    stop = threading.Event()
    sent = [0]

    def flood():                         # 2,048-byte datagrams of zeros at 2,000/s from another address
        s = _attacker()
        junk = bytes(2048)
        t0 = time.perf_counter()
        while not stop.is_set():
            s.sendto(junk, host.address)
            sent[0] += 1
            while time.perf_counter() - t0 < sent[0] / 2000.0 and not stop.is_set():
                time.sleep(0.0002)
        s.close()
    th = threading.Thread(target=flood, daemon=True)
    th.start()
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    # (a generous answer age: flood, server and console share one interpreter here; the bench measures 1 ms)
    log = VirtualConsole(tr, ConsoleProfile(), Motion("push", 1.0), max_force_age_s=0.05).run(1.0)
    stop.set()
    th.join()
    tr.close()
    assert sent[0] > 1000
    assert log.received >= 0.95 * log.sent          # bench/runtime_latency.py measures the 99% target
    assert host.decoder.stats["oversize"] >= 0.9 * sent[0] - 50
    line = srv.stats.line(host.decoder.stats, 1.0, 2000.0)
    assert f"bad {srv.stats.bad(host.decoder.stats)} (2000/s now)" in line and "oversize" in line


def test_decoding_cost_is_bounded_per_byte_whatever_the_content():
    import os as _os

    from vascsim.link.protocol import StreamDecoder

    def cost(data, reps=40, trials=9):
        # the least of several trials: a preemption on a busy machine lengthens one trial, not the least
        dec = StreamDecoder()
        best = float("inf")
        for _ in range(trials):
            t0 = time.perf_counter()
            for _ in range(reps):
                dec.feed(data)
                dec.decode_datagram(data)
            best = min(best, (time.perf_counter() - t0) / reps)
        return best
    zeros, rand, ones = bytes(2048), _os.urandom(2048), b"\x01" * 2048
    c = [cost(x) for x in (zeros, rand, ones)]
    assert max(c) < 100e-6                      # was 560 us for the zeros
    assert max(c) < 8 * min(c) + 20e-6


def test_console_rejects_an_impossible_force_as_corrupt():
    from vascsim.hardware.echo import EchoHost

    host = EchoHost(force_N=5.5e10).start()   # the CRC-16 residual case of the issue: a FORCE of 5.5e10 N
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.2))
    log = con.run(0.2)
    tr.close()
    host.stop()
    assert log.corrupt >= 150 and log.received == 0
    assert max(abs(x[2]) for x in con.trace) == 0.0 and log.host_lost


def test_no_frame_is_read_out_of_the_tail_of_an_over_long_run():
    """Found by bench/fuzz_link.py: after an overflow the rest of the run, up to the next 0x00, is discarded; a
    frame's own leading 0x00 ends the garbage, so the frame after it is read (issue 21 item 6)."""
    from vascsim.link.protocol import StreamDecoder, cobs_encode, crc16_ccitt_false

    good = State(1, 2, 3, 4, 5)
    raw = encode(good)
    assert raw[0] == 0 and raw[-1] == 0
    for chunk in (1, 3, 64, 70, 1000):
        for junk in (b"\x01" * 100, b"\x13\x37garbage", bytes(range(1, 40))):
            dec = StreamDecoder()
            data = junk + raw
            got = []
            for i in range(0, len(data), chunk):
                got += dec.feed(data[i:i + chunk])
            assert got == [good]                # garbage before a frame no longer takes the frame with it
        dec = StreamDecoder()
        data = b"\x01" * 100 + raw[1:]          # without its leading delimiter the frame is glued to the run
        got = []
        for i in range(0, len(data), chunk):
            got += dec.feed(data[i:i + chunk])
        assert got == [] and dec.stats["overflow"] >= 1
        assert dec.feed(raw) == [good]          # resynchronised at the delimiter
    block = cobs_encode(bytes(61) + b"\x00\x00")   # a 64-byte block: one more than the largest frame
    assert len(block) == 64
    assert StreamDecoder().decode_datagram(block + b"\x00") == []
    assert crc16_ccitt_false(b"") == 0xFFFF


def test_foreign_frames_are_logged_per_new_address_then_once_a_second(paper_vessel):
    lines = []
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), UdpTransport(("127.0.0.1", 0)), ConsoleProfile(),
                 log=lines.append)
    st = State(CLUTCH, 0, 0, 100, 0)
    assert srv.session.receive_frame(st, ("127.0.0.1", 1), 0.0) is not None
    for k in range(1000):                      # 1000 spoofed source ports within half a second
        assert srv.session.receive_frame(st, ("127.0.0.1", 2 + k), 0.5 * k / 1000) is None
    assert srv.stats.foreign == 1000
    assert sum("dropped a frame from 127.0.0.1:" in x for x in lines) <= 256 + 1
    assert "127.0.0.1:2 " in lines[1] and "session bound to 127.0.0.1:1" in lines[1]
    srv.tr.close()


def test_state_with_an_impossible_depth_jump_is_dropped_unless_it_persists(paper_vessel):
    class Sink:
        sent = []

        def send(self, msg, to=None):
            self.sent.append(msg)
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), Sink(), ConsoleProfile())
    for k in range(5):
        srv.handle(State(CLUTCH, k, k * 1000, 4000, 0), None, 0.0)
    srv.handle(State(CLUTCH, 5, 5000, 4000 + 2_000_000, 0), None, 0.0)   # 10 m in 1 ms: a CRC-16 residual
    assert len(Sink.sent) == 5 and srv.stats.implausible == 1
    srv.handle(State(CLUTCH, 6, 6000, 4010, 0), None, 0.0)
    assert len(Sink.sent) == 6 and srv.time_s == pytest.approx(6e-3)     # the dropped frame cost no time
    for k in range(7, 10):                                                # a persistent jump: followed
        srv.handle(State(CLUTCH, k, k * 1000, 900_000, 0), None, 0.0)
    assert len(Sink.sent) == 7 and srv.stats.implausible == 3      # the third is taken


def test_default_loop_blocks_when_idle_and_spin_mode_does_not(paper_vessel):
    import gc

    model = CalibratedModel(paper_vessel, Params(), "paper")
    cpu = {}
    c0 = time.thread_time()
    gc.collect()                      # serve() starts with one full collection: its cost, on this heap
    gc_cost = time.thread_time() - c0
    for spin in (None, True):
        host = UdpTransport(("127.0.0.1", 0))
        srv = Server(model, host, ConsoleProfile(), spin=spin)
        c0 = time.thread_time()
        srv.serve(duration_s=1.0, status_interval_s=0)
        cpu[spin] = time.thread_time() - c0
        host.close()
    # spinning takes a core (about 1 s of CPU in 1 s on a quiet machine, 0.4 s with twice as many busy processes
    # as cores); the default, idle, blocks: only its start-up collection
    assert cpu[None] < 2 * gc_cost + 0.1 and cpu[True] - cpu[None] > 0.15, cpu   # (0.25 s at 3x load)


def test_a_flood_of_other_datagrams_makes_the_default_loop_wait_instead_of_spin(paper_vessel):
    """A loop spinning at a real-time priority keeps the kernel's packet delivery off its core: under a flood the
    default loop must wait in select (each datagram still wakes it), and say so once."""
    from vascsim.runtime import server as S

    class Flood:
        timestamps = False
        timeouts = []

        def recv_raw(self, timeout_s=0.0):
            self.timeouts.append(timeout_s)
            time.sleep(1e-4)
            return [(b"\x00junk-datagram\x00", ("10.0.0.9", 4000 + k)) for k in range(5)]   # ~40,000 a second

        def send(self, msg, to=None):
            pass

    lines = []
    tr = Flood()
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), tr, ConsoleProfile(), log=lines.append)
    srv.serve(duration_s=1.4, status_interval_s=0)
    said = [x for x in lines if "instead of spinning" in x]
    assert len(said) == 1, lines
    assert tr.timeouts[-1] == S.BLOCK_TIMEOUT_S
    assert srv.stats.foreign + srv.stats.bad(srv.session.decoder.stats) > 1000   # every one counted, none answered
