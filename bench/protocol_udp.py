"""Virtual console against a minimal echo host (its own process) over UDP loopback at 1 kHz: frames lost or
misordered in 60,000, and the time from the last FORCE frame to a zero coil command after the host stops."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.hardware.console import Motion, VirtualConsole  # noqa: E402
from vascsim.link.profile import ConsoleProfile  # noqa: E402
from vascsim.link.transport import UdpTransport  # noqa: E402

ECHO = ("import sys, time; from vascsim.hardware.echo import EchoHost; h = EchoHost(0.5, ('127.0.0.1', int(sys.argv[1])))"
        ".start(); time.sleep(float(sys.argv[2])); h.stop()")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60_000)
    ap.add_argument("--out")
    a = ap.parse_args()
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    secs = a.frames / 1000.0
    host = subprocess.Popen([sys.executable, "-c", ECHO, str(port), str(secs + 5)])
    time.sleep(1.0)
    tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port))
    con = VirtualConsole(tr, ConsoleProfile(), Motion("strokes", secs))
    log = con.run(secs)
    tr.close()
    host.terminate()
    host.wait()
    seq = np.array(log.answered_seq)
    misordered = int(np.sum(np.diff(seq.astype(np.int64)) % 65536 > 32768))
    rtt = np.array(log.rtt_s) * 1e6
    res = {"frames": log.sent, "received": log.received, "lost": log.sent - log.received, "misordered": misordered,
           "rtt_p50_us": float(np.percentile(rtt, 50)), "rtt_p99_us": float(np.percentile(rtt, 99)),
           "rtt_max_us": float(rtt.max())}
    print(f"{log.sent} frames at 1 kHz: {res['lost']} lost, {misordered} misordered, rtt p50 {res['rtt_p50_us']:.0f} us "
          f"p99 {res['rtt_p99_us']:.0f} us")
    # watchdog: the host stops answering mid-session
    wd = []
    for trial in range(5):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        host = subprocess.Popen([sys.executable, "-c", ECHO, str(port), "1.5"])
        time.sleep(0.8)
        tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port))
        con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 1.5))

        def tick(c, k, t, host=host):
            if k == 400:
                host.kill()
        log = con.run(1.0, stop_host_at_s=0.4, on_tick=tick)
        tr.close()
        host.wait()
        wd.append(log.zero_after_stop_s)
    p = ConsoleProfile()
    res["watchdog_zero_after_last_force_s"] = wd
    res["watchdog_bound_s"] = p.watchdog_timeout_s + 1.0 / p.frame_rate_hz
    print(f"coil zero after the last FORCE: {[round(x * 1e3, 2) for x in wd]} ms (bound: timeout + one frame = "
          f"{res['watchdog_bound_s'] * 1e3:.1f} ms)")
    # forged FORCE frames from another address to a console whose host is gone (issue 14: coil held at 1.2 A)
    dead = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dead.bind(("127.0.0.1", 0))
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    from vascsim.link.protocol import FORCE_ENABLED, Force, encode
    tr = UdpTransport(("127.0.0.1", 0), dead.getsockname())
    con = VirtualConsole(tr, ConsoleProfile(), Motion("push", 1.0))

    def forge(c, k, t):
        for s_ in (c.seq - 1, c.seq):
            evil.sendto(encode(Force(FORCE_ENABLED, s_ & 0xFFFF, 2.4, 1200)), tr.address)
    log = con.run(1.0, on_tick=forge)
    res["forged_force"] = {"forged_frames": 2 * log.sent, "taken": log.received,
                           "max_coil_current_A": max(abs(x[2]) for x in con.trace), "host_lost": log.host_lost}
    print(f"forged FORCE from another address: {log.received} of {2 * log.sent} taken, coil max "
          f"{res['forged_force']['max_coil_current_A']} A, host lost: {log.host_lost}")
    for x in (tr, dead, evil):
        x.close()
    write("protocol_udp", res, a.out)


if __name__ == "__main__":
    main()
