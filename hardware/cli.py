"""``vascsim console``: the virtual console process."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.hardware.profile import ConsoleProfile
from vascsim.hardware.transport import SerialTransport, UdpTransport, parse_hostport


def console_main(a) -> int:
    profile = ConsoleProfile.load(a.console_profile)
    if a.udp:
        tr = UdpTransport(("127.0.0.1", 0), parse_hostport(a.udp))
    else:
        tr = SerialTransport(a.serial)
    if a.motion and Path(a.motion).suffix == ".csv":
        motion = Motion.from_session(a.motion)
    else:
        motion = Motion(a.motion or "strokes", a.duration_s, profile.frame_rate_hz)
    from vascsim.hardware.console import HandModel

    con = VirtualConsole(tr, profile, motion, hand=HandModel() if a.hand else None, record=a.record,
                         sensor_noise_N=a.sensor_noise_N, sensor_offset_N=a.sensor_offset_N)
    log = con.run(a.duration_s)
    rtt = np.array(log.rtt_s) * 1e6
    lost = log.sent - log.received
    msg = f"console: sent {log.sent} STATE, got {log.received} FORCE ({lost} missing), {log.out_of_order} out of order, " \
          f"watchdog active {log.watchdog_ticks} ticks"
    if rtt.size:
        msg += f"; round trip p50 {np.percentile(rtt, 50):.0f} us, p99 {np.percentile(rtt, 99):.0f} us, max {rtt.max():.0f} us"
    print(msg, file=sys.stderr)
    tr.close()
    return 0
