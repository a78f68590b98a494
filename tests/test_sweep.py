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
