"""``vascsim console``: the virtual console process. Exits 1 when it lost its host."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from vascsim.core.errors import InputError
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.link.keys import LINK_LABEL, load_key, subkey
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import LinkKey
from vascsim.link.transport import SerialTransport, UdpTransport, is_loopback, parse_hostport, resolve


def console_main(a) -> int:
    profile = ConsoleProfile.load(a.console_profile)
    key = LinkKey(subkey(load_key(a.key), LINK_LABEL), b"C") if a.key else None
    if a.udp:
        host, port = parse_hostport(a.udp)
        resolve(host, port)  # a clear error for a name that does not resolve
        if not is_loopback(host) and key is None and not a.insecure:
            raise InputError(f"{host} is not a loopback address: give --key FILE (keyed link) or --insecure",
                             field="--udp")
        tr = UdpTransport(("", 0), (host, port), key=key)
    else:
        tr = SerialTransport(a.serial, key=key)
    if a.motion and Path(a.motion).suffix == ".csv":
        motion = Motion.from_session(a.motion)
    else:
        motion = Motion(a.motion or "strokes", a.duration_s, profile.frame_rate_hz)
    from vascsim.hardware.console import HandModel

    con = VirtualConsole(tr, profile, motion, hand=HandModel() if a.hand else None, record=a.record,
                         sensor_noise_N=a.sensor_noise_N, sensor_offset_N=a.sensor_offset_N, overwrite=a.overwrite)
    log = con.run(a.duration_s)
    rtt = np.array(log.rtt_s) * 1e6
    msg = "console: " + log.summary()
    if rtt.size:
        msg += f"; round trip p50 {np.percentile(rtt, 50):.0f} us, p99 {np.percentile(rtt, 99):.0f} us, max {rtt.max():.0f} us"
    print(msg, file=sys.stderr)
    tr.close()
    if log.host_lost:
        print("console: error: lost the host (no valid FORCE frame at the end of the run); the coil was ramped to 0",
              file=sys.stderr)
        return 1
    return 0
