import subprocess
import sys

import numpy as np
import pytest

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
