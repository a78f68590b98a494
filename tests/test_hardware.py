import os
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vascsim.hardware.coil import Coil
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.hardware.echo import EchoHost
from vascsim.hardware.encoders import Clutch, QuadratureDecoder, delta_i32, quadrature_edges, wrap_i32
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import (Error, Force, ForceDetail, Heartbeat, Hello, State, StreamDecoder, cobs_decode,
                                       cobs_encode, crc16_ccitt_false, encode)
from vascsim.link.transport import UdpTransport

# the hex test vectors of docs/protocol.md
VECTORS = [
    (State(0x01, 1, 1000, 12345, -7), "000401010103e803010339300107f9ffffffae9500"),
    (Force(0x01, 1, 0.5, 250), "0004020101010101033ffa010103eeab00"),
    (Force(0x01, 1, 0.5, 250, 200.0), "0004020101010101033ffa05d0072ece00"),
    (Heartbeat(0, 7, 123456), "00021202070440e2010391d800"),
    (Error(1, 42, 0), "000411012a0101010103324000"),
    (Hello(2e5, 4096, 0.125, 2.0, 1.5, 2.5, 3000),
     "00031001010104504348010380450101023e010102400103c03f01052040b80b0103272b00"),
    (ForceDetail(0, 1, 0.375, 0.25, 0.125, 0.0, 0.0625, -0.5),
     "0002130201010103c03e0103803e0101023e01010101010101010103b03f010104bfa2d500"),
    (Hello(2e5, 4096, 0.125, 2.0, 1.5, 2.5, 3000, detail=True),
     "00041001040104504348010380450101023e010102400103c03f01052040b80b01035b0f00"),
]


def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1


@pytest.mark.parametrize("msg,hexstr", VECTORS)
def test_protocol_vectors(msg, hexstr):
    from pathlib import Path

    assert encode(msg).hex() == hexstr
    assert StreamDecoder().feed(bytes.fromhex(hexstr)) == [msg]
    assert StreamDecoder().decode_datagram(bytes.fromhex(hexstr)) == [msg]
    assert StreamDecoder().decode_datagram(bytes.fromhex(hexstr)[1:]) == [msg]   # without the leading 0x00 too
    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    assert f"`{hexstr}`" in doc


def test_all_frames_roundtrip():
    msgs = [State(3, 65535, 2**32 - 1, -2**31, 2**31 - 1), Force(7, 9, -1.25, -32768),
            Hello(2e5, 4096, 0.125, 2.0, 1.5, 2.5, 3000, True, False), Error(2, 5, 77), Heartbeat(1, 2, 3)]
    data = b"".join(encode(m) for m in msgs)
    dec = StreamDecoder()
    out = []
    for i in range(0, len(data), 3):  # any chunking
        out += dec.feed(data[i:i + 3])
    assert out == msgs and dec.stats["frames"] == len(msgs)


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_cobs_roundtrip(data):
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


@given(st.binary(max_size=400), st.integers(0, 50))
@settings(max_examples=2000, deadline=None)
def test_decoder_never_raises_on_garbage(data, cut):
    dec = StreamDecoder()
    dec.feed(data[:cut])
    for m in dec.feed(data[cut:]):
        assert type(m).__name__ in ("State", "Force", "Hello", "Error", "Heartbeat")


@given(st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=6))
@settings(max_examples=1500, deadline=None)
def test_mutated_frames_are_dropped_not_misread(mutations):
    good = State(1, 77, 123, 4567, -89)
    raw = bytearray(encode(good))
    for pos, val in mutations:
        raw[pos % (len(raw) - 1)] = val
    dec = StreamDecoder()
    got = dec.feed(bytes(raw) + encode(good))
    assert got[-1] == good  # resynchronised after whatever came before
    for m in got[:-1]:
        assert m == good or isinstance(m, (State, Force, Hello, Error, Heartbeat))


def test_decoder_counts_bad_frames():
    dec = StreamDecoder()
    bad_crc = bytearray(encode(State(1, 1, 1, 1, 1)))
    bad_crc[3] ^= 0x40
    wrong_type = encode(State(1, 1, 1, 1, 1))
    body = b"\x7f\x00\x01\x02\x03\x04\x05\x06"
    unknown = cobs_encode(body + struct.pack("<H", crc16_ccitt_false(body))) + b"\x00"
    dec.feed(bytes(bad_crc) + unknown + b"\x05\x01\x00" + os.urandom(500).replace(b"\x00", b"\x01"))
    assert dec.stats["crc"] >= 1 and dec.stats["type"] == 1 and dec.stats["overflow"] >= 1
    assert dec.feed(wrong_type) == [State(1, 1, 1, 1, 1)]   # its leading 0x00 ends the over-long run
    dec.feed(os.urandom(500).replace(b"\x00", b"\x01"))
    assert dec.feed(wrong_type[1:]) == []      # without it, glued to the run: discarded up to its 0x00
    assert dec.feed(wrong_type) == [State(1, 1, 1, 1, 1)]


def test_quadrature_x4_illegal_transitions_and_wrap():
    q = QuadratureDecoder()
    q.feed(quadrature_edges(0, 10))
    assert q.count == 10
    q.feed(quadrature_edges(10, 3, state=q.state))
    assert q.count == 3
    q.update(1 - (q.state >> 1), 1 - (q.state & 1))  # both channels at once
    assert q.errors == 1 and q.count == 3
    assert wrap_i32(2**31) == -2**31
    assert delta_i32(-2**31 + 5, 2**31 - 5) == 10


def test_clutch_accumulates_only_while_gripped():
    c = Clutch(0.1)
    c.move(0.08, True)
    c.move(0.0, False)   # released: carriage back, catheter stays
    c.move(0.0, True)    # re-grip
    c.move(0.05, True)
    c.move(0.09, True)
    assert c.depth_m == pytest.approx(0.17)
    assert c.move(0.2, True) == pytest.approx(0.18)  # the slide ends at 100 mm


def test_coil_saturation_slew_and_watchdog():
    p = ConsoleProfile(max_current_A=1.0, coil_N_per_A=2.0, max_force_N=5.0, max_slew_A_s=100.0)
    c = Coil(p)
    assert c.command(4.0, 0.0)          # within the force limit, twice the current limit: saturates
    o = c.step(0.0, 1e-3)
    assert o.saturated and o.slew_limited and o.current_A == pytest.approx(0.1)
    for k in range(1, 20):
        c.command(4.0, k * 1e-3)
        o = c.step(k * 1e-3, 1e-3)
    assert o.current_A == pytest.approx(1.0)
    t = 19e-3
    for k in range(1, 10):  # no more frames: zero within timeout + ramp
        o = c.step(t + k * 1e-3, 1e-3)
    assert o.current_A == 0.0 and o.watchdog
    assert not c.command(float("nan"), 1.0)
    assert c.step(1.0, 1e-3).current_A == 0.0


def test_coil_rejects_impossible_force_as_corrupt_not_clamped():
    p = ConsoleProfile(max_force_N=2.5, max_current_A=1.5, coil_N_per_A=2.0)
    c = Coil(p)
    for bad in (5.5e10, -3.0, float("inf"), float("nan")):
        assert not c.command(bad, 0.0)
    assert c.last_valid_s is None and c.step(0.0, 1e-3).watchdog
    assert not c.command(1.0, 0.0, current_mA=32767)     # a current field no healthy host sends
    assert c.command(2.6, 0.0, current_mA=1300)           # within the 10% margin: a command, then clamped
    assert c.step(0.0, 1e-3).current_A <= p.max_current_A


def test_profile_rejects_bad_values(tmp_path):
    from vascsim.core.errors import InputError

    (tmp_path / "p.json").write_text('{"counts_per_m": -1}')
    with pytest.raises(InputError, match="positive"):
        ConsoleProfile.load(tmp_path / "p.json")


def test_udp_console_against_echo_host(tmp_path):
    host = EchoHost(force_N=0.4).start()
    try:
        tr = UdpTransport(("127.0.0.1", 0), host.address)
        rec = tmp_path / "rec.csv"
        # a generous answer age: echo host and console share one interpreter here (its lock delays answers)
        con = VirtualConsole(tr, ConsoleProfile(), Motion("strokes", 1.0), record=str(rec), sensor_noise_N=0.001,
                             max_force_age_s=0.05)
        log = con.run(1.0)
        tr.close()
    finally:
        host.stop()
    assert log.sent == 1000
    assert log.received >= 995 and log.out_of_order == 0
    assert log.answered_seq == sorted(log.answered_seq)
    from vascsim.calib.data import load_sessions

    ds = load_sessions([rec])  # a recorded session feeds the calibration loader unchanged
    # a row per frame whose physical force (FORCE_DETAIL) came back; the others are counted, not written
    assert ds.sample_count == log.recorded >= 990 and log.recorded + log.unrecorded == log.sent
    from vascsim.core.session import read_session

    s = read_session(rec)
    live = s.extra["watchdog"][-300:] == 0    # ticks where the coil followed the host (a loaded CI machine
    assert live.sum() >= 200                  # may delay a few answers past the 3 ms watchdog)
    assert abs(s.force_N[-300:][live].mean() - 0.4) < 0.01


def test_watchdog_zeroes_coil_after_host_stops():
    host = EchoHost(force_N=1.0).start()
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.4))

    def tick(console, k, t):
        if k == 200:
            host.paused = True
    log = con.run(0.4, stop_host_at_s=0.2, on_tick=tick)
    tr.close()
    host.stop()
    p = ConsoleProfile()
    assert log.zero_after_stop_s is not None
    assert log.zero_after_stop_s <= p.watchdog_timeout_s + 1.0 / p.frame_rate_hz + 0.5e-3


def test_serial_over_pty():
    serial = pytest.importorskip("serial")  # noqa: F841
    import pty

    from vascsim.link.transport import SerialTransport

    master, slave = pty.openpty()
    tr = SerialTransport(os.ttyname(slave))
    msgs = [State(1, k, k * 1000, k, -k) for k in range(50)]
    os.write(master, b"".join(encode(m) for m in msgs))
    got = []
    for _ in range(50):
        got += [m for m, _ in tr.recv(0.01)]
        if len(got) == 50:
            break
    assert got == msgs
    tr.send(Force(1, 3, 0.25, 125))
    data = os.read(master, 100)
    assert StreamDecoder().feed(data) == [Force(1, 3, 0.25, 125)]
    tr.close()
    os.close(master)


def test_hand_model_yields_to_the_rendered_force():
    from vascsim.hardware.console import HandModel

    host = EchoHost(force_N=1.0).start()
    try:
        tr = UdpTransport(("127.0.0.1", 0), host.address)
        hand = HandModel(stiffness_N_m=300.0)
        con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 1.5, speed_m_s=0.0), hand=hand,
                             max_force_age_s=0.05)   # one interpreter for both ends: its lock delays answers
        con.run(1.5)
        tr.close()
    finally:
        host.stop()
    # a constant 1 N resisting force holds the hand 1/300 m behind its target (static equilibrium); ticks where
    # the watchdog acted (answers delayed on a loaded machine) are left out
    pos = [x[1] for x in con.trace[-300:] if not x[3]]
    assert len(pos) >= 200
    assert sum(pos) / len(pos) == pytest.approx(-1.0 / 300.0, rel=0.08)


def test_the_old_hardware_import_paths_still_work():
    """protocol, transport, keys and profile moved to vascsim.link; hardware/ keeps thin re-exports."""
    import vascsim.hardware.keys as hk
    import vascsim.hardware.profile as hp
    import vascsim.hardware.protocol as hpr
    import vascsim.hardware.transport as ht
    import vascsim.link.keys as lk
    import vascsim.link.profile as lp
    import vascsim.link.protocol as lpr
    import vascsim.link.transport as lt

    assert hpr.encode is lpr.encode and hpr.State is lpr.State and hpr._CTR is lpr._CTR
    assert hk.load_key is lk.load_key and hk.MODEL_LABEL == lk.MODEL_LABEL and hp.ConsoleProfile is lp.ConsoleProfile
    assert ht.UdpTransport is lt.UdpTransport and ht.SerialTransport is lt.SerialTransport
