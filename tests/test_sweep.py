import glob
import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("ray")
pa = pytest.importorskip("pyarrow.parquet")

from vascsim.calib.synth import synth_sessions  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.sweep.runner import run_sweep  # noqa: E402

CLEAR = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    v.save(d / "v.json")
    CLEAR.save(d / "params.json")
    for k in range(2):
        synth_sessions(v, CLEAR, d / f"p{k}", insertions=2, sample_rate_hz=60.0, noise_fraction=0.02, seed=k)
    (d / "manifest.json").write_text(json.dumps({
        "name": "tiny", "retries": 1,
        "calibrations": [{"vessel": "v.json", "params": "params.json",
                          "sessions": ["p0/session_*.csv", "p1/session_*.csv", "missing/*.csv"],
                          "settings": [{"backend": "torch", "report": False}]}],
        "simulations": [{"vessel": "v.json", "grid": {"viscosity_Pa_s": [3e-3, 4e-3]}, "profiles": ["push"],
                         "batch": 2, "steps": 50}],
    }))
    return d


def test_sweep_records_failures_and_resumes(manifest, tmp_path):
    out = tmp_path / "results"
    rows = run_sweep(manifest / "manifest.json", out, num_cpus=2, max_jobs=2, progress=False)  # interrupted
    assert len(rows) == 2
    rows = run_sweep(manifest / "manifest.json", out, num_cpus=2, progress=False)              # resumed
    assert len(rows) == 5
    table = pa.read_table(out / "results.parquet").to_pylist()
    status = {r["job_id"]: r for r in table}
    failed = [r for r in table if r["status"] != "ok"]
    assert len(failed) == 1 and "not found" in failed[0]["error"] and failed[0]["attempts"] == 2
    ok_cal = [r for r in table if r["kind"] == "calibration" and r["status"] == "ok"]
    assert len(ok_cal) == 2 and all(abs(r["viscosity_Pa_s"] / 3.5e-3 - 1) < 0.1 for r in ok_cal)
    assert all((out / "jobs" / r["job_id"] / "model.json").exists() for r in ok_cal)
    assert (out / "results.csv").stat().st_size > 0
    # a third run has nothing left but the failed job
    rows = run_sweep(manifest / "manifest.json", out, num_cpus=2, progress=False)
    assert sum(r["status"] == "ok" for r in rows) == 4 and len(status) == 5


def test_jobs_are_keyed_by_input_content(manifest, tmp_path):
    import shutil

    from vascsim.sweep.manifest import load_manifest

    d = tmp_path / "m"
    shutil.copytree(manifest, d)
    _, jobs = load_manifest(d / "manifest.json")
    before = {j.job_id for j in jobs}
    f = sorted((d / "p0").glob("session_*.csv"))[0]
    f.write_text(f.read_text().replace("0.0,", "0.0,", 1) + "")  # same bytes: same jobs
    assert {j.job_id for j in load_manifest(d / "manifest.json")[1]} == before
    text = f.read_text().splitlines(keepends=True)
    f.write_text("".join(text[:-1]))  # one row fewer: the jobs reading it are new jobs
    after = {j.job_id for j in load_manifest(d / "manifest.json")[1]}
    assert len(before - after) == 1 and len(after - before) == 1


def test_a_fit_that_did_not_converge_is_reported_and_fails_the_sweep(manifest, tmp_path, monkeypatch):
    import argparse

    import vascsim.calib.fit as fit
    from vascsim.sweep import runner
    from vascsim.sweep.jobs import run_job
    from vascsim.sweep.manifest import load_manifest

    real = fit.calibrate

    def stalled(*a, **k):
        res = real(*a, **k)
        res.converged, res.message = False, "iteration limit"
        return res

    monkeypatch.setattr(fit, "calibrate", stalled)
    job = [j for j in load_manifest(manifest / "manifest.json")[1] if j.kind == "calibration"][0]
    row = run_job(job.kind, {**job.spec, "settings": {"report": False}}, str(tmp_path / "job"))
    assert row["status"] == "not_converged" and "iteration limit" in row["error"]
    monkeypatch.setattr(runner, "run_sweep", lambda *a, **k: [row, {"status": "ok"}])
    rc = runner.sweep_main(argparse.Namespace(manifest=str(manifest / "manifest.json"), out=str(tmp_path / "o"),
                                              address=None, num_cpus=1))
    assert rc == 4


def test_results_csv_is_plain_and_in_natural_order(tmp_path):
    from vascsim.tests.test_core import check_standard_csv
    from vascsim.sweep.runner import write_table

    rows = [{"job_id": "a", "kind": "calibration", "status": "failed", "error": 'ValueError: x, "y"\nz',
             "spec": {"a": 1, "b": [1, 2]}, "estimates": {f"radius_m[{i}]": {"estimate": i * 1e-3, "std_error": 1e-5}
                                                           for i in range(12)}}]
    write_table(rows, tmp_path)
    header = check_standard_csv(tmp_path / "results.csv")
    r = [h for h in header if h.startswith("radius_m[") and not h.endswith("error")]
    assert r == [f"radius_m[{i}]" for i in range(12)]
    assert header[:3] == ["job_id", "kind", "status"]
