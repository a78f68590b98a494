"""Keyed link mode (issue 14): HMAC-SHA256 tag per frame, replay window, --insecure, test vectors."""

import subprocess
import sys
import threading
import time

import pytest

from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.keys import LINK_LABEL, subkey
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, Force, LinkKey, State, StreamDecoder, encode
from vascsim.link.transport import UdpTransport
from vascsim.runtime.server import Server

KEY = bytes(range(32))
# docs/protocol.md, keyed mode test vectors (link key = bytes 00..1f)
KEYED_VECTORS = [
    (State(0x01, 1, 1000, 12345, -7, ctr=1), b"C"),
    (Force(0x01, 1, 0.5, 250, ctr=1), b"H"),
]


def test_keyed_vectors_match_the_docs():
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    for msg, d in KEYED_VECTORS:
        wire = encode(msg, LinkKey(KEY, d)).hex()
        assert wire in doc
        rx = StreamDecoder(key=LinkKey(KEY, b"H" if d == b"C" else b"C"))
        (got,) = rx.feed(bytes.fromhex(wire))
        assert got == msg and got.ctr == msg.ctr
    assert subkey(bytes.fromhex("00" * 32), LINK_LABEL).hex() in doc


def test_tag_checks_direction_key_and_every_bit():
    tx = LinkKey(KEY, b"C")
    wire = encode(State(1, 5, 5000, 100, 0, ctr=99), tx)
    assert StreamDecoder(key=LinkKey(KEY, b"H")).feed(wire)            # host receives console frames
    assert not StreamDecoder(key=LinkKey(KEY, b"C")).feed(wire)        # a reflected frame is refused
    other = StreamDecoder(key=LinkKey(bytes(32), b"H"))
    assert not other.feed(wire) and other.stats["auth"] == 1
    plain = StreamDecoder(key=LinkKey(KEY, b"H"))
    assert not plain.feed(encode(State(1, 5, 5000, 100, 0))) and plain.stats["auth"] + plain.stats["length"] >= 1
    from vascsim.link.protocol import cobs_decode, crc16_ccitt_false, frame
    raw = cobs_decode(wire[1:-1])[:-2]
    for i in range(len(raw) * 8):                      # flip any bit, even with a correct CRC: refused
        b = bytearray(raw)
        b[i // 8] ^= 1 << (i % 8)
        dec = StreamDecoder(key=LinkKey(KEY, b"H"))
        assert dec.feed(frame(bytes(b))) == [] and crc16_ccitt_false(bytes(b)) is not None


def _keyed_pair(paper_vessel, **kw):
    host = UdpTransport(("127.0.0.1", 0), key=LinkKey(KEY, b"H"))
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), host, ConsoleProfile(), **kw)
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": 10, "status_interval_s": 0, "stop": stop},
                          daemon=True)
    th.start()
    return srv, host, stop, th


def test_keyed_session_end_to_end_and_replays_refused(paper_vessel, tmp_path):
    srv, host, stop, th = _keyed_pair(paper_vessel)
    tr = UdpTransport(("127.0.0.1", 0), host.address, key=LinkKey(KEY, b"C"))
    sent_raw = []
    orig = tr.send_raw

    def capture(data, to=None):
        sent_raw.append(data)
        orig(data, to)
    tr.send_raw = capture
    # a generous answer age: server and console share one interpreter here (its lock, not the link, delays them)
    log = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.5), record=str(tmp_path / "k.csv"),
                         max_force_age_s=0.05).run(0.5)
    assert log.received >= 0.97 * log.sent and not log.host_lost
    assert log.recorded >= 0.97 * log.sent and log.unsolicited == 0   # keyed FORCE_DETAIL frames, one per FORCE
    time.sleep(0.1)
    n = srv.stats.frames
    for raw in sent_raw[-50:]:                  # replayed from the console's own address
        orig(raw)
    time.sleep(0.2)
    assert srv.stats.frames == n and srv.stats.replays == 50
    plain = UdpTransport(("127.0.0.1", 0), host.address)   # unkeyed frames: refused
    plain.send(State(CLUTCH, 1, 1000, 100, 0))
    time.sleep(0.1)
    assert host.decoder.stats["auth"] >= 1 and srv.stats.frames == n
    stop.set()
    th.join()
    for t in (tr, plain, host):
        t.close()


def test_replayed_old_session_cannot_keep_the_real_console_out(paper_vessel):
    """A capture replayed to a host whose session ended may bind it (it is answered, to the replayer only), but
    the real console, counting higher, takes the session at its first frame (issue 21 item 5)."""
    srv, host, stop, th = _keyed_pair(paper_vessel, session_timeout_s=0.1)
    tx = LinkKey(KEY, b"C")
    old = UdpTransport(("127.0.0.1", 0), host.address, key=tx)
    for k in range(5):
        old.send(State(CLUTCH, k, k * 1000, 100, 0, ctr=1000 + k))
    time.sleep(0.3)                            # the session timed out
    evil = UdpTransport(("127.0.0.1", 0), host.address, key=tx)
    for k in range(5):                         # the recorded frames of that session, replayed from elsewhere
        evil.send_raw(encode(State(CLUTCH, k, k * 1000, 100, 0, ctr=1000 + k), tx))
    time.sleep(0.1)
    assert srv.peer == evil.address
    real = UdpTransport(("127.0.0.1", 0), host.address, key=tx)

    def replay_on(c, k, t):                    # the capture goes on being replayed during the real session
        evil.send_raw(encode(State(CLUTCH, 5 + k, (5 + k) * 1000, 100, 0, ctr=1005 + k), tx))
    log = VirtualConsole(real, ConsoleProfile(), Motion("push", 0.2), max_force_age_s=0.05).run(0.2, on_tick=replay_on)
    assert srv.peer == real.address and log.received >= 0.9 * log.sent
    assert srv.stats.foreign >= 150            # the replayer's frames, once the real console took the session
    stop.set()
    th.join()
    for t in (old, evil, real, host):
        t.close()


def test_console_refuses_replayed_force_with_the_right_seq():
    from vascsim.hardware.echo import EchoHost

    host = EchoHost(force_N=1.0)
    host.tr.close()
    host.tr = UdpTransport(("127.0.0.1", 0), key=LinkKey(KEY, b"H"))
    host.paused = True
    host.start()
    tr = UdpTransport(("127.0.0.1", 0), host.address, key=LinkKey(KEY, b"C"))
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.2))

    def tick(c, k, t):   # a FORCE with the right seq but the counter of an older STATE (a replay)
        host.tr.send(Force(1, c.seq, 2.0, 1000, ctr=c.ctr - 70000), tr.address)
    log = con.run(0.2, on_tick=tick)
    host.stop()
    tr.close()
    assert log.unsolicited >= 150 and log.received == 0 and con.coil.last_valid_s is None


def test_non_loopback_bind_is_keyed_by_default_and_insecure_says_so(paper_vessel, tmp_path):
    mp = tmp_path / "m.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(mp)
    base = [sys.executable, "-m", "vascsim", "serve", "--model", str(mp), "--duration-s", "0.1",
            "--status-interval-s", "0"]
    r = subprocess.run(base + ["--udp", "0.0.0.0:0"], capture_output=True, text=True)
    assert r.returncode == 0 and "keyed (key" in r.stderr and "UNKEYED" not in r.stderr, r.stderr
    r = subprocess.run(base + ["--udp", "0.0.0.0:0", "--insecure"], capture_output=True, text=True)
    assert r.returncode == 0 and "UNKEYED (--insecure)" in r.stderr, r.stderr
