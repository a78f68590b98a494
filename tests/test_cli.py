import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vascsim.tests.test_core import check_standard_csv
from vascsim.core.session import read_session, write_session


def run(*args):
    return subprocess.run([sys.executable, "-m", "vascsim", *args], capture_output=True, text=True)


def test_vessel_commands_and_bad_input(tmp_path):
    r = run("vessel", "synth", "tapered", "-o", str(tmp_path / "t.stl"))
    assert r.returncode == 0 and (tmp_path / "t.truth.json").exists()
    r = run("vessel", "build", str(tmp_path / "t.stl"), "--units", "m", "--segments", "10", "-o", str(tmp_path / "v.json"))
    assert r.returncode == 0 and "total resistance" in r.stdout
    r = run("vessel", "info", str(tmp_path / "v.json"))
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 13
    r = run("vessel", "openings", str(tmp_path / "t.stl"), "--units", "m")
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 2
    for bad in (["vessel", "build", str(tmp_path / "missing.stl"), "-o", "x.json"],
                ["vessel", "synth", "banana", "-o", str(tmp_path / "b.stl")],
                ["vessel", "build", str(tmp_path / "t.stl"), "--units", "mm", "-o", str(tmp_path / "x.json")],
                ["vessel", "build", str(tmp_path / "t.stl"), "--segments", "1", "-o", str(tmp_path / "x.json")]):
        r = run(*bad)
        assert r.returncode == 2, bad
        assert "Traceback" not in r.stderr and r.stderr.startswith("vascsim: error:"), r.stderr


def test_simulate_trajectory_csv_contract(tmp_path, paper_vessel):
    paper_vessel.save(tmp_path / "v.json")
    t = np.arange(200) * 1e-3
    depth = np.concatenate([np.linspace(0, 0.03, 190), [0.06] * 10])  # the last rows lie beyond the route
    write_session(tmp_path / "traj.csv", {"time_s": t, "depth_m": depth, "angle_rad": 0 * t,
                                          "insertion_id": np.zeros(200, dtype=int)})
    (tmp_path / "p.json").write_text('{"viscosity_Pa_s": 0.004}')
    r = run("simulate", "--vessel", str(tmp_path / "v.json"), "--params", str(tmp_path / "p.json"),
            "--trajectory", str(tmp_path / "traj.csv"), "--out", str(tmp_path / "f.csv"))
    assert r.returncode == 0, r.stderr
    out = read_session(tmp_path / "f.csv", require_force=True)
    assert len(out) == 200
    assert set(out.extra) >= {"segment", "resistance_Pa_s_m3", "drag_N", "shear_N", "contact_N"}
    assert out.insertion_id is not None
    assert np.all(out.extra["segment"][-10:] == -1) and np.all(out.force_N[-10:] == 0)
    r = run("simulate", "--vessel", str(tmp_path / "v.json"), "--profile", "strokes", "--batch", "3", "--steps", "100",
            "--out", str(tmp_path / "f.npz"))
    assert r.returncode == 0
    z = np.load(tmp_path / "f.npz")
    assert z["force_N"].shape == (3, 100)


def test_model_build_and_unknown_param(tmp_path, paper_vessel):
    paper_vessel.save(tmp_path / "v.json")
    r = run("model", "build", "--vessel", str(tmp_path / "v.json"), "-o", str(tmp_path / "m.json"))
    assert r.returncode == 0
    (tmp_path / "p.json").write_text('{"viscocity_Pa_s": 0.004}')
    r = run("model", "build", "--vessel", str(tmp_path / "v.json"), "--params", str(tmp_path / "p.json"),
            "-o", str(tmp_path / "m2.json"))
    assert r.returncode == 2 and "viscocity_Pa_s" in r.stderr and "did you mean" in r.stderr


ROOT = Path(__file__).resolve().parents[1]


def vascsim_run(*args, cwd=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "vascsim", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout)


def test_version_help_defaults_and_one_line_errors(tmp_path, paper_vessel):
    from vascsim import __version__

    r = vascsim_run("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"vascsim {__version__}"
    r = vascsim_run("simulate", "--help")
    assert "(default: 2000)" in r.stdout and "(default: paper)" in r.stdout and "seconds" in r.stdout
    paper_vessel.save(tmp_path / "v.json")
    (tmp_path / "big.json").write_text((tmp_path / "v.json").read_text().replace('"radius_m": ', '"radius_m": 1e400, "x": ', 1))
    (tmp_path / "deep.json").write_text("[" * 100000 + "]" * 100000)
    (tmp_path / "p.json").write_text('{"viscosity_Pa_s": "thick"}')
    cases = [
        (["vessel", "info", str(tmp_path / "big.json")], "out of range"),
        (["vessel", "info", str(tmp_path / "deep.json")], "nested"),
        (["model", "build", "--vessel", str(tmp_path / "v.json"), "--params", str(tmp_path / "p.json"), "-o",
          str(tmp_path / "m.json")], "viscosity_Pa_s"),
        (["serve", "--model", str(tmp_path / "deep.json"), "--udp", "127.0.0.1:0", "--duration-s", "0.1"], "nested"),
    ]
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    if not wp.get_cuda_device_count():
        cases.append((["simulate", "--vessel", str(tmp_path / "v.json"), "--profile", "push", "--batch", "1",
                       "--steps", "10", "--device", "cuda", "--out", str(tmp_path / "f.npz")], "not available"))
    for args, match in cases:
        r = vascsim_run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.startswith("vascsim: error:") and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert match in r.stderr and "Traceback" not in r.stderr


def test_simulate_stdout_is_quiet_and_csv_has_insertion_id(tmp_path, paper_vessel):
    paper_vessel.save(tmp_path / "v.json")
    r = vascsim_run("simulate", "--vessel", str(tmp_path / "v.json"), "--profile", "strokes", "--batch", "3",
                    "--steps", "200", "--out", str(tmp_path / "f.csv"))
    assert r.returncode == 0, r.stderr
    assert r.stdout == "" and "Warp" not in r.stderr and "CUDA" not in r.stderr and "Module" not in r.stderr
    s = read_session(tmp_path / "f.csv")  # vascsim reads its own multi-insertion file
    assert len(s.insertions()) == 3 and len(s) == 600
    check_standard_csv(tmp_path / "f.csv")
    r = vascsim_run("simulate", "--vessel", str(tmp_path / "v.json"), "--trajectory", str(tmp_path / "f.csv"),
                    "--out", str(tmp_path / "g.parquet"))
    assert r.returncode == 0, r.stderr
    assert len(read_session(tmp_path / "g.parquet").insertions()) == 3
    r = vascsim_run("simulate", "--vessel", str(tmp_path / "v.json"), "--profile", "push", "--batch", "2",
                    "--steps", "50", "--out", str(tmp_path / "f.csv"))
    assert r.returncode == 2 and "--overwrite" in r.stderr
    r = vascsim_run("simulate", "--vessel", str(tmp_path / "v.json"), "--profile", "push", "--batch", "2",
                    "--steps", "50", "--out", str(tmp_path / "f.npz"))
    z = np.load(tmp_path / "f.npz")
    assert z["time_s"].shape == (2, 50) and z["time_s"][0, 1] == pytest.approx(1e-3)
    assert "flags" not in z and z["outside_route"].dtype == bool


def test_telemetry_switches_are_the_ones_installed_versions_read():
    import importlib.util

    from vascsim._env import TELEMETRY_ENV, rerun_executable

    ray_spec = importlib.util.find_spec("ray")
    if ray_spec is not None:
        src = Path(ray_spec.origin).parent / "_common" / "usage" / "usage_constants.py"
        assert 'USAGE_STATS_ENABLED_ENV_VAR = "RAY_USAGE_STATS_ENABLED"' in src.read_text()
        assert TELEMETRY_ENV["RAY_USAGE_STATS_ENABLED"] == "0"
    binary = Path(rerun_executable()).read_bytes()
    # the viewer's analytics switch is the analytics_enabled field of its analytics.json (re_analytics)
    for s in (b"analytics_enabled", b"analytics.json", b"FORCE_RERUN_ANALYTICS"):
        assert s in binary
    for s in (b"RERUN_ANALYTICS=", b"RERUN_TELEMETRY=0"):
        assert s not in binary  # the names vascsim used to set: nothing reads them
    r = subprocess.run([sys.executable, "-c", "import os, vascsim.cli; print(os.environ.get('RAY_USAGE_STATS_ENABLED'))"],
                       capture_output=True, text=True, env={k: v for k, v in os.environ.items()
                                                            if k != "RAY_USAGE_STATS_ENABLED"})
    assert r.stdout.strip() == "0"


def test_example_scripts_run(tmp_path):
    """Each example runs twice in a row into the same folder; quickstart reports progress on stderr."""
    for k in range(2):
        r = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"), str(tmp_path / "q")],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (k, r.stderr)
        assert "converged True" in r.stdout and (tmp_path / "q" / "report" / "resistance.png").exists()
        assert "Warp" not in r.stdout + r.stderr
        assert "calibrating" in r.stderr and "fit: evaluation" in r.stderr  # not silent while it fits
    for k in range(2):
        r = subprocess.run([sys.executable, str(ROOT / "examples" / "paper_experiment.py"), str(tmp_path / "p")],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (k, r.stderr)
    for f in ("resistance_per_segment.csv", "force_trace.csv"):
        check_standard_csv(tmp_path / "p" / f)
    assert read_session(tmp_path / "p" / "force_trace.csv").force_N is not None


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    block = text.split("## Command line", 1)[1].split("\n\n", 2)[1]
    cmds = []
    for line in block.splitlines():
        line = line.split("  #", 1)[0].strip()
        if line:
            cmds.append(line)
    return cmds


def test_readme_command_list_end_to_end(tmp_path):
    """Every command of the README's list, in order, with its default flags (optional parts included, except
    --view, which needs a display), in a fresh folder; then every CSV written is read by numpy, pyarrow and csv."""
    import shlex
    import socket
    import time

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the sweep's calibration: sessions of a tip clear of the wall (made once the vessel exists, below)
    (tmp_path / "clear.json").write_text('{"tip_bend_rad": 0.0, "tip_radius_m": 0.0005}')
    (tmp_path / "manifest.yaml").write_text(
        "name: readme\ncalibrations:\n  - vessel: vessel.json\n    params: clear.json\n    sessions: ['clear/*.csv']\n"
        "    settings: [{report: false}]\nsimulations:\n  - vessel: vessel.json\n    batch: 2\n    steps: 100\n")
    cmds = _readme_commands()
    assert len(cmds) >= 15
    server = None
    # top to bottom, twice in the same folder (every output is replaced on purpose, nothing fails)
    for line in cmds + cmds:
        line = line.replace("127.0.0.1:9000", f"127.0.0.1:{port}").replace("[--view]", "")
        line = line.replace("[NAME]", "").replace("[", "").replace("]", "")
        args = shlex.split(line)
        args = [str(ROOT / a) if a.startswith(("data/", "examples/")) else a for a in args]
        if args[0] == "python":
            assert Path(args[1]).exists(), line  # run by test_example_scripts_run
            continue
        assert args[0] == "vascsim"
        rest = args[1:]
        if rest[0] == "serve":
            server = subprocess.Popen([sys.executable, "-m", "vascsim", *rest], cwd=tmp_path, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
            time.sleep(2.0)
            continue
        if rest[0] == "view" and rest[1] == "out/demo/demo.rrd":
            r = vascsim_run("view", "model.json", "--save", "out/demo/demo.rrd", "--overwrite", cwd=tmp_path)
            assert r.returncode == 0, r.stderr
            if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
                continue  # would open a window
            r = vascsim_run(*rest, cwd=tmp_path)
            assert r.returncode == 2 and "--web" in r.stderr and "http://127.0.0.1:9090" in r.stderr, r.stderr
            continue
        if rest[0] == "sweep":
            r = vascsim_run("synth", "--vessel", "vessel.json", "--params", "clear.json", "--insertions", "2",
                            "--out", "clear", "--overwrite", cwd=tmp_path)
            assert r.returncode == 0, r.stderr
        r = vascsim_run(*rest, cwd=tmp_path)
        if rest[0] == "calibrate" and r.returncode == 0 and "--json" not in rest:
            assert r.stdout.splitlines()[0].split()[:2] == ["parameter", "estimate"], r.stdout  # the table
        if rest[0] == "calibrate" and ("served.csv" in rest or "session.csv" in rest):
            # the loop's own recordings of the calibrated model fit at round-off: every parameter the tip saw
            # comes back identifiable, nothing held at the prior, and the note says what such data are
            assert r.returncode == 0, (line, r.stdout, r.stderr)
            assert "HELD AT THE PRIOR" not in r.stdout and "round-off" in r.stdout + r.stderr, r.stdout
        elif rest[0] == "calibrate" and r.returncode == 3:
            # exit 3: the solver honestly did not meet its tolerance; the model is still written
            assert "did not meet its tolerance" in r.stderr and "--max-evaluations" in r.stderr, r.stderr
        else:
            assert r.returncode == 0, (line, r.stdout, r.stderr)
        assert "Warp 1." not in r.stdout and "load on device" not in r.stdout, line
        if rest[0] == "console":
            server.send_signal(signal.SIGINT)
            out, err = server.communicate(timeout=30)
            assert server.returncode in (0, 130), err
    for name in ("vessel.json", "forces.npz", "model.json", "report/report.md", "served.csv", "session.csv",
                 "model.rrd", "results/results.csv", "nominal_model.json", "forces.rrd", "session.rrd"):
        assert (tmp_path / name).exists(), name
    import json

    model = json.loads((tmp_path / "model.json").read_text())
    assert model["fit"] is not None and model.get("signature"), "the calibrated, signed model stays in place"
    assert json.loads((tmp_path / "nominal_model.json").read_text())["fit"] is None
    csvs = sorted(tmp_path.rglob("*.csv"))
    assert len(csvs) >= 13
    for p in csvs:
        check_standard_csv(p)
        if p.name not in ("results.csv", "resistance_per_segment.csv"):
            read_session(p, require_force=False)


def test_import_vascsim_stays_light_and_exports_the_api():
    code = ("import sys, vascsim; heavy = [m for m in ('warp', 'torch', 'jax', 'trimesh', 'rerun', 'matplotlib', "
            "'pyarrow', 'ray') if m in sys.modules]; print(heavy); "
            "missing = [n for n in vascsim.__all__ if not getattr(vascsim, n).__doc__ and n != '__version__']; "
            "print(missing)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    heavy, missing = r.stdout.strip().splitlines()
    assert heavy == "[]" and missing == "[]", r.stdout
    assert "Warp" not in r.stdout + r.stderr  # resolving Simulator initialised Warp quietly


# ---- issue 20: outputs, --json, progress, errors -------------------------------------------------------------
def _one_error_line(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vascsim: error:") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in r.stderr, (n, r.stderr)


def test_every_writing_command_refuses_to_replace_its_output(tmp_path, paper_vessel):
    """vessel synth/build, model build, simulate, synth and calibrate (model and report) refuse an existing
    output without --overwrite (one line, exit 2, the file untouched, before any work), and accept it with."""
    import time

    v = tmp_path / "v.json"
    paper_vessel.save(v)
    for name in ("t.stl", "t.truth.json", "built.json", "m.json", "f.npz", "model.json"):
        (tmp_path / name).write_text("precious")
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "report.md").write_text("precious")
    (tmp_path / "s").mkdir()
    write_session(tmp_path / "s" / "session_000.csv", {"time_s": np.arange(3) * 1e-3, "depth_m": np.zeros(3),
                                                       "force_N": np.zeros(3)})
    cases = [
        (["vessel", "synth", "tapered", "-o", str(tmp_path / "t.stl")], "t.stl"),
        (["vessel", "synth", "tapered", "-o", str(tmp_path / "u.stl"), "--truth", str(tmp_path / "t.truth.json")],
         "t.truth.json"),
        (["model", "build", "--vessel", str(v), "-o", str(tmp_path / "m.json")], "m.json"),
        (["simulate", "--vessel", str(v), "--profile", "push", "--batch", "1", "--steps", "10", "--out",
          str(tmp_path / "f.npz")], "f.npz"),
        (["calibrate", "--vessel", str(v), "--data", str(tmp_path / "s" / "*.csv"), "--out",
          str(tmp_path / "model.json")], "model.json"),
        (["calibrate", "--vessel", str(v), "--data", str(tmp_path / "s" / "*.csv"), "--out",
          str(tmp_path / "new_model.json"), "--report", str(tmp_path / "rep")], "rep"),
        (["synth", "--vessel", str(v), "--insertions", "1", "--out", str(tmp_path / "s")], "session_000.csv"),
    ]
    for args, name in cases:
        t0 = time.perf_counter()
        r = vascsim_run(*args)
        _one_error_line(r, "--overwrite", name)
        assert time.perf_counter() - t0 < 30
    for name in ("t.stl", "t.truth.json", "m.json", "f.npz", "model.json"):
        assert (tmp_path / name).read_text() == "precious", name
    assert (tmp_path / "rep" / "report.md").read_text() == "precious"
    assert not (tmp_path / "new_model.json").exists() and not (tmp_path / "u.stl").exists()
    r = vascsim_run("vessel", "synth", "tapered", "-o", str(tmp_path / "t.stl"))
    _one_error_line(r, "--overwrite")
    r = vascsim_run("vessel", "synth", "tapered", "-o", str(tmp_path / "t.stl"), "--overwrite")
    assert r.returncode == 0, r.stderr
    r = vascsim_run("vessel", "build", str(tmp_path / "t.stl"), "--units", "m", "--segments", "10", "-o",
                    str(tmp_path / "built.json"))
    _one_error_line(r, "--overwrite", "built.json")
    assert (tmp_path / "built.json").read_text() == "precious"
    r = vascsim_run("model", "build", "--vessel", str(v), "-o", str(tmp_path / "m.json"), "--overwrite")
    assert r.returncode == 0 and (tmp_path / "m.json").read_text() != "precious"


def test_verbose_and_quiet_anywhere_and_vessel_json(tmp_path):
    import json

    r = vascsim_run("vessel", "synth", "bifurcation", "-o", str(tmp_path / "y.stl"), "--verbose")
    assert r.returncode == 0, r.stderr
    r = vascsim_run("-q", "vessel", "build", str(tmp_path / "y.stl"), "--units", "m", "--segments", "10",
                    "-o", str(tmp_path / "v.json"), "--json")
    assert r.returncode == 0 and r.stderr == "", r.stderr  # --quiet before the verb: no notes, no progress
    doc = json.loads(r.stdout)
    assert doc["segment_count"] == 10 and len(doc["segments"]) == 10 and doc["output"].endswith("v.json")
    for args in (["vessel", "info", str(tmp_path / "v.json"), "--json", "--quiet"],
                 ["--verbose", "vessel", "info", str(tmp_path / "v.json"), "--json"],
                 ["vessel", "info", "--verbose", str(tmp_path / "v.json"), "--json"]):
        r = vascsim_run(*args)
        assert r.returncode == 0, (args, r.stderr)
        info = json.loads(r.stdout)  # exactly one JSON document on stdout
        assert [s["radius_m"] for s in info["segments"]] == [s["radius_m"] for s in doc["segments"]]
        assert info["total_resistance_Pa_s_m3"] == pytest.approx(sum(s["resistance_Pa_s_m3"] for s in info["segments"]))
    r = vascsim_run("vessel", "openings", str(tmp_path / "y.stl"), "--units", "m", "--json")
    ops = json.loads(r.stdout)["openings"]
    assert len(ops) == 3 and sum(o["inlet"] for o in ops) == 1 and all(o["radius_m"] > 0 for o in ops)
    r = vascsim_run("vessel", "tree", str(tmp_path / "y.stl"), "--units", "m", "--json", "-q")
    assert r.returncode == 0, r.stderr
    tree = json.loads(r.stdout)
    assert tree["inlet"] in [o["index"] for o in ops] and len(tree["junctions"]) == 1 and len(tree["branches"]) == 3
    r = vascsim_run("vessel", "info", str(tmp_path / "v.json"))
    assert r.returncode == 0 and "total resistance" in r.stdout  # the table without --json


@pytest.fixture(scope="module")
def small_sessions(tmp_path_factory):
    """A 5-segment tube and two short contact-free sessions (a fit of a few seconds)."""
    from vascsim.calib.synth import synth_sessions
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel

    d = tmp_path_factory.mktemp("small")
    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    v.save(d / "v.json")
    clear = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    clear.save(d / "clear.json")
    synth_sessions(v, clear, d / "s", insertions=2, sample_rate_hz=60.0, seed=2)
    return d


def test_calibrate_table_json_and_exit_codes(small_sessions, tmp_path):
    import json

    d = small_sessions
    base = ["calibrate", "--vessel", str(d / "v.json"), "--params", str(d / "clear.json"), "--data",
            str(d / "s" / "session_*.csv")]
    r = vascsim_run(*base, "--out", str(tmp_path / "m.json"), "--report", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split()[:3] == ["parameter", "estimate", "std_error"]
    assert any(ln.startswith("viscosity_Pa_s") for ln in lines) and any(ln.startswith("radius_mm[") for ln in lines)
    assert "fitting" in r.stderr or "calibrating" in r.stderr  # progress on stderr
    assert (tmp_path / "rep" / "report.md").exists()
    r = vascsim_run(*base, "--out", str(tmp_path / "m.json"), "--json", "--overwrite", "--quiet")
    assert r.returncode == 0 and r.stderr == "", r.stderr
    doc = json.loads(r.stdout)
    vis = doc["parameters"]["viscosity_Pa_s"]
    assert doc["converged"] is True and doc["model"].endswith("m.json") and len(doc["radii"]) == 5
    assert vis["identifiable"] and vis["ci95"][0] < vis["estimate"] < vis["ci95"][1]
    model = json.loads((tmp_path / "m.json").read_text())
    assert model["fit"] is not None
    # a polish cut at 2 residual evaluations does not meet its tolerance: exit 3, the hint names the flag
    r = vascsim_run(*base, "--out", str(tmp_path / "m3.json"), "--max-evaluations", "2", "--starts", "1",
                    "--robust", "off")
    assert r.returncode == 3, r.stderr
    assert "--max-evaluations" in r.stderr and "max_iterations" not in r.stderr
    assert (tmp_path / "m3.json").exists()


def test_short_session_is_a_one_line_error_before_fitting(small_sessions, tmp_path):
    import time

    d = small_sessions
    src = sorted((d / "s").glob("session_*.csv"))[0]
    (tmp_path / "short.csv").write_bytes(src.read_bytes()[:3000])
    side = Path(str(src) + ".json")
    if side.exists():   # beside its finalised sidecar a cut file is refused as cut (one line, exit 2)
        (tmp_path / "short.csv.json").write_bytes(side.read_bytes())
        r = vascsim_run("calibrate", "--vessel", str(d / "v.json"), "--data", str(tmp_path / "short.csv"),
                        "--out", str(tmp_path / "m.json"))
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("vascsim: error: ") and "short.csv" in last and "cut" in last, r.stderr
        (tmp_path / "short.csv.json").unlink()
    t0 = time.perf_counter()
    r = vascsim_run("calibrate", "--vessel", str(d / "v.json"), "--data", str(tmp_path / "short.csv"),
                    "--out", str(tmp_path / "m.json"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and errors[0] == r.stderr.strip().splitlines()[-1], r.stderr  # notes, then one error
    assert errors[0].startswith("vascsim: error: ") and "short.csv" in errors[0] and "too few" in errors[0]
    assert "fitting" not in r.stderr and "internal error" not in r.stderr  # refused before any fit
    assert time.perf_counter() - t0 < 30 and not (tmp_path / "m.json").exists()


def test_api_errors_name_api_arguments_and_with_radii_checks(small_sessions, paper_vessel):
    import vascsim
    from vascsim.core.errors import InputError

    d = small_sessions
    data = str(d / "s" / "session_*.csv")
    for kw, name in (({"starts": 0}, "starts"), ({"max_evaluations": -1}, "max_evaluations"),
                     ({"robust": "maybe"}, "robust"), ({"radius_accuracy": 2.0}, "radius_accuracy"),
                     ({"fit": "banana"}, "fit")):
        with pytest.raises(InputError) as e:
            vascsim.calibrate(str(d / "v.json"), data, **kw, progress=False)
        assert e.value.field == name and "--" not in str(e.value), (kw, str(e.value))
    with pytest.raises(InputError) as e:
        vascsim.simulate(paper_vessel, batch=0, progress=False)
    assert e.value.field == "batch"
    with pytest.raises(InputError, match="30 radii"):
        paper_vessel.with_radii(np.ones(29) * 1e-3)
    with pytest.raises(InputError):
        paper_vessel.with_radii(np.full(30, np.nan))
    assert paper_vessel.with_radii(paper_vessel.segment_radius_m * 1.1).segment_radius_m[0] == pytest.approx(
        paper_vessel.segment_radius_m[0] * 1.1)


def test_api_progress_default_on_off_and_callback(small_sessions, capsys):
    import vascsim
    from vascsim.api import Progress

    d = small_sessions
    lines = []
    cal = vascsim.calibrate(str(d / "v.json"), str(d / "s" / "session_*.csv"), str(d / "clear.json"),
                            progress=lines.append)
    assert cal.converged and any(ln.startswith("calibrating") for ln in lines)
    assert capsys.readouterr().err == ""  # a callback: nothing on stderr
    cal = vascsim.calibrate(str(d / "v.json"), str(d / "s" / "session_*.csv"), str(d / "clear.json"),
                            progress=False)
    assert capsys.readouterr().err == ""
    import time

    p = Progress(lines.append, after_s=0.3, every_s=0.5)
    lines.clear()
    with p.phase("waiting"):
        time.sleep(1.3)
    assert lines[0] == "waiting ..." and any("still running" in x for x in lines) and lines[-1].startswith("waiting: done")
    lines.clear()
    with p.phase("quick"):
        pass
    assert lines == []  # a phase shorter than a second says nothing
    vascsim.calibrate(str(d / "v.json"), str(d / "s" / "session_*.csv"), str(d / "clear.json"))
    assert "calibrating" in capsys.readouterr().err  # the default: progress on stderr
    summary = cal.summary()
    import json

    json.dumps(summary, allow_nan=False)
    from vascsim.core.errors import InputError

    with pytest.raises(InputError, match="overwrite"):
        cal.save(d / "v.json")  # refuses to replace a file


def test_finite_json_never_writes_nan():
    import json

    from vascsim.api import finite_json

    doc = finite_json({"a": float("nan"), "b": [1.0, float("inf"), np.float64(2.0)], "c": {"d": np.nan}})
    assert doc == {"a": None, "b": [1.0, None, 2.0], "c": {"d": None}}
    json.dumps(doc, allow_nan=False)


def test_console_recording_of_a_served_nominal_tube_calibrates(tmp_path):
    """serve a nominal 30-segment tube, record it with the console, calibrate the recording: a fit (no
    ZeroDivisionError), the model written."""
    import socket
    import time

    for args in (["vessel", "synth", "straight", "-o", "tube.stl"],
                 ["vessel", "build", "tube.stl", "--units", "m", "-o", "tube.json", "-q"],
                 ["model", "build", "--vessel", "tube.json", "-o", "nominal.json"]):
        r = vascsim_run(*args, cwd=tmp_path)
        assert r.returncode == 0, (args, r.stderr)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", "nominal.json", "--udp",
                               f"127.0.0.1:{port}", "--status-interval-s", "0"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2.0)
        r = vascsim_run("console", "--udp", f"127.0.0.1:{port}", "--motion", "strokes", "--duration-s", "3",
                        "--record", "console.csv", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    finally:
        server.send_signal(signal.SIGINT)
        server.communicate(timeout=30)
    r = vascsim_run("calibrate", "--vessel", "tube.json", "--data", "console.csv", "--out", "m.json", cwd=tmp_path)
    assert "ZeroDivisionError" not in r.stderr and "internal error" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "m.json").exists() and r.stdout.startswith("parameter")


def test_cli_and_api_calibrate_share_their_defaults():
    """`vascsim calibrate` and vascsim.calibrate: the same defaults (the CLI calls the API's pipeline)."""
    import inspect

    import vascsim.api as api
    from vascsim.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction").choices["calibrate"]
    cli = {a.dest: a.default for a in sub._actions}
    sig = inspect.signature(api.calibrate).parameters
    names = {"fit": "fit", "fix": "fix", "mode": "mode", "backend": "backend", "method": "method", "starts": "starts",
             "smoothness": "smoothness", "robust": "robust", "radius_accuracy": "radius_accuracy",
             "shear_uncertainty": "shear_uncertainty", "max_evaluations": "max_evaluations", "device": "device"}
    for cli_name, api_name in names.items():
        d_api = sig[api_name].default
        d_cli = cli[cli_name]
        assert (tuple(d_api) if isinstance(d_api, tuple) else d_api) == (() if d_cli == "" else d_cli), cli_name
    assert inspect.signature(api.run_calibration).parameters.keys() == sig.keys()
    assert all(inspect.signature(api.run_calibration).parameters[k].default == v.default for k, v in sig.items())


def test_exit_3_only_when_the_final_polish_missed_its_tolerance(small_sessions):
    """converged: the solver's final verdict (a tolerance met); the API's hint names API arguments."""
    from types import SimpleNamespace

    import vascsim
    from vascsim.api import _met_tolerance

    assert _met_tolerance(SimpleNamespace(converged=False, message="`ftol` termination condition is satisfied."))
    assert not _met_tolerance(SimpleNamespace(converged=False,
                                              message="The maximum number of function evaluations is exceeded."))
    d = small_sessions
    cal = vascsim.calibrate(str(d / "v.json"), str(d / "s" / "session_*.csv"), str(d / "clear.json"),
                            max_evaluations=2, starts=1, robust="off", progress=False)
    assert not cal.converged and "max_evaluations" in cal.hint and "--" not in cal.hint, cal.hint
