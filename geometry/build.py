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
MAX_VOXELS_RETRY = 3.2e7   # the finer grid's budget when the first finds no path
MIN_EXTENT_M, MAX_EXTENT_M = 1.0e-3, 1.0   # plausible vessel mesh sizes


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
    if units not in (None, "m", "mm"):
        raise InputError(f"units must be 'm' or 'mm', got {units!r}", field="--units")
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
    if units is None:
        units = "mm" if ext > 2.0 else "m"
        repairs.append(f"units not given: extents {ext:.4g} look like {units} (pass --units to be explicit)")
    scale = 1e-3 if units == "mm" else 1.0
    ext_m = ext * scale
    if not (MIN_EXTENT_M <= ext_m <= MAX_EXTENT_M):
        other = "mm" if units == "m" else "m"
        raise InputError(f"largest extent is {ext_m:.4g} m with --units {units}, not a plausible vessel "
                         f"({MIN_EXTENT_M:g}..{MAX_EXTENT_M:g} m): is the mesh in {other}?", file=fname)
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
    centreline than SIBLING_FACTOR times its own lumen radius lies on another branch."""
    from scipy.spatial import cKDTree

    empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    if tree is None or not tree.branches:
        return empty
    dense = resample_uniform(route_pts, max(50, int(arc_length(route_pts)[-1] / (0.25 * lumen.pitch))))[1]
    kd = cKDTree(dense)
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
        d, _ = kd.query(p)
        rq = np.maximum(lumen.radius_at(p), 0.5 * lumen.pitch)
        other = d > np.maximum(2.5 * lumen.pitch, SIBLING_FACTOR * rq)
        ok = other[:-1] & other[1:]
        A.append(p[:-1][ok])
        B.append(p[1:][ok])
        R.append(0.5 * (rq[:-1] + rq[1:])[ok])
    if not A:
        return empty
    return np.concatenate(A), np.concatenate(B), np.concatenate(R)


class _BranchSlicer:
    """Sections of the route's own lumen (Slicer.section with an owner rule).

    A wall point belongs to the branch whose centreline is nearest in units of that branch's lumen radius,
    d / r (the tube function by which VMTK groups a surface into branches): the route's centreline or one of
    the other branches' (``others``: segments A, B and radii R from ``_other_branches``)."""

    def __init__(self, slicer: Slicer, others, lumen, route_pts=None):
        from scipy.spatial import cKDTree

        self.slicer, self.lumen = slicer, lumen
        self.active = lumen is not None and len(others[0]) > 0 and route_pts is not None
        if self.active:
            A, B, R = others
            self.other_pts = np.concatenate([A, 0.5 * (A + B)])
            self.other_r = np.concatenate([R, R])
            self.kd_other = cKDTree(self.other_pts)
            self.set_route(route_pts, lumen)

    def set_route(self, route_pts, lumen):
        from scipy.spatial import cKDTree

        if not self.active:
            return
        dense = resample_uniform(route_pts, max(50, int(arc_length(route_pts)[-1] / (0.5 * lumen.pitch))))[1]
        self.route_r = np.maximum(lumen.radius_at(dense), 0.5 * lumen.pitch)
        self.kd_route = cKDTree(dense)

    def owner(self, x):
        d_own, i = self.kd_route.query(x)
        d_oth, j = self.kd_other.query(x, k=4)
        own = d_own / self.route_r[i]
        oth = np.min(d_oth / self.other_r[j], axis=1)
        return own <= oth

    def section(self, p, t, reach):
        if not self.active:
            return self.slicer.section(p, t, reach)
        own = float(self.lumen.radius_at(np.asarray(p)[None])[0]) + 0.5 * self.lumen.pitch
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
    if b is None:
        r_typ = a.radius_m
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
    if lumen is None:
        fc = mesh.triangles_center
        near = pts[np.argmin(((fc[:, None, :] - pts[None, ::max(1, len(pts) // 200), :]) ** 2).sum(-1), axis=1)
                   * max(1, len(pts) // 200)]
        if np.sum(np.einsum("ij,ij->i", mesh.face_normals, fc - near)) < 0:
            mesh.invert()
            loaded.repairs.append("normals pointed inward: flipped them")
    slicer = Slicer(mesh.vertices, mesh.faces, mesh.face_normals, mesh.face_adjacency)
    others = _other_branches(tree, pts, lumen) if lumen is not None else (np.zeros((0, 3)),) * 2 + (np.zeros(0),)
    bslicer = _BranchSlicer(slicer, others, lumen, pts)
    reach = 6.0 * max(o.radius_m for o in loaded.openings)
    for _ in range(refine_iterations):
        t = _tangents(pts)
        new = pts.copy()
        for k in range(1, len(pts) - 1):
            sec = bslicer.section(pts[k], t[k], reach)
            # a centroid far off the point is a section through a branch zone: keep the point there
            if sec.valid and np.linalg.norm(sec.centroid_m - pts[k]) < 0.3 * math.sqrt(sec.area_m2 / math.pi):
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
    clipped = np.zeros(q.shape, dtype=bool)
    for k in range(len(q)):
        sec = bslicer.section(qp[k], qt[k], reach)
        if sec.valid:
            area[k] = sec.area_m2
            clipped[k] = sec.clipped > 0
        if progress is not None:
            progress(k + 1, len(q))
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
    build = {"segment_count": segment_count, "segment_length_m": seg_len,
             "from_opening": a.index, "to_opening": None if b is None else b.index,
             "samples_per_segment": sub, "refine_iterations": refine_iterations,
             "repairs": loaded.repairs, "method": method, "unclosed_sections": unclosed,
             "radius_convention": "branch_cut_section_area", "curvature_smoothing_m": CURVATURE_SCALE * r_typ,
             "branch_cut_sections": {"count": int(clipped.sum()), "depth_ranges_m": _runs(q, clipped)}}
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
        route = _route_record(loaded, a, b, inlet, tree, pts, s)
    model = VesselModel(edges[:-1], np.full(segment_count, seg_len), radius, s, pts, t, n, bn, k1, k2,
                        name=name or Path(mesh_path).stem,
                        source={"mesh_sha256": loaded.sha256, "mesh_file": Path(mesh_path).name,
                                "units": loaded.units},
                        build=build, route=route)
    return model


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
