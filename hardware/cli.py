"""``vascsim console``: the virtual console process. Exits 1 when it lost its host, 3 when its recording stopped
early (the run went on)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.keys import link_key_for_cli
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import LinkKey
from vascsim.link.transport import SerialTransport, UdpTransport, parse_hostport, resolve


def console_main(a) -> int:
    profile = ConsoleProfile.load(a.console_profile)
    secret, words = link_key_for_cli(a.key, a.insecure)   # keyed by default (the user's link key)
    key = LinkKey(secret, b"C") if secret else None
    if a.udp:
        host, port = parse_hostport(a.udp)
        resolve(host, port)  # a clear error for a name that does not resolve
        tr = UdpTransport(("", 0), (host, port), key=key)
    else:
        tr = SerialTransport(a.serial, key=key, reconnect_s=getattr(a, "serial_reconnect_s", 2.0))
    if a.motion and Path(a.motion).suffix == ".csv":
        motion = Motion.from_session(a.motion)
    else:
        motion = Motion(a.motion or "strokes", a.duration_s, profile.frame_rate_hz)
    from vascsim.hardware.console import HandModel

    con = VirtualConsole(tr, profile, motion, hand=HandModel() if a.hand else None, record=a.record,
                         sensor_noise_N=a.sensor_noise_N, sensor_offset_N=a.sensor_offset_N, overwrite=a.overwrite)
    print(f"console: {a.udp or a.serial}, {words}", file=sys.stderr, flush=True)
    log = con.run(a.duration_s)
    rtt = np.array(log.rtt_s) * 1e6
    msg = "console: " + log.summary()
    if rtt.size:
        msg += f"; round trip p50 {np.percentile(rtt, 50):.0f} us, p99 {np.percentile(rtt, 99):.0f} us, max {rtt.max():.0f} us"
    print(msg, file=sys.stderr)
    tr.close()
    if log.link_lost:
        print(f"console: error: {log.link_lost}; the coil was ramped to 0", file=sys.stderr)
        return 1
    if log.host_lost:
        print("console: error: lost the host (no valid FORCE frame at the end of the run); the coil was ramped to 0",
              file=sys.stderr)
        return 1
    if log.recording_failed:
        print(f"console: error: recording {a.record} stopped early ({log.recording_failed['error']})",
              file=sys.stderr)
        return 3
    return 0
