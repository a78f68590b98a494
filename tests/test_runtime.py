import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import CLUTCH, FORCE_FAULT, Force, State, encode
from vascsim.link.transport import UdpTransport
from vascsim.runtime.evaluator import Evaluator
from vascsim.runtime.server import Server


def test_runtime_and_hardware_import_lean():
    code = ("import sys, vascsim.runtime.server, vascsim.runtime.cli, vascsim.hardware.console, "
            "vascsim.hardware.cli, vascsim.link.protocol, vascsim.link.transport, vascsim.link.keys, "
            "vascsim.link.profile, vascsim.link.session; heavy = [m for m in ('warp', 'jax', 'torch', 'trimesh', 'rerun', 'scipy') "
            "if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    # the link, shared by both ends, sits below them: it imports neither (nor anything heavy)
    code = ("import sys, vascsim.link.protocol, vascsim.link.transport, vascsim.link.keys, vascsim.link.profile, "
            "vascsim.link.session; print([m for m in sys.modules if m.split('.')[0] in ('warp', 'jax', 'torch', "
            "'trimesh', 'rerun', 'scipy') or m.startswith(('vascsim.hardware', 'vascsim.runtime'))])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("mode", ["paper", "physical"])
def test_evaluator_agrees_with_warp_kernels(device, paper_vessel, mode):
    from vascsim.kernels.simulator import Simulator, motion_batch

    d, ang = motion_batch("random", 2, 400, 5e-3, paper_vessel, seed=4)
    vel = np.gradient(d, 5e-3, axis=1)
    f = Simulator(paper_vessel, Params(), mode, device=device, dtype=np.float64).rollout(d, vel, ang)
    ev = Evaluator(CalibratedModel(paper_vessel, Params(), mode))
    got = np.array([[ev.evaluate(d[b, t], vel[b, t], ang[b, t])[3] for t in range(d.shape[1])] for b in range(2)])
    scale = np.abs(f.force_N).max()
    assert np.max(np.abs(got - f.force_N)) <= 1e-5 * scale


def _serve_in_thread(srv, seconds):
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": seconds, "status_interval_s": 0, "stop": stop},
                          daemon=True)
    th.start()
    return th, stop


def test_served_force_at_gain_1_is_the_physical_force(paper_vessel, tmp_path):
    model = CalibratedModel(paper_vessel, Params(), "paper")
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(model, host, ConsoleProfile(), gain=1.0, record=str(tmp_path / "served.csv"))
    th, stop = _serve_in_thread(srv, 5.0)
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    # a generous answer age: server and console share one interpreter here (its lock, not the link, delays them)
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 1.0, speed_m_s=0.02), max_force_age_s=0.05)
    log = con.run(1.0)
    stop.set()
    th.join()
    tr.close()
    host.close()
    assert log.received >= 990 and srv.stats.frames >= 990
    from vascsim.core.session import read_session

    s = read_session(tmp_path / "served.csv")
    ev = Evaluator(model)
    want = np.array([ev.evaluate(d, v, a)[3] for d, v, a in zip(s.depth_m, s.velocity_m_s, s.angle_rad)])
    np.testing.assert_allclose(s.force_N, want, rtol=1e-6, atol=1e-12)


def test_faults_garbage_restart_duplicates_and_nan(paper_vessel):
    model = CalibratedModel(paper_vessel, Params(), "paper")
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(model, host, ConsoleProfile())
    th, stop = _serve_in_thread(srv, 5.0)
    c = UdpTransport(("127.0.0.1", 0), host.address)

    def exchange(msgs, raw=b""):
        if raw:
            c.send_raw(raw)
        for m in msgs:
            c.send(m)
        got = []
        for _ in range(50):
            got += [m for m, _ in c.recv(0.02)]
            if len(got) >= len(msgs):
                break
        return got

    got = exchange([State(CLUTCH, k, k * 1000, 2000 + k, 0) for k in range(10)], raw=b"\x13\x37garbage\x00")
    assert len(got) == 10
    exchange([State(CLUTCH, 9, 9000, 2009, 0)])          # duplicate: dropped
    got = exchange([State(CLUTCH, 3, 3000, 2003, 0)])     # late: dropped
    assert got == []
    got = exchange([State(CLUTCH, k, k * 1000, 2000, 0) for k in range(5)])  # the console restarted
    assert len(got) >= 2
    srv.evaluator.evaluate = lambda d, v, a: (0.0, 0.0, float("nan"), float("nan"), 0, 0)
    got = exchange([State(CLUTCH, 5, 5000, 2001, 0)])
    stop.set()
    th.join()
    c.close()
    host.close()
    assert got[0].flags & FORCE_FAULT and got[0].force_N == 0.0
    assert srv.stats.duplicates == 1 and srv.stats.restarts >= 1 and srv.stats.faults == 1
    assert host.decoder.stats["cobs"] + host.decoder.stats["crc"] + host.decoder.stats["length"] >= 1


def test_model_altered_by_one_byte_is_refused(paper_vessel, tmp_path):
    p = tmp_path / "model.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(p)
    raw = bytearray(p.read_bytes())
    i = raw.index(b'"viscosity_Pa_s": 0.0035') + len(b'"viscosity_Pa_s": 0.003')
    raw[i] = ord("6")
    p.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="content hash"):
        CalibratedModel.load(p)


def test_model_swap_between_frames(paper_vessel):
    m1 = CalibratedModel(paper_vessel, Params(), "paper")
    m2 = CalibratedModel(paper_vessel, Params(segment_pressure_drop_Pa=1.6), "paper")
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(m1, host, ConsoleProfile(), gain=1.0)

    class Sink:
        sent = []

        def send(self, msg, to=None):
            self.sent.append(msg)
    srv.tr = Sink()
    srv.handle(State(CLUTCH, 0, 0, 2000, 0), None, 0.0)
    srv.handle(State(CLUTCH, 1, 1000, 2000, 0), None, 1e-3)   # the force starts at 0 N, then slews (host clock)
    srv.request_swap(m2)
    srv.handle(State(CLUTCH, 2, 2000, 2000, 0), None, 2e-3)
    host.close()
    d = ConsoleProfile().depth_m(2000)
    assert Sink.sent[0].force_N == 0.0
    assert Sink.sent[1].force_N == pytest.approx(Evaluator(m1).evaluate(d, 0.0, 0.0)[3], rel=1e-6)
    assert Sink.sent[2].force_N == pytest.approx(Evaluator(m2).evaluate(d, 0.0, 0.0)[3], rel=1e-6)
    assert srv.stats.swaps == 1


def test_serve_cli_refuses_bad_model(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"format": "vascsim.model", "version": 9}))
    r = subprocess.run([sys.executable, "-m", "vascsim", "serve", "--model", str(p), "--udp", "127.0.0.1:0",
                        "--duration-s", "0.1"], capture_output=True, text=True)
    assert r.returncode == 2 and "version" in r.stderr and "Traceback" not in r.stderr


def test_changed_model_file_is_swapped_or_refused(paper_vessel, tmp_path):
    import time

    p = tmp_path / "model.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(p)
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(CalibratedModel.load(p), host, ConsoleProfile(), model_path=str(p))
    raw = p.read_bytes().replace(b'"viscosity_Pa_s": 0.0035', b'"viscosity_Pa_s": 0.0036', 1)
    p.write_bytes(raw)                       # altered without a new hash: refused
    srv._mtime = -1
    srv._check_model_file()
    time.sleep(0.5)
    assert srv._pending is None
    CalibratedModel(paper_vessel, Params(segment_pressure_drop_Pa=1.2), "paper").save(p)
    srv._mtime = -1
    srv._check_model_file()
    for _ in range(50):
        if srv._pending is not None:
            break
        time.sleep(0.05)
    assert srv._pending is not None
    host.close()
