"""Runtime latency: the server (`vascsim serve`, its own process) against a spinning client over UDP loopback.

Figures (JSON to bench/results/runtime_latency.json, table in bench/RESULTS.md):
- default `serve` (adaptive spin-then-block) at 1 kHz: round trip p50/p99/p99.9, frames lost (an answer later
  than 0.9 of a period counts as lost), and the server's own share from the kernel's receive time stamp to its
  send, as its status line reports it; the same with `--block` (always select) for comparison;
- under a flood of 2,048-byte zero datagrams at 2,000/s (another process, another address): share answered, p99;
- keyed mode: the extra cost per frame in process (decode + tag check + frame + tag) and end to end;
- in process: the evaluator alone and the whole frame path; start to first served frame; a rate sweep.
On a shared machine (other processes busy) every figure is pessimistic: the machine's load is recorded.
"""

from __future__ import annotations

import argparse
import os
import re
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
from vascsim.link.keys import LINK_LABEL, load_key, subkey, write_new_key  # noqa: E402
from vascsim.link.profile import ConsoleProfile  # noqa: E402
from vascsim.link.protocol import CLUTCH, Force, LinkKey, State, StreamDecoder, encode  # noqa: E402
from vascsim.link.transport import UdpTransport  # noqa: E402
from vascsim.runtime.evaluator import Evaluator  # noqa: E402
from vascsim.runtime.server import Server  # noqa: E402

FLOOD = ("import socket, sys, time\n"
         "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); dst = ('127.0.0.1', int(sys.argv[1]))\n"
         "rate, secs = float(sys.argv[2]), float(sys.argv[3]); junk = bytes(2048); n = 0; t0 = time.perf_counter()\n"
         "while time.perf_counter() - t0 < secs:\n"
         "    s.sendto(junk, dst); n += 1\n"
         "    d = t0 + n / rate - time.perf_counter()\n"
         "    if d > 0: time.sleep(d)\n"
         "print(n)\n")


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
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)


def stop_server(proc) -> dict:
    proc.terminate()
    _, err = proc.communicate(timeout=20)
    m = re.search(r"from kernel receive p50 ([\d.]+) p99 ([\d.]+) us", err or "")
    u = re.search(r"latency p50 ([\d.]+) p99 ([\d.]+)", err or "")
    out = {}
    r = re.search(r"real-time priority: ([^\n]+)", err or "")
    out["server_realtime"] = r.group(1).strip() if r else "off"
    if m:
        out["server_share_p50_us"], out["server_share_p99_us"] = float(m.group(1)), float(m.group(2))
    if u:
        out["server_user_p50_us"], out["server_user_p99_us"] = float(u.group(1)), float(u.group(2))
    return out


def spin_client(port, rate_hz, seconds, key: LinkKey | None = None) -> dict:
    """A client that spins (never sleeps): STATE at rate_hz, then polls for its FORCE for 0.9 of a period."""
    tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port), key=key)
    ctr = time.time_ns() // 1000
    ctr += 1
    from dataclasses import replace
    tr.send(replace(ConsoleProfile().hello(), ctr=ctr))
    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    rtt = np.full(n, np.nan)
    pc = time.perf_counter
    t0 = pc() + 0.05
    for k in range(n):
        target = t0 + k * period
        while pc() < target:
            tr.recv(0.0)  # drain (late answers are not counted)
        ctr += 1
        seq = k & 0xFFFF
        ts = pc()
        tr.send(State(CLUTCH, seq, int(k * period * 1e6), int(4000 + 2000 * np.sin(k / 300.0)), k, ctr=ctr))
        deadline = ts + 0.9 * period
        while True:
            now = pc()
            got = False
            for m, _ in tr.recv(0.0):
                if isinstance(m, Force) and m.seq == seq:
                    rtt[k] = (pc() - ts) * 1e6
                    got = True
            if got or now > deadline:
                break
    tr.close()
    ok = rtt[np.isfinite(rtt)]
    return {"rate_hz": rate_hz, "seconds": seconds, "sent": n, "answered": int(ok.size), "lost": int(n - ok.size),
            "answered_share": ok.size / n, "rtt_p50_us": pct(ok, 50), "rtt_p99_us": pct(ok, 99),
            "rtt_p999_us": pct(ok, 99.9), "rtt_max_us": float(ok.max()) if ok.size else float("nan")}


WARMUP_S = 1.5


BURN = "import time, sys\nt = time.time() + float(sys.argv[1])\nwhile time.time() < t: pass\n"


def served_run(model_path, rate_hz, seconds, extra=(), key_file=None, flood_hz=0.0, burners=0) -> dict:
    """``burners``: that many CPU-bound processes at the ordinary priority run beside server and client (a
    compile, a fit, a viewer on the same machine)."""
    port = free_port()
    extra = list(extra) + (["--key", str(key_file)] if key_file else [])
    proc = start_server(model_path, port, extra)
    time.sleep(WARMUP_S)
    flood = None
    if flood_hz:
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), str(flood_hz), str(seconds + 0.5)],
                                 stdout=subprocess.PIPE, text=True)
        time.sleep(0.2)
    burn = [subprocess.Popen([sys.executable, "-c", BURN, str(seconds + 1.0)]) for _ in range(burners)]
    key = LinkKey(subkey(load_key(key_file), LINK_LABEL), b"C") if key_file else None
    try:
        r = spin_client(port, rate_hz, seconds, key)
    finally:
        for p in burn:
            p.wait()
        r["cpu_burners"] = burners
        if flood is not None:
            out, _ = flood.communicate(timeout=30)
            r["flood_datagrams"] = int(out.strip() or 0)
            r["flood_rate_hz"] = r["flood_datagrams"] / (seconds + 0.5)
        r.update(stop_server(proc))
    r["server_flags"] = " ".join(extra[:1]) or "(default)"
    return r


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
        proc.communicate()
        s.close()
    return float("nan")


def frame_path(model, key: bytes | None, n=30_000) -> np.ndarray:
    """In process: decode (and check the tag), handle, encode (and tag) the FORCE; us per frame."""
    rx = LinkKey(key, b"H") if key else None
    tx = LinkKey(key, b"C") if key else None

    class Sink:
        def send(self, msg, to=None):
            encode(msg, rx)
    srv = Server(model, Sink(), ConsoleProfile())
    srv.keyed = key is not None
    dec = StreamDecoder(key=rx)
    frames = [encode(State(CLUTCH, k & 0xFFFF, k * 1000, int(4000 + 2000 * np.sin(k / 500)), k, ctr=k + 1), tx)
              for k in range(n)]
    ts = np.empty(n)
    pc = time.perf_counter
    for k, raw in enumerate(frames):
        t0 = pc()
        (st,) = dec.decode_datagram(raw)
        srv.on_message(st, None, t0)
        ts[k] = pc() - t0
    return ts * 1e6


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=20.0, help="seconds of each 1 kHz run")
    ap.add_argument("--sweep-s", type=float, default=2.0)
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke test, not a measurement)")
    ap.add_argument("--with-view", action="store_true", help="also 1 kHz with the live view saving a .rrd at 30 Hz")
    ap.add_argument("--out")
    a = ap.parse_args()
    global WARMUP_S
    n_frames = 30_000
    if a.quick:
        a.duration_s, a.sweep_s, n_frames, WARMUP_S = 0.5, 0.3, 3000, 1.0
    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    model = CalibratedModel(v, Params(), "paper")
    res = {"load_average_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        mp = Path(tmp) / "model.json"
        model.save(mp)
        kf = Path(tmp) / "link.key"
        write_new_key(kf)
        # 1. in process
        ev = Evaluator(model)
        rng = np.random.default_rng(0)
        ne = 5 * n_frames // 3
        d, vel, ang = rng.uniform(0, v.route_length_m, ne), rng.normal(0, 0.02, ne), rng.uniform(0, 6, ne)
        ts = np.empty(len(d))
        pc = time.perf_counter
        for k in range(len(d)):
            t0 = pc()
            ev.evaluate(d[k], vel[k], ang[k])
            ts[k] = pc() - t0
        res["evaluate_p50_us"], res["evaluate_p99_us"] = pct(ts * 1e6, 50), pct(ts * 1e6, 99)
        plain = frame_path(model, None, n_frames)
        keyed = frame_path(model, subkey(load_key(kf), LINK_LABEL), n_frames)
        res["frame_path_p50_us"], res["frame_path_p99_us"] = pct(plain, 50), pct(plain, 99)
        res["keyed_frame_path_p50_us"], res["keyed_frame_path_p99_us"] = pct(keyed, 50), pct(keyed, 99)
        res["keyed_extra_per_frame_us"] = pct(keyed, 50) - pct(plain, 50)
        print(f"in process: evaluate p50 {res['evaluate_p50_us']:.1f} us; frame path p50 {pct(plain, 50):.1f} "
              f"p99 {pct(plain, 99):.1f} us; keyed p50 {pct(keyed, 50):.1f} p99 {pct(keyed, 99):.1f} us "
              f"(+{res['keyed_extra_per_frame_us']:.1f} us a frame, both directions' tags)")
        res["start_to_first_frame_s"] = first_frame(mp)
        print(f"start to first served frame: {res['start_to_first_frame_s']:.3f} s")
        # 2. 1 kHz against a spinning client
        # the client stands in for the console's microcontroller, at the ordinary priority. (Both at SCHED_FIFO on
        # a 2-core machine is worse, not better: two spinning real-time threads starve ksoftirqd, which delivers
        # deferred loopback packets; p50 doubled when tried.)
        nb = os.cpu_count() or 2
        runs = (("udp_1khz_default", (), None, 0.0), ("udp_1khz_realtime_off", ("--realtime", "off"), None, 0.0),
                ("udp_1khz_default_busy_machine", (), None, 0.0, nb),
                ("udp_1khz_realtime_off_busy_machine", ("--realtime", "off"), None, 0.0, nb),
                ("udp_1khz_block", ("--block",), None, 0.0),
                ("udp_1khz_keyed", (), kf, 0.0), ("udp_1khz_zero_flood_2000hz", (), None, 2000.0))
        for name, extra, key, flood, *burn in runs:
            r = served_run(mp, 1000.0, a.duration_s, extra, key, flood, burn[0] if burn else 0)
            res[name] = r
            print(f"{name}: rtt p50 {r['rtt_p50_us']:.0f} p99 {r['rtt_p99_us']:.0f} p99.9 {r['rtt_p999_us']:.0f} "
                  f"max {r['rtt_max_us']:.0f} us, answered {r['answered_share']:.2%} (lost {r['lost']}); server "
                  f"share p50 {r.get('server_share_p50_us', float('nan')):.1f} p99 "
                  f"{r.get('server_share_p99_us', float('nan')):.1f} us; server real-time {r['server_realtime']}"
                  + (f"; flood {r['flood_rate_hz']:.0f}/s" if flood else ""))
        if a.with_view:
            runs_v = served_run(mp, 1000.0, a.duration_s, ("--view-save", str(Path(tmp) / "live.rrd")))
            res["udp_1khz_with_live_view"] = runs_v
            print(f"with the live view: rtt p50 {runs_v['rtt_p50_us']:.0f} p99 {runs_v['rtt_p99_us']:.0f} us, "
                  f"lost {runs_v['lost']}")
        res["keyed_extra_rtt_p50_us"] = res["udp_1khz_keyed"]["rtt_p50_us"] - res["udp_1khz_default"]["rtt_p50_us"]
        # 3. rate sweep (default serve)
        res["sweep"] = []
        for rate in (1000.0, 2000.0, 5000.0):
            r = served_run(mp, rate, a.sweep_s)
            res["sweep"].append(r)
            print(f"sweep {rate:6.0f} Hz: rtt p50 {r['rtt_p50_us']:.0f} p99 {r['rtt_p99_us']:.0f} us, lost "
                  f"{r['lost']} of {r['sent']}")
    res["load_average_after"] = os.getloadavg()
    d = res["udp_1khz_default"]
    f = res["udp_1khz_zero_flood_2000hz"]
    res["cpu_count"] = os.cpu_count()
    res["targets"] = {"default_p99_le_100us": d["rtt_p99_us"] <= 100.0, "default_none_lost": d["lost"] == 0,
                      "flood_answered_ge_99pct": f["answered_share"] >= 0.99, "flood_p99_lt_1ms": f["rtt_p99_us"] < 1000}
    print("targets:", res["targets"])
    write("runtime_latency", res, a.out)


if __name__ == "__main__":
    main()
