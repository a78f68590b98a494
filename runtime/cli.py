"""``vascsim serve``."""

from __future__ import annotations

import signal
import sys
import threading

from vascsim.core.errors import InputError
from vascsim.link.keys import link_key_for_cli, load_key
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import LinkKey
from vascsim.link.transport import SerialTransport, UdpTransport, parse_hostport, resolve
from vascsim.runtime.modelload import load_model
from vascsim.runtime.server import Server


def serve_main(a) -> int:
    if not 1 <= a.rt_priority <= 99:
        raise InputError("must be 1..99", field="--rt-priority")
    if not a.session_timeout_s > 0:
        raise InputError("must be positive", field="--session-timeout-s")
    link_secret, link_words = link_key_for_cli(a.key, a.insecure)   # keyed by default (the user's link key)
    key = load_key(a.key) if a.key else None
    model_key = load_key(a.model_key, "--model-key") if a.model_key else key
    if a.require_signature and model_key is None:
        raise InputError("--require-signature needs --key FILE or --model-key FILE", field="--require-signature")
    model = load_model(a.model, model_key, a.require_signature)
    profile = ConsoleProfile.load(a.console_profile)
    link_key = LinkKey(link_secret, b"H") if link_secret else None
    if a.udp:
        host, port = parse_hostport(a.udp)
        resolve(host, port)  # a clear error for a name that does not resolve
        tr = UdpTransport((host, port), key=link_key, timestamps=True)
    else:
        tr = SerialTransport(a.serial, key=link_key, reconnect_s=getattr(a, "serial_reconnect_s", 2.0))
    if a.realtime == "on":  # refuse before anything is opened or recorded
        from vascsim.runtime import realtime as rt

        restore, _ = rt.enter("on", a.rt_priority)
        restore()
    try:
        srv = Server(model, tr, profile, gain=a.gain, record=a.record, model_path=a.model,
                     spin=True if a.spin else (False if a.block else None), realtime=a.realtime,
                     rt_priority=a.rt_priority, session_timeout_s=a.session_timeout_s,
                     rebind=a.rebind, model_key=model_key, require_signature=a.require_signature,
                     overwrite=a.overwrite)
    except BaseException:
        tr.close()
        raise
    where = a.udp or a.serial
    if a.udp:
        h, p = tr.address[:2]
        where = f"[{h}]:{p}" if ":" in h else f"{h}:{p}"
    print(f"serve: model {a.model} ({model.mode} mode, {model.vessel.segment_count} segments) on {where}"
          f", {link_words}; limits {srv.hmap.max_force_N:g} N, {srv.hmap.max_slew_N_s:g} N/s",
          file=sys.stderr, flush=True)
    live = None
    if a.view or a.view_save:
        from vascsim.views.rerun_views import LiveView  # imported only when asked for: the loop stays lean

        live = LiveView(srv, model.vessel, a.view_rate_hz, save=a.view_save)
    stop = threading.Event()
    try:
        signal.signal(signal.SIGTERM, lambda *_: stop.set())  # terminate: stop between frames, print the summary
    except ValueError:
        pass  # not the main thread
    try:
        stats = srv.serve(a.duration_s, a.status_interval_s, stop)
    except KeyboardInterrupt:
        stats = srv.stats
    if live is not None:
        live.close()
    print(stats.line(srv.session.decoder.stats, 1.0).replace("frames/s", "frames"), file=sys.stderr)
    tr.close()
    rc = 0
    if srv.recorder is not None and srv.recorder.failed:  # the session ran, its recording stopped early
        f = srv.recorder.failure
        print(f"serve: error: recording {a.record} stopped after row {f['row']} ({f['error']}); the rows before "
              f"it are kept", file=sys.stderr)
        rc = 3
    if srv.link_lost:
        print(f"serve: error: {srv.link_lost}", file=sys.stderr)
        rc = 1
    return rc
