"""Sweep throughput on a local Ray instance with 1 and 2 workers: 8 small calibrations each."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.calib.synth import synth_sessions  # noqa: E402
from vascsim.core.params import Params  # noqa: E402
from vascsim.core.vessel import VesselModel  # noqa: E402
from vascsim.sweep.runner import run_sweep  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=8)
    ap.add_argument("--out")
    a = ap.parse_args()
    p = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    res = {"jobs": a.jobs, "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 30), 45e-3)
        v.save(d / "v.json")
        p.save(d / "params.json")
        for k in range(a.jobs):
            synth_sessions(v, p, d / f"p{k}", insertions=6, sample_rate_hz=200.0, seed=k)
        (d / "m.json").write_text(json.dumps({"calibrations": [{"vessel": "v.json", "params": "params.json",
                                                                 "sessions": [f"p{k}/session_*.csv" for k in range(a.jobs)],
                                                                 "settings": [{"report": False}]}]}))
        for workers in (1, 2):
            t0 = time.perf_counter()
            rows = run_sweep(d / "m.json", d / f"out{workers}", num_cpus=workers, progress=False)
            wall = time.perf_counter() - t0
            job_s = sum(r["seconds"] for r in rows)
            res["runs"].append({"workers": workers, "wall_s": wall, "sum_job_s": job_s, "jobs_per_s": len(rows) / wall,
                                "ok": sum(r["status"] == "ok" for r in rows)})
            print(f"{workers} worker(s): {len(rows)} jobs in {wall:.1f} s ({len(rows) / wall:.2f} jobs/s; "
                  f"job time {job_s:.1f} s)")
    r1, r2 = res["runs"]
    res["speedup_2_over_1"] = r1["wall_s"] / r2["wall_s"]
    print(f"speed-up with 2 workers: {res['speedup_2_over_1']:.2f}x")
    write("sweep_scaling", res, a.out)


if __name__ == "__main__":
    main()
