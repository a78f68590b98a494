"""Recordings that never lose data silently (issue 21 item 7): a kill loses at most 50 ms, the sidecar says
whether the file was finalised, a full disk stops the recording (not the loop) and says where, non-finite forces
are flagged faults, the model hash is the file's, hot swaps are recorded."""

import errno
import json
import mmap
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.core.hashing import file_sha256
from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.core.session import FAULT_BIT, BackgroundWriter, SessionWriter, read_session, sidecar_path

COLS = ["time_s", "depth_m", "force_N", "flags"]


def _sidecar(p):
    return json.loads(sidecar_path(p).read_text())


# ---- a kill loses at most 50 ms ------------------------------------------------------------------------------
_CHILD = textwrap.dedent("""
    import mmap, os, struct, sys, time
    from vascsim.runtime.recording import Recorder
    path, counter = sys.argv[1], sys.argv[2]
    fd = os.open(counter, os.O_RDWR)
    m = mmap.mmap(fd, 8)
    rec = Recorder(path, {"source": "kill test"})
    t0 = time.perf_counter()
    k = 0
    while True:                      # 1 kHz, as serve answers the console
        rec.put((k * 1e-3, 1e-5 * k, 0.0, 0.0, 0.01, 0.02, 0.0, 0.0, 0.0, 1, 1))
        m[0:8] = struct.pack("<q", k)   # the last row handed to the recorder (a shared page survives the kill)
        k += 1
        if k == 1:
            sys.stdout.write("go\\n")
            sys.stdout.flush()
        wait = t0 + k * 1e-3 - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
""")


def test_sigkill_loses_at_most_50_ms_and_no_row_is_torn(tmp_path):
    child = tmp_path / "child.py"
    child.write_text(_CHILD)
    lost = []
    rng = np.random.default_rng(1)
    for kill in range(3):
        path, counter = tmp_path / f"rec{kill}.csv", tmp_path / f"counter{kill}"
        counter.write_bytes(b"\xff" * 8)
        proc = subprocess.Popen([sys.executable, str(child), str(path), str(counter)], stdout=subprocess.PIPE,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(0.3 + 0.3 * rng.random())
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        with open(counter, "r+b") as f:
            produced = struct.unpack("<q", mmap.mmap(f.fileno(), 8)[0:8])[0] + 1
        s = read_session(path)
        assert any("not finalised" in w for w in s.warnings)   # the sidecar still says incomplete
        assert _sidecar(path)["status"] == "incomplete"
        n = len(s)
        # every row there, in order, none torn or misread: rows 0..n-1 exactly
        np.testing.assert_array_equal(s.time_s, np.arange(n) * 1e-3)
        np.testing.assert_array_equal(s.force_N, np.full(n, 0.01))
        lost.append(produced - n)
    assert max(lost) <= 50, lost        # 1 kHz rows: at most 50 ms of them
    assert min(lost) >= 0


# ---- the sidecar: incomplete at the start, finalised at the end -------------------------------------------------
def test_sidecar_is_incomplete_until_finalised_and_must_match(tmp_path):
    p = tmp_path / "r.csv"
    w = BackgroundWriter(p, COLS, {"source": "test"}, fault_flag=("flags", FAULT_BIT))
    first = _sidecar(p)
    assert first["status"] == "incomplete" and "started" in first and first["source"] == "test"
    for k in range(100):
        w.put((k * 1e-3, 1e-4 * k, 0.01 * k, 1))
    time.sleep(0.1)                      # the 20 ms flush: rows are in the file before close
    s = read_session(p)
    assert len(s) == 100 and "not finalised" in s.warnings[0]
    w.close()
    doc = _sidecar(p)
    assert doc["status"] == "complete" and doc["rows"] == 100 and doc["sha256"] == file_sha256(p)
    s = read_session(p)
    assert len(s) == 100 and s.warnings == []
    # a finalised file that changed afterwards is an error, not a silently shorter session
    lines = p.read_text().splitlines(keepends=True)
    p.write_text("".join(lines[:-10]))
    with pytest.raises(InputError, match="does not match its finalised sidecar") as e:
        read_session(p)
    assert "90 rows" in str(e.value) and "100 rows" in str(e.value)


def test_calibrate_says_a_recording_was_not_finalised(tmp_path):
    from vascsim.calib.data import load_sessions

    p = tmp_path / "r.csv"
    w = SessionWriter(p, ["time_s", "depth_m", "force_N"], flush_s=0.0)
    for k in range(20):
        w.write_row([k * 1e-3, 1e-4 * k, 0.001 * k])
    ds = load_sessions([p])             # the writer never closed: as after a crash
    assert ds.sample_count == 20 and any("not finalised" in x for x in ds.warnings)
    w.close()


# ---- a failed write ---------------------------------------------------------------------------------------------
class FullDisk:
    """A file that takes ``budget`` bytes, then raises ENOSPC (a full disk), as the real file object would."""

    def __init__(self, f, budget):
        self.f, self.budget = f, budget

    def write(self, b):
        if self.budget <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = self.f.write(bytes(b)[:self.budget])
        self.budget -= n
        return n

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_full_disk_stops_the_recording_not_the_loop_and_says_where(tmp_path):
    p = tmp_path / "r.csv"
    said = []
    w = BackgroundWriter(p, COLS, {"source": "test"}, log=said.append)
    w.writer._f = FullDisk(w.writer._f, budget=3000)      # room for about 100 rows, the last block cut in half
    for k in range(400):
        w.put((k * 1e-3, 1e-4 * k, 0.01, 1))             # never raises, never blocks
        if k % 50 == 0:
            time.sleep(0.03)
    w.close()
    assert w.failed
    f = w.failure
    assert "ENOSPC" in f["error"] and 0 < f["row"] < 400
    assert f["time_s"] == pytest.approx((f["row"] - 1) * 1e-3)
    assert len(said) == 1 and f"after row {f['row']}" in said[0] and "ENOSPC" in said[0]
    doc = _sidecar(p)
    assert doc["status"] == "failed" and doc["stopped_at"] == f and doc["rows"] == f["row"]
    assert doc["rows_not_recorded"] == 400 - f["row"]
    s = read_session(p)                                   # cut back to its last whole row: nothing torn
    assert len(s) == f["row"] and "stopped early" in s.warnings[0] and len(s.warnings) == 1
    np.testing.assert_array_equal(s.time_s, np.arange(f["row"]) * 1e-3)


def test_failed_fsync_is_a_failed_recording(tmp_path):
    class EIO(FullDisk):
        def write(self, b):
            raise OSError(errno.EIO, "Input/output error")

    p = tmp_path / "r.csv"
    w = SessionWriter(p, COLS, flush_s=0.0, log=lambda s: None)
    w.write_row([0.0, 0.0, 0.0, 0])
    w._f = EIO(w._f, 0)
    w.write_row([1e-3, 0.0, 0.0, 0])
    w.write_row([2e-3, 0.0, 0.0, 0])
    w.close()
    assert w.failed["row"] == 1 and "EIO" in w.failed["error"] and w.rows_lost == 2
    assert len(read_session(p)) == 1


# ---- non-finite forces are faults, and the file still loads -----------------------------------------------------
def test_non_finite_forces_are_flagged_faults_and_the_file_loads(tmp_path):
    p = tmp_path / "r.csv"
    w = BackgroundWriter(p, COLS, fault_flag=("flags", FAULT_BIT))
    for k in range(10):
        f = float("nan") if k == 4 else (float("inf") if k == 7 else 0.01 * k)
        w.put((k * 1e-3, 1e-4 * k, f, 1))
    w.close()
    raw = [ln.split(",") for ln in p.read_text().splitlines()[1:]]
    assert raw[4][2] == "0.0" and int(raw[4][3]) == 1 | FAULT_BIT and int(raw[5][3]) == 1
    assert _sidecar(p)["fault_rows"] == 2
    s = read_session(p)                                   # loads: the faults are left out, and said
    assert len(s) == 8 and np.all(np.isfinite(s.force_N)) and 4e-3 not in s.time_s
    assert "2 row(s) flagged as model faults" in s.warnings[0]


# ---- serve: model hash, hot swaps, faults, exit code ------------------------------------------------------------
class _Sink:
    def __init__(self):
        self.sent = []

    def send(self, msg, to=None):
        self.sent.append(msg)


def test_serve_recording_model_hash_swaps_and_faults(paper_vessel, tmp_path):
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.protocol import CLUTCH, State
    from vascsim.runtime.modelload import load_model
    from vascsim.runtime.server import Server

    m1p, m2p = tmp_path / "m1.json", tmp_path / "m2.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(m1p)
    CalibratedModel(paper_vessel, Params(segment_pressure_drop_Pa=1.6), "paper").save(m2p)
    m1, m2 = load_model(m1p), load_model(m2p)
    assert m1.file_sha256 == file_sha256(m1p) and CalibratedModel.load(m1p).file_sha256 == file_sha256(m1p)
    rec = tmp_path / "served.csv"
    srv = Server(m1, _Sink(), ConsoleProfile(), record=str(rec), model_path=str(m1p))
    for k in range(5):
        srv.handle(State(CLUTCH, k, k * 1000, 2000 + k, 0), None, 0.0)
    srv.request_swap(m2)
    for k in range(5, 8):
        srv.handle(State(CLUTCH, k, k * 1000, 2000 + k, 0), None, 0.0)
    srv.evaluator.evaluate = lambda d, v, a: (0.0, 0.0, float("nan"), float("nan"), 0, 0)   # a broken model
    srv.handle(State(CLUTCH, 8, 8000, 2008, 0), None, 0.0)
    srv.recorder.close()
    assert not srv.recorder.failed
    doc = _sidecar(rec)
    # what a user can check: sha256sum m1.json
    assert doc["model_sha256"] == file_sha256(m1p) and doc["model_file"] == str(m1p)
    assert doc["model_content_sha256"] == json.loads(m1p.read_text())["content_sha256"]
    (ev,) = doc["events"]
    assert ev["event"] == "model_swap" and ev["row"] == 5 and ev["time_s"] == pytest.approx(4e-3)
    assert ev["old_model_sha256"] == file_sha256(m1p) and ev["new_model_sha256"] == file_sha256(m2p)
    s = read_session(rec)
    assert len(s) == 8 and "model faults" in s.warnings[0]
    line = rec.read_text().splitlines()[-1].split(",")
    assert int(line[10]) & FAULT_BIT and line[4] == "0.0"


def _free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


_SERVE_FULL_DISK = textwrap.dedent("""
    import errno, sys
    import vascsim.core.session as s
    orig, calls = s.SessionWriter._write_all, [0]
    def write_all(self, data):          # the disk fills after the header and a few blocks
        calls[0] += 1
        if calls[0] > 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        orig(self, data)
    s.SessionWriter._write_all = write_all
    from vascsim.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def test_serve_exit_code_says_the_recording_failed(paper_vessel, tmp_path):
    from vascsim.hardware.console import Motion, VirtualConsole
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.transport import UdpTransport

    mp = tmp_path / "m.json"
    CalibratedModel(paper_vessel, Params(), "paper").save(mp)
    script = tmp_path / "serve_full_disk.py"
    script.write_text(_SERVE_FULL_DISK)
    port = _free_port()
    rec = tmp_path / "served.csv"
    proc = subprocess.Popen([sys.executable, str(script), "serve", "--model", str(mp), "--udp",
                             f"127.0.0.1:{port}", "--record", str(rec), "--duration-s", "3", "--insecure"],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 30
    while not sidecar_path(rec).exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.2)
    tr = UdpTransport(("", 0), ("127.0.0.1", port))
    log = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.6, speed_m_s=0.02)).run(0.6)
    tr.close()
    err = proc.communicate(timeout=30)[1]
    assert log.received >= 500                           # the loop kept answering after the disk filled
    assert proc.returncode == 3, err
    assert "recording stopped" in err and "ENOSPC" in err and "Traceback" not in err
    doc = _sidecar(rec)
    assert doc["status"] == "failed" and doc["stopped_at"]["row"] == len(read_session(rec))


def test_console_recording_failure_keeps_the_run_and_is_reported(paper_vessel, tmp_path, monkeypatch):
    import vascsim.core.session as sess
    from vascsim.hardware.console import Motion, VirtualConsole
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.transport import UdpTransport
    from vascsim.runtime.server import Server

    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), host, ConsoleProfile())
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": 5, "status_interval_s": 0, "stop": stop},
                          daemon=True)
    th.start()
    orig, calls = sess.SessionWriter._write_all, [0]

    def write_all(self, data):
        calls[0] += 1
        if calls[0] > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        orig(self, data)

    monkeypatch.setattr(sess.SessionWriter, "_write_all", write_all)
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    rec = tmp_path / "con.csv"
    log = VirtualConsole(tr, ConsoleProfile(), Motion("push", 0.5, speed_m_s=0.02), record=str(rec)).run(0.5)
    stop.set()
    th.join()
    tr.close()
    host.close()
    f = log.recording_failed
    # the session went on after the recording stopped: every frame sent, answers kept coming (how many arrive in
    # time depends on the machine's load: late ones are dropped as stale, counted)
    assert log.sent == 500 and f and sum(q > f["row"] + 50 for q in log.answered_seq) >= 100, log
    assert f and "ENOSPC" in f["error"] and "recording stopped" in log.summary()
    s = read_session(rec)
    assert len(s) == f["row"] and "stopped early" in s.warnings[0]


def test_full_disk_sidecar_is_updated_in_the_space_it_reserved(tmp_path, monkeypatch):
    import tempfile

    p = tmp_path / "r.csv"
    w = BackgroundWriter(p, COLS, {"source": "test"}, log=lambda s: None)
    size = sidecar_path(p).stat().st_size

    def no_space(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tempfile, "mkstemp", no_space)        # no room for a new sidecar either
    w.writer._f = FullDisk(w.writer._f, budget=1000)
    for k in range(200):
        w.put((k * 1e-3, 0.0, 0.0, 0))
        if k % 10 == 0:
            time.sleep(0.025)                                 # blocks of about 10 rows
    w.close()
    monkeypatch.undo()
    assert sidecar_path(p).stat().st_size == size             # rewritten in place
    doc = _sidecar(p)
    assert doc["status"] == "failed" and doc["stopped_at"]["row"] == len(read_session(p)) > 0
