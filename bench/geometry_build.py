"""Mesh -> 30-segment vessel: median wall time of 5 builds (the 17,593-face CathSim aortic arch when
../shared is present, and the bundled meshes: default routes and the issue-15 routes carotid 0 -> 2, phantom
3 -> 7), with each route's lumen check (closest approach of the centreline to the wall)."""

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
    car, ph = MESH_DIR / "carotids_beamadapter.stl", MESH_DIR / "vascular_phantom_beamadapter.obj"
    cases = [("carotids_beamadapter.stl", car, "mm", None, None),
             ("carotids_beamadapter.stl 0->2", car, "mm", 0, 2),
             ("vascular_phantom_beamadapter.obj", ph, "mm", None, None),
             ("vascular_phantom_beamadapter.obj 3->7", ph, "mm", 3, 7)]
    if SHARED.exists():
        cases.insert(0, ("aortic_arch_lowtort_cathsim.stl", SHARED, "m", None, None))
    res = {}
    for name, path, units, i, j in cases:
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            m = build_vessel(path, units=units, segment_count=30, start=i, end=j)
            times.append(time.perf_counter() - t0)
        chk = m.build.get("lumen_check", {})
        res[name] = {"median_s": statistics.median(times), "times_s": times, "route_length_m": m.route_length_m,
                     "route": [m.build["from_opening"], m.build["to_opening"]],
                     "radius_min_m": float(m.segment_radius_m.min()), "radius_max_m": float(m.segment_radius_m.max()),
                     "min_wall_distance_m": chk.get("min_wall_distance_m"),
                     "min_curvature_radius_over_lumen_radius": chk.get("min_curvature_radius_over_lumen_radius"),
                     "unclosed_sections": m.build["unclosed_sections"]["count"],
                     "branch_cut_sections": m.build["branch_cut_sections"]["count"]}
        wall = chk.get("min_wall_distance_m")
        print(f"{name:40s} median {statistics.median(times):6.2f} s   route {m.route_length_m * 1e3:6.1f} mm"
              + (f"   centreline >= {wall * 1e3:.2f} mm inside" if wall is not None else ""))
    write("geometry_build", {"segments": 30, "repeats": a.repeats, "cases": res}, a.out)


if __name__ == "__main__":
    main()
