"""Mesh -> 30-segment vessel: median wall time of 5 builds (the 17,593-face CathSim aortic arch when
../shared is present, and the bundled meshes)."""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.data import MESH_DIR  # noqa: E402
from vascsim.geometry.build import build_vessel  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "vessels" / "aortic_arch_lowtort_cathsim.stl"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out")
    a = ap.parse_args()
    cases = [("carotids_beamadapter.stl", MESH_DIR / "carotids_beamadapter.stl", "mm"),
             ("vascular_phantom_beamadapter.obj", MESH_DIR / "vascular_phantom_beamadapter.obj", "mm")]
    if SHARED.exists():
        cases.insert(0, ("aortic_arch_lowtort_cathsim.stl", SHARED, "m"))
    res = {}
    for name, path, units in cases:
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            m = build_vessel(path, units=units, segment_count=30)
            times.append(time.perf_counter() - t0)
        res[name] = {"median_s": statistics.median(times), "times_s": times, "route_length_m": m.route_length_m,
                     "radius_min_m": float(m.segment_radius_m.min()), "radius_max_m": float(m.segment_radius_m.max())}
        print(f"{name:36s} median {statistics.median(times):6.2f} s   route {m.route_length_m * 1e3:6.1f} mm")
    write("geometry_build", {"segments": 30, "repeats": a.repeats, "cases": res}, a.out)


if __name__ == "__main__":
    main()
