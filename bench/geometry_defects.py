"""Broken copies of the bundled carotid (and a synthetic tube) through `vessel build` (issue 22): holes of 2, 4
and 8 mm punched in the wall (faces within that radius of a wall point beside the middle of a segment
removed), the mesh in cm, 0.3 mm Gaussian vertex noise over several seeds; the CathSim arch's flagged
segments when ../shared is present. Per case: repaired or refused (and the message), openings, inlet, route,
route length and radii against the clean build, worst inside and outside the branch zone."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.core.errors import InputError  # noqa: E402
from vascsim.data import MESH_DIR  # noqa: E402
from vascsim.geometry.build import build_vessel  # noqa: E402
from vascsim.geometry.synth import punch_hole, synth_vessel, vertex_noise, wall_point  # noqa: E402

ARCH = next((p / "aortic_arch_lowtort_cathsim.stl" for p in (Path(__file__).resolve().parents[2] / "shared" / "data"
                                                              / "vessels", Path("/work/shared/data/vessels"))
             if (p / "aortic_arch_lowtort_cathsim.stl").exists()), Path("absent"))


def _zone(model):
    """Segments overlapping each junction on the route to two junction radii past it."""
    a, b = model.segment_start_m, model.segment_start_m + model.segment_length_m
    z = np.zeros(model.segment_count, dtype=bool)
    for j in (model.route or {}).get("junctions", []):
        z |= (b > j["depth_m"]) & (a < j["depth_m"] + 2 * j["radius_m"])
    return z




def _case(path, units, base, segments=30):
    import trimesh  # noqa: F401

    try:
        m = build_vessel(path, units=units, segment_count=segments)
    except InputError as e:
        return {"outcome": "refused", "message": str(e).split(": ", 1)[-1]}
    dr = m.segment_radius_m / base.segment_radius_m - 1
    z = _zone(base)
    r = m.route or {}
    return {"outcome": "repaired" if m.build.get("wall_holes") else "built",
            "wall_holes": m.build.get("wall_holes", []),
            "route": [r.get("from_opening"), r.get("to_opening")], "inlet": r.get("inlet_opening"),
            "opening_count": r.get("opening_count"),
            "same_route": [r.get("from_opening"), r.get("to_opening"), r.get("inlet_opening"), r.get("opening_count")]
            == [base.route["from_opening"], base.route["to_opening"], base.route["inlet_opening"],
                base.route["opening_count"]] if base.route else None,
            "route_length_rel_diff": float(m.route_length_m / base.route_length_m - 1),
            "max_abs_radius_rel_diff_outside_zone": float(np.abs(dr[~z]).max()),
            "max_abs_radius_rel_diff_in_zone": float(np.abs(dr[z]).max()) if z.any() else None,
            "radius_rel_diff": dr.tolist()}


def main():
    import trimesh

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--out")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="vascsim_defects_"))
    res = {"holes": {}, "noise": {}, "units": {}}
    car = trimesh.load(MESH_DIR / "carotids_beamadapter.stl", process=False)
    car.merge_vertices()
    v0, f0 = np.asarray(car.vertices) * 1e-3, np.asarray(car.faces)
    base = build_vessel(MESH_DIR / "carotids_beamadapter.stl", units="mm")
    res["carotid_zone_segments"] = np.flatnonzero(_zone(base)).tolist()
    for seg in (6, 21):
        w = wall_point(base, seg, v0)
        for rad in (2, 4, 8):
            v, f = punch_hole(v0, f0, w, rad * 1e-3)
            p = tmp / f"carotid_hole_{seg}_{rad}.stl"
            trimesh.Trimesh(v * 1e3, f, process=False).export(p)
            res["holes"][f"carotid segment {seg}, {rad} mm"] = {"wall_point_m": w.tolist(), **_case(p, "mm", base)}
    sv = synth_vessel("straight", ring_vertices=32)
    tp = tmp / "tube.stl"
    sv.trimesh().export(tp)
    tbase = build_vessel(tp, units="m", segment_count=10)
    w = sv.vertices_m.reshape(len(sv.ring_s_m), -1, 3)[len(sv.ring_s_m) // 2, 3]
    for rad in (2, 4, 8):
        v, f = punch_hole(sv.vertices_m, sv.faces, w, rad * 1e-3)
        p = tmp / f"tube_hole_{rad}.stl"
        trimesh.Trimesh(v, f, process=False).export(p)
        res["holes"][f"straight 3 mm tube, {rad} mm"] = _case(p, "m", tbase, segments=10)
    p = tmp / "carotid_cm.stl"
    trimesh.Trimesh(v0 * 1e2, f0, process=False).export(p)
    for units in ("mm", None, "cm"):
        res["units"][f"carotid in cm, --units {units}"] = _case(p, units, base)
    zmax, omax = [], []
    for seed in range(a.seeds):
        v, f = vertex_noise(v0, f0, 0.3e-3, seed=100 + seed)
        p = tmp / f"carotid_noise_{seed}.stl"
        trimesh.Trimesh(v * 1e3, f, process=False).export(p)
        c = _case(p, "mm", base)
        res["noise"][f"seed {100 + seed}"] = c
        if c["outcome"] != "refused":
            zmax.append(c["max_abs_radius_rel_diff_in_zone"])
            omax.append(c["max_abs_radius_rel_diff_outside_zone"])
    refused = [k for k, c in res["noise"].items() if c["outcome"] == "refused"]
    res["noise_summary"] = {"vertex_noise_sd_m": 0.3e-3, "seeds": a.seeds, "built": len(zmax), "refused": refused,
                            "max_abs_in_zone": max(zmax), "max_abs_outside_zone": max(omax),
                            "in_zone_per_seed": zmax, "target_in_zone": 0.05}
    if ARCH.exists():
        m = build_vessel(ARCH, units="m")
        res["cathsim_arch"] = {"route_length_m": m.route_length_m, "method": m.build["method"],
                               "widenings": m.build["widenings"], "segment_radius_m": m.segment_radius_m.tolist()}
    for k, v in res["holes"].items():
        zin = v.get("max_abs_radius_rel_diff_in_zone")
        print(f"{k:32s} {v['outcome']:9s} " + (f"L {v['route_length_rel_diff']:+.3%}  radii outside zone "
              f"{v['max_abs_radius_rel_diff_outside_zone']:.2%}" + ("" if zin is None else f", in zone {zin:.2%}")
              if v["outcome"] != "refused" else v["message"][:110]))
    s = res["noise_summary"]
    print(f"noise 0.3 mm, {s['built']} of {a.seeds} seeds built: branch zone max {s['max_abs_in_zone']:.1%} ("
          + ", ".join(f"{x:.1%}" for x in s["in_zone_per_seed"]) + f"), outside {s['max_abs_outside_zone']:.1%}"
          + (f"; refused: {', '.join(s['refused'])}" if s["refused"] else ""))
    write("geometry_defects", res, a.out)


if __name__ == "__main__":
    main()
