"""Mesh -> route -> centreline -> cross-sections -> segments (method and limits: docs/geometry.md)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import splev, splprep
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from vascsim.core.errors import InputError
from vascsim.core.frames import arc_length, bishop_frames, resample_uniform
from vascsim.core.hashing import file_sha256
from vascsim.core.vessel import VesselModel
from vascsim.geometry.sections import Slicer

MESH_SUFFIXES = (".stl", ".obj", ".ply")
# a tree point is on a sibling branch once the route's centreline is this many of its lumen radii away (the
# bifurcation region, where VMTK's branch extractor blanks the centrelines, stays with the route)
SIBLING_FACTOR = 1.5
RECENTRE_CUT = False     # re-centre the route on branch-cut sections too (they move with mesh noise)
ZONE_BRIDGE = True       # branch zones: the route's radius in the owner rule at least bridged across
# a sibling's centreline starts only where it is also farther than SIBLING_FACTOR x this x the route's own lumen
# radius from the route: in a wide junction the medial paths run apart slowly and wander with mesh noise there
SIBLING_OWN_FACTOR = 1.3
# branch zones: in the owner rule the route's centreline from ZONE_BEFORE junction radii before each junction on
# the route to ZONE_AFTER past it is the cubic Hermite curve between the ends of that stretch (the medial path in
# a wide junction wanders by up to 1 mm under 0.3 mm of vertex noise; docs/geometry.md, "Noise")
ZONE_BEFORE, ZONE_AFTER = 1.0, 3.0
RADIUS_WINDOW = 1.0    # robust_radius: median window, in lumen radii of arc length
MAX_VOXELS_RETRY = 3.2e7   # the finer grid's budget when the first finds no path
MIN_EXTENT_M, MAX_EXTENT_M = 1.0e-3, 1.0   # plausible vessel mesh sizes
UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}   # --units choices, metres per unit
MIN_LUMEN_RADIUS_M, MAX_LUMEN_RADIUS_M = 0.5e-3, 30e-3   # human vessels (radius of the openings)
# openings and holes (docs/geometry.md, "Openings and holes")
RIM_PLANARITY = 0.2       # an opening's rim: RMS distance from its best-fit plane / its radius, at most
LUMEN_FIT = (0.7, 1.4)    # an opening's rim: the lumen just inside it (equal-area radius) / the rim's equal-area radius
RIM_ROUNDNESS = 1.6       # an opening's rim: perimeter radius / equal-area radius (in its plane), at most
HOLE_FIT_RESIDUAL = 0.1   # the quadric fitted around a hole: median distance of the wall from it / rim radius, at most
BLIND_REACH = 2.0         # a closed side end: farther than this x the lumen radius from the paths found so far
WIDENING_FACTOR = 1.6    # a segment is flagged where the wall lies farther than this x its equal-area radius
GAP_FACING = 3.0          # two rims facing each other closer than this many (summed) radii: a missing stretch


@dataclass
class Opening:
    """An open end of the mesh: a boundary loop."""

    index: int
    vertex_ids: np.ndarray
    centroid_m: np.ndarray
    radius_m: float          # perimeter / (2 pi)
    component: int

    def describe(self) -> str:
        c = self.centroid_m * 1e3
        return (f"{self.index:3d}  centre ({c[0]:9.3f}, {c[1]:9.3f}, {c[2]:9.3f}) mm  "
                f"radius {self.radius_m * 1e3:7.3f} mm  piece {self.component}")


@dataclass
class LoadedMesh:
    mesh: object              # trimesh.Trimesh, in metres
    path: str
    sha256: str
    units: str
    repairs: list[str] = field(default_factory=list)
    openings: list[Opening] = field(default_factory=list)
    component_count: int = 1
    holes: list[dict] = field(default_factory=list)      # holes in the wall found (and filled) on loading


def load_mesh(path: str | Path, units: str | None = None) -> LoadedMesh:
    """Load STL/OBJ/PLY/VTP/VTK (or a label volume's surface), check it, repair what is safe (merge duplicates, winding, small holes), in metres."""
    import trimesh

    from vascsim.geometry.readers import VOLUME_SUFFIXES, VTK_SUFFIXES, label_volume_surface, suffix_of, vtk_surface

    path = Path(path)
    fname = str(path)
    if not path.is_file():
        raise InputError("mesh file not found", file=fname)
    suf = suffix_of(path)
    if suf not in MESH_SUFFIXES + VTK_SUFFIXES + VOLUME_SUFFIXES:
        raise InputError(f"unsupported mesh type {path.suffix!r}; use STL, OBJ, PLY, VTP, VTK, or a label volume "
                         f"(NIfTI .nii/.nii.gz, NRRD)", file=fname)
    if units not in (None,) + tuple(UNIT_SCALE):
        raise InputError(f"units must be one of {', '.join(UNIT_SCALE)}, got {units!r}", field="--units")
    pre: list[str] = []
    if suf in VOLUME_SUFFIXES:
        v, f, vol_units = label_volume_surface(path)
        if units is not None and units != vol_units:
            pre.append(f"--units {units} ignored: the volume's spacing is in {vol_units}")
        units = vol_units
        pre.append("surface of the label volume by marching cubes (Gaussian of 1 voxel, its curvature shift undone; "
                   f"level {getattr(label_volume_surface, 'last_level', 0.5):.3f}, where it encloses the labelled "
                   "voxels' volume)")
        mesh = trimesh.Trimesh(v, f, process=False)
    elif suf in VTK_SUFFIXES:
        v, f = vtk_surface(path)
        mesh = trimesh.Trimesh(v, f, process=False)
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                mesh = trimesh.load(fname, force="mesh", process=False)
        except Exception as e:  # trimesh raises many types on malformed files
            raise InputError(f"not a readable mesh ({type(e).__name__}: {str(e)[:120]})", file=fname) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(getattr(mesh, "faces", [])) == 0:
        raise InputError("the file holds no triangles (empty or not a mesh)", file=fname)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise InputError(f"vertex {bad} has NaN or infinite coordinates", file=fname)
    repairs: list[str] = pre
    ext = float(np.max(mesh.extents))
    declared = units is not None
    if units is None:
        units = "mm" if ext > 2.0 else "m"
        repairs.append(f"units not given: extents {ext:.4g} look like {units} (pass --units to be explicit)")
    scale = UNIT_SCALE[units]
    ext_m = ext * scale
    if not (MIN_EXTENT_M <= ext_m <= MAX_EXTENT_M):
        other = min((u for u in UNIT_SCALE if u != units), key=lambda u: abs(math.log(ext * UNIT_SCALE[u] / 0.1)))
        raise InputError(f"largest extent is {ext_m:.4g} m with --units {units}, not a plausible vessel "
                         f"({MIN_EXTENT_M:g}..{MAX_EXTENT_M:g} m): is the mesh in {other}? use --units {other}",
                         file=fname)
    nv0, nf0 = len(mesh.vertices), len(mesh.faces)
    mesh = trimesh.Trimesh(v * scale, np.asarray(mesh.faces), process=False)
    mesh.merge_vertices(digits_vertex=12)
    mesh.update_faces(mesh.unique_faces())
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.vertices) < nv0:
        repairs.append(f"merged {nv0 - len(mesh.vertices)} duplicate vertices")
    if len(mesh.faces) < nf0:
        repairs.append(f"removed {nf0 - len(mesh.faces)} duplicate or degenerate faces")
    if len(mesh.faces) < 8:
        raise InputError("fewer than 8 usable triangles", file=fname)
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
        repairs.append("made the face winding consistent")
    loaded = LoadedMesh(mesh, fname, file_sha256(path), units, repairs)
    _fill_small_holes(loaded)
    loaded.openings, loaded.component_count = find_openings(loaded.mesh)
    if loaded.openings:
        _tell_holes_from_openings(loaded)
        _check_lumen_units(loaded, ext, declared, suf in VOLUME_SUFFIXES)
    if suf in VOLUME_SUFFIXES and not loaded.openings:
        raise InputError("the labelled vessel does not reach the volume's faces, so its surface is closed (no "
                         "openings): crop the volume so that the vessel runs out through its faces at the "
                         "route's ends", file=fname)
    return loaded


def _boundary_loops(mesh):
    """Directed boundary edges grouped into loops: list of (edge array (k, 2), vertex ids)."""
    import trimesh

    idx = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    if len(idx) == 0:
        return []
    edges = mesh.edges[idx]
    verts, inv = np.unique(edges, return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = coo_matrix((np.ones(len(inv)), (inv[:, 0], inv[:, 1])), shape=(len(verts), len(verts)))
    n, lab = connected_components(g, directed=False)
    loops = []
    for c in range(n):
        e = edges[lab[inv[:, 0]] == c]
        vids, deg = np.unique(e, return_counts=True)
        if len(e) >= 3 and np.all(deg == 2):  # a closed cycle; open cracks are not openings
            loops.append((e, vids))
    return loops


def _fill_small_holes(loaded: LoadedMesh) -> None:
    """Close boundary loops that are holes in the wall, not vessel ends: few edges, or small perimeter."""
    import trimesh

    mesh = loaded.mesh
    loops = _boundary_loops(mesh)
    if len(loops) < 2:
        return
    perim = [np.linalg.norm(mesh.vertices[e[:, 1]] - mesh.vertices[e[:, 0]], axis=1).sum() for e, _ in loops]
    big = max(perim)
    new_v = [mesh.vertices]
    new_f = [mesh.faces]
    nv = len(mesh.vertices)
    filled = 0
    for (e, vids), p in zip(loops, perim):
        if len(e) <= 3 or p < 0.15 * big:
            c = mesh.vertices[vids].mean(axis=0)
            new_v.append(c[None])
            new_f.append(np.stack([e[:, 1], e[:, 0], np.full(len(e), nv)], 1))
            nv += 1
            filled += 1
    if filled:
        loaded.mesh = trimesh.Trimesh(np.concatenate(new_v), np.concatenate(new_f), process=False)
        loaded.repairs.append(f"filled {filled} small hole(s) in the wall")


def _rim(mesh, vids: np.ndarray, e: np.ndarray, slicer: Slicer) -> dict:
    """A boundary loop's centre, radius (perimeter / 2 pi), planarity (RMS distance from its best-fit plane /
    radius), equal-area radius (the loop projected on that plane), roundness (radius / equal-area radius: 1 for
    a circle) and lumen fit (equal-area radius of the section half an equal-area radius inside it, parallel to
    the rim, over the rim's equal-area radius; NaN where that section is no closed loop: a hole in the side of
    a tube). Vertex noise lengthens a rim's perimeter (0.3 mm: by up to 36% on the carotid's ends), not its
    area, so the fit is judged on the area."""
    v = mesh.vertices
    p = v[vids]
    c = p.mean(axis=0)
    r = float(np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1).sum()) / (2 * math.pi)
    basis = np.linalg.svd(p - c, full_matrices=False)[2]
    n = basis[-1]
    planarity = float(np.sqrt(np.mean(((p - c) @ n) ** 2))) / max(r, 1e-300)
    a, b = v[e[:, 0]] - c, v[e[:, 1]] - c
    xa, ya, xb, yb = a @ basis[0], a @ basis[1], b @ basis[0], b @ basis[1]
    r_area = math.sqrt(abs(0.5 * float(np.sum(xa * yb - ya * xb))) / math.pi)
    near = v[np.linalg.norm(v - c, axis=1) < 3 * r]
    if (near - c).mean(axis=0) @ n < 0:
        n = -n
    sec = slicer.section(c + 0.5 * r_area * n, n, 3.0 * r)
    fit = math.sqrt(sec.area_m2 / math.pi) / r_area if sec.valid and r_area > 0 else float("nan")
    return {"centre": c, "radius": r, "normal_in": n, "planarity": planarity, "area_radius": r_area,
            "roundness": r / max(r_area, 1e-300), "lumen_fit": fit}


def _tell_holes_from_openings(loaded: LoadedMesh) -> None:
    """Openings are planar rims whose size fits the lumen they end; other boundary loops are holes in the wall:
    each is filled (a patch fitted to the wall around it) and said, or the mesh is refused (InputError)."""
    import trimesh

    # a copy to measure on: trimesh 5.2's invert() keeps cached face normals un-negated, so the loaded mesh's
    # cache must stay as it was (the build may flip the mesh later)
    mesh = trimesh.Trimesh(loaded.mesh.vertices.copy(), loaded.mesh.faces.copy(), process=False)
    loops = _boundary_loops(mesh)
    if len(loops) < 2:
        return
    slicer = Slicer(mesh.vertices, mesh.faces, mesh.face_normals, mesh.face_adjacency)
    rims = [_rim(mesh, vids, e, slicer) for e, vids in loops]
    ok = [x["planarity"] <= RIM_PLANARITY and x["roundness"] <= RIM_ROUNDNESS
          and LUMEN_FIT[0] <= x["lumen_fit"] <= LUMEN_FIT[1] for x in rims]
    if not any(ok):
        return      # nothing looks like a vessel end: leave the loops to the route's own checks and messages
    why = {}
    for i, x in enumerate(rims):
        if not ok[i]:
            why[i] = (f"not planar: {x['planarity']:.2f} radii off its plane" if x["planarity"] > RIM_PLANARITY
                      else "no lumen behind it" if not np.isfinite(x["lumen_fit"])
                      else f"the lumen behind it is {x['lumen_fit']:.2f} x its size"
                      if not LUMEN_FIT[0] <= x["lumen_fit"] <= LUMEN_FIT[1]
                      else f"not round: its perimeter is {x['roundness']:.2f} x a circle's of its area")
    # two rims facing each other across a short gap: the vessel is cut through (a missing stretch of wall)
    for i in range(len(rims)):
        for j in range(i + 1, len(rims)):
            a, b = rims[i], rims[j]
            d = b["centre"] - a["centre"]
            dist = float(np.linalg.norm(d))
            if dist < 0.5 * min(a["radius"], b["radius"]) or dist > GAP_FACING * (a["radius"] + b["radius"]):
                continue
            if (-a["normal_in"]) @ d > 0.7 * dist and (-b["normal_in"]) @ (-d) > 0.7 * dist:
                c = 0.5 * (a["centre"] + b["centre"]) * 1e3
                raise InputError(f"the vessel is cut through at ({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm: two rims "
                                 f"(radius {a['radius'] * 1e3:.2f} and {b['radius'] * 1e3:.2f} mm) face each other "
                                 f"{dist * 1e3:.1f} mm apart, a missing stretch of wall that cannot be filled "
                                 f"safely: repair the mesh", file=loaded.path)
    holes = [i for i in range(len(rims)) if not ok[i]]
    if not holes:
        return
    new_v, new_f = [mesh.vertices], [mesh.faces]
    nv = len(mesh.vertices)
    graph = _vertex_graph(mesh)
    for i in holes:
        e, vids = loops[i]
        x = rims[i]
        c = x["centre"] * 1e3
        where = f"({c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}) mm (rim radius {x['radius'] * 1e3:.2f} mm; {why[i]})"
        patch = _hole_patch(mesh, graph, e, x, nv)
        if isinstance(patch, str):
            raise InputError(f"the wall has a hole at {where} that cannot be filled safely ({patch}): close it "
                             f"in a mesh editor", file=loaded.path)
        pv, pf = patch
        new_v.append(pv)
        new_f.append(pf)
        nv += len(pv)
        loaded.holes.append({"position_m": [float(t) for t in x["centre"]], "rim_radius_m": x["radius"],
                             "reason": why[i], "action": "filled", "triangles": int(len(pf))})
        loaded.repairs.append(f"hole in the wall at {where}: filled with {len(pf)} triangles fitted to the wall "
                              f"around it")
    loaded.mesh = trimesh.Trimesh(np.concatenate(new_v), np.concatenate(new_f), process=False)
    loaded.openings, loaded.component_count = find_openings(loaded.mesh)


def _check_lumen_units(loaded: LoadedMesh, extent: float, declared: bool, volume: bool) -> None:
    """Refuse a lumen implausible for the units (human vessels: 0.5-30 mm radius), naming the likely unit;
    with no --units, take the one unit whose extents and opening radii are both plausible (said)."""
    radii = np.array([o.radius_m for o in loaded.openings])
    lo, hi = float(radii.min()), float(radii.max())
    if hi >= MIN_LUMEN_RADIUS_M and lo <= MAX_LUMEN_RADIUS_M:
        return
    cur = UNIT_SCALE[loaded.units]
    fits = [u for u in UNIT_SCALE if u != loaded.units
            and hi * UNIT_SCALE[u] / cur >= MIN_LUMEN_RADIUS_M and lo * UNIT_SCALE[u] / cur <= MAX_LUMEN_RADIUS_M
            and MIN_EXTENT_M <= extent * UNIT_SCALE[u] <= MAX_EXTENT_M]
    said = (f"opening radii {lo * 1e3:.2g}-{hi * 1e3:.2g} mm" if len(radii) > 1 else f"opening radius {lo * 1e3:.2g} mm")
    if not declared and not volume and len(fits) == 1:
        f = UNIT_SCALE[fits[0]] / cur
        loaded.mesh.vertices = loaded.mesh.vertices * f
        for o in loaded.openings:
            o.centroid_m = o.centroid_m * f
            o.radius_m *= f
        for h in loaded.holes:
            h["position_m"] = [x * f for x in h["position_m"]]
            h["rim_radius_m"] *= f
        loaded.repairs = [r for r in loaded.repairs if not r.startswith("units not given")]
        loaded.repairs.insert(0, f"units not given: {said} in {loaded.units} would be no human vessel "
                                 f"(0.5-30 mm radius); extents {extent:.4g} and radii fit {fits[0]} (pass --units "
                                 f"to be explicit)")
        loaded.units = fits[0]
        return
    how = ("the volume's spacing" if volume else f"--units {loaded.units}" if declared
           else f"units guessed as {loaded.units} from the extents")
    hint = (f": is the mesh in {fits[0]}? use --units {fits[0]}" if fits and not volume
            else ": check the units" if not volume else ": check the volume's voxel spacing")
    raise InputError(f"{said} with {how}: not a human vessel (lumen radius 0.5-30 mm){hint}", file=loaded.path)


def _ordered_loop(e: np.ndarray) -> np.ndarray:
    """Vertex ids of a boundary loop in the order of its directed edges (the faces' winding)."""
    nxt = dict(zip(e[:, 0].tolist(), e[:, 1].tolist()))
    start = int(e[0, 0])
    out = [start]
    while True:
        k = nxt[out[-1]]
        if k == start or len(out) > len(e):
            break
        out.append(k)
    return np.array(out)


def _hole_patch(mesh, graph, e: np.ndarray, rim: dict, first_id: int):
    """Rings from the hole's rim to its centre (a grid relaxed to the discrete harmonic map of the rim seen
    along its axis), lifted along the axis onto a quadric fitted to the wall around the hole (a cylinder or a
    sphere is one exactly): (new vertices (k, 3), faces (f, 3) indexed into the mesh's vertices then from
    ``first_id``), or a string saying why the hole cannot be filled safely."""
    v = mesh.vertices
    loop = _ordered_loop(e)
    if len(loop) != len(e):
        return "its rim is not a simple loop"
    c, r, n = rim["centre"], rim["radius"], rim["normal_in"]
    p = v[loop] - c
    u = np.linalg.svd(p, full_matrices=False)[2][0]
    u = u - (u @ n) * n
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    rim2 = np.stack([p @ u, p @ w], 1) / r
    # the wall around the hole: vertices within 1.5 rim radii along the surface
    d = dijkstra(graph, indices=loop, min_only=True, limit=1.5 * r)
    around = v[np.isfinite(d)] - c
    if len(around) < 2 * len(loop):
        return "too little wall around it to fit"
    x = around / r
    A = np.stack([x[:, 0] ** 2, x[:, 1] ** 2, x[:, 2] ** 2, x[:, 0] * x[:, 1], x[:, 0] * x[:, 2], x[:, 1] * x[:, 2],
                  x[:, 0], x[:, 1], x[:, 2], np.ones(len(x))], 1)
    q = np.linalg.svd(A, full_matrices=False)[2][-1]
    Q = np.array([[q[0], q[3] / 2, q[4] / 2], [q[3] / 2, q[1], q[5] / 2], [q[4] / 2, q[5] / 2, q[2]]])
    g = 2 * x @ Q + q[6:9]
    resid = np.abs(A @ q) / np.maximum(np.linalg.norm(g, axis=1), 1e-12)     # first-order distance, in radii
    if float(np.median(resid)) > HOLE_FIT_RESIDUAL:
        return f"the wall around it is no smooth surface (fit residual {np.median(resid):.2f} rim radii)"
    # the side of the fitted wall's normal that the mesh's faces at the rim turn to
    rim_faces = np.flatnonzero(np.isin(mesh.faces, loop).any(axis=1))
    gr = 2 * ((mesh.triangles_center[rim_faces] - c) / r) @ Q + q[6:9]
    side = 1.0 if np.median(np.einsum("ij,ij->i", gr, mesh.face_normals[rim_faces])) > 0 else -1.0
    # the grid: K - 1 interior rings of m nodes and a centre node, spaced like the rim's edges
    edge = float(np.mean(np.linalg.norm(np.diff(v[np.append(loop, loop[0])], axis=0), axis=1)))
    K = max(2, int(math.ceil(r / max(edge, 1e-12))))
    m = len(loop)
    grid = np.concatenate([rim2[None] * (1 - k / K) for k in range(K)] + [np.zeros((1, m, 2))])   # (K+1, m, 2)
    for _ in range(40 * K * K):     # Jacobi sweeps of the discrete Laplace equation, the rim fixed
        cen = grid[K - 1].mean(axis=0)
        new = grid.copy()
        new[1:K] = 0.25 * (np.roll(grid[1:K], 1, axis=1) + np.roll(grid[1:K], -1, axis=1) + grid[0:K - 1]
                           + grid[2:K + 1])
        new[K] = cen
        grid = new
    pts2 = np.concatenate([grid[0:K].reshape(-1, 2), grid[K, :1]])   # rim, rings 1..K-1, centre
    ring = [np.arange(m) + k * m for k in range(K)]
    centre = K * m
    tris = []
    for k in range(K - 1):
        a, b = ring[k], ring[k + 1]
        tris += [np.stack([np.roll(a, -1), a, b], 1), np.stack([np.roll(a, -1), b, np.roll(b, -1)], 1)]
    tris.append(np.stack([np.roll(ring[-1], -1), ring[-1], np.full(m, centre)], 1))
    tris = np.concatenate(tris)
    t2 = pts2[tris]
    if not (np.all(_area2(t2) > 0) or np.all(_area2(t2) < 0)):
        # a notched rim (long thin faces removed): ear-clip its outline, then split each triangle at its
        # centroid twice (no edge is split, so the patch meets the mesh edge to edge)
        # a notched rim (long thin faces removed): ear-clip its outline, then halve every edge but the rim's
        # twice, each new node lifted onto the fitted wall (the patch meets the mesh edge to edge)
        ears = _ear_clip(rim2)
        if ears is None:
            return "its rim seen along its axis crosses itself (it wraps round the vessel)"
        pts3, tris = p / r, ears[:, ::-1]
        for _ in range(2):
            pts3, tris = _halve_inner_edges(pts3, tris, m)
            y = _project(pts3[m:], Q, q)
            if isinstance(y, str):
                return y
            pts3[m:] = y
    else:
        y = _project(pts2[m:, 0:1] * u + pts2[m:, 1:2] * w, Q, q)   # interior nodes, from the rim's plane
        if isinstance(y, str):
            return y
        pts3 = np.concatenate([p / r, y])
    # no fold: every patch face turned like the mesh's faces at the rim, against the fitted wall's normal
    tri = pts3[tris]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    gc = 2 * tri.mean(axis=1) @ Q + q[6:9]
    size = np.linalg.norm(fn, axis=1)
    cos = np.einsum("ij,ij->i", fn, gc) * side / np.maximum(size * np.linalg.norm(gc, axis=1), 1e-300)
    # (slivers along a straight rim and steep faces at a jagged rim do not count; a fold turns faces over)
    if np.any((cos < -0.3) & (size > 1e-3)) or size[cos < 0].sum() > 0.02 * size.sum():
        return "a patch on the wall fitted around it would fold (the hole wraps round the vessel)"
    new_v = c + r * pts3[m:]
    # node ids: the rim's are the mesh's own; each rim edge is used against its direction (winding kept)
    ids = np.concatenate([loop, first_id + np.arange(len(new_v))])
    return new_v, ids[tris].astype(np.int64)


def _halve_inner_edges(pts: np.ndarray, tris: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Split every edge except the rim's (nodes 0..m-1 in loop order) at its midpoint; winding kept."""
    rim = {(min(i, (i + 1) % m), max(i, (i + 1) % m)) for i in range(m)}
    mid: dict = {}
    extra = []

    def half(a, b):
        key = (min(a, b), max(a, b))
        if key in rim:
            return -1
        if key not in mid:
            mid[key] = len(pts) + len(extra)
            extra.append(0.5 * (pts[a] + pts[b]))
        return mid[key]

    out = []
    for tri in tris.tolist():
        for rot in range(3):     # rotate so that the split edges come first: ab, then bc
            a, b, c = tri[rot:] + tri[:rot]
            s = [half(a, b), half(b, c), half(c, a)]
            if s[0] >= 0 and (s[1] >= 0 or s[2] < 0):
                break
        else:
            out.append(tri)      # no edge split
            continue
        ab, bc, ca = s
        if ca >= 0 and bc >= 0:
            out += [[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]
        elif bc >= 0:
            out += [[ab, b, bc], [a, ab, bc], [a, bc, c]]
        else:
            out += [[a, ab, c], [ab, b, c]]
    return np.concatenate([pts, np.array(extra).reshape(-1, 3)]), np.array(out, dtype=np.int64)


def _area2(t2: np.ndarray) -> np.ndarray:
    """Twice the signed areas of 2D triangles (k, 3, 2)."""
    return ((t2[:, 1, 0] - t2[:, 0, 0]) * (t2[:, 2, 1] - t2[:, 0, 1])
            - (t2[:, 1, 1] - t2[:, 0, 1]) * (t2[:, 2, 0] - t2[:, 0, 0]))


def _ear_clip(xy: np.ndarray) -> np.ndarray | None:
    """Triangles (k, 3) of a simple polygon (m, 2) by ear clipping, each in the polygon's own order; None if
    the polygon is not simple."""
    idx = list(range(len(xy)))
    sign = 1.0 if np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1]) > 0 else -1.0
    out = []
    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            tri = xy[[i0, i1, i2]][None]
            if sign * _area2(tri)[0] <= 0:
                continue            # a reflex corner
            rest = [j for j in idx if j not in (i0, i1, i2)]
            if rest:
                pt = xy[rest]
                inside = np.ones(len(rest), dtype=bool)
                for a, b in ((i0, i1), (i1, i2), (i2, i0)):
                    inside &= sign * _area2(np.stack([np.broadcast_to(xy[a], pt.shape),
                                                      np.broadcast_to(xy[b], pt.shape), pt], 1)) >= 0
                if inside.any():
                    continue
            out.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            return None
    out.append(tuple(idx))
    return np.array(out, dtype=np.int64)


def _project(x: np.ndarray, Q: np.ndarray, q: np.ndarray):
    """The nearest points of the fitted quadric to points x (k, 3) (Newton steps along its gradient; rim radii),
    or why there are none within half a rim radius."""
    y = x.copy()
    for _ in range(30):
        val = np.einsum("ij,jk,ik->i", y, Q, y) + y @ q[6:9] + q[9]
        g = 2 * y @ Q + q[6:9]
        y = y - (val / np.maximum((g * g).sum(1), 1e-300))[:, None] * g
    val = np.einsum("ij,jk,ik->i", y, Q, y) + y @ q[6:9] + q[9]
    g = 2 * y @ Q + q[6:9]
    if not np.all(np.abs(val) / np.maximum(np.linalg.norm(g, axis=1), 1e-300) < 1e-3):
        return "the wall fitted around it does not span it"
    if np.max(np.linalg.norm(y - x, axis=1)) > 0.5:
        return "the wall fitted around it lies more than half a rim radius off the rim's plane"
    return y


def find_openings(mesh) -> tuple[list[Opening], int]:
    """Open ends (boundary loops), largest first, and the number of connected pieces (by shared vertices)."""
    import trimesh

    labels = np.full(len(mesh.vertices), -1)
    comps = trimesh.graph.connected_components(mesh.edges, nodes=np.arange(len(mesh.vertices)), min_len=1)
    for k, c in enumerate(comps):
        labels[c] = k
    out = []
    for e, vids in _boundary_loops(mesh):
        p = np.linalg.norm(mesh.vertices[e[:, 1]] - mesh.vertices[e[:, 0]], axis=1).sum()
        out.append((p, vids))
    out.sort(key=lambda x: -x[0])
    return [Opening(i, vids, mesh.vertices[vids].mean(axis=0), p / (2 * math.pi), int(labels[vids[0]]))
            for i, (p, vids) in enumerate(out)], len(comps)


def _vertex_graph(mesh):
    e = mesh.edges_unique
    w = mesh.edges_unique_length
    n = len(mesh.vertices)
    return coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()


def choose_route(loaded: LoadedMesh, start: int | None, end: int | None):
    """(opening A, opening B, geodesic distance field from A, graph)."""
    ops = loaded.openings
    fname = loaded.path
    if len(ops) == 0:
        raise InputError("the mesh is a closed surface (no openings): a catheter route needs two open ends. "
                         "Cut the vessel's inlet and outlet open (e.g. clip planes in a mesh editor) and "
                         "build again", file=fname)
    if len(ops) == 1:
        # one open end: the route runs through the lumen to where it closes (a blind end)
        loaded.repairs.append("one opening: the route follows the lumen from it to the closed end")
        return ops[0], None, None, None, _vertex_graph(loaded.mesh)
    for name, i in (("--from", start), ("--to", end)):
        if i is not None and not (0 <= i < len(ops)):
            raise InputError(f"opening {i} does not exist (the mesh has openings 0..{len(ops) - 1}; "
                             f"list them with `vascsim vessel openings`)", field=name)
    if start is not None and start == end:
        raise InputError("--from and --to must be different openings", field="--to")
    graph = _vertex_graph(loaded.mesh)
    if start is None or end is None:
        if loaded.component_count > 1 and (start is None and end is None):
            raise InputError(f"the mesh has {loaded.component_count} disconnected pieces; choose the route's "
                             f"openings with --from and --to (see `vascsim vessel openings`)", file=fname)
        cand = [o.index for o in ops]
        fixed = start if start is not None else end
        dist = {}
        for i in ([fixed] if fixed is not None else cand):
            d = dijkstra(graph, indices=ops[i].vertex_ids, min_only=True)
            for j in cand:
                if j != i:
                    dist[(i, j)] = float(np.min(d[ops[j].vertex_ids]))
        finite = {k: v for k, v in dist.items() if np.isfinite(v)}
        if not finite:
            raise InputError("no two openings are connected through the mesh", file=fname)
        a, b = max(finite, key=finite.get)
        if fixed is not None and end is None:
            start, end = fixed, b
        elif fixed is not None:
            start, end = b, fixed
        else:
            # by default the catheter enters at the wider end (access vessels are the larger ones)
            start, end = (a, b) if ops[a].radius_m >= ops[b].radius_m else (b, a)
    oa, ob = ops[start], ops[end]
    if np.linalg.norm(oa.centroid_m - ob.centroid_m) < 0.5 * min(oa.radius_m, ob.radius_m):
        # two rims around one centre: the outer and inner rim of one end of a thick-walled phantom
        inner = oa if oa.radius_m <= ob.radius_m else ob
        loaded.repairs.append(f"openings {start} and {end} are concentric rims of one end (a thick-walled phantom): "
                              f"the route follows the lumen from the inner rim ({inner.index}) to the closed end")
        return inner, None, None, None, graph
    da, pred, _ = dijkstra(graph, indices=ops[start].vertex_ids, min_only=True, return_predecessors=True)
    if not np.isfinite(np.min(da[ops[end].vertex_ids])):
        raise InputError(f"openings {start} and {end} lie on disconnected pieces of the mesh", file=fname)
    return ops[start], ops[end], da, pred, graph


def _loop_normal(mesh, op: Opening) -> np.ndarray:
    p = mesh.vertices[op.vertex_ids] - op.centroid_m
    n = np.linalg.svd(p, full_matrices=False)[2][-1]
    # point into the vessel: towards the vertices near the opening but off its plane
    near = mesh.vertices[np.linalg.norm(mesh.vertices - op.centroid_m, axis=1) < 3 * op.radius_m]
    if (near - op.centroid_m).mean(axis=0) @ n < 0:
        n = -n
    return n / np.linalg.norm(n)


def _march_centreline(mesh, slicer: Slicer, a: Opening, b: Opening | None) -> np.ndarray | None:
    """Centreline by marching cross-sections from opening A into the lumen until opening B.

    Used where the surface distance between the openings is short although the lumen between them is
    long (two ends that touch, as in a U-shaped arch whose ends lie in one base plane).
    """
    step = 0.3 * a.radius_m
    pts = [a.centroid_m]
    d = _loop_normal(mesh, a)
    p = a.centroid_m + step * d
    reach = 4.0 * max(a.radius_m, b.radius_m if b is not None else 0.0)
    misses = 0
    for _ in range(20000):
        sec = slicer.section(p, d, reach)
        if not sec.valid:
            # go straight on through short stretches without a clean loop (welded ends, bifurcations)
            misses += 1
            if misses * step > 2.0 * a.radius_m:
                break
            p = p + step * d
            continue
        c = sec.centroid_m
        new_d = c - pts[-1]
        nd = float(np.linalg.norm(new_d))
        if nd == 0 or (new_d / nd) @ d < 0.7:
            # the section's centre jumped sideways or back (a branch joins the lumen here): go straight on
            misses += 1
            if misses * step > 3.0 * a.radius_m:
                break
            p = p + step * d
            continue
        misses = 0
        d = 0.5 * d + 0.5 * new_d / nd
        d /= np.linalg.norm(d)
        pts.append(c)
        if b is not None and len(pts) > 8 and np.linalg.norm(c - b.centroid_m) < 1.5 * b.radius_m:
            break
        p = c + step * d
    if b is None:  # a blind end: the lumen ends where the sections stop
        return np.array(pts) if arc_length(np.array(pts))[-1] > 4.0 * a.radius_m else None
    if np.linalg.norm(pts[-1] - b.centroid_m) > 2.0 * max(b.radius_m, step):
        return None
    pts.append(b.centroid_m)
    return np.array(pts)


def _smooth(points: np.ndarray, spacing: float, smooth_m: float) -> np.ndarray:
    s = arc_length(points)
    keep = np.concatenate([[True], np.diff(s) > 1e-12])
    points, s = points[keep], s[keep]
    k = min(3, len(points) - 1)
    tck, _ = splprep(points.T, u=s / s[-1], s=len(points) * smooth_m ** 2, k=k)
    dense = np.array(splev(np.linspace(0, 1, max(200, 4 * len(points))), tck)).T
    dense[0], dense[-1] = points[0], points[-1]
    count = max(16, int(math.ceil(arc_length(dense)[-1] / spacing)) + 1)
    return resample_uniform(dense, count)[1]


def _other_branches(tree, route_pts: np.ndarray, lumen) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments (A, B) of the tree's centrelines that the route does not follow, and their lumen radii.

    Medial paths through one lumen run together (within a few voxels); a tree point farther from the route's
    centreline than SIBLING_FACTOR times the larger of its own lumen radius and SIBLING_OWN_FACTOR x the route's
    (at the nearest route point) lies on another branch."""
    from scipy.spatial import cKDTree

    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    if tree is None or not tree.branches:
        return empty
    dense = resample_uniform(route_pts, max(50, int(arc_length(route_pts)[-1] / (0.25 * lumen.pitch))))[1]
    kd = cKDTree(dense)
    route_r = robust_radius(dense, lumen)
    A, B, R = [], [], []
    for br in tree.branches:
        p = br["points_m"]
        if len(p) < 2:
            continue
        if len(p) >= 5:
            sm = np.stack([np.convolve(np.pad(p[:, j], 2, mode="edge"), np.ones(5) / 5, mode="valid")
                           for j in range(3)], 1)
            sm[0], sm[-1] = p[0], p[-1]
            p = sm
        rq = np.maximum(robust_radius(p, lumen), 0.5 * lumen.pitch)
        d, ii = kd.query(p)
        other = d > np.maximum(2.5 * lumen.pitch, SIBLING_FACTOR * np.maximum(rq, SIBLING_OWN_FACTOR * route_r[ii]))
        ok = other[:-1] & other[1:]
        A.append(p[:-1][ok])
        B.append(p[1:][ok])
        R.append(0.5 * (rq[:-1] + rq[1:])[ok])
    if not A:
        return empty
    return np.concatenate(A), np.concatenate(B), np.concatenate(R)


def robust_radius(pts: np.ndarray, lumen) -> np.ndarray:
    """The lumen radius D along a path (K, 3), median-filtered over RADIUS_WINDOW x the path's median D of arc
    length: D is the distance to the nearest wall voxel, so one vertex poking into the lumen (mesh noise) takes
    it down at a point; the median keeps the tube's radius (m, (K,))."""
    r = lumen.radius_at(pts)
    if len(pts) < 3:
        return r
    ds = float(arc_length(pts)[-1]) / (len(pts) - 1)
    k = int(round(RADIUS_WINDOW * float(np.median(r)) / max(ds, 1e-12)))
    k = min(k + (k + 1) % 2, len(pts) - (len(pts) + 1) % 2)
    if k < 3:
        return r
    from scipy.ndimage import median_filter

    return median_filter(r, size=k, mode="nearest")


def _hermite(pa, ta, pb, tb, u):
    """Cubic Hermite curve from pa (tangent ta) to pb (tangent tb) at parameters u (k,) in [0, 1]: (k, 3)."""
    u = u[:, None]
    return ((2 * u**3 - 3 * u**2 + 1) * pa + (u**3 - 2 * u**2 + u) * ta + (-2 * u**3 + 3 * u**2) * pb
            + (u**3 - u**2) * tb)


def _route_junctions(dense: np.ndarray, tree) -> list[tuple[np.ndarray, float]]:
    """(point, radius) of the tree's junctions within 1.5 junction radii of the route ``dense`` (K, 3)."""
    out = []
    for j in (tree.junctions if tree is not None else []):
        if np.min(np.linalg.norm(dense - j["point_m"], axis=1)) <= 1.5 * j["radius_m"]:
            out.append((np.asarray(j["point_m"], dtype=np.float64), float(j["radius_m"])))
    return out


def _bridge_line(dense: np.ndarray, tree) -> np.ndarray:
    """The route (K, 3) as the owner rule sees it: around each junction on it, from ZONE_BEFORE junction radii
    before to ZONE_AFTER past the route's nearest point, the cubic Hermite curve between the ends of that stretch
    (the route's own tangents there, scaled by the stretch's length). Outside the zones the route itself."""
    sd = arc_length(dense)
    line = dense.copy()

    def at(x):
        return np.array([np.interp(x, sd, dense[:, j]) for j in range(3)])

    for pj, rj in _route_junctions(dense, tree):
        i = int(np.argmin(np.linalg.norm(dense - pj, axis=1)))
        a, b = max(sd[i] - ZONE_BEFORE * rj, 0.0), min(sd[i] + ZONE_AFTER * rj, sd[-1])
        inside = (sd > a) & (sd < b)
        if b - a <= 0 or inside.sum() < 2:
            continue
        h, L = 0.25 * rj, b - a
        ta, tb = at(a) - at(a - h), at(b + h) - at(b)
        if not (np.linalg.norm(ta) > 0 and np.linalg.norm(tb) > 0):
            continue          # a zone at the route's very end: keep the route
        ta, tb = ta / np.linalg.norm(ta) * L, tb / np.linalg.norm(tb) * L
        line[inside] = _hermite(at(a), ta, at(b), tb, (sd[inside] - a) / L)
    return line


class _BranchSlicer:
    """Sections of the route's own lumen (Slicer.section with an owner rule).

    A wall point belongs to the branch whose centreline is nearest in units of that branch's lumen radius,
    d / r (the tube function by which VMTK groups a surface into branches): the route's centreline or one of
    the other branches' (``others``: segments A, B and radii R from ``_other_branches``)."""

    def __init__(self, slicer: Slicer, others, lumen, route_pts=None, tree=None):
        from scipy.spatial import cKDTree

        self.slicer, self.lumen, self.tree = slicer, lumen, tree
        self.active = lumen is not None and len(others[0]) > 0 and route_pts is not None
        if self.active:
            A, B, R = others
            self.other_pts = np.concatenate([A, 0.5 * (A + B)])
            self.other_r = np.concatenate([R, R])
            self.kd_other = cKDTree(self.other_pts)
            self.set_route(route_pts, lumen)

    def bridge(self, zones, s_route) -> bool:
        """Raise the route's radius inside each zone [start, end] (depths, m) to at least the straight line between
        the radii one lumen radius before and after it and, past each junction on the route inside the zone, to
        at least the smooth step (cubic, level at both ends) from the route's radius at the junction down to the
        radius after the zone: there the route leaves the junction near the carina, where D falls steeply and
        both mesh noise and the medial path's wander take it down (docs/geometry.md, "Noise"). False if nothing
        changed."""
        if not self.active:
            return False
        sd = arc_length(self.dense)
        r = self.route_r.copy()
        js = [float(sd[int(np.argmin(np.linalg.norm(self.dense - pj, axis=1)))])
              for pj, _ in _route_junctions(self.dense, self.tree)]
        for z0, z1 in zones:
            r0 = float(np.interp(z0, sd, self.route_r))
            a, b = z0 - r0, z1 + float(np.interp(z1, sd, self.route_r))
            ra, rb = float(np.interp(a, sd, self.route_r)), float(np.interp(b, sd, self.route_r))
            inside = (sd > a) & (sd < b)
            r[inside] = np.maximum(r[inside], ra + (rb - ra) * (sd[inside] - a) / max(b - a, 1e-12))
            for sj in js:
                if a < sj < b:
                    rj = float(np.interp(sj, sd, self.route_r))
                    past = (sd > sj) & (sd < b)
                    u = (sd[past] - sj) / (b - sj)
                    r[past] = np.maximum(r[past], rj + (rb - rj) * (3 * u ** 2 - 2 * u ** 3))
        changed = not np.array_equal(r, self.route_r)
        self.route_r = r
        return changed

    def set_route(self, route_pts, lumen):
        from scipy.spatial import cKDTree

        if not self.active:
            return
        dense = resample_uniform(route_pts, max(50, int(arc_length(route_pts)[-1] / (0.5 * lumen.pitch))))[1]
        self.route_r = np.maximum(robust_radius(dense, lumen), 0.5 * lumen.pitch)
        self.dense = dense
        self.kd_route = cKDTree(_bridge_line(dense, self.tree))

    def owner(self, x):
        d_own, i = self.kd_route.query(x)
        d_oth, j = self.kd_other.query(x, k=4)
        own = d_own / self.route_r[i]
        oth = np.min(d_oth / self.other_r[j], axis=1)
        return own <= oth

    def section(self, p, t, reach):
        if not self.active:
            return self.slicer.section(p, t, reach)
        own = float(self.route_r[self.kd_route.query(np.asarray(p))[1]]) + 0.5 * self.lumen.pitch
        return self.slicer.section(p, t, reach, self.owner, own)


def _tangents(pts: np.ndarray) -> np.ndarray:
    """Unit tangents (M, 3) of a polyline by central differences in arc length."""
    d = np.gradient(pts, arc_length(pts), axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)


def _curvature(pts: np.ndarray) -> np.ndarray:
    """|dT/ds| (1/m) of a polyline, by central differences (vectorised)."""
    s = arc_length(pts)
    d = np.gradient(pts, s, axis=0)
    t = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    return np.linalg.norm(np.gradient(t, s, axis=0), axis=1)


CURVATURE_SCALE = 1.0   # the curvature's smoothing width, in lumen radii (docs/geometry.md, "Curvature")
CENTROID_OFFSET = 0.1   # a section centroid corrects the route's curvature only within this many radii of it


def _route_frames(pts: np.ndarray, s: np.ndarray, bslicer, reach: float, r_typ: float):
    """Bishop frames and curvatures (1/m) of the route ``pts`` (M, 3).

    The route is a smoothing spline, which may wander from the true centreline by up to its tolerance in
    waves a few radii long (100 um over 17 mm on a 3 mm tube: 14 1/m of false curvature); the centroids of
    its (branch-cut) cross-sections lie on the centreline to a few um. So the curvature is that of the
    centroids, after a Gaussian of CURVATURE_SCALE lumen radii in arc length (``core.frames.bishop_frames``
    with ``smooth_m``). Where a section is not a clean loop around the point (a branch zone) or its centroid
    is more than CENTROID_OFFSET radii off the route (a tight bend the curvature limit has eased on purpose:
    there the curvature must be the route's own), the offset is interpolated from the nearest clean ones."""
    t = _tangents(pts)
    off = np.full(pts.shape, np.nan)
    off[0] = off[-1] = 0.0
    # the offsets vary over radii, not samples: a section every half radius is enough (sigma is one radius)
    every = max(1, int(0.5 * r_typ / max(float(s[-1]) / max(len(pts) - 1, 1), 1e-12)))
    for k in range(1, len(pts) - 1, every):
        sec = bslicer.section(pts[k], t[k], reach)
        if sec.valid and np.linalg.norm(sec.centroid_m - pts[k]) < CENTROID_OFFSET * math.sqrt(sec.area_m2 / math.pi):
            off[k] = sec.centroid_m - pts[k]
    ok = np.isfinite(off[:, 0])
    for j in range(3):
        off[~ok, j] = np.interp(s[~ok], s[ok], off[ok, j])
    return bishop_frames(pts, s, smooth_m=CURVATURE_SCALE * r_typ, curve_m=pts + off)


def _limit_curvature(pts: np.ndarray, radius_m: np.ndarray, spacing: float, max_ratio: float = 1.0,
                     iterations: int = 300) -> tuple[np.ndarray, int]:
    """Smooth locally (Laplacian, ends fixed) where curvature * lumen radius exceeds ``max_ratio``.

    Returns the points and the number of passes that changed something."""
    passes = 0
    w = max(2, int(round(float(np.max(radius_m)) / spacing)))
    for _ in range(iterations):
        bad = _curvature(pts) * radius_m > max_ratio
        bad[[0, -1]] = False
        if not bad.any():
            break
        grow = np.convolve(bad.astype(float), np.ones(2 * w + 1), mode="same") > 0
        grow[[0, -1]] = False
        lap = 0.5 * (pts[:-2] + pts[2:]) - pts[1:-1]
        pts = pts.copy()
        pts[1:-1][grow[1:-1]] += 0.5 * lap[grow[1:-1]]
        passes += 1
    return resample_uniform(pts, len(pts))[1], passes


def lumen_openings(loaded: LoadedMesh) -> list[Opening]:
    """The openings that end the lumen: of two concentric rims (a thick-walled phantom's end) the inner one."""
    ops = loaded.openings
    drop = set()
    for i, a in enumerate(ops):
        for b in ops[i + 1:]:
            if np.linalg.norm(a.centroid_m - b.centroid_m) < 0.5 * min(a.radius_m, b.radius_m):
                drop.add(a.index if a.radius_m > b.radius_m else b.index)
    return [o for o in ops if o.index not in drop]


def _length_graph(lumen):
    """The lumen's 26-connected voxel graph weighted by step length (m)."""
    vox, ids = lumen.vox, lumen.ids
    rows, cols, w = [], [], []
    for off in [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]:
        nb = vox + off
        ok = np.all((nb >= 0) & (nb < np.array(lumen.shape)), axis=1)
        a = np.flatnonzero(ok)
        b = ids[tuple(nb[ok].T)]
        a, b = a[b >= 0], b[b >= 0]
        rows.append(a)
        cols.append(b)
        w.append(np.full(len(a), math.sqrt(sum(x * x for x in off)) * lumen.pitch))
    r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    n = len(vox)
    return coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                      shape=(n, n)).tocsr()


def closed_ends(lumen, k: int, max_ends: int = 8, reach: float = BLIND_REACH) -> list[Opening]:
    """The lumen's closed (blind) ends seen from its opening k, farthest first: the voxel farthest from the
    opening along the lumen, then repeatedly the voxel farthest from the paths found so far while it lies more
    than ``reach`` x the lumen radius where it leaves them (a stub, not the wall of the tube). As openings
    (index from len(lumen.openings)), vertex_ids empty, radius the distance-field radius there."""
    g = _length_graph(lumen)
    n0 = lumen.opening_node(k)
    if n0 < 0:
        return []
    ends, tree_nodes = [], [n0]
    for _ in range(max_ends):
        d, pred, src = dijkstra(g, indices=tree_nodes, min_only=True, return_predecessors=True)
        d[~np.isfinite(d)] = -1.0
        far = int(np.argmax(d))
        attach = float(lumen.dist[tuple(lumen.vox[src[far]])])
        if d[far] <= 0 or (ends and d[far] <= reach * max(attach, lumen.pitch)):
            break
        path = [far]
        while pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        tree_nodes = sorted(set(tree_nodes) | set(path))
        # the end of the medial path: the first point back from the far voxel whose inscribed sphere reaches it
        pc = lumen.voxel_centre(lumen.vox[path])
        back = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pc, axis=0), axis=1))])
        dd = lumen.dist[tuple(lumen.vox[path].T)]
        i = int(np.argmax(back >= dd)) if np.any(back >= dd) else len(path) - 1
        ends.append(Opening(-1, np.zeros(0, dtype=np.int64), pc[i], max(float(dd[i]), lumen.pitch), 0))
    return ends


def blind_lumen(loaded: LoadedMesh, a: Opening):
    """(Lumen of the openings that end it with opening a first, its closed ends as openings 1..k after the real
    ones) for a route from a to a closed end; the lumen's openings are [a, closed ends...]."""
    from vascsim.geometry.lumen import Lumen

    mesh = loaded.mesh
    lumen = Lumen(mesh.vertices, mesh.faces, [a])
    if not lumen.inside.any():
        return lumen, []
    if lumen.orient():
        mesh.invert()
        loaded.repairs.append("normals pointed inward: flipped them")
    ends = closed_ends(lumen, 0)
    for j, o in enumerate(ends):
        o.index = 1 + j
        lumen.openings.append(o)
        lumen.opening_voxels.append(lumen._index(o.centroid_m[None]))
    return lumen, ends


def blind_tree_lines(loaded: LoadedMesh) -> list[str]:
    """``vessel tree`` where the lumen has one open end (one opening, or the two concentric rims of a thick-walled
    phantom): the route from it to its closed end, the closed side ends found, and the widenings along it."""
    model = build_vessel(loaded.path, loaded=loaded)
    ends = lumen_openings(loaded)
    a = model.build["from_opening"]
    out = [f"openings ({len(loaded.openings)}; the lumen's only open end: opening {a}"
           + (", the inner of two concentric rims)" if len(ends) < len(loaded.openings) else ")")]
    out += ["  " + o.describe() + ("  inlet" if o.index == a else "") for o in loaded.openings]
    out.append(f"one branch: opening {a} -> its closed end, length {model.route_length_m * 1e3:.2f} mm "
               f"({model.build['method']})")
    ce = [c for c in model.build.get("closed_ends", []) if not c["route_end"]]
    if ce:
        out.append(f"closed side ends ({len(ce)}; their lumens are cut off the route's sections)")
        for k, c in enumerate(ce):
            x = np.array(c["point_m"]) * 1e3
            out.append(f"  {k:3d}  centre ({x[0]:9.3f}, {x[1]:9.3f}, {x[2]:9.3f}) mm  radius {c['radius_m'] * 1e3:6.3f} mm")
    w = model.build.get("widenings", [])
    if w:
        out.append(f"widenings or side openings along it, not cut ({len(w)} of {model.segment_count} segments: "
                   f"wall farther than {WIDENING_FACTOR:g} x the segment's equal-area radius)")
        for x in w:
            i = x["segment"]
            d0 = model.segment_start_m[i] * 1e3
            out.append(f"  segment {i:3d}  depth {d0:7.1f}-{d0 + model.segment_length_m[i] * 1e3:7.1f} mm  wall up to "
                       f"{x['max_wall_distance_m'] * 1e3:6.2f} mm from the route ({x['max_wall_distance_over_radius']:.2f} x "
                       f"radius {x['radius_m'] * 1e3:.2f} mm)")
    return out


def pick_inlet(loaded: LoadedMesh) -> int | None:
    """The inlet: the widest opening; among openings within 2% of the widest, the one farthest from the
    centre of the other openings (the root of the tree rather than one of its leaves)."""
    ops = loaded.openings
    if not ops:
        return None
    rmax = max(o.radius_m for o in ops)
    cand = [o.index for o in ops if o.radius_m >= 0.98 * rmax]
    if len(cand) == 1 or len(ops) < 3:
        return cand[0]
    c = np.array([o.centroid_m for o in ops])

    def isolation(i):
        return float(np.linalg.norm(c[i] - np.delete(c, i, axis=0).mean(axis=0)))

    return max(cand, key=isolation)


def build_vessel(mesh_path: str | Path, *, units: str | None = None, segment_count: int | None = 30,
                 segment_length_m: float | None = None, start: int | None = None, end: int | None = None,
                 refine_iterations: int = 3, name: str | None = None, progress=None,
                 loaded: LoadedMesh | None = None) -> VesselModel:
    """Build a segmented vessel model along one route of a surface mesh (or of an already loaded one)."""
    if loaded is None:
        loaded = load_mesh(mesh_path, units)
    mesh = loaded.mesh
    lumen = tree = None
    inlet = pick_inlet(loaded)
    if len(loaded.openings) >= 2 and loaded.component_count == 1 and start is None and end is None:
        start = inlet          # the default route starts at the inlet
    a, b, _, _, _ = choose_route(loaded, start, end)
    closed = None
    if b is None:
        r_typ = a.radius_m
        # the lumen from the opening to its farthest closed end; the other closed ends (side branches that end
        # blind, as in a phantom) are the tree's other leaves, so their lumens are cut off the route's sections
        lumen, closed = blind_lumen(loaded, a)
        raw = lumen.path(0, 1) if closed else None
        if raw is not None and arc_length(raw)[-1] > 4.0 * a.radius_m:
            tree = lumen.tree(0)
            method = "distance-field medial path to the closed end + branch-cut perpendicular sections"
        else:
            lumen = tree = closed = None
            marched = _march_centreline(mesh, Slicer(mesh.vertices, mesh.faces, mesh.face_normals,
                                                     mesh.face_adjacency), a, None)
            if marched is None:
                raise InputError(f"could not follow the lumen from opening {a.index} to its closed end: "
                                 f"no tube-like part", file=loaded.path)
            raw = marched
            method = "marching sections + perpendicular sections"
    else:
        from vascsim.geometry.lumen import Lumen

        r_typ = float(np.median([a.radius_m, b.radius_m]))
        lumen = Lumen(mesh.vertices, mesh.faces, loaded.openings)
        if lumen.orient():   # (the lumen keeps its own copy of the faces and knows their orientation)
            mesh.invert()
            loaded.repairs.append("normals pointed inward: flipped them")
        raw = lumen.path(a.index, b.index) if lumen.inside.any() else None
        first = lumen.pitch
        while raw is None and lumen.inside.any() and float(np.prod(lumen.shape)) * 8 <= MAX_VOXELS_RETRY:
            # a lumen narrower than about two voxels breaks the voxel graph: halve the pitch (within budget)
            finer = Lumen(mesh.vertices, mesh.faces, loaded.openings, pitch_m=lumen.pitch / 2)
            finer.orientation = lumen.orientation
            lumen = finer
            raw = lumen.path(a.index, b.index) if lumen.inside.any() else None
            if raw is not None:
                loaded.repairs.append(f"no voxel path at a {1e3 * first:.3f} mm pitch (a narrow lumen): "
                                      f"used {1e3 * lumen.pitch:.3f} mm")
        if raw is None or arc_length(raw)[-1] < 2.0 * max(a.radius_m, b.radius_m):
            raise InputError(f"could not follow the lumen from opening {a.index} to opening {b.index}: no "
                             f"tube-like part (or a lumen narrower than {1e3 * lumen.pitch:.3f} mm, the finest "
                             f"voxels tried)", file=loaded.path)
        if loaded.component_count == 1:
            # the tree from the route's own start: every other opening's path leaves the route at a junction
            # on it (also where loops close, which the inlet's shortest-path tree may not pass)
            tree = lumen.tree(a.index)
        method = "distance-field medial path + branch-cut perpendicular sections"

    spacing = max(r_typ / 2.0, arc_length(raw)[-1] / 400.0)
    pts = _smooth(raw, spacing, 0.1 * r_typ)
    if lumen is None or closed is not None:
        fc = mesh.triangles_center
        near = pts[np.argmin(((fc[:, None, :] - pts[None, ::max(1, len(pts) // 200), :]) ** 2).sum(-1), axis=1)
                   * max(1, len(pts) // 200)]
        if np.sum(np.einsum("ij,ij->i", mesh.face_normals, fc - near)) < 0:
            mesh.invert()
            loaded.repairs.append("normals pointed inward: flipped them")
    slicer = Slicer(mesh.vertices, mesh.faces, mesh.face_normals, mesh.face_adjacency)
    others = _other_branches(tree, pts, lumen) if lumen is not None else (np.zeros((0, 3)),) * 2 + (np.zeros(0),)
    bslicer = _BranchSlicer(slicer, others, lumen, pts, tree)
    reach = 6.0 * max(o.radius_m for o in loaded.openings)
    for _ in range(refine_iterations):
        t = _tangents(pts)
        new = pts.copy()
        for k in range(1, len(pts) - 1):
            sec = bslicer.section(pts[k], t[k], reach)
            # a centroid far off the point is a section through a branch zone: keep the point there
            if sec.valid and (RECENTRE_CUT or not sec.clipped) and \
                    np.linalg.norm(sec.centroid_m - pts[k]) < 0.3 * math.sqrt(sec.area_m2 / math.pi):
                new[k] = sec.centroid_m
        pts = _smooth(new, spacing, 0.02 * r_typ)
        bslicer.set_route(pts, lumen)
    curvature_passes = 0
    if lumen is not None:
        dense = resample_uniform(pts, max(len(pts), int(arc_length(pts)[-1] / (0.1 * r_typ))))[1]
        pts, curvature_passes = _limit_curvature(dense, np.maximum(lumen.radius_at(dense), 0.5 * lumen.pitch),
                                                 float(arc_length(dense)[-1]) / (len(dense) - 1))
        bslicer.set_route(pts, lumen)
    s = arc_length(pts)
    length = float(s[-1])
    if segment_length_m is not None:
        if not (segment_length_m > 0):
            raise InputError("segment length must be positive", field="--segment-length-m")
        segment_count = max(2, int(round(length / segment_length_m)))
    if segment_count is None or segment_count < 2:
        raise InputError(f"need at least 2 segments, got {segment_count}", field="--segments")
    t, n, bn, k1, k2 = _route_frames(pts, s, bslicer, reach, r_typ)
    # cross-sections at sub-samples of each segment (midpoint rule for the mean area)
    edges = np.linspace(0.0, length, segment_count + 1)
    seg_len = length / segment_count
    # fine sub-samples: the midpoint rule must resolve sudden steps of the radius inside a segment
    step = max(0.05 * r_typ, length / 1000.0)
    sub = max(4, int(math.ceil(seg_len / step)))
    q = ((np.arange(segment_count)[:, None] + (np.arange(sub)[None, :] + 0.5) / sub) * seg_len).ravel()
    qp = np.stack([np.interp(q, s, pts[:, j]) for j in range(3)], 1)
    qt = np.stack([np.interp(q, s, t[:, j]) for j in range(3)], 1)
    area = np.full(q.shape, np.nan)
    wall_max = np.full(q.shape, np.nan)
    clipped = np.zeros(q.shape, dtype=bool)
    todo = np.arange(len(q))
    for rnd in range(2):
        for k in todo:
            sec = bslicer.section(qp[k], qt[k], reach)
            area[k], wall_max[k], clipped[k] = np.nan, np.nan, False
            if sec.valid:
                area[k] = sec.area_m2
                wall_max[k] = np.nan if sec.clipped else sec.max_wall_distance_m   # (a cut section is handled)
                clipped[k] = sec.clipped > 0
            if progress is not None and rnd == 0:
                progress(k + 1, len(q))
        # branch zones (runs of cut or unclosed sections): the route's own radius in the owner rule is bridged
        # across each zone from the radius just outside it, where mesh noise barely moves it (the distance field
        # inside a zone dips wherever the route nears a rough carina); then the zone's sections again
        zones = _runs(q, clipped | ~np.isfinite(area)) if bslicer.active and ZONE_BRIDGE else []
        if rnd or not zones or not bslicer.bridge(zones, s):
            break
        todo = np.flatnonzero(np.any([(q >= z0 - 2 * r_typ) & (q <= z1 + 2 * r_typ) for z0, z1 in zones], axis=0))
    ok = np.isfinite(area)
    if ok.mean() < 0.5:
        raise InputError(f"only {ok.mean():.0%} of the cross-sections along the route are closed loops around "
                         f"the centreline: no tube-like part along the route from opening {a.index}",
                         file=loaded.path)
    unclosed = {"count": int((~ok).sum()), "of": int(len(q)), "depth_ranges_m": _runs(q, ~ok)}
    if not ok.all():
        area[~ok] = np.interp(q[~ok], q[ok], area[ok])
        loaded.repairs.append(
            f"{int((~ok).sum())} of {len(q)} cross-sections were not closed loops around the centreline, at depths "
            + ", ".join(f"{x * 1e3:.1f}-{y * 1e3:.1f} mm" for x, y in unclosed["depth_ranges_m"])
            + ": their areas are interpolated between the closed (branch-cut) sections on either side")
    mean_area = area.reshape(segment_count, sub).mean(axis=1)
    radius = np.sqrt(mean_area / math.pi)
    widenings = _widenings(wall_max.reshape(segment_count, sub), radius)
    if widenings:
        loaded.repairs.append(
            "widening or side opening not cut at segment(s) " + ", ".join(str(w["segment"]) for w in widenings)
            + f": the wall lies more than {WIDENING_FACTOR:g} x the equal-area radius from the route there (max "
            + ", ".join(f"{w['max_wall_distance_over_radius']:.2f}" for w in widenings)
            + " x); their radii average over it (build.widenings)")
    build = {"segment_count": segment_count, "segment_length_m": seg_len,
             "from_opening": a.index, "to_opening": None if b is None else b.index,
             "samples_per_segment": sub, "refine_iterations": refine_iterations,
             "repairs": loaded.repairs, "method": method, "unclosed_sections": unclosed,
             "radius_convention": "branch_cut_section_area", "curvature_smoothing_m": CURVATURE_SCALE * r_typ,
             "branch_cut_sections": {"count": int(clipped.sum()), "depth_ranges_m": _runs(q, clipped)},
             "wall_holes": loaded.holes, "widenings": widenings}
    route = None
    if lumen is not None:
        wall = lumen.wall_distance(pts)
        rc = 1.0 / np.maximum(np.hypot(k1, k2), 1e-12)
        rl = np.maximum(lumen.radius_at(pts), 1e-12)
        inner = slice(1, len(pts) - 1)
        build["lumen_check"] = {"voxel_pitch_m": lumen.pitch,
                                "min_wall_distance_m": float(wall[inner].min()),
                                "min_curvature_radius_m": float(rc[inner].min()),
                                "min_curvature_radius_over_lumen_radius": float((rc / rl)[inner].min()),
                                "curvature_limit_passes": curvature_passes}
        if closed is None:
            route = _route_record(loaded, a, b, inlet, tree, pts, s)
        else:
            build["closed_ends"] = [{"point_m": [float(x) for x in o.centroid_m], "radius_m": float(o.radius_m),
                                     "route_end": k == 0} for k, o in enumerate(closed)]
    model = VesselModel(edges[:-1], np.full(segment_count, seg_len), radius, s, pts, t, n, bn, k1, k2,
                        name=name or Path(mesh_path).stem,
                        source={"mesh_sha256": loaded.sha256, "mesh_file": Path(mesh_path).name,
                                "units": loaded.units},
                        build=build, route=route)
    return model


def _widenings(wall_max: np.ndarray, radius: np.ndarray) -> list[dict]:
    """Segments whose farthest wall point from the route, in the section planes not branch-cut, exceeds
    WIDENING_FACTOR x their equal-area radius: a widening, a pouch or a side opening that no branch cut removed.
    wall_max: (N, sub) per sub-sample (NaN where no closed section or a cut one)."""
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        top = np.nanmax(wall_max, axis=1)
    for i, (w, r) in enumerate(zip(top, radius)):
        if np.isfinite(w) and w > WIDENING_FACTOR * r:
            out.append({"segment": i, "max_wall_distance_m": float(w), "radius_m": float(r),
                        "max_wall_distance_over_radius": float(w / r)})
    return out


def _runs(q: np.ndarray, mask: np.ndarray) -> list[list[float]]:
    """[start, end] depths of the runs where mask holds."""
    out = []
    i = 0
    while i < len(mask):
        if mask[i]:
            j = i
            while j + 1 < len(mask) and mask[j + 1]:
                j += 1
            out.append([float(q[i]), float(q[j])])
            i = j + 1
        else:
            i += 1
    return out


def _route_record(loaded, a, b, inlet, tree, pts, s) -> dict:
    """The route's openings and the depths of the junctions on it (where the paths from the route's start to
    the other openings leave the route; within 1.5 junction radii of the centreline)."""
    junctions = []
    if tree is not None:
        for k, j in enumerate(tree.junctions):
            d = np.linalg.norm(pts - j["point_m"], axis=1)
            i = int(np.argmin(d))
            if d[i] <= max(j["radius_m"], 1e-9) * 1.5:
                junctions.append({"junction": k, "depth_m": float(s[i]), "radius_m": float(j["radius_m"]),
                                  "point_m": [float(x) for x in j["point_m"]]})
    junctions.sort(key=lambda x: x["depth_m"])
    return {"from_opening": a.index, "to_opening": b.index, "inlet_opening": inlet,
            "opening_count": len(loaded.openings), "junctions": junctions}
