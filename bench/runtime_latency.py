"""Runtime latency: the server (`vascsim serve`, its own process) against a spinning client over UDP loopback.

One run measures, each 1 kHz run in its own server process (figures to bench/results/runtime_latency.json):
- the floor: a bare Python UDP ping-pong (a blocking recvfrom/sendto echo process and the same client) at the
  scheduling serve's loop gets by default (SCHED_FIFO 40 where permitted), quiet and with one CPU burner per
  core, and quiet at the ordinary priority;
- default `serve` (keyed by default, the loop at a real-time priority where permitted), quiet and with one CPU
  burner per core: round trip p50/p99/p99.9, frames lost (an answer later than 0.9 of a period counts as
  lost), the server's share from the kernel's receive time stamp to its send; and the ratio of its p99 to the
  bare ping-pong's p99 of the same load, measured in this run (issue 21: >= 99.9% answered, p99 <= 3x);
- default `serve` under 40,000 wrong-tag datagrams a second (keyed-looking frames with a valid CRC, from 16
  other source ports; issue 21: >= 99% of the console's frames answered), and under 2,000/s 2,048-byte zeros;
- in process: the evaluator, the whole frame path, plain and keyed; start to first served frame.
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
from vascsim.link.keys import KEY_ENV, LINK_LABEL, load_key, subkey, write_new_key  # noqa: E402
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


TAG_FLOOD = ("import socket, sys, time\n"
             "sys.path[:0] = sys.argv[4:]\n"
             "from vascsim.link.protocol import LinkKey, State, encode\n"
             "dst = ('127.0.0.1', int(sys.argv[1])); rate, secs = float(sys.argv[2]), float(sys.argv[3])\n"
             "socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(16)]\n"
             "wrong = LinkKey(bytes(range(100, 132)), b'C')   # a key nobody has: the CRC is right, the tag wrong\n"
             "frames = [encode(State(1, k & 0xFFFF, k * 1000, 4000, 0, ctr=10**15 + k), wrong) for k in range(4096)]\n"
             "n = 0; t0 = time.perf_counter()\n"
             "while True:\n"
             "    now = time.perf_counter() - t0\n"
             "    if now >= secs: break\n"
             "    due = int(now * rate)\n"
             "    while n < due:\n"
             "        socks[n % 16].sendto(frames[n % 4096], dst); n += 1\n"
             "    time.sleep(0.0005)\n"
             "print(n)\n")
SPOOF_FLOOD = ("import socket, struct, sys, time\n"    # raw IPv4: the source is the console's own address
               "sys.path[:0] = sys.argv[5:]\n"
               "from vascsim.link.protocol import LinkKey, State, encode\n"
               "dport, rate, secs, sport = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])\n"
               "s = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)\n"
               "lo = socket.inet_aton('127.0.0.1')\n"
               "wrong = LinkKey(bytes(range(100, 132)), b'C')\n"
               "def pkt(p):\n"
               "    udp = struct.pack('!HHHH', sport, dport, 8 + len(p), 0) + p\n"
               "    return struct.pack('!BBHHHBBH4s4s', 0x45, 0, 20 + len(udp), 0, 0, 64, 17, 0, lo, lo) + udp\n"
               "frames = [pkt(encode(State(1, k, k * 1000, 4000, 0, ctr=10**15 + k), wrong)) for k in range(4096)]\n"
               "n = 0; t0 = time.perf_counter()\n"
               "while True:\n"
               "    now = time.perf_counter() - t0\n"
               "    if now >= secs: break\n"
               "    due = int(now * rate)\n"
               "    while n < due:\n"
               "        s.sendto(frames[n % 4096], ('127.0.0.1', 0)); n += 1\n"
               "    time.sleep(0.0005)\n"
               "print(n)\n")
BARE_ECHO = ("import os, socket, sys\n"
             "if sys.argv[2] == 'rt':   # the scheduling serve's loop gets by default, where permitted\n"
             "    try: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(40))\n"
             "    except (OSError, AttributeError): pass\n"
             "print(os.sched_getscheduler(0) == getattr(os, 'SCHED_FIFO', -1), flush=True)\n"
             "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(('127.0.0.1', int(sys.argv[1])))\n"
             "while True:\n"
             "    d, a = s.recvfrom(2048); s.sendto(d, a)\n")


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


def start_server(model_path, port, extra=()):
    env = dict(os.environ, RERUN_TELEMETRY="0")   # VASCSIM_LINK_KEY: the bench's own default link key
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
    lines = [x for x in (err or "").splitlines() if "frames " in x]
    if lines:
        out["server_summary"] = lines[-1].strip()   # its counts: dup, ooo, stale, bad by kind, clamps
    return out


def spin_client(port, rate_hz, seconds, key: LinkKey | None = None, tr=None) -> dict:
    """A client that spins (never sleeps): STATE at rate_hz, then polls for its FORCE (or, against the bare
    echo, its own STATE back) for 0.9 of a period. ``tr``: its transport, made beforehand (else here)."""
    tr = tr or UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port), key=key)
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
                if isinstance(m, (Force, State)) and m.seq == seq:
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


def served_run(model_path, rate_hz, seconds, extra=(), flood_hz=0.0, burners=0, bare="", flood="zeros") -> dict:
    """One 1 kHz run against default ``serve`` (keyed with the bench's default link key; ``--insecure`` in
    ``extra`` for an unkeyed one) or, ``bare``, against a bare Python echo. ``burners``: that many CPU-bound
    processes at the ordinary priority beside server and client (a compile, a fit, a viewer on the same
    machine). ``flood``: "zeros" (2,048-byte zero datagrams) or "tag" (wrong-tag frames from 16 ports)."""
    port = free_port()
    if bare:
        proc = subprocess.Popen([sys.executable, "-c", BARE_ECHO, str(port), bare], stdout=subprocess.PIPE, text=True)
        bare_rt = proc.stdout.readline().strip() == "True"
        time.sleep(0.3)
        key = None
    else:
        proc = start_server(model_path, port, extra)
        time.sleep(WARMUP_S)
        key = None if "--insecure" in extra else LinkKey(subkey(load_key(os.environ[KEY_ENV]), LINK_LABEL), b"C")
    fl = []
    tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port), key=key)
    if flood_hz:   # the wrong-tag flood from two processes (one Python sender does not reach 40,000/s here)
        code, nproc = {"tag": (TAG_FLOOD, 2), "spoof": (SPOOF_FLOOD, 2)}.get(flood, (FLOOD, 1))
        spoof = [str(tr.address[1])] if flood == "spoof" else []
        if spoof:   # bind first: a spoofed flood begun before the console binds shares its source's bucket
            from dataclasses import replace

            tr.send(replace(ConsoleProfile().hello(), ctr=time.time_ns() // 1000))
            time.sleep(0.1)
        fl = [subprocess.Popen([sys.executable, "-c", code, str(port), str(flood_hz / nproc), str(seconds + 0.5),
                                *spoof, *sys.path[:3]], stdout=subprocess.PIPE, text=True) for _ in range(nproc)]
        time.sleep(0.3)
    burn = [subprocess.Popen([sys.executable, "-c", BURN, str(seconds + 1.0)]) for _ in range(burners)]
    try:
        r = spin_client(port, rate_hz, seconds, key, tr)
    finally:
        for p in burn:
            p.wait()
        r["cpu_burners"] = burners
        if fl:
            r["flood_datagrams"] = sum(int(p.communicate(timeout=30)[0].strip() or 0) for p in fl)
            r["flood_rate_hz"] = r["flood_datagrams"] / (seconds + 0.5)
            r["flood_kind"] = flood
        if bare:
            proc.kill()
            proc.wait()
            r["server_realtime"] = "SCHED_FIFO 40 (bare echo)" if bare_rt else "off (bare echo, ordinary priority)"
        else:
            r.update(stop_server(proc))
    r["server_flags"] = f"bare Python echo ({bare})" if bare else (" ".join(extra) or "(default: keyed)")
    return r


def first_frame(model_path) -> float:
    port = free_port()
    key = LinkKey(subkey(load_key(os.environ[KEY_ENV]), LINK_LABEL), b"C")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.002)
    t0 = time.perf_counter()
    proc = start_server(model_path, port)
    dec = StreamDecoder(key=key)
    seq = 0
    ctr = time.time_ns() // 1000
    try:
        while time.perf_counter() - t0 < 10:
            s.sendto(encode(State(CLUTCH, seq, seq * 1000, 4000, 0, ctr=ctr + seq), key), ("127.0.0.1", port))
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
    """In process, the server's real input path: the session's source gate, decode (and check the tag),
    checks, evaluate, map, safety, encode (and tag) the FORCE; us per frame."""
    rx = LinkKey(key, b"H") if key else None
    tx = LinkKey(key, b"C") if key else None

    class Sink:
        def __init__(self):
            self.key = rx

        def send(self, msg, to=None):
            encode(msg, rx)
    srv = Server(model, Sink(), ConsoleProfile(), log=lambda s: None)
    c0 = time.time_ns() // 1000
    frames = [encode(State(CLUTCH, k & 0xFFFF, k * 1000, int(4000 + 2000 * np.sin(k / 500)), k, ctr=c0 + k), tx)
              for k in range(n)]
    ts = np.empty(n)
    pc = time.perf_counter
    addr = ("127.0.0.1", 40000)
    wall = time.time()
    for k, raw in enumerate(frames):
        t0 = pc()
        srv.on_datagram(raw, addr, t0, wall)
        ts[k] = pc() - t0
    assert srv.stats.frames == n, srv.stats
    return ts * 1e6


def gate_cost(n=20_000) -> dict:
    """In process, us per datagram the host spends on a wrong-tag frame: from another source (the gate before
    any decoding), and from the bound console's own address (decoded and tag-checked: a spoofed source)."""
    from vascsim.link.session import HostSession

    k = bytes(range(32))
    s = HostSession(ConsoleProfile(), LinkKey(k, b"H"))
    s.receive(encode(State(CLUTCH, 0, 0, 100, 0, ctr=10), LinkKey(k, b"C")), ("127.0.0.1", 1), 0.0, time.time())
    junk = encode(State(CLUTCH, 0, 0, 100, 0, ctr=99), LinkKey(bytes(32), b"C"))
    out = {}
    for name, src in (("gate_other_source_us", ("127.0.0.1", 2)), ("tag_checked_bound_source_us", ("127.0.0.1", 1))):
        best = float("inf")
        for _ in range(5):
            t0 = time.perf_counter()
            for i in range(n):
                s.receive(junk, src, 0.001 + i * 2.5e-5, time.time())
            best = min(best, (time.perf_counter() - t0) / n)
        out[name] = best * 1e6
    return out


def _say(name, r):
    print(f"{name}: rtt p50 {r['rtt_p50_us']:.0f} p99 {r['rtt_p99_us']:.0f} p99.9 {r['rtt_p999_us']:.0f} "
          f"max {r['rtt_max_us']:.0f} us, answered {r['answered_share']:.2%} (lost {r['lost']}); server share p50 "
          f"{r.get('server_share_p50_us', float('nan')):.1f} p99 {r.get('server_share_p99_us', float('nan')):.1f} us;"
          f" server {r['server_flags']}, real-time {r['server_realtime']}"
          + (f"; flood {r['flood_rate_hz']:.0f}/s ({r['flood_kind']})" if "flood_rate_hz" in r else ""), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=10.0, help="seconds of each 1 kHz run")
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke test, not a measurement)")
    ap.add_argument("--with-view", action="store_true", help="also 1 kHz with the live view saving a .rrd at 30 Hz")
    ap.add_argument("--out")
    a = ap.parse_args()
    global WARMUP_S
    n_frames = 30_000
    if a.quick:
        a.duration_s, n_frames, WARMUP_S = 0.5, 3000, 1.0
    sv = synth_vessel("paper")
    v = VesselModel.from_profile(sv.centreline_m, sv.segment_radius_m(30))
    model = CalibratedModel(v, Params(), "paper")
    res = {"load_average_before": os.getloadavg(), "duration_s": a.duration_s}
    with tempfile.TemporaryDirectory() as tmp:
        mp = Path(tmp) / "model.json"
        model.save(mp)
        os.environ[KEY_ENV] = str(Path(tmp) / "config" / "link.key")   # serve's default key, made on first use
        (Path(tmp) / "config").mkdir(mode=0o700)
        write_new_key(os.environ[KEY_ENV])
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
        keyed = frame_path(model, subkey(load_key(os.environ[KEY_ENV]), LINK_LABEL), n_frames)
        res["frame_path_p50_us"], res["frame_path_p99_us"] = pct(plain, 50), pct(plain, 99)
        res["keyed_frame_path_p50_us"], res["keyed_frame_path_p99_us"] = pct(keyed, 50), pct(keyed, 99)
        res["keyed_extra_per_frame_us"] = pct(keyed, 50) - pct(plain, 50)
        print(f"in process: evaluate p50 {res['evaluate_p50_us']:.1f} us; frame path p50 {pct(plain, 50):.1f} "
              f"p99 {pct(plain, 99):.1f} us; keyed p50 {pct(keyed, 50):.1f} p99 {pct(keyed, 99):.1f} us "
              f"(+{res['keyed_extra_per_frame_us']:.1f} us a frame, both directions' tags)", flush=True)
        res.update(gate_cost(n_frames // 3))
        print(f"a wrong-tag datagram costs the host {res['gate_other_source_us']:.1f} us from another source (the "
              f"gate), {res['tag_checked_bound_source_us']:.1f} us from the bound console's address (tag checked)",
              flush=True)
        res["start_to_first_frame_s"] = first_frame(mp)
        print(f"start to first served frame: {res['start_to_first_frame_s']:.3f} s", flush=True)
        # 2. 1 kHz against a spinning client, in one run: the bare floor and default serve, quiet and busy.
        # The client stands in for the console's microcontroller, at the ordinary priority. (Both at SCHED_FIFO on
        # a 2-core machine is worse, not better: two spinning real-time threads starve ksoftirqd, which delivers
        # deferred loopback packets; p50 doubled when tried.)
        nb = os.cpu_count() or 2
        runs = (("bare_pingpong", dict(bare="rt")),
                ("udp_1khz_default", {}),
                ("bare_pingpong_ordinary_priority", dict(bare="ordinary")),
                ("bare_pingpong_busy_machine", dict(bare="rt", burners=nb)),
                ("udp_1khz_default_busy_machine", dict(burners=nb)),
                ("bare_pingpong_wrong_tag_flood_40khz", dict(bare="rt", flood_hz=40_000.0, flood="tag")),
                ("udp_1khz_wrong_tag_flood_40khz", dict(flood_hz=40_000.0, flood="tag")),
                ("udp_1khz_wrong_tag_flood_40khz_spoofed_source", dict(flood_hz=40_000.0, flood="spoof")),
                ("udp_1khz_zero_flood_2000hz", dict(flood_hz=2000.0)),
                ("udp_1khz_insecure", dict(extra=("--insecure",))))
        for name, kw in runs:
            r = served_run(mp, 1000.0, a.duration_s, **kw)
            res[name] = r
            _say(name, r)
        if a.with_view:
            r = served_run(mp, 1000.0, a.duration_s, ("--view-save", str(Path(tmp) / "live.rrd")))
            res["udp_1khz_with_live_view"] = r
            _say("with the live view", r)
    res["load_average_after"] = os.getloadavg()
    res["cpu_count"] = os.cpu_count()
    q, b = res["udp_1khz_default"], res["udp_1khz_default_busy_machine"]
    res["p99_over_bare_p99"] = q["rtt_p99_us"] / res["bare_pingpong"]["rtt_p99_us"]
    res["p99_over_bare_p99_busy_machine"] = b["rtt_p99_us"] / res["bare_pingpong_busy_machine"]["rtt_p99_us"]
    f = res["udp_1khz_wrong_tag_flood_40khz"]
    res["targets"] = {"default_answered_ge_99_9pct": q["answered_share"] >= 0.999,
                      "default_busy_answered_ge_99_9pct": b["answered_share"] >= 0.999,
                      "default_p99_le_3x_bare": res["p99_over_bare_p99"] <= 3.0,
                      "default_busy_p99_le_3x_bare": res["p99_over_bare_p99_busy_machine"] <= 3.0,
                      "tag_flood_40khz_answered_ge_99pct": f["answered_share"] >= 0.99
                      and f.get("flood_rate_hz", 0) >= 0.9 * 40_000}
    # the floor under the same flood: a bare echo (which answers every datagram, the flood's too) with the same
    # client and flooders on the same cores -- on a 2-core machine the client and two flood senders compete for
    # the CPUs, so frames the client itself sends late count as lost whatever the server does
    res["flood_answered_over_bare"] = f["answered_share"] / max(res["bare_pingpong_wrong_tag_flood_40khz"]
                                                                ["answered_share"], 1e-12)
    print(f"p99 / bare p99: quiet {res['p99_over_bare_p99']:.2f}, busy {res['p99_over_bare_p99_busy_machine']:.2f}; "
          f"40 kHz flood answered: serve {f['answered_share']:.2%}, bare echo "
          f"{res['bare_pingpong_wrong_tag_flood_40khz']['answered_share']:.2%}")
    print("targets:", res["targets"])
    write("runtime_latency", res, a.out)


if __name__ == "__main__":
    main()
