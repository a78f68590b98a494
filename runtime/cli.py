"""``vascsim serve``."""

from __future__ import annotations

import sys

from vascsim.core.modelfile import CalibratedModel
from vascsim.hardware.profile import ConsoleProfile
from vascsim.hardware.transport import SerialTransport, UdpTransport, parse_hostport
from vascsim.runtime.server import Server


def serve_main(a) -> int:
    model = CalibratedModel.load(a.model)  # refuses a model whose format, version or hash does not verify
    profile = ConsoleProfile.load(a.console_profile)
    if a.udp:
        host, port = parse_hostport(a.udp)
        tr = UdpTransport((host, port))
    else:
        tr = SerialTransport(a.serial)
    srv = Server(model, tr, profile, gain=a.gain, record=a.record, model_path=a.model, spin=a.spin)
    print(f"serve: model {a.model} ({model.mode} mode, {model.vessel.segment_count} segments) on "
          f"{a.udp or a.serial}", file=sys.stderr, flush=True)
    live = None
    if a.view or a.view_save:
        from vascsim.views.rerun_views import LiveView  # imported only when asked for: the loop stays lean

        live = LiveView(srv, model.vessel, a.view_rate_hz, save=a.view_save)
    try:
        stats = srv.serve(a.duration_s, a.status_interval_s)
    except KeyboardInterrupt:
        stats = srv.stats
    if live is not None:
        live.close()
    print(stats.line(tr.decoder.stats, 1.0).replace("frames/s", "frames"), file=sys.stderr)
    tr.close()
    return 0
