"""Rows a SIGKILL loses from a live recording at 1 kHz: a child process records as serve does (Recorder: a
thread, rows handed to the OS every 20 ms) and is killed at random moments; the rows it had handed to the
recorder (a counter in a shared page, which outlives the kill) minus the whole rows in the file. The same
against the old writer (500-row blocks) for comparison. Also checks that no row is torn or misread. Then the
real thing: ``vascsim serve --record`` killed while a virtual console drives it (rows lost: FORCE frames the
console got minus rows in the file).

    python bench/recording_crash.py [--kills 10] [--serve-kills 3] [--out bench/results/recording_crash.json]
"""

from __future__ import annotations

import argparse
import mmap
import signal
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.core.session import read_session  # noqa: E402

CHILD = textwrap.dedent("""
    import mmap, os, struct, sys, time
    path, counter, kind = sys.argv[1], sys.argv[2], sys.argv[3]
    if kind == "recorder":
        from vascsim.runtime.recording import Recorder
        rec = Recorder(path, {"source": "bench"})
        put = rec.put
    else:   # the writer before issue 21: 500-row blocks
        from vascsim.core.session import SessionWriter
        from vascsim.runtime.recording import Recorder
        w = SessionWriter(path, Recorder.COLUMNS, block_rows=500)
        put = w.write_row
    m = mmap.mmap(os.open(counter, os.O_RDWR), 8)
    t0 = time.perf_counter()
    k = 0
    while True:
        put((k * 1e-3, 1e-5 * k, 0.0, 0.0, 0.01, 0.02, 0.0, 0.0, 0.0, 1, 1))
        m[0:8] = struct.pack("<q", k)
        k += 1
        if k == 1:
            print("go", flush=True)
        wait = t0 + k * 1e-3 - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
""")


def kill_once(tmp: Path, kind: str, i: int, rng) -> dict:
    child = tmp / "child.py"
    child.write_text(CHILD)
    path, counter = tmp / f"{kind}{i}.csv", tmp / f"{kind}{i}.counter"
    counter.write_bytes(b"\xff" * 8)
    proc = subprocess.Popen([sys.executable, str(child), str(path), str(counter), kind], stdout=subprocess.PIPE)
    assert proc.stdout.readline().strip() == b"go"
    time.sleep(0.5 + rng.random())
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    with open(counter, "r+b") as f:
        produced = struct.unpack("<q", mmap.mmap(f.fileno(), 8)[0:8])[0] + 1
    s = read_session(path)
    n = len(s)
    intact = bool(np.array_equal(s.time_s, np.arange(n) * 1e-3))
    return {"produced": produced, "in_file": n, "lost_rows": produced - n, "lost_ms": (produced - n) * 1.0,
            "rows_intact": intact, "warnings": s.warnings}


def kill_serve(tmp: Path, i: int, rng) -> dict:
    import socket
    import threading

    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel
    from vascsim.hardware.console import Motion, VirtualConsole
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.transport import UdpTransport

    mp = tmp / "m.json"
    if not mp.exists():
        CalibratedModel(VesselModel.straight([1e-3, 1.1e-3, 1.2e-3], 0.05), Params(), "paper").save(mp)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    rec = tmp / f"served{i}.csv"
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", str(mp), "--udp",
                             f"127.0.0.1:{port}", "--record", str(rec), "--status-interval-s", "0", "--insecure"],
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 30
    while not (tmp / f"served{i}.csv.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    tr = UdpTransport(("", 0), ("127.0.0.1", port))
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 2.5, speed_m_s=0.01))
    got = {}

    def killer():
        time.sleep(0.8 + rng.random())
        got["received"] = con.log.received   # FORCE frames so far: each one a row the server had put
        proc.send_signal(signal.SIGKILL)
    th = threading.Thread(target=killer)
    th.start()
    con.run(2.5)
    th.join()
    proc.wait(10)
    tr.close()
    sess = read_session(rec)
    n = len(sess)
    return {"received_before_kill": got["received"], "in_file": n, "lost_rows": got["received"] - n,
            "rows_intact": bool(np.all(np.diff(sess.time_s) > 0)), "warnings": sess.warnings}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=10)
    ap.add_argument("--serve-kills", type=int, default=3)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for kind in ("recorder", "blocks500"):
            runs = [kill_once(Path(d), kind, i, rng) for i in range(a.kills)]
            lost = [r["lost_rows"] for r in runs]
            out[kind] = {"kills": a.kills, "max_lost_rows": max(lost), "mean_lost_rows": float(np.mean(lost)),
                         "lost_rows": lost, "all_rows_intact": all(r["rows_intact"] for r in runs),
                         "torn_rows_reported": sum(any("row_crc32" in w for w in r["warnings"]) for r in runs)}
            print(kind, out[kind], file=sys.stderr)
        runs = [kill_serve(Path(d), i, rng) for i in range(a.serve_kills)]
        lost = [r["lost_rows"] for r in runs]
        out["vascsim_serve"] = {"kills": a.serve_kills, "max_lost_rows": max(lost) if lost else None,
                                "lost_rows": lost, "all_rows_intact": all(r["rows_intact"] for r in runs),
                                "not_finalised_warned": all(any("not finalised" in w for w in r["warnings"])
                                                            for r in runs)}
        print("vascsim serve", out["vascsim_serve"], file=sys.stderr)
    write("recording_crash", {"rate_hz": 1000, "target_max_lost_rows": 50, **out}, a.out)


if __name__ == "__main__":
    main()
