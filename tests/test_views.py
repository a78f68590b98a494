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


def blueprint_origins(path):
    """{origin: view kind} of every view in the blueprint saved in a .rrd."""
    r = rr.chunk.RrdReader(str(path))
    out = {}
    for ch in r.stream(store=r.blueprints()[0]).to_chunks():
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            for o, k in zip(rb.column("ViewBlueprint:space_origin").to_pylist(),
                            rb.column("ViewBlueprint:class_identifier").to_pylist()):
                out[o[0]] = k[0]
    return out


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
    assert not (tmp_path / "x.rrd").exists()  # no half-written recording


def test_live_view_streams_from_outside_the_loop(tmp_path, paper_vessel):
    import time

    from vascsim.core.modelfile import CalibratedModel
    from vascsim.core.params import Params
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.protocol import CLUTCH, State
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


def _files_under(d):
    import os

    return sorted(os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs)


def _start_and_stop(cmd, env, port, timeout_s=60.0, settle=None):
    """Start ``cmd``, wait until something listens on 127.0.0.1:port, then until ``settle()`` is true (at most
    ``timeout_s``; None: 1.5 s), then interrupt it; returns (rc, out, err, listeners)."""
    import signal
    import socket
    import time

    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    t0 = time.monotonic()
    up = False
    while time.monotonic() - t0 < timeout_s and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                up = True
                break
        time.sleep(0.2)
    if settle is None:
        time.sleep(1.5)  # let the viewer initialise its analytics, if it were going to
    else:
        while time.monotonic() - t0 < timeout_s and proc.poll() is None and not settle():
            time.sleep(0.2)
    listeners = _listeners(port)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    assert up, err
    return proc.returncode, out, err, listeners


def _listeners(port):
    """Local addresses (hex, /proc/net/tcp) listening on ``port``; None where /proc is not there."""
    import os

    if not os.path.exists("/proc/net/tcp"):
        return None
    found = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, p = parts[1].split(":")
            if int(p, 16) == port and parts[3] == "0A":
                found.append(addr)
    return found


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewing_writes_no_analytics_state_in_a_scratch_home(tmp_path, paper_vessel):
    """`vascsim view --web` in a scratch HOME leaves HOME empty; the same viewer started plainly writes its
    analytics config there (so the test can fail), and vascsim's viewer listens on 127.0.0.1 only."""
    import os

    from vascsim._env import rerun_executable

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    rrd = tmp_path / "v.rrd"
    assert subprocess.run([sys.executable, "-m", "vascsim", "view", str(vp), "--save", str(rrd)]).returncode == 0
    # rerun turns its analytics off by itself when `CI` is set (as on the project's CI runner): strip it, or the
    # control cannot show anything and vascsim's own switch would go untested
    base = {k: v for k, v in os.environ.items()
            if not k.startswith(("XDG_", "RERUN", "FORCE_RERUN")) and k != "CI"}
    home = tmp_path / "home_plain"
    home.mkdir()
    web = _free_port()
    rc, out, err, _ = _start_and_stop([rerun_executable(), str(rrd), "--web-viewer", "--bind", "127.0.0.1",
                                       "--port", str(_free_port()), "--web-viewer-port", str(web)],
                                      dict(base, HOME=str(home), BROWSER="true"), web,
                                      settle=lambda: any(f.endswith("analytics.json") for f in _files_under(home)))
    assert any(f.endswith("analytics.json") for f in _files_under(home)), "control: rerun wrote no analytics state"
    home = tmp_path / "home_vascsim"
    home.mkdir()
    web = _free_port()
    rc, out, err, listeners = _start_and_stop([sys.executable, "-m", "vascsim", "view", str(rrd), "--web",
                                               "--web-port", str(web)], dict(base, HOME=str(home)), web)
    assert rc in (0, -2, 130), err
    assert out.strip().startswith(f"http://127.0.0.1:{web}/") and "Traceback" not in err
    assert _files_under(home) == []
    if listeners is not None:
        assert listeners and all(a in ("0100007F", "00000000000000000000000001000000") for a in listeners), listeners


def test_view_without_display_says_how_to_use_web(tmp_path, paper_vessel):
    import os

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "vascsim", "view", str(vp)], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "--web" in r.stderr and "127.0.0.1" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_model_and_session_recordings_have_every_panel_filled(tmp_path, paper_vessel):
    from vascsim.calib.data import load_sessions
    from vascsim.calib.fit import calibrate
    from vascsim.calib.problem import Problem
    from vascsim.calib.report import calibrated_model
    from vascsim.calib.synth import synth_sessions
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel
    from vascsim.views import rerun_views as rv

    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    clear = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    truth = synth_sessions(v, clear, tmp_path / "s", insertions=2, sample_rate_hz=60.0, seed=2)
    data = load_sessions(truth["files"])
    pb = Problem(v, clear.replace(viscosity_Pa_s=4e-3), data)
    res = calibrate(pb)
    model = calibrated_model(pb, res)
    model.save(tmp_path / "m.json")
    rv.view_file(tmp_path / "m.json", save=tmp_path / "m.rrd")
    rows = rows_by_entity(tmp_path / "m.rrd")
    for s in ("nominal", "estimate", "ci95_low", "ci95_high"):
        assert rows.get(f"/calibration/radius_mm/{s}", 0) == 1 or s == "nominal"
    assert rows["/info/calibration"] == 1 and rows["/info/vessel"] == 1
    # the demo's layout: every panel of the blueprint has data
    import rerun as rr

    rv._LOGGED.clear()
    rr.init("t", spawn=False)
    rr.save(str(tmp_path / "d.rrd"))
    rv.log_vessel(v)
    s = __import__("vascsim.core.session", fromlist=["read_session"]).read_session(truth["files"][0])
    rv.log_trace(v, s.time_s, s.depth_m, {"force_N": s.force_N}, rendered=s.force_N)
    rv.log_session(s, "served")
    rv.log_calibration(model, truth=truth, nominal_radius_m=v.segment_radius_m, residuals=res.residuals, data=data)
    rv.send_blueprint()
    rr.disconnect()
    rows = rows_by_entity(tmp_path / "d.rrd")
    demo_roots = {p[0] for p in rv.PANELS} - set(rv.REPORT_ROOTS) - (set(rv.SESSION_PANEL_ROOTS) - {"/served"})
    assert demo_roots <= rv._LOGGED
    for root in demo_roots:
        assert sum(n for e, n in rows.items() if e.startswith(root + "/") or e == root) > 0, root
    assert rows["/calibration/residual_N/insertion_1"] == int(data.mask[1].sum())
    for col in ("depth_m", "force_N", "angle_rad", "velocity_m_s"):  # every session column is shown
        if getattr(s, col) is not None:
            assert rows[f"/served/{col}"] == len(s), col
    assert s.angle_rad is not None


def test_view_report_folder(tmp_path, capsys):
    """A small fit -> report folder -> `vascsim view DIR --save`: every panel of its blueprint has rows, the
    model-vs-measured residuals are the fit's; a missing session is left out with one stderr line; a folder
    that is not a report: exit 2, one line."""
    import json
    import shutil
    from pathlib import Path

    from vascsim.calib.data import load_sessions
    from vascsim.calib.fit import calibrate
    from vascsim.calib.problem import Problem
    from vascsim.calib.report import calibrated_model, write_report
    from vascsim.calib.synth import synth_sessions
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel
    from vascsim.views import rerun_views as rv
    from vascsim.views.report_view import log_fit

    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    v.save(tmp_path / "v.json")
    clear = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    truth = synth_sessions(v, clear, tmp_path / "s", insertions=3, sample_rate_hz=60.0, seed=2)
    data = load_sessions(truth["files"])
    pb = Problem(v, clear.replace(viscosity_Pa_s=4e-3), data)
    res = calibrate(pb, starts=2)
    model = calibrated_model(pb, res)
    model.save(tmp_path / "m.json")
    rep = tmp_path / "rep"
    write_report(pb, res, model, rep, truth, model_path=tmp_path / "m.json", vessel_path=tmp_path / "v.json")
    inputs = json.loads((rep / "report.json").read_text())["inputs"]
    assert inputs["model"]["path"] == "../m.json" and inputs["vessel"]["path"] == "../v.json"
    assert [e["path"] for e in inputs["sessions"]] == [f"../s/session_{k:03d}.csv" for k in range(3)]
    assert all(len(e["sha256"]) == 64 and e["insertions"] == 1 for e in inputs["sessions"])
    # the model's force against the data is the fit's (residuals fitted - measured)
    rr.init("t", spawn=False)
    rr.save(str(tmp_path / "t.rrd"))
    r, _ = log_fit(model, data, [0, 1, 2])
    rr.disconnect()
    scale = np.sqrt(np.mean(res.residuals ** 2))
    assert r.shape == res.residuals.shape and np.max(np.abs(r - res.residuals)) < 1e-6 * scale + 1e-12

    # every panel of the blueprint has data (the blueprint is built from rv._LOGGED)
    rv.build_recording(rep, tmp_path / "in.rrd")
    rows = rows_by_entity(tmp_path / "in.rrd")
    plots = json.loads((rep / "report.json").read_text())["plots"]
    assert {"/vessel", "/fit", "/sessions", "/calibration/radius_mm", "/calibration/residual_N", "/resistance",
            "/report", "/info", "/catheter", "/forces/physical"} | {f"/plots/{Path(p).stem}" for p in plots} <= rv._LOGGED
    for root in rv._LOGGED:
        assert sum(n for e, n in rows.items() if e.startswith(root + "/") or e == root) > 0, root

    # the CLI, from another folder (paths resolve relative to the report folder)
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path, moved, ignore=shutil.ignore_patterns("*.rrd", "moved"))
    from vascsim.runtime.modelload import sign_model_file

    sign_model_file(moved / "m.json", bytes(range(32)))  # signed after the fit: still the fit's model
    assert (moved / "m.json").read_bytes() != (tmp_path / "m.json").read_bytes()
    cli = [sys.executable, "-m", "vascsim", "view"]
    r = subprocess.run(cli + [str(moved / "rep"), "--save", str(tmp_path / "rep.rrd")], capture_output=True,
                       text=True, cwd=moved / "s")
    assert r.returncode == 0 and "note" not in r.stderr, r.stderr
    assert rows_by_entity(tmp_path / "rep.rrd") == rows
    views = blueprint_origins(tmp_path / "rep.rrd")  # every panel of the saved layout has data
    assert views["/report"] == "TextDocument" and views["/plots/force"] == "2D" and views["/"] == "3D"
    assert {"/fit", "/sessions", "/calibration/residual_N", "/calibration/radius_mm"} <= set(views)
    for origin in set(views) - {"/"}:
        assert sum(n for e, n in rows.items() if e.startswith(origin + "/") or e == origin) > 0, origin
    for k in range(3):
        n = int(data.mask[k].sum())
        assert rows[f"/fit/insertion_{k}/model_force_N"] - 1 == rows[f"/calibration/residual_N/insertion_{k}"] == n  # 1: the style
    assert rows["/report/report_md"] == 1 and rows["/info/inputs"] == 1

    # a missing session and a changed model: the rest is shown, one stderr line says what is left out
    (moved / "s" / "session_001.csv").unlink()
    (moved / "v.json").write_text((moved / "v.json").read_text() + "\n")
    (tmp_path / "s" / "session_001.csv").unlink()  # the absolute path is not there either
    r = subprocess.run(cli + [str(moved / "rep"), "--save", str(tmp_path / "part.rrd"), "--insertion", "1"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    note = [x for x in r.stderr.splitlines() if x.startswith("note:")]
    assert len(note) == 1 and "session ../s/session_001.csv missing" in note[0], r.stderr
    assert "vessel ../v.json changed since the fit (sha256 differs)" in note[0]
    assert "insertion 1 is not here: the catheter shows insertion 0" in note[0]
    part = rows_by_entity(tmp_path / "part.rrd")
    assert "/fit/insertion_1/model_force_N" not in part and "/calibration/radius_mm/nominal" not in part
    assert part["/fit/insertion_2/model_force_N"] == rows["/fit/insertion_2/model_force_N"]  # numbered as in the fit
    assert part["/calibration/residual_N/insertion_2"] == int(data.mask[2].sum())

    # a report written before the inputs block: its text and plots, and a note saying why only those
    doc = json.loads((moved / "rep" / "report.json").read_text())
    del doc["inputs"]
    (moved / "rep" / "report.json").write_text(json.dumps(doc))
    capsys.readouterr()
    rv.build_recording(moved / "rep", tmp_path / "old.rrd")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no inputs block" in err[0]
    old = rows_by_entity(tmp_path / "old.rrd")
    assert old["/report/report_md"] == 1 and old["/plots/force"] == 1 and "/vessel/mesh" not in old

    # not a report folder
    r = subprocess.run(cli + [str(tmp_path / "s"), "--save", str(tmp_path / "no.rrd")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "no report.json" in r.stderr and str(tmp_path / "s") in r.stderr
    assert not (tmp_path / "no.rrd").exists()


# ---- issue 20: every file opens under its own name; read back; --web on signals and busy ports -------------
def test_forces_npz_carries_its_vessel_and_provenance(tmp_path, paper_vessel):
    """`vascsim simulate --out f.npz` then `vascsim view f.npz --save` without --vessel: the vessel and the
    provenance come from inside the npz; the recording reads back (read_recording) with the npz's force."""
    import json

    from vascsim.views.rerun_views import read_recording

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    r = subprocess.run([sys.executable, "-m", "vascsim", "simulate", "--vessel", str(vp), "--profile", "strokes",
                        "--batch", "2", "--steps", "300", "--dt-s", "2e-3", "--out", str(tmp_path / "f.npz")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    vp.unlink()  # the npz alone must be enough
    with np.load(tmp_path / "f.npz", allow_pickle=False) as z:
        prov = json.loads(str(z["provenance_json"][()]))
        force = z["force_N"][1].copy()
        t = z["time_s"][1].copy()
    assert prov["format"] == "vascsim.forces" and prov["dt_s"] == 2e-3 and prov["profile"] == "strokes"
    assert prov["params"]["viscosity_Pa_s"] > 0 and len(prov["vessel_sha256"]) == 64
    r = subprocess.run([sys.executable, "-m", "vascsim", "view", str(tmp_path / "f.npz"), "--insertion", "1",
                        "--save", str(tmp_path / "f.rrd")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rec = read_recording(tmp_path / "f.rrd")
    got = rec["/forces/physical/force_N"]
    np.testing.assert_allclose(got["time_s"], t, atol=1e-9)
    np.testing.assert_allclose(got["Scalars:scalars"], force, rtol=1e-6, atol=1e-12)
    assert "vessel_sha256" in rec["/info/simulation"]["TextDocument:text"][0]
    assert rec["/vessel/mesh"] is not None
    # an old npz without provenance still needs --vessel: a one-line error that says so
    np.savez(tmp_path / "old.npz", depth_m=np.zeros((1, 5)), force_N=np.zeros((1, 5)))
    r = subprocess.run([sys.executable, "-m", "vascsim", "view", str(tmp_path / "old.npz"), "--save",
                        str(tmp_path / "old.rrd")], capture_output=True, text=True)
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and last.startswith("vascsim: error:") and "--vessel" in last
    assert r.stderr.count("error") == 1 and "Traceback" not in r.stderr


def test_session_files_are_filed_under_what_wrote_them(tmp_path, paper_vessel):
    """A simulation CSV goes under /simulation (not /served), a synthetic session under /synthetic with all its
    columns (angle and velocity included)."""
    from vascsim.calib.synth import synth_sessions
    from vascsim.core.params import Params
    from vascsim.core.session import read_session
    from vascsim.views.rerun_views import read_recording, view_file

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    r = subprocess.run([sys.executable, "-m", "vascsim", "simulate", "--vessel", str(vp), "--profile", "push",
                        "--batch", "1", "--steps", "200", "--out", str(tmp_path / "f.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    view_file(tmp_path / "f.csv", save=tmp_path / "f.rrd")
    ents = set(read_recording(tmp_path / "f.rrd"))
    assert "/simulation/force_N" in ents and "/simulation/drag_N" in ents
    assert not any(e.startswith("/served") for e in ents)
    truth = synth_sessions(paper_vessel, Params(), tmp_path / "s", insertions=1, sample_rate_hz=50.0, seed=1)
    s = read_session(truth["files"][0])
    view_file(truth["files"][0], save=tmp_path / "s.rrd")
    rec = read_recording(tmp_path / "s.rrd", ["/synthetic"])
    for col in ("depth_m", "force_N", "angle_rad", "velocity_m_s"):
        if getattr(s, col) is not None:
            assert len(rec[f"/synthetic/{col}"]["Scalars:scalars"]) == len(s), col
    assert s.angle_rad is not None and "/synthetic/angle_rad" in rec


def test_read_recording_refuses_what_is_not_a_recording(tmp_path):
    from vascsim.core.errors import InputError
    from vascsim.views.rerun_views import read_recording

    (tmp_path / "x.rrd").write_bytes(b"not a recording")
    with pytest.raises(InputError):
        read_recording(tmp_path / "x.rrd")
    with pytest.raises(InputError, match="not found"):
        read_recording(tmp_path / "missing.rrd")


def test_web_view_refuses_a_busy_port(tmp_path, paper_vessel):
    import socket

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "vascsim", "view", str(vp), "--web", "--web-port", str(port)],
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "in use" in r.stderr and str(port) in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stdout == ""


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_web_view_stops_its_viewer_on_signals(tmp_path, paper_vessel, sig):
    """SIGTERM / SIGHUP to `vascsim view --web`: the viewer it started is gone and its port is free."""
    import signal
    import socket
    import time

    vp = tmp_path / "v.json"
    paper_vessel.save(vp)
    rrd = tmp_path / "v.rrd"
    assert subprocess.run([sys.executable, "-m", "vascsim", "view", str(vp), "--save", str(rrd)]).returncode == 0
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "view", str(rrd), "--web", "--web-port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    up = False
    while time.monotonic() - t0 < 60 and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                up = True
                break
        time.sleep(0.2)
    assert up, proc.stderr.read() if proc.poll() is not None else "viewer not up"
    time.sleep(0.5)
    proc.send_signal(getattr(signal, sig))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + getattr(signal, sig), (proc.returncode, err)
    assert "Traceback" not in err
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) != 0:
                break
        time.sleep(0.2)
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0, "the web viewer still listens after " + sig


def test_meshes_documents_and_tables_open_too(tmp_path):
    """The other files vascsim writes open as well: a mesh (vessel synth), truth.json, a results table."""
    from vascsim.core.errors import InputError
    from vascsim.core.jsonio import write_json
    from vascsim.core.session import write_csv_table
    from vascsim.geometry.synth import synth_vessel
    from vascsim.views.rerun_views import read_recording, view_file

    synth_vessel("straight").trimesh().export(tmp_path / "t.stl")
    view_file(tmp_path / "t.stl", save=tmp_path / "t.rrd")
    rec = read_recording(tmp_path / "t.rrd")
    assert len(rec["/vessel/openings"]["Points3D:labels"][0]) == 2 and "/vessel/mesh" in rec
    write_json(tmp_path / "truth.json", {"radius_m": [1e-3, 2e-3], "parameters": {"viscosity_Pa_s": 3.5e-3}})
    view_file(tmp_path / "truth.json", save=tmp_path / "j.rrd")
    assert "viscosity_Pa_s" in read_recording(tmp_path / "j.rrd")["/info/truth"]["TextDocument:text"][0]
    write_csv_table(tmp_path / "results.csv", {"job_id": np.arange(3), "loss_N2": np.ones(3)})
    view_file(tmp_path / "results.csv", save=tmp_path / "r.rrd")
    assert "loss_N2" in read_recording(tmp_path / "r.rrd")["/info/results"]["TextDocument:text"][0]
    (tmp_path / "broken.csv").write_text("time_s,depth_m\n0,x\n")
    with pytest.raises(InputError):  # a broken session is still an error, not a text panel
        view_file(tmp_path / "broken.csv", save=tmp_path / "b.rrd")
