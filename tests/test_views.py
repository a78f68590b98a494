import collections
import subprocess
import sys

import numpy as np
import pytest

rr = pytest.importorskip("rerun")


def rows_by_entity(path):
    c = collections.Counter()
    for ch in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        c[ch.entity_path] += ch.num_rows
    return c


def test_vessel_and_simulation_recordings(tmp_path, paper_vessel):
    from vascsim.core.params import Params
    from vascsim.kernels.simulator import Simulator, motion_batch
    from vascsim.views.rerun_views import view_file

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    view_file(vp, save=tmp_path / "v.rrd")
    rows = rows_by_entity(tmp_path / "v.rrd")
    for e in ("/vessel/mesh", "/vessel/centreline", "/vessel/segments", "/resistance"):
        assert rows[e] == 1
    d, ang = motion_batch("push", 2, 3000, 1e-3, paper_vessel, speed_m_s=0.015)
    f = Simulator(paper_vessel, Params(), device="cpu").rollout(d, None, ang, dt_s=1e-3)
    np.savez(tmp_path / "f.npz", depth_m=d, time_s=np.broadcast_to(np.arange(3000) * 1e-3, d.shape), **f.as_dict())
    view_file(tmp_path / "f.npz", vessel_path=vp, save=tmp_path / "f.rrd")
    rows = rows_by_entity(tmp_path / "f.rrd")
    for comp in ("drag_N", "shear_N", "contact_N", "force_N"):
        assert rows[f"/forces/physical/{comp}"] == 3000
    assert rows["/catheter/tip"] == 3000
    assert rows["/events/contact"] == int((f.contact_N[0] != 0).sum()) > 0


def test_view_cli_refuses_unknown_files(tmp_path):
    (tmp_path / "x.json").write_text('{"format": "other"}')
    r = subprocess.run([sys.executable, "-m", "vascsim", "view", str(tmp_path / "x.json"), "--save",
                        str(tmp_path / "x.rrd")], capture_output=True, text=True)
    assert r.returncode == 2 and "not a vascsim" in r.stderr and "Traceback" not in r.stderr


def test_live_view_streams_from_outside_the_loop(tmp_path, paper_vessel):
    import time

    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.params import Params
    from vascsim.hardware.profile import ConsoleProfile
    from vascsim.hardware.protocol import CLUTCH, State
    from vascsim.runtime.server import Server
    from vascsim.views.rerun_views import LiveView

    class Sink:
        def send(self, msg, to=None):
            pass

    srv = Server(CalibratedModel(paper_vessel, Params(), "paper"), Sink(), ConsoleProfile())
    live = LiveView(srv, paper_vessel, rate_hz=50.0, save=tmp_path / "live.rrd")
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < 3.0:
        srv.handle(State(CLUTCH, k & 0xFFFF, k * 1000, 1000 + 10 * k, 0), None, time.perf_counter())
        k += 1
        time.sleep(0.001)
    live.close()
    rows = rows_by_entity(tmp_path / "live.rrd")
    assert rows["/vessel/mesh"] == 1
    assert 10 <= rows["/forces/rendered/force_N"] <= 3.0 * 50 + 5  # bounded by the view's rate, not 1 kHz
