"""Runtime latency: start to first served frame, in-process evaluation per frame, and the round trip against
the virtual console over UDP loopback at 1 kHz (server in its own process), plus a rate sweep."""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.core.modelfile import CalibratedModel  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.geometry.synth import synth_vessel  # noqa: E402
from vascsim.hardware.console import Motion, VirtualConsole  # noqa: E402
from vascsim.hardware.profile import ConsoleProfile  # noqa: E402
from vascsim.hardware.protocol import CLUTCH, State, StreamDecoder, encode  # noqa: E402
from vascsim.hardware.transport import UdpTransport  # noqa: E402
from vascsim.runtime.evaluator import Evaluator  # noqa: E402
from vascsim.runtime.server import Server  # noqa: E402


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


def start_server(model_path, port, extra=()):
    env = dict(os.environ, RERUN_TELEMETRY="0")
    return subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", str(model_path), "--udp",
                             f"127.0.0.1:{port}", "--status-interval-s", "0", *extra], env=env,
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)


def first_frame(model_path) -> float:
    port = free_port()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.002)
    t0 = time.perf_counter()
    proc = start_server(model_path, port)
    dec = StreamDecoder()
    seq = 0
    try:
        while time.perf_counter() - t0 < 10:
            s.sendto(encode(State(CLUTCH, seq, seq * 1000, 4000, 0)), ("127.0.0.1", port))
            seq += 1
            try:
                data, _ = s.recvfrom(256)
                if dec.decode_datagram(data):
                    return time.perf_counter() - t0
            except (socket.timeout, ConnectionRefusedError):
                pass
    finally:
        proc.terminate()
        proc.wait()
        s.close()
    return float("nan")


def console_run(model_path, rate_hz, seconds, extra=()):
    port = free_port()
    proc = start_server(model_path, port, extra)
    time.sleep(1.0)
    tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port))
    prof = ConsoleProfile(frame_rate_hz=rate_hz)
    con = VirtualConsole(tr, prof, Motion("strokes", seconds, rate_hz, speed_m_s=0.02))
    log = con.run(seconds)
    tr.close()
    proc.terminate()
    proc.wait()
    rtt = np.array(log.rtt_s) * 1e6
    return {"rate_hz": rate_hz, "seconds": seconds, "sent": log.sent, "received": log.received,
            "lost": log.sent - log.received, "out_of_order": log.out_of_order,
            "rtt_p50_us": pct(rtt, 50), "rtt_p99_us": pct(rtt, 99), "rtt_p999_us": pct(rtt, 99.9),
            "rtt_max_us": float(rtt.max()) if rtt.size else float("nan"),
            "share_over_1ms": float((rtt > 1000).mean()) if rtt.size else float("nan"),
            "over_2ms": int((rtt > 2000).sum())}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--sweep-s", type=float, default=3.0)
    ap.add_argument("--view-s", type=float, default=20.0, help="seconds with and without the live view")
    ap.add_argument("--only-view", action="store_true", help="only the live-view comparison (merged into --out)")
    ap.add_argument("--out")
    a = ap.parse_args()
    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    model = CalibratedModel(v, Params(), "paper")
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        mp = Path(tmp) / "model.json"
        model.save(mp)
        # the live view (30 Hz, its own thread, here into a .rrd) against none, same settings
        res["live_view"] = {}
        for key, extra in (("without", ()), ("with_view_30hz", ("--view-save", str(Path(tmp) / "live.rrd")))):
            r = console_run(mp, 1000.0, a.view_s, extra)
            res["live_view"][key] = r
            print(f"live view {key}: rtt p50 {r['rtt_p50_us']:.0f} p99 {r['rtt_p99_us']:.0f} max {r['rtt_max_us']:.0f} us, "
                  f"lost {r['lost']}")
        if a.only_view:
            import json as _json

            path = Path(a.out) if a.out else Path(__file__).resolve().parent / "results" / "runtime_latency.json"
            doc = _json.loads(path.read_text()) if path.exists() else {}
            doc["live_view"] = res["live_view"]
            path.write_text(_json.dumps(doc, indent=1))
            return
        # 1. in-process: the evaluator alone, and the whole per-frame path (decode to encode, no socket)
        ev = Evaluator(model)
        rng = np.random.default_rng(0)
        d, vel, ang = rng.uniform(0, v.route_length_m, 100_000), rng.normal(0, 0.02, 100_000), rng.uniform(0, 6, 100_000)
        ts = np.empty(len(d))
        pc = time.perf_counter
        for k in range(len(d)):
            t0 = pc()
            ev.evaluate(d[k], vel[k], ang[k])
            ts[k] = pc() - t0
        res["evaluate_p50_us"], res["evaluate_p99_us"] = pct(ts * 1e6, 50), pct(ts * 1e6, 99)

        class Sink:
            def send(self, msg, to=None):
                encode(msg)
        srv = Server(model, Sink(), ConsoleProfile())
        dec = StreamDecoder()
        frames = [encode(State(CLUTCH, k & 0xFFFF, k * 1000, int(4000 + 2000 * np.sin(k / 500)), k)) for k in range(50_000)]
        ts = np.empty(len(frames))
        for k, raw in enumerate(frames):
            t0 = pc()
            (st,) = dec.decode_datagram(raw)
            srv.handle(st, None, t0)
            ts[k] = pc() - t0
        res["frame_path_p50_us"], res["frame_path_p99_us"] = pct(ts * 1e6, 50), pct(ts * 1e6, 99)
        print(f"in-process: evaluate p50 {res['evaluate_p50_us']:.1f} us p99 {res['evaluate_p99_us']:.1f} us; "
              f"whole frame p50 {res['frame_path_p50_us']:.1f} us p99 {res['frame_path_p99_us']:.1f} us")
        # 2. start to first served frame
        res["start_to_first_frame_s"] = first_frame(mp)
        print(f"start to first served frame: {res['start_to_first_frame_s']:.3f} s")
        # 3. 1 kHz for the full duration
        for key, extra in (("udp_1khz", ()), ("udp_1khz_spin", ("--spin",))):
            res[key] = console_run(mp, 1000.0, a.duration_s, extra)
            r = res[key]
            print(f"UDP 1 kHz {a.duration_s:.0f} s {' '.join(extra) or '(select)'}: rtt p50 {r['rtt_p50_us']:.0f} p99 "
                  f"{r['rtt_p99_us']:.0f} p99.9 {r['rtt_p999_us']:.0f} max {r['rtt_max_us']:.0f} us, >1 ms "
                  f"{r['share_over_1ms']:.4%}, >2 ms {r['over_2ms']}, lost {r['lost']}")
        # 4. rate sweep
        res["sweep"] = []
        for rate in (1000.0, 2000.0, 5000.0, 10000.0):
            r = console_run(mp, rate, a.sweep_s, ("--spin",))
            res["sweep"].append(r)
            print(f"sweep {rate:7.0f} Hz (--spin): rtt p99 {r['rtt_p99_us']:.0f} us, lost {r['lost']} of {r['sent']}")
        ok = [r["rate_hz"] for r in res["sweep"] if r["rtt_p99_us"] < 1000 and r["lost"] <= 0.001 * r["sent"]]
        res["highest_rate_with_p99_under_1ms_hz"] = max(ok) if ok else None
    write("runtime_latency", res, a.out)


if __name__ == "__main__":
    main()
