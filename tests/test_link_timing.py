"""Issue 21 items 2 and 3 on the console: stale FORCE frames are dropped, and after any gap the force comes back
at no more than the model's slew limit, measured at the coil."""

import threading

import numpy as np
import pytest

from vascsim.core.modelfile import CalibratedModel
from vascsim.core.params import Params
from vascsim.hardware.coil import Coil
from vascsim.hardware.console import Motion, VirtualConsole
from vascsim.hardware.echo import EchoHost
from vascsim.link.profile import ConsoleProfile
from vascsim.link.protocol import Force
from vascsim.link.transport import UdpTransport
from vascsim.runtime.server import Server


def _console(host, seconds, **kw):
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    return tr, VirtualConsole(tr, ConsoleProfile(), Motion("push", seconds), **kw)


def test_delayed_force_frames_are_dropped_as_stale():
    host = EchoHost(force_N=1.0, delay_s=0.04).start()     # every answer 40 ms late
    tr, con = _console(host, 0.3)
    log = con.run(0.3)
    host.stop()
    tr.close()
    assert log.received == 0 and log.stale >= 200 and "stale" in log.summary()
    assert max(abs(x[2]) for x in con.trace) == 0.0 and log.host_lost


def test_a_stalled_hosts_backlog_is_never_rendered():
    host = EchoHost(force_N=1.0).start()
    tr, con = _console(host, 0.5, max_force_age_s=0.003)

    def tick(c, k, t):
        if k == 200:
            host.stall(0.05)                                 # the host hangs for 50 ms, then answers its backlog
    log = con.run(0.5, on_tick=tick)
    host.stop()
    tr.close()
    assert log.stale >= 40                                   # the backlog: dropped and counted
    assert max(log.rtt_s) <= 0.003                           # no rendered answer older than the bound


def _coil_force(con):
    return np.array([x[2] for x in con.trace]) * con.p.coil_N_per_A


def _drop_answers(con, tr, first, last):
    """FORCE frames lost on the way to the console from tick ``first`` to ``last`` (its watchdog fires)."""
    orig = tr.recv
    state = {"k": 0}

    def recv(timeout_s=0.0):
        got = orig(timeout_s)
        return [] if first <= state["k"] < last else got

    def tick(c, k, t):
        state["k"] = k
    tr.recv = recv
    return tick


@pytest.mark.parametrize("slew,limit", [(200.0, 200.0), (0.0, 1000.0)])
def test_after_a_watchdog_event_the_coil_rises_at_the_hosts_slew_limit(slew, limit):
    host = EchoHost(force_N=2.0, slew_N_s=slew).start()
    tr, con = _console(host, 0.4, max_force_age_s=0.05)
    log = con.run(0.4, on_tick=_drop_answers(con, tr, 150, 170))
    host.stop()
    tr.close()
    f = _coil_force(con)
    rise = np.diff(f) / 1e-3
    # ramped to 0 during the loss (a console lagging on a loaded machine may see it a little later)
    zero = 150 + int(np.argmax(f[150:] == 0.0))
    assert log.watchdog_ticks >= 5 and f[zero] == 0.0 and zero < 250
    assert rise.max() <= limit + 1e-6                           # never faster than the host's limit, at the coil
    assert rise[zero:].max() >= 0.9 * limit                     # and back at that limit after the watchdog event
    assert f.max() == pytest.approx(2.0)


def test_served_force_returns_at_the_models_slew_after_lost_answers(paper_vessel):
    model = CalibratedModel(paper_vessel, Params(), "paper")
    host = UdpTransport(("127.0.0.1", 0))
    srv = Server(model, host, ConsoleProfile())             # model haptic: 2.0 N, 200 N/s
    stop = threading.Event()
    th = threading.Thread(target=srv.serve, kwargs={"duration_s": 10, "status_interval_s": 0, "stop": stop},
                          daemon=True)
    th.start()
    tr = UdpTransport(("127.0.0.1", 0), host.address)
    p = ConsoleProfile()
    m = Motion("push", 0.5)
    m.depth[:] = paper_vessel.route_length_m + 0.05         # beyond the route: the end stop, clamped at 2.0 N
    con = VirtualConsole(tr, p, m, max_force_age_s=0.05)
    con.run(0.5, on_tick=_drop_answers(con, tr, 250, 270))
    stop.set()
    th.join()
    tr.close()
    host.close()
    f = _coil_force(con)
    rise = np.diff(f) / 1e-3
    assert f[250:350].min() == 0.0 and f.max() > 1.0   # (a loaded machine adds watchdog dips of its own)
    assert rise.max() <= srv.hmap.max_slew_N_s + 1e-6            # 200 N/s at the coil, not the coil's 1000


def test_coil_never_takes_a_higher_slew_than_its_own():
    p = ConsoleProfile()
    c = Coil(p)
    c.command(2.5, 0.0, 1250, slew_N_s=1e6)                    # a host claiming 1e6 N/s
    out = c.step(0.0, 1e-3)
    assert out.force_N == pytest.approx(p.max_slew_A_s * p.coil_N_per_A * 1e-3)
    assert Force.unpack(Force(1, 1, 0.5, 250, 7e4).pack()).slew_N_s == 6553.5   # sent lowered, never raised
