"""One line and exit 2 for every bad input of issue 14; recordings; the console's exit code."""

import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.link.transport import UdpTransport, parse_hostport


def _run(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "vascsim", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def model_path(paper_vessel, tmp_path):
    p = tmp_path / "m.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(p)
    return str(p)


def _one_line_exit_2(r, *words):
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for w in words:
        assert w in r.stderr


def test_parse_hostport_ipv6_and_errors():
    assert parse_hostport("[::1]:5000") == ("::1", 5000)
    assert parse_hostport(":7") == ("127.0.0.1", 7)
    for bad in ("::1:5000", "[::1]5000", "host:http", "h:70000"):
        with pytest.raises(InputError):
            parse_hostport(bad)


def test_ipv6_loopback_link_works():
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    try:
        a = UdpTransport(("::1", 0))
    except InputError:
        pytest.skip("no IPv6 loopback here")
    from vascsim.link.protocol import State
    b = UdpTransport(("", 0), a.address)
    b.send(State(1, 2, 3, 4, 5))
    got = a.recv(0.5)
    assert got and got[0][0] == State(1, 2, 3, 4, 5) and got[0][1] == b.address
    a.close()
    b.close()


def test_serve_bad_addresses_one_line_exit_2(model_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    common = ["serve", "--model", model_path, "--duration-s", "0.1", "--status-interval-s", "0"]
    _one_line_exit_2(_run(*common, "--udp", f"127.0.0.1:{port}"), "in use")
    busy.close()
    _one_line_exit_2(_run(*common, "--udp", "no-such-host.invalid:5000"), "cannot resolve")
    _one_line_exit_2(_run(*common, "--udp", "192.0.2.1:5000", "--insecure"), "not an address of this machine")
    _one_line_exit_2(_run(*common, "--udp", "::1:5000"), "brackets")
    r = _run(*common, "--udp", "[::]:0")                                  # all interfaces: keyed by default
    assert r.returncode in (0, 2) and "Traceback" not in r.stderr        # 2 only where IPv6 is off
    assert r.returncode == 2 or "keyed (key" in r.stderr


def test_record_refuses_to_overwrite(model_path, tmp_path):
    rec = tmp_path / "served.csv"
    rec.write_text("precious\n" * 10)
    _one_line_exit_2(_run("serve", "--model", model_path, "--udp", "127.0.0.1:0", "--record", str(rec),
                          "--duration-s", "0.1"), "exists", "--overwrite")
    assert rec.read_text() == "precious\n" * 10
    r = _run("serve", "--model", model_path, "--udp", "127.0.0.1:0", "--record", str(rec), "--overwrite",
             "--duration-s", "0.2", "--status-interval-s", "0")
    assert r.returncode == 0, r.stderr
    _one_line_exit_2(_run("console", "--udp", "127.0.0.1:9", "--record", str(rec), "--duration-s", "0.1"), "exists")


def test_console_exits_non_zero_when_it_lost_its_host():
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead.bind(("127.0.0.1", 0))
    r = _run("console", "--udp", f"127.0.0.1:{dead.getsockname()[1]}", "--duration-s", "0.3")
    dead.close()
    assert r.returncode == 1 and "lost the host" in r.stderr and "Traceback" not in r.stderr
    _one_line_exit_2(_run("console", "--udp", "no-such-host.invalid:5000", "--duration-s", "0.1"), "cannot resolve")


def test_served_recording_has_physical_and_rendered_force(paper_vessel, tmp_path):
    from vascsim.core.session import read_session
    from vascsim.hardware.console import Motion, VirtualConsole
    from vascsim.link.profile import ConsoleProfile
    from vascsim.runtime.evaluator import Evaluator
    from vascsim.runtime.server import Server

    model = CalibratedModel(paper_vessel, Params(), "paper")
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(model, host, ConsoleProfile(), record=str(tmp_path / "served.csv"))   # default gains (300)
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": 5, "status_interval_s": 0, "stop": stop})
    th.start()
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.5, speed_m_s=0.02), max_force_age_s=0.05,
                         record=str(tmp_path / "con.csv"),
                         sensor_noise_N=0.002)
    log = con.run(0.5)
    stop.set()
    th.join()
    tr.close()
    host.close()
    s = read_session(tmp_path / "served.csv")
    ev = Evaluator(model)
    phys = [ev.evaluate(d, v, a)[3] for d, v, a in zip(s.depth_m, s.velocity_m_s, s.angle_rad)]
    assert s.force_N == pytest.approx(phys, rel=1e-6, abs=1e-12)
    rendered = s.extra["rendered_force_N"]
    assert abs(rendered).max() > 50 * abs(s.force_N).max()   # gains of 300 on the blood-flow forces
    # the console's recording holds the same physical force for the same depths (the host's FORCE_DETAIL, float32),
    # the rendered force and the sensor reading in their own columns
    c = read_session(tmp_path / "con.csv")
    assert log.recorded == len(c.depth_m) >= 450 and log.recorded + log.unrecorded == log.sent
    served = {round(t, 6): (d, v, f) for t, d, v, f in zip(s.time_s, s.depth_m, s.velocity_m_s, s.force_N)}
    pairs = [(row, served[round(t, 6)]) for t, *row in zip(c.time_s, c.depth_m, c.velocity_m_s, c.force_N)
             if round(t, 6) in served]
    assert len(pairs) >= 400     # the same frames: the same depth, velocity and force (float32 on the wire)
    got, want = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    assert got == pytest.approx(want, rel=1e-6, abs=1e-9)
    assert np.abs(c.extra["hand_depth_m"] - c.depth_m).max() < 1e-5          # the encoder's quantisation
    assert abs(c.extra["rendered_force_N"]).max() > 50 * abs(c.force_N).max()
    assert np.std(c.extra["sensor_force_N"] - c.extra["rendered_force_N"]) > 0.001


def test_console_profile_bad_json_one_line(tmp_path, model_path):
    p = tmp_path / "p.json"
    for text in ("[" * 50000 + "]" * 50000, '{"max_force_N": 1e400}', '{"max_force_N": 5.0, "x": 1}'):
        p.write_text(text)
        _one_line_exit_2(_run("serve", "--model", model_path, "--udp", "127.0.0.1:0", "--console-profile", str(p),
                              "--duration-s", "0.1"), str(p))
