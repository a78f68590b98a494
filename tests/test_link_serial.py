"""Issue 21 item 6 over a pseudo-terminal: a hung-up serial line is detected, logged, reopened or the process
exits non-zero (never a silent spin); a frame after garbage on the line is still read; keyed by default."""

import os
import subprocess
import sys
import time
import tty

import pytest

pytest.importorskip("serial")
if not hasattr(os, "openpty"):
    pytest.skip("no pseudo-terminals here", allow_module_level=True)

from vascsim.link.keys import link_key_for_cli  # noqa: E402
from vascsim.link.protocol import CLUTCH, Force, LinkKey, State, StreamDecoder, encode  # noqa: E402
from vascsim.link.transport import LinkLost, SerialTransport  # noqa: E402


def _pty():
    master, slave = os.openpty()
    tty.setraw(master)
    return master, slave, os.ttyname(slave)


def _read_frames(master, dec, want, timeout_s=5.0):
    import select

    got = []
    t0 = time.monotonic()
    while len(got) < want and time.monotonic() - t0 < timeout_s:
        r, _, _ = select.select([master], [], [], 0.05)
        if r:
            got += dec.feed(os.read(master, 4096))
    return got


def test_serve_on_a_serial_line_answers_then_exits_non_zero_when_it_hangs_up(paper_vessel, tmp_path):
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.params import Params

    mp = tmp_path / "m.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(mp)
    master, slave, path = _pty()
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", str(mp), "--serial", path,
                             "--serial-reconnect-s", "0.5", "--duration-s", "30", "--status-interval-s", "0"],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        line = proc.stderr.readline()
        assert "keyed (key" in line, line                  # keyed by default on serial too
        os.close(slave)
        secret, _ = link_key_for_cli(None, False)
        tx = LinkKey(secret, b"C")
        rx = StreamDecoder(key=tx)                         # the console end receives the host's direction
        ctr = time.time_ns() // 1000
        for k in range(20):                                # garbage before every other frame: still read
            os.write(master, (b"\x13\x37garbage" if k % 2 else b"") + encode(State(CLUTCH, k, k * 1000, 4000, 0,
                                                                                  ctr=ctr + k), tx))
            time.sleep(0.002)
        got = [m for m in _read_frames(master, rx, 20) if isinstance(m, Force)]
        assert len(got) == 20
        t_hang = time.monotonic()
        os.close(master)                                   # the line hangs up (a USB adapter pulled)
        rc = proc.wait(timeout=20)
        took = time.monotonic() - t_hang
    finally:
        if proc.poll() is None:
            proc.kill()
        err = proc.stderr.read()
    assert rc == 1 and "hung up" in err and "did not come back within 0.5 s" in err and "Traceback" not in err
    assert took < 10


def test_a_hung_up_line_is_reopened_and_the_link_goes_on():
    m1, s1, p1 = _pty()
    lines = []
    tr = SerialTransport(p1, reconnect_s=2.0, log=lines.append)
    os.close(s1)
    os.write(m1, encode(State(1, 1, 1, 1, 1)))
    assert [m for m, _ in tr.recv(0.5)] == [State(1, 1, 1, 1, 1)]
    os.write(m1, encode(State(1, 2, 2, 2, 2))[:7])        # half a frame, then the line goes
    m2, s2, p2 = _pty()
    import serial

    tr._open = lambda: serial.Serial(p2, timeout=0, write_timeout=0)   # the adapter comes back (elsewhere)
    os.close(m1)
    time.sleep(0.05)
    assert tr.recv(0.2) == [] and tr.hangups == 1 and tr.reconnects == 1
    assert "hung up" in lines[0] and "reopened" in lines[1]
    os.close(s2)
    os.write(m2, encode(State(1, 3, 3, 3, 3)))
    assert [m for m, _ in tr.recv(0.5)] == [State(1, 3, 3, 3, 3)]   # the half frame was not glued to it
    tr.close()
    os.close(m2)


def test_a_line_that_stays_gone_raises_link_lost_quickly_and_quietly():
    m, s, p = _pty()
    tr = SerialTransport(p, reconnect_s=0.3, log=lambda s: None)
    os.close(s)
    os.close(m)
    t0, c0 = time.monotonic(), time.process_time()
    with pytest.raises(LinkLost, match="did not come back within 0.3 s"):
        for _ in range(100):
            tr.recv_raw(0.01)
    assert time.monotonic() - t0 < 2.0 and time.process_time() - c0 < 0.2   # waited, did not spin


def test_console_on_a_serial_line_exits_non_zero_when_it_hangs_up():
    master, slave, path = _pty()
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "console", "--serial", path, "--duration-s", "20",
                             "--serial-reconnect-s", "0.3"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            text=True)
    try:
        proc.stderr.readline()
        os.close(slave)
        _read_frames(master, StreamDecoder(key=LinkKey(link_key_for_cli(None, False)[0], b"C")), 5, 2.0)
        os.close(master)
        rc = proc.wait(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        err = proc.stderr.read()
    assert rc == 1 and "hung up" in err and "did not come back" in err and "Traceback" not in err
