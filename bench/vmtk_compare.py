"""vascsim's centrelines and section radii against VMTK 1.5.2 on the bundled meshes (issue 15 acceptance).

VMTK installs from PyPI only on Python 3.12, so it runs in a side environment (not a vascsim dependency):
    PYENV_VERSION=3.12.1 python3.12 -m venv /tmp/vmtkenv && /tmp/vmtkenv/bin/pip install vmtk
    python bench/vmtk_compare.py [--vmtk-python /tmp/vmtkenv/bin/python]
The side script bench/_vmtk_side.py computes, on the same repaired surface (mm, outward normals): VMTK
centrelines between the capped openings (vmtkcenterlines, profile id seeds), their sections
(vmtkcenterlinesections: CenterlineSectionArea, closed flags) on the whole surface and on the surface
clipped to the route's branch groups (vmtkbranchextractor + vmtkbranchclipper on the tree of centrelines
from the route's start to every other opening; a clipped section is taken no wider than the whole one). Both routes are cut into the same 30 equal fractions of their
own length; a segment's radius is sqrt(mean closed section area / pi) (equal volume). A segment is in a
bifurcation zone when it overlaps the stretch of the route within 1 mm of a VMTK bifurcation group (blanked).
Beside both tools' radii each segment gets the median wall distance seen from vascsim's route in the section
plane (WALL_SAMPLES sections x WALL_DIRECTIONS rays: the first wall crossing in each direction, the wall a tip
there would meet), and both radii are judged against it (``wall_judgement``: largest differences in and outside
the zones, which tool is nearer in each zone segment, the segments more than WALL_JUDGE off the wall).
Route lengths are compared with VMTK's raw centreline, with it after vmtkcenterlinesmoothing at its defaults,
and with both centrelines after the same Gaussian low-pass (ends fixed) at 0.5-3 mm; the difference is traced
along the route (``length_along_route``). Which tool's length is right is checked on synthetic meshes of exact
centreline length through the same path (``synthetic_exact_length``: faceted, rough and tightly bent tubes, Y
bifurcations) and on the bundled meshes after a Taubin smoothing of the surface with the openings fixed
(``smoothed_surface``: how much of each length is facet-scale roughness). Writes
bench/results/vmtk_compare.json (about 4 minutes on 2 cores; ``--quick``: the bundled meshes only, to
bench/results/vmtk_compare_quick.json). VMTK's Delaunay step stalls on tubes with many
co-circular vertices per ring (64), so the synthetic tubes have 10 (as coarse as the carotid's facets).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.core.frames import arc_length  # noqa: E402
from vascsim.data import MESH_DIR  # noqa: E402
from vascsim.geometry.build import build_vessel, load_mesh, pick_inlet  # noqa: E402
from vascsim.geometry.lumen import Lumen  # noqa: E402

CASES = [("carotids_beamadapter.stl", 0, 2), ("vascular_phantom_beamadapter.obj", 3, 7)]
if __import__("os").environ.get("VMTK_CASE"):
    CASES = [CASES[int(__import__("os").environ["VMTK_CASE"])]]
SEGMENTS = 30
VMTK_TIMEOUT_S = 300
SIDE = Path(__file__).resolve().parent / "_vmtk_side.py"


def _segment_radius(s, area, n):
    """Equal-volume radius of n equal fractions of [0, s[-1]] from sampled areas (NaN: excluded)."""
    edges = np.linspace(0, s[-1], n + 1)
    out = np.full(n, np.nan)
    for i in range(n):
        m = (s >= edges[i]) & (s <= edges[i + 1]) & np.isfinite(area)
        if m.any():
            out[i] = math.sqrt(float(np.mean(area[m])) / math.pi)
    return out


def _polyline_distance(p, line):
    """Distance from each point of p to the polyline (segments)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", p[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-30), 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - q, axis=2).min(axis=1)


SCALES_M = (0.5e-3, 1.0e-3, 2.0e-3, 3.0e-3)   # widths of the common low-pass for the route-length check


def _resample(p, h):
    """The polyline p resampled every h (m) of arc length (the ends kept)."""
    s = arc_length(p)
    keep = np.concatenate([[True], np.diff(s) > 1e-12])
    p, s = p[keep], s[keep]
    q = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / h)) + 1))
    return np.stack([np.interp(q, s, p[:, j]) for j in range(3)], 1)


def low_pass(p, sigma_m, h=0.05e-3):
    """p after a Gaussian filter of width sigma_m in arc length (resampled every h); the ends stay fixed (odd
    reflection about them), so a straight line keeps its length and only wiggles shorter than ~sigma go."""
    from scipy.ndimage import gaussian_filter1d

    q = _resample(p, h)
    k = sigma_m / h
    pad = min(int(4 * k) + 1, len(q) - 1)
    x = np.concatenate([2 * q[0] - q[1:pad + 1][::-1], q, 2 * q[-1] - q[-pad - 1:-1][::-1]])
    return gaussian_filter1d(x, k, axis=0, mode="nearest")[pad:-pad]


def lengths(vsim, vmtk, vmtk_smoothed, exact_m=None) -> dict:
    """Route lengths (m) of both tools' centrelines: as built, and after the same low-pass at each of SCALES_M
    (a length definition both share: wiggles shorter than the scale do not count); against the exact length
    when there is one. ``zigzag_rms_m``: RMS distance of VMTK's raw points from its own 1 mm low-pass."""
    ln = lambda p: float(arc_length(p)[-1])  # noqa: E731
    out = {"vascsim": ln(vsim), "vmtk": ln(vmtk), "vmtk_smoothed": ln(vmtk_smoothed)}
    out["rel_diff"] = out["vascsim"] / out["vmtk"] - 1.0
    out["rel_diff_smoothed"] = out["vascsim"] / out["vmtk_smoothed"] - 1.0
    out["by_scale"] = []
    for sg in SCALES_M:
        a, b = ln(low_pass(vsim, sg)), ln(low_pass(vmtk, sg))
        row = {"sigma_m": sg, "vascsim": a, "vmtk": b, "rel_diff": a / b - 1.0}
        if exact_m is not None:
            row["vascsim_vs_exact"], row["vmtk_vs_exact"] = a / exact_m - 1.0, b / exact_m - 1.0
        out["by_scale"].append(row)
    fine = _resample(vmtk, 0.05e-3)
    out["vmtk_zigzag_rms_m"] = float(np.sqrt(np.mean(np.sum((fine - low_pass(vmtk, 1e-3)) ** 2, axis=1))))
    if exact_m is not None:
        out["exact"] = exact_m
        for k in ("vascsim", "vmtk", "vmtk_smoothed"):
            out[f"{k}_vs_exact"] = out[k] / exact_m - 1.0
    return out


WALL_DIRECTIONS = 72        # rays per section for the median wall distance
WALL_SAMPLES = 8            # sections per segment
WALL_JUDGE = 0.10           # a segment radius more than this far from the median wall distance is flagged


def wall_distances_in_plane(mesh, origin, normal, directions: int = WALL_DIRECTIONS, reach=None) -> np.ndarray:
    """Distance (m) from ``origin`` to the first wall crossing along each of ``directions`` rays in the plane
    through it perpendicular to ``normal`` (inf where a ray meets no wall within ``reach``): the wall a tip at
    that point of the route would meet, direction by direction."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    nrm = normal / np.linalg.norm(normal)
    tri = v[f]
    if reach is not None:
        near = np.linalg.norm(tri.mean(axis=1) - origin, axis=1) < reach
        tri = tri[near]
    h = (tri - origin) @ nrm                               # (F, 3) signed heights
    if np.any(np.abs(h) < 1e-12):                          # a vertex on the plane: move the plane a hair
        h = h - 1e-9
    cross = (h.min(axis=1) < 0) & (h.max(axis=1) > 0)
    tri, h = tri[cross], h[cross]
    pts = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        hi, hj = h[:, i], h[:, j]
        ok = (hi < 0) != (hj < 0)
        t = np.where(ok, hi / np.where(ok, hi - hj, 1.0), np.nan)
        pts.append(tri[:, i] + t[:, None] * (tri[:, j] - tri[:, i]))
    pts = np.stack(pts, 1)                                   # (k, 3 edges, 3): two finite per triangle
    good = np.isfinite(pts[..., 0])
    seg = np.stack([p[g][:2] for p, g in zip(pts, good) if g.sum() >= 2]) if len(pts) else np.zeros((0, 2, 3))
    u = np.cross(nrm, [1.0, 0.0, 0.0] if abs(nrm[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(nrm, u)
    th = np.linspace(0, 2 * math.pi, directions, endpoint=False)
    out = np.full(directions, np.inf)
    if len(seg) == 0:
        return out
    a = np.stack([(seg[:, 0] - origin) @ u, (seg[:, 0] - origin) @ w], 1)
    b = np.stack([(seg[:, 1] - origin) @ u, (seg[:, 1] - origin) @ w], 1)
    e = np.stack([np.cos(th), np.sin(th)], 1)                # (D, 2)
    ab = b - a
    # a + t ab = lam e  ->  solve per (direction, segment)
    den = ab[None, :, 0] * e[:, None, 1] - ab[None, :, 1] * e[:, None, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 1] * e[:, None, 0] - a[None, :, 0] * e[:, None, 1]) / den
        lam = (a[None, :, 1] * ab[None, :, 0] - a[None, :, 0] * ab[None, :, 1]) / den
    hit = (t >= 0) & (t <= 1) & (lam > 0) & np.isfinite(lam)
    return np.where(hit, lam, np.inf).min(axis=1)


def median_wall_distance(mesh, centreline, segments: int, reach: float) -> np.ndarray:
    """Per segment (equal fractions of ``centreline``'s length): the median over WALL_SAMPLES sections and
    WALL_DIRECTIONS rays of the distance from the route to the wall in the section plane (m)."""
    s = arc_length(centreline)
    tg = np.gradient(centreline, s, axis=0)
    out = np.full(segments, np.nan)
    for i in range(segments):
        q = (i + (np.arange(WALL_SAMPLES) + 0.5) / WALL_SAMPLES) * s[-1] / segments
        d = []
        for x in q:
            o = np.array([np.interp(x, s, centreline[:, j]) for j in range(3)])
            t = np.array([np.interp(x, s, tg[:, j]) for j in range(3)])
            r = wall_distances_in_plane(mesh, o, t, reach=reach)
            d.append(r[np.isfinite(r)])
        d = np.concatenate(d)
        if len(d):
            out[i] = float(np.median(d))
    return out


def _project(p, line):
    """Arc length along ``line`` of the nearest point to each of p, and the distance to it (m)."""
    s = arc_length(line)
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", p[:, None, :] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-30), 0, 1)
    d = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
    k = d.argmin(axis=1)
    i = np.arange(len(p))
    return s[k] + t[i, k] * np.linalg.norm(ab[k], axis=1), d[i, k]


def along_route(vsim, vmtk, stations: int = 10) -> dict:
    """Where the lengths part: at equal fractions of VMTK's route, VMTK's arc length, vascsim's arc length at
    the nearest point of its centreline, and their difference (m); the distances between the two start and the
    two end points."""
    s_m = arc_length(vmtk)
    idx = np.unique(np.round(np.linspace(0, len(vmtk) - 1, stations + 1)).astype(int))
    s_v, dev = _project(vmtk[idx], vsim)
    return {"vmtk_s_m": s_m[idx].tolist(), "vascsim_s_m": s_v.tolist(), "diff_m": (s_v - s_m[idx]).tolist(),
            "distance_m": dev.tolist(), "vascsim_beyond_vmtk_end_m": float(arc_length(vsim)[-1] - s_v[-1]),
            "start_points_apart_m": float(np.linalg.norm(vsim[0] - vmtk[0])),
            "end_points_apart_m": float(np.linalg.norm(vsim[-1] - vmtk[-1]))}


def _prepare(path, units, start, end, vmtk_python, work: Path, stem: str):
    """The repaired surface (outward normals) written in mm, VMTK run on it from opening start to end (the tree
    to every other opening too). Returns (loaded, lumen, job, VMTK's output, VMTK seconds)."""
    loaded = load_mesh(path, units=units)
    lumen = Lumen(loaded.mesh.vertices, loaded.mesh.faces, loaded.openings)
    mesh = loaded.mesh.copy()
    if lumen.orient():
        mesh.invert()
        lumen = Lumen(mesh.vertices, mesh.faces, loaded.openings, pitch_m=lumen.pitch)
        lumen.orient()
    stl = work / (stem + "_mm.stl")
    mm = mesh.copy()
    mm.vertices = mm.vertices * 1e3
    mm.export(stl)
    ops = loaded.openings
    inlet = pick_inlet(loaded)
    job = {"surface_stl_mm": str(stl), "source_mm": (ops[start].centroid_m * 1e3).tolist(),
           "target_mm": (ops[end].centroid_m * 1e3).tolist(), "inlet_mm": (ops[inlet].centroid_m * 1e3).tolist(),
           "others_mm": [(o.centroid_m * 1e3).tolist() for o in ops if o.index not in (start, end)],
           "step_mm": 0.2, "clipped_vtp": str(work / (stem + "_clipped.vtp"))}
    jp, op = work / (stem + "_job.json"), work / (stem + "_vmtk.json")
    jp.write_text(json.dumps(job))
    t0 = time.perf_counter()
    subprocess.run([vmtk_python, str(SIDE), str(jp), str(op)], check=True, capture_output=True, text=True,
                   timeout=VMTK_TIMEOUT_S)
    vmtk_s = time.perf_counter() - t0
    return loaded, lumen, job, json.loads(op.read_text()), vmtk_s


def run_case(name, start, end, vmtk_python, work: Path):
    path = MESH_DIR / name
    t0 = time.perf_counter()
    model = build_vessel(path, units="mm", start=start, end=end, segment_count=SEGMENTS)
    build_s = time.perf_counter() - t0
    loaded, lumen, job, v, vmtk_s = _prepare(path, "mm", start, end, vmtk_python, work, Path(name).stem)
    ops = loaded.openings
    vp = np.array(v["points_mm"]) * 1e-3
    clipped = "clipped_section_area_mm2" in v
    reference = ("VMTK sections (vmtkcenterlinesections) of the branch-clipped surface" if clipped
                 else "VMTK sections of the whole surface")
    if clipped:
        va = np.array(v["clipped_section_area_mm2"]) * 1e-6
        closed = np.array(v["clipped_section_closed"]) > 0
    elif Path(job["clipped_vtp"]).exists():
        # vmtkcenterlinesections crashed on the clipped surface: cut VMTK's clipped surface with vascsim's
        # slicer, perpendicular to VMTK's centreline at its points (closed loops only)
        from vascsim.geometry.readers import vtk_surface
        from vascsim.geometry.sections import Slicer
        import trimesh

        cv, cf = vtk_surface(job["clipped_vtp"])
        cm = trimesh.Trimesh(cv * 1e-3, cf, process=True)
        sl = Slicer(cm.vertices, cm.faces, cm.face_normals, cm.face_adjacency)
        tg = np.gradient(vp, axis=0)
        mis = np.array(v["mis_radius_mm"]) * 1e-3
        va = np.full(len(vp), np.nan)
        for i in range(len(vp)):
            sec = sl.section(vp[i], tg[i], 4.0 * mis[i])
            if sec.valid:
                va[i] = sec.area_m2
        closed = np.isfinite(va)
        va = np.nan_to_num(va)
        clipped = True
        reference = ("VMTK's branch-clipped surface (vmtkbranchclipper) cut by vascsim's slicer perpendicular to "
                     "VMTK's centreline (vmtkcenterlinesections crashed on it)")
    else:
        va = np.array(v["section_area_mm2"]) * 1e-6
        closed = np.array(v["section_closed"]) > 0
    wa = np.array(v["section_area_mm2"]) * 1e-6
    wclosed = np.array(v["section_closed"]) > 0
    if np.linalg.norm(vp[0] - ops[start].centroid_m) > np.linalg.norm(vp[-1] - ops[start].centroid_m):
        # VMTK runs from target to source
        vp, va, closed, wa, wclosed = vp[::-1], va[::-1], closed[::-1], wa[::-1], wclosed[::-1]
    vs = arc_length(vp)
    vsm = np.array(v["smoothed_points_mm"]) * 1e-3
    if np.linalg.norm(vsm[0] - vp[0]) > np.linalg.norm(vsm[-1] - vp[0]):
        vsm = vsm[::-1]
    # a branch-clipped section is never wider than the whole surface's one (where it is, the clipped
    # surface's open cut gave a spurious contour): take the smaller
    va = np.where(wclosed & (wa > 0), np.minimum(va, wa), va)
    r_vmtk = _segment_radius(vs, np.where(closed & (va > 0), va, np.nan), SEGMENTS)
    r_whole = _segment_radius(vs, np.where(wclosed & (wa > 0), wa, np.nan), SEGMENTS)
    r_vsim = model.segment_radius_m
    # bifurcation zones along the route (as fractions of the route)
    zones = []
    for grp in v["bifurcation_points_mm"]:
        g = np.array(grp) * 1e-3
        d = np.linalg.norm(vp[:, None, :] - g[None], axis=2).min(axis=1)
        near = d < 1e-3
        if near.any():
            zones.append([float(vs[near].min() / vs[-1]), float(vs[near].max() / vs[-1])])
    e = np.linspace(0, 1, SEGMENTS + 1)
    in_zone = np.array([any(a < z[1] and b > z[0] for z in zones) for a, b in zip(e[:-1], e[1:])])
    rel = r_vsim / r_vmtk - 1.0
    ok = np.isfinite(rel)
    # the wall seen from the route: median distance in the section plane, per segment (item 8 of issue 22)
    mwd = median_wall_distance(loaded.mesh, model.centreline_m, SEGMENTS,
                               reach=8.0 * max(o.radius_m for o in ops))
    vs_wall = r_vsim / mwd - 1.0
    vm_wall = r_vmtk / mwd - 1.0
    wall_vsim = lumen.wall_distance(model.centreline_m)[1:-1]
    # VMTK's path starts and ends on its own caps, which may lie a little beyond vascsim's (a fan over each rim):
    # judge both centrelines between the openings, i.e. without the points within an opening radius of the
    # route's end openings that are outside the capped lumen
    wv = lumen.wall_distance(vp)
    beyond = np.zeros(len(vp), dtype=bool)
    for o in (ops[start], ops[end]):
        beyond |= (np.linalg.norm(vp - o.centroid_m, axis=1) < o.radius_m) & (wv < 0)
    beyond[[0, -1]] = True
    wall_vmtk = wv[~beyond]
    dev = _polyline_distance(model.centreline_m[::2], vp)
    res = {
        "route": [start, end], "build_s": build_s, "vmtk_s": vmtk_s,
        "mesh_median_edge_m": float(np.median(loaded.mesh.edges_unique_length)),
        "surface_roughness_m": surface_roughness(loaded.mesh),
        "route_length_m": lengths(model.centreline_m, vp, vsm),
        "length_along_route": along_route(model.centreline_m, vp),
        "segments": [{"index": i, "vascsim_radius_m": float(r_vsim[i]),
                      "vmtk_radius_m": None if not np.isfinite(r_vmtk[i]) else float(r_vmtk[i]),
                      "vmtk_whole_surface_radius_m": None if not np.isfinite(r_whole[i]) else float(r_whole[i]),
                      "rel_diff": None if not ok[i] else float(rel[i]), "bifurcation_zone": bool(in_zone[i]),
                      "median_wall_distance_m": None if not np.isfinite(mwd[i]) else float(mwd[i]),
                      "vascsim_vs_wall": None if not np.isfinite(vs_wall[i]) else float(vs_wall[i]),
                      "vmtk_vs_wall": None if not np.isfinite(vm_wall[i]) else float(vm_wall[i]),
                      "vascsim_off_wall": bool(np.isfinite(vs_wall[i]) and abs(vs_wall[i]) > WALL_JUDGE),
                      "vmtk_off_wall": bool(np.isfinite(vm_wall[i]) and abs(vm_wall[i]) > WALL_JUDGE)}
                     for i in range(SEGMENTS)],
        "bifurcation_zones_fraction": zones,
        "vmtk_reference": reference + " (clipped: the route's branch groups, bifurcations included; a clipped "
                                      "section is taken no wider than the whole surface's)",
        "vmtk_clipped_sections_failed": v.get("clipped_sections_failed"),
        "vmtk_route_groups": v.get("route_groups"), "vmtk_tree_openings_reached": v.get("tree_outlets_reached"),
        "max_abs_rel_diff_outside_zones": float(np.nanmax(np.abs(rel[~in_zone & ok]))) if (~in_zone & ok).any() else None,
        "max_abs_rel_diff_inside_zones": float(np.nanmax(np.abs(rel[in_zone & ok]))) if (in_zone & ok).any() else None,
        "mean_radius_rel_diff": float(np.mean(r_vsim[ok]) / np.mean(r_vmtk[ok]) - 1.0),
        "segments_without_vmtk_section": int((~ok).sum()),
        "wall_judgement": _judge_against_wall(vs_wall, vm_wall, in_zone),
        "vascsim_min_wall_distance_m": float(wall_vsim.min()),
        "vmtk_min_wall_distance_m": float(wall_vmtk.min()),
        "vmtk_points_beyond_the_openings": int(beyond.sum()) - 2,
        "max_centreline_deviation_m": float(dev.max()),
        "vascsim_unclosed_sections": model.build["unclosed_sections"]["count"],
        "vascsim_branch_cut_sections": model.build["branch_cut_sections"]["count"],
    }
    res["pass"] = {
        "outside_zones_within_5pct": res["max_abs_rel_diff_outside_zones"] is not None
        and res["max_abs_rel_diff_outside_zones"] <= 0.05,
        "inside_zones_within_15pct": res["max_abs_rel_diff_inside_zones"] is None
        or res["max_abs_rel_diff_inside_zones"] <= 0.15,
        "mean_within_2pct": abs(res["mean_radius_rel_diff"]) <= 0.02,
        "route_length_within_1pct": abs(res["route_length_m"]["rel_diff"]) <= 0.01,
        "route_length_within_1pct_of_smoothed_vmtk": abs(res["route_length_m"]["rel_diff_smoothed"]) <= 0.01,
        "route_length_within_1pct_of_vmtk_at_1mm_low_pass":
            abs(res["route_length_m"]["by_scale"][1]["rel_diff"]) <= 0.01,
        "centreline_0p3mm_inside": res["vascsim_min_wall_distance_m"] >= 0.3e-3,
        "build_under_5s": build_s < 5.0,
    }
    return res


def _judge_against_wall(vs_wall, vm_wall, in_zone) -> dict:
    """Both tools' radii against the median wall distance from the route, in and outside the branch zones:
    the largest relative differences, which tool is nearer the wall segment by segment in the zones, and the
    segments off the wall by more than WALL_JUDGE (a widening or a branch opening neither tool's radius
    describes)."""
    def mx(a, m):
        a = a[m & np.isfinite(a)]
        return float(np.abs(a).max()) if len(a) else None

    z = in_zone & np.isfinite(vs_wall) & np.isfinite(vm_wall)
    return {"criterion": f"|radius / median wall distance - 1| <= {WALL_JUDGE:g}",
            "vascsim_max_abs_in_zones": mx(vs_wall, in_zone), "vmtk_max_abs_in_zones": mx(vm_wall, in_zone),
            "vascsim_max_abs_outside_zones": mx(vs_wall, ~in_zone), "vmtk_max_abs_outside_zones": mx(vm_wall, ~in_zone),
            "zone_segments_vascsim_nearer_the_wall": int((np.abs(vs_wall[z]) < np.abs(vm_wall[z])).sum()),
            "zone_segments_compared": int(z.sum()),
            "vascsim_off_wall_segments": [int(i) for i in np.flatnonzero(np.abs(np.nan_to_num(vs_wall)) > WALL_JUDGE)],
            "vmtk_off_wall_segments": [int(i) for i in np.flatnonzero(np.abs(np.nan_to_num(vm_wall)) > WALL_JUDGE)],
            "vascsim_within_in_zones": mx(vs_wall, in_zone) is not None and mx(vs_wall, in_zone) <= WALL_JUDGE}


def synth_meshes():
    """Synthetic meshes of exact centreline length: (label, SynthVessel, route as (from, to) opening names)."""
    from vascsim.geometry.synth import synth_bifurcation, synth_vessel

    y = dict(lengths_m=(20e-3, 25e-3, 25e-3))
    coarse = dict(ring_vertices=10, ring_step_m=1.9e-3)     # the carotid's median edge is 1.87 mm
    return [
        ("curved tube r 3 mm, bend 25 mm, 10 per ring, 1.9 mm rings, irregular (carotid-like facets)",
         synth_vessel("curved", irregular_seed=1, **coarse), None),
        ("curved tube r 3 mm, bend 8 mm, 10 per ring, 1.9 mm rings, irregular",
         synth_vessel("curved", irregular_seed=2, bend_radius_m=8e-3, **coarse), None),
        ("curved tube r 3 mm, bend 25 mm, 1.9 mm facets, rough: 0.2 mm radial noise (the carotid's roughness)",
         synth_vessel("curved", irregular_seed=1, radial_noise_m=0.2e-3, **coarse), None),
        ("curved tube r 3 mm, bend 25 mm, 1.9 mm facets, rough: 0.3 mm radial noise",
         synth_vessel("curved", irregular_seed=1, radial_noise_m=0.3e-3, **coarse), None),
        ("curved tube r 3 mm, bend 8 mm, 1.9 mm facets, rough: 0.2 mm radial noise",
         synth_vessel("curved", irregular_seed=2, bend_radius_m=8e-3, radial_noise_m=0.2e-3, **coarse), None),
        ("Y parent 3 mm -> daughter 2.4 mm (30 deg), marching cubes 0.3 mm", synth_bifurcation(voxel_m=0.3e-3, **y),
         ("parent", "daughter_1")),
        ("Y parent 3 mm -> daughter 2.4 mm (30 deg), marching cubes 0.6 mm", synth_bifurcation(voxel_m=0.6e-3, **y),
         ("parent", "daughter_1")),
    ]


def surface_roughness(mesh) -> float:
    """Standard deviation (m) over the interior vertices of the normal component of the umbrella vector (mean of
    the neighbours minus the vertex): a facet-scale roughness index. It also holds the smooth curvature's part
    (0.10 mm on the noise-free 1.9 mm-faceted tube of radius 3 mm), so compare meshes of like facet size."""
    import trimesh

    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    edges = m.edges_sorted
    _, inv, cnt = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    boundary = np.zeros(len(m.vertices), dtype=bool)
    boundary[edges[cnt[inv.ravel()] == 1].ravel()] = True
    vn = m.vertex_normals
    val = [float((m.vertices[nb].mean(axis=0) - m.vertices[i]) @ vn[i])
           for i, nb in enumerate(m.vertex_neighbors) if nb and not boundary[i]]
    return float(np.std(val))


def run_synth(label, sv, route, vmtk_python, work: Path, k: int):
    """Both tools on a synthetic mesh (written in metres) against its exact centreline length."""
    path = work / f"synth{k}.stl"
    sv.trimesh().export(path)
    ops = load_mesh(path, units="m").openings
    ends = ((sv.centreline_m[0], sv.centreline_m[-1]) if route is None
            else (sv.openings_m[route[0]], sv.openings_m[route[1]]))
    a, b = (int(np.argmin([np.linalg.norm(o.centroid_m - e) for o in ops])) for e in ends)
    t0 = time.perf_counter()
    model = build_vessel(path, units="m", start=a, end=b, segment_count=SEGMENTS)
    build_s = time.perf_counter() - t0
    loaded, lumen, job, v, vmtk_s = _prepare(path, "m", a, b, vmtk_python, work, f"synth{k}")
    vp, vsm = _vmtk_paths(v, ops[a].centroid_m)
    exact = sv.centreline_m
    return {"label": label, "openings": [a, b], "build_s": build_s, "vmtk_s": vmtk_s,
            "mesh_median_edge_m": float(np.median(sv.trimesh().edges_unique_length)),
            "surface_roughness_m": surface_roughness(sv.trimesh()),
            "route_length_m": lengths(model.centreline_m, vp, vsm, exact_m=sv.route_length_m),
            "max_distance_to_exact_centreline_m": {"vascsim": float(_project(model.centreline_m, exact)[1].max()),
                                                   "vmtk": float(_project(vp, exact)[1].max())},
            "vascsim_min_wall_distance_m": model.build["lumen_check"]["min_wall_distance_m"]}


def _vmtk_paths(v: dict, start_m) -> tuple:
    """VMTK's raw and smoothed centreline points (m), both oriented to start at ``start_m`` (VMTK may run from
    the target to the source)."""
    vp = np.array(v["points_mm"]) * 1e-3
    vsm = np.array(v["smoothed_points_mm"]) * 1e-3
    if np.linalg.norm(vp[0] - start_m) > np.linalg.norm(vp[-1] - start_m):
        vp = vp[::-1]
    if np.linalg.norm(vsm[0] - vp[0]) > np.linalg.norm(vsm[-1] - vp[0]):
        vsm = vsm[::-1]
    return vp, vsm


def taubin_pinned(mesh, passes: int, lam: float = 0.5, mu: float = -0.53):
    """The mesh after ``passes`` Taubin (lambda | mu) smoothing passes, equal weights, boundary (opening) vertices
    fixed: removes facet-scale roughness without shrinking the lumen or moving the openings."""
    import trimesh
    from trimesh.smoothing import laplacian_calculation

    lap = laplacian_calculation(mesh, equal_weight=True)
    edges = mesh.edges_sorted
    _, inv, cnt = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
    fixed = np.zeros(len(mesh.vertices), dtype=bool)
    fixed[edges[cnt[inv.ravel()] == 1].ravel()] = True
    v = np.array(mesh.vertices, dtype=np.float64)
    for _ in range(passes):
        for f in (lam, mu):
            d = lap.dot(v) - v
            d[fixed] = 0.0
            v = v + f * d
    return trimesh.Trimesh(v, mesh.faces, process=False)


SMOOTHED_SURFACE_PASSES = (3, 10)


def run_smoothed_surface(name, start, end, passes, vmtk_python, work: Path):
    """Both tools on the bundled mesh after ``taubin_pinned``: how much of each route length is the surface's
    roughness."""
    first = load_mesh(MESH_DIR / name, units="mm")
    base = first.mesh
    sm = taubin_pinned(base, passes)
    path = work / f"{Path(name).stem}_taubin{passes}.stl"
    sm.export(path)
    # the openings keep their rims, but equal-sized ones may be numbered differently: match them by centre
    ops = load_mesh(path, units="m").openings
    start, end = (int(np.argmin([np.linalg.norm(o.centroid_m - first.openings[k].centroid_m) for o in ops]))
                  for k in (start, end))
    model = build_vessel(path, units="m", start=start, end=end, segment_count=SEGMENTS)
    loaded, lumen, job, v, vmtk_s = _prepare(path, "m", start, end, vmtk_python, work, path.stem)
    ops = loaded.openings
    vp, vsm = _vmtk_paths(v, ops[start].centroid_m)
    return {"taubin_passes": passes, "median_vertex_move_m": float(np.median(np.linalg.norm(sm.vertices - base.vertices,
                                                                                             axis=1))),
            "surface_roughness_m": surface_roughness(sm), "route_length_m": lengths(model.centreline_m, vp, vsm),
            "vascsim_min_wall_distance_m": model.build["lumen_check"]["min_wall_distance_m"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vmtk-python", default="/tmp/vmtkenv/bin/python")
    ap.add_argument("--out")
    ap.add_argument("--quick", action="store_true",
                    help="the bundled meshes only (no smoothed-surface or synthetic length runs)")
    a = ap.parse_args()
    if not Path(a.vmtk_python).exists():
        sys.exit(f"VMTK's Python not found at {a.vmtk_python}: make the side environment (see this script's docstring)")
    ver = subprocess.run([a.vmtk_python, "-c", "import importlib.metadata as m; print(m.version('vmtk'))"],
                         capture_output=True, text=True).stdout.strip()
    res = {}
    with tempfile.TemporaryDirectory() as d:
        for name, s, e in CASES:
            r = run_case(name, s, e, a.vmtk_python, Path(d))
            res[f"{name} {s}->{e}"] = r
            r["smoothed_surface"] = []
            for n in (() if a.quick else SMOOTHED_SURFACE_PASSES):
                q = run_smoothed_surface(name, s, e, n, a.vmtk_python, Path(d))
                r["smoothed_surface"].append(q)
                L = q["route_length_m"]
                print(f"   surface Taubin-smoothed ({n} passes, openings fixed; vertices moved "
                      f"{q['median_vertex_move_m'] * 1e3:.2f} mm median, roughness {r['surface_roughness_m'] * 1e3:.3f}"
                      f" -> {q['surface_roughness_m'] * 1e3:.3f} mm): vascsim {L['vascsim'] * 1e3:.2f} mm, VMTK raw "
                      f"{L['vmtk'] * 1e3:.2f} mm ({L['rel_diff']:+.2%}), smoothed {L['rel_diff_smoothed']:+.2%}")
            print(f"{name} {s}->{e}: length {r['route_length_m']['rel_diff']:+.2%} (smoothed VMTK "
                  f"{r['route_length_m']['rel_diff_smoothed']:+.2%}), radii outside zones "
                  f"max {r['max_abs_rel_diff_outside_zones']:.1%}, inside "
                  f"{(r['max_abs_rel_diff_inside_zones'] or 0):.1%}, mean {r['mean_radius_rel_diff']:+.2%}, "
                  f"wall >= {r['vascsim_min_wall_distance_m'] * 1e3:.2f} mm (VMTK's "
                  f"{r['vmtk_min_wall_distance_m'] * 1e3:.2f} mm), build {r['build_s']:.2f} s; "
                  f"pass {all(r['pass'].values())} {r['pass']}")
            print("   length by low-pass width: " + ", ".join(
                f"{b['sigma_m'] * 1e3:.1f} mm {b['rel_diff']:+.2%}" for b in r["route_length_m"]["by_scale"]))
            al = r["length_along_route"]
            print("   vascsim - VMTK arc length along the route (mm): "
                  + " ".join(f"{x * 1e3:+.2f}" for x in al["diff_m"]))
            for sg in r["segments"]:
                print(f"   {sg['index']:3d} vascsim {sg['vascsim_radius_m'] * 1e3:6.3f} mm  vmtk "
                      f"{(sg['vmtk_radius_m'] or float('nan')) * 1e3:6.3f} mm (whole surface "
                      f"{(sg['vmtk_whole_surface_radius_m'] or float('nan')) * 1e3:6.3f})  "
                      f"{(sg['rel_diff'] if sg['rel_diff'] is not None else float('nan')):+7.2%}  wall "
                      f"{(sg['median_wall_distance_m'] or float('nan')) * 1e3:6.3f} mm (vascsim "
                      f"{(sg['vascsim_vs_wall'] if sg['vascsim_vs_wall'] is not None else float('nan')):+6.1%}, VMTK "
                      f"{(sg['vmtk_vs_wall'] if sg['vmtk_vs_wall'] is not None else float('nan')):+6.1%})"
                      f"{'  zone' if sg['bifurcation_zone'] else ''}"
                      f"{'  OFF-WALL' if sg['vascsim_off_wall'] else ''}")
            wj = r["wall_judgement"]
            print(f"   against the median wall distance: in zones vascsim max {wj['vascsim_max_abs_in_zones'] or 0:.1%}, "
                  f"VMTK {wj['vmtk_max_abs_in_zones'] or 0:.1%} (vascsim nearer in "
                  f"{wj['zone_segments_vascsim_nearer_the_wall']}/{wj['zone_segments_compared']}); outside vascsim "
                  f"{wj['vascsim_max_abs_outside_zones'] or 0:.1%}, VMTK {wj['vmtk_max_abs_outside_zones'] or 0:.1%}; "
                  f"off the wall by > {WALL_JUDGE:.0%}: vascsim {wj['vascsim_off_wall_segments']}, VMTK "
                  f"{wj['vmtk_off_wall_segments']}")
        synth = []
        for k, (label, sv, route) in enumerate([] if a.quick else synth_meshes()):
            r = run_synth(label, sv, route, a.vmtk_python, Path(d), k)
            synth.append(r)
            L = r["route_length_m"]
            print(f"{label}: exact {L['exact'] * 1e3:.2f} mm; vascsim {L['vascsim_vs_exact']:+.2%}, VMTK raw "
                  f"{L['vmtk_vs_exact']:+.2%}, VMTK smoothed {L['vmtk_smoothed_vs_exact']:+.2%}; 1 mm low-pass: "
                  f"vascsim {L['by_scale'][1]['vascsim_vs_exact']:+.2%}, VMTK {L['by_scale'][1]['vmtk_vs_exact']:+.2%}")
    write("vmtk_compare_quick" if a.quick else "vmtk_compare", {"vmtk_version": ver, "segments": SEGMENTS, "cases": res, "synthetic_exact_length": synth},
          a.out)


if __name__ == "__main__":
    main()
