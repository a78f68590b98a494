"""The lumen as a voxel distance field: medial paths between openings, the branch tree, wall distances.

The surface (openings capped) is sampled densely, rasterised into voxels of ``pitch_m`` and filled; the
Euclidean distance transform of the interior gives the distance to the wall D (m). Paths of least cost
sum(step / D^p) on the 26-connected voxel graph keep as far from the wall as they can (the distance-field
analogue of VMTK's Voronoi centrelines). Exact distances to the mesh triangles (``wall_distance``) check
the result.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

COST_POWER = 3.0           # cost of a step ~ 1 / D^p
MAX_VOXELS = 4.0e6         # budget for the bounding-box grid
VOXELS_PER_RADIUS = 6.0    # preferred resolution: the smallest opening's radius / pitch


def surface_samples(v: np.ndarray, f: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on every triangle no farther than ``h`` apart, and the index of their triangle."""
    tri = v[f]
    e = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(axis=1)
    k = np.maximum(1, np.ceil(e / h).astype(np.int64))
    pts, ids = [], []
    for n in np.unique(k):
        sel = np.flatnonzero(k == n)
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        m = (i + j) <= n
        a, b = (i[m] / n), (j[m] / n)
        c = 1.0 - a - b
        t = tri[sel]
        p = (a[None, :, None] * t[:, None, 0] + b[None, :, None] * t[:, None, 1] + c[None, :, None] * t[:, None, 2])
        pts.append(p.reshape(-1, 3))
        ids.append(np.repeat(sel, m.sum()))
    return np.concatenate(pts), np.concatenate(ids)


def closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest point of triangle (a, b, c) to p, row by row (Ericson, Real-Time Collision Detection 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v_ = np.where(den != 0, vb / den, 0.0)
        w_ = np.where(den != 0, vc / den, 0.0)
        out = a + ab * v_[:, None] + ac * w_[:, None]          # inside the face
        # edges
        t_ab = d1 / (d1 - d3)
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t_ac = d2 / (d2 - d6)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    out = np.where(e_bc[:, None], b + (c - b) * np.nan_to_num(t_bc)[:, None], out)
    out = np.where(e_ac[:, None], a + ac * np.nan_to_num(t_ac)[:, None], out)
    out = np.where(e_ab[:, None], a + ab * np.nan_to_num(t_ab)[:, None], out)
    # vertices
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


@dataclass
class Tree:
    """The branch tree from the inlet: one voxel path per other opening, and where they merge."""

    inlet: int
    paths: dict                          # opening index -> (K, 3) points from the inlet to that opening
    junctions: list = field(default_factory=list)   # dicts: point_m, radius_m, openings (the subtrees)
    branches: list = field(default_factory=list)    # dicts: id, from, to (node names), length_m,
    #                                                  median_radius_m, points_m (K, 3)


class Lumen:
    """Voxel model of the lumen of a surface mesh with openings (metres)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, openings, pitch_m: float | None = None):
        self.v = np.asarray(vertices, dtype=np.float64)
        self.f = np.asarray(faces, dtype=np.int64)
        self.openings = list(openings)
        lo, hi = self.v.min(axis=0), self.v.max(axis=0)
        if pitch_m is None:
            r_min = min(o.radius_m for o in self.openings) if self.openings else float(np.min(hi - lo)) / 4
            pitch_m = max(r_min / VOXELS_PER_RADIUS, (float(np.prod(hi - lo)) / MAX_VOXELS) ** (1 / 3))
        self.pitch = float(pitch_m)
        h = self.pitch
        self.origin = lo - 2.5 * h
        self.shape = tuple(int(x) for x in np.ceil((hi - lo) / h).astype(int) + 6)
        # walls and caps (a fan from each opening's centroid)
        wall_pts, wall_tri = surface_samples(self.v, self.f, 0.5 * h)
        self._tri_tree = cKDTree(wall_pts)
        self._tri_of_sample = wall_tri
        cap_v, cap_f = [self.v], []
        nv = len(self.v)
        for o in self.openings:
            ring = self._ordered_ring(o.vertex_ids)
            cap_v.append(o.centroid_m[None])
            cap_f.append(np.stack([ring, np.roll(ring, -1), np.full(len(ring), nv)], 1))
            nv += 1
        grid_wall = np.zeros(self.shape, dtype=bool)
        grid_wall[tuple(self._index(wall_pts).T)] = True
        cap_mask = np.zeros(self.shape, dtype=bool)
        self.opening_voxels: list[np.ndarray] = []
        cv = np.concatenate(cap_v)
        cap_sets = []
        for k, o in enumerate(self.openings):
            cp, _ = surface_samples(cv, cap_f[k], 0.5 * h)
            ix = self._index(cp)
            cap_mask[tuple(ix.T)] = True
            cap_sets.append(ix)
        filled = ndimage.binary_fill_holes(grid_wall | cap_mask)
        self.inside = filled & ~grid_wall & ~cap_mask
        self.outside = ~filled
        # distance to the wall; the caps are not wall (voxels beyond them count as open). This is the Euclidean
        # distance transform of (inside | caps), computed only where needed: the nearest background voxel of
        # an inside voxel is one next to the foreground (a k-d tree over those is faster on sparse grids)
        fg = self.inside | cap_mask
        edge = ndimage.binary_dilation(fg, structure=np.ones((3, 3, 3), dtype=bool)) & ~fg
        self.dist = np.zeros(self.shape, dtype=np.float64)
        iv = np.argwhere(self.inside)
        if len(iv):
            d, _ = cKDTree(np.argwhere(edge).astype(np.float64)).query(iv.astype(np.float64))
            self.dist[tuple(iv.T)] = d * h
        off = np.array([(i, j, k) for i in range(-2, 3) for j in range(-2, 3) for k in range(-2, 3)])
        for ix in cap_sets:
            ix = np.unique(ix, axis=0)
            nb = np.unique((ix[:, None, :] + off[None]).reshape(-1, 3), axis=0)
            nb = nb[np.all((nb >= 0) & (nb < np.array(self.shape)), axis=1)]
            self.opening_voxels.append(nb[self.inside[tuple(nb.T)]])
        self._build_graph()

    # ---- grid helpers -------------------------------------------------------------------------------
    def _ordered_ring(self, vids: np.ndarray) -> np.ndarray:
        """The opening's vertices in angular order around its centroid (fine for planar-ish rims)."""
        p = self.v[vids]
        c = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - c, full_matrices=False)
        ang = np.arctan2((p - c) @ vt[1], (p - c) @ vt[0])
        return np.asarray(vids)[np.argsort(ang)]

    def _index(self, pts: np.ndarray) -> np.ndarray:
        ix = np.floor((pts - self.origin) / self.pitch).astype(np.int64)
        return np.clip(ix, 0, np.array(self.shape) - 1)

    def voxel_centre(self, ix: np.ndarray) -> np.ndarray:
        return self.origin + (np.asarray(ix) + 0.5) * self.pitch

    def radius_at(self, pts: np.ndarray) -> np.ndarray:
        """Distance to the wall from the voxel field (trilinear), m; 0 outside."""
        q = ((np.atleast_2d(pts) - self.origin) / self.pitch - 0.5).T
        return ndimage.map_coordinates(self.dist, q, order=1, mode="constant", cval=0.0)

    def _build_graph(self) -> None:
        ids = np.full(self.shape, -1, dtype=np.int64)
        vox = np.argwhere(self.inside)
        ids[tuple(vox.T)] = np.arange(len(vox))
        self.vox, self.ids = vox, ids
        d = self.dist[tuple(vox.T)] / self.pitch
        cost = (np.maximum(d, 0.25)) ** -COST_POWER
        rows, cols, w = [], [], []
        offs = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]
        for off in offs:
            nb = vox + off
            ok = np.all((nb >= 0) & (nb < np.array(self.shape)), axis=1)
            a = np.flatnonzero(ok)
            b = ids[tuple(nb[ok].T)]
            good = b >= 0
            a, b = a[good], b[good]
            step = math.sqrt(sum(x * x for x in off)) * self.pitch
            rows.append(a)
            cols.append(b)
            w.append(step * 0.5 * (cost[a] + cost[b]))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        n = len(vox)
        self.graph = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                                shape=(n, n)).tocsr()

    def opening_node(self, k: int) -> int:
        """The graph node of opening k: its voxel nearest the opening's centroid (-1 if none)."""
        ix = self.opening_voxels[k]
        if len(ix) == 0:
            return -1
        d = np.linalg.norm(self.voxel_centre(ix) - self.openings[k].centroid_m, axis=1)
        return int(self.ids[tuple(ix[np.argmin(d)])])

    def _walk(self, pred: np.ndarray, node: int) -> list[int]:
        path = [node]
        while pred[path[-1]] >= 0:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def path(self, a: int, b: int) -> np.ndarray | None:
        """Least-cost path from opening a to opening b: (K, 3) points, opening centroids at both ends."""
        na, nb = self.opening_node(a), self.opening_node(b)
        if na < 0 or nb < 0:
            return None
        dist, pred = dijkstra(self.graph, indices=na, return_predecessors=True)
        if not np.isfinite(dist[nb]):
            return None
        nodes = self._walk(pred, nb)
        pts = self.voxel_centre(self.vox[nodes])
        ca, cb = self.openings[a].centroid_m, self.openings[b].centroid_m
        # the voxels next to an opening are off its centre by up to a voxel: start from the centroids
        far = ((np.linalg.norm(pts - ca, axis=1) > 0.5 * self.openings[a].radius_m)
               & (np.linalg.norm(pts - cb, axis=1) > 0.5 * self.openings[b].radius_m))
        if far.sum() >= 2:
            pts = pts[far]
        return np.concatenate([[ca], pts, [cb]])

    def tree(self, inlet: int) -> Tree:
        """Least-cost paths from the inlet to every other opening, their junctions and branches."""
        n0 = self.opening_node(inlet)
        dist, pred = dijkstra(self.graph, indices=n0, return_predecessors=True)
        owner: dict[int, list[int]] = {}
        walks = {}
        for k in range(len(self.openings)):
            if k == inlet:
                continue
            nk = self.opening_node(k)
            if nk < 0 or not np.isfinite(dist[nk]):
                continue
            walks[k] = self._walk(pred, nk)
            for node in walks[k]:
                owner.setdefault(node, []).append(k)
        paths = {k: np.concatenate([[self.openings[inlet].centroid_m], self.voxel_centre(self.vox[w]),
                                    [self.openings[k].centroid_m]]) for k, w in walks.items()}
        # junctions: nodes where the set of openings served changes along a path
        junctions, seen = [], {}
        for k, w in walks.items():
            for i in range(len(w) - 1):
                here, nxt = owner[w[i]], owner[w[i + 1]]
                if len(here) > len(nxt) and w[i] not in seen:
                    seen[w[i]] = len(junctions)
                    p = self.voxel_centre(self.vox[w[i]])
                    subs = sorted({tuple(sorted(owner[c])) for c in _children(w[i], walks, owner)})
                    junctions.append({"point_m": p, "radius_m": float(self.dist[tuple(self.vox[w[i]])]),
                                      "subtrees": [list(s) for s in subs]})
        tree = Tree(inlet, paths, junctions)
        tree.branches = _branches(tree, walks, seen, self)
        return tree

    # ---- exact distances ----------------------------------------------------------------------------
    def unsigned_wall_distance(self, pts: np.ndarray) -> np.ndarray:
        """Exact distance (m) from each point (n, 3) to the nearest mesh triangle (the caps not counted).

        An upper bound U comes from the triangles of the nearest surface samples; every triangle whose
        bounding sphere comes within U of the point is then measured exactly, so the minimum is exact."""
        pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
        if not hasattr(self, "_tri_centre"):
            tri = self.v[self.f]
            self._tri_centre = tri.mean(axis=1)
            self._tri_extent = np.linalg.norm(tri - self._tri_centre[:, None, :], axis=2).max(axis=1) * (1 + 1e-9)
            self._centre_tree = cKDTree(self._tri_centre)
        _, nn = self._tri_tree.query(pts, k=min(8, len(self._tri_of_sample)))
        nn = np.atleast_2d(nn)
        upper = np.full(len(pts), np.inf)
        for j in range(nn.shape[1]):
            upper = np.minimum(upper, self._tri_distance(pts, self._tri_of_sample[nn[:, j]]))
        e_max = float(self._tri_extent.max())
        best = upper.copy()
        lists = self._centre_tree.query_ball_point(pts, upper + e_max)
        cnt = np.array([len(c) for c in lists])
        if cnt.sum() == 0:
            return best
        pi = np.repeat(np.arange(len(pts)), cnt)
        ti = np.fromiter((t for c in lists for t in c), dtype=np.int64, count=int(cnt.sum()))
        lb = np.linalg.norm(self._tri_centre[ti] - pts[pi], axis=1) - self._tri_extent[ti]
        keep = lb <= upper[pi]
        pi, ti = pi[keep], ti[keep]
        np.minimum.at(best, pi, self._tri_distance(pts[pi], ti))
        return best

    def _tri_distance(self, pts: np.ndarray, tri_ids: np.ndarray) -> np.ndarray:
        t = self.f[tri_ids]
        c = closest_on_triangles(pts, self.v[t[:, 0]], self.v[t[:, 1]], self.v[t[:, 2]])
        return np.linalg.norm(pts - c, axis=1)

    def winding_number(self, pts: np.ndarray, chunk: int = 64) -> np.ndarray:
        """Generalized winding number (n,) of the surface closed by a fan over each opening (Jacobson et al.
        2013: the sum of the triangles' signed solid angles / 4 pi, Van Oosterom-Strackee): about +1 inside
        an outward-wound surface, -1 inside an inward-wound one, 0 outside. A folded or noisy triangle changes
        it only by its own solid angle, so far from the wall it stays near an integer."""
        pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
        if not hasattr(self, "_closed_tris"):
            self._closed_tris = self._closed_surface()
        tri = self._closed_tris
        out = np.empty(len(pts))
        for i in range(0, len(pts), chunk):
            p = pts[i:i + chunk]
            a, b, c = (tri[None, :, j, :] - p[:, None, :] for j in range(3))
            la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
            num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
            den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la \
                + np.einsum("pfi,pfi->pf", c, a) * lb
            out[i:i + chunk] = 2.0 * np.arctan2(num, den).sum(axis=1) / (4.0 * math.pi)
        return out

    def _closed_surface(self) -> np.ndarray:
        """Triangles (F', 3, 3) of the mesh plus a fan over each boundary loop, wound like the mesh (each
        boundary edge a -> b of a face gets the cap triangle b -> a -> the loop's centroid)."""
        f = self.f
        directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        key = np.sort(directed, axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        bnd = directed[cnt[inv.ravel()] == 1]
        tris = [self.v[f]]
        if len(bnd):
            from scipy.sparse.csgraph import connected_components

            n = len(self.v)
            g = coo_matrix((np.ones(len(bnd)), (bnd[:, 0], bnd[:, 1])), shape=(n, n))
            _, lab = connected_components(g, directed=False)
            for comp in np.unique(lab[bnd[:, 0]]):
                e = bnd[lab[bnd[:, 0]] == comp]
                c = self.v[np.unique(e)].mean(axis=0)
                tris.append(np.stack([self.v[e[:, 1]], self.v[e[:, 0]], np.broadcast_to(c, (len(e), 3))], axis=1))
        return np.concatenate(tris)

    def wall_distance(self, pts: np.ndarray, k: int = 8) -> np.ndarray:
        """Distance (m) from each point to the mesh triangles, positive inside the lumen.

        The distance is exact (``unsigned_wall_distance``); the side comes from the filled voxel grid for
        points more than 1.8 voxels from the wall and from the winding number of the capped surface (inside
        where |w| > 1/2) for the others, never from the nearest triangle's normal, which a folded or noisy
        triangle turns the wrong way. ``k`` is kept for compatibility."""
        pts = np.atleast_2d(np.asarray(pts, dtype=np.float64))
        d = self.unsigned_wall_distance(pts)
        # a point farther than a voxel diagonal from the wall lies in a voxel that holds no wall sample, so the
        # filled grid decides (inside, or outside the filled region); the rest, near the wall or the caps,
        # get the winding number
        ix = self._index(pts)
        in_box = np.all((pts >= self.origin) & (pts < self.origin + np.array(self.shape) * self.pitch), axis=1)
        vin, vout = self.inside[tuple(ix.T)] & in_box, self.outside[tuple(ix.T)] | ~in_box
        inside = vin.copy()
        unsure = (d <= 1.8 * self.pitch) | ~(vin | vout)
        if unsure.any():
            inside[unsure] = np.abs(self.winding_number(pts[unsure])) > 0.5
        return np.where(inside, d, -d)

    orientation = 1.0   # -1 when the mesh normals point inward (set by ``orient``)

    def orient(self) -> bool:
        """Check the normals' direction at the deepest voxels (the sign of the winding number there); True if
        they point inward."""
        deep = self.vox[np.argsort(self.dist[tuple(self.vox.T)])[-20:]]
        inward = bool(np.mean(self.winding_number(self.voxel_centre(deep))) < 0)
        self.orientation = -1.0 if inward else 1.0
        return inward


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def _children(node, walks, owner):
    out = []
    for w in walks.values():
        for i in range(len(w) - 1):
            if w[i] == node:
                out.append(w[i + 1])
    return out


def _branches(tree: Tree, walks: dict, junction_of: dict, lumen: Lumen) -> list:
    """Pieces of the paths between nodes (the inlet, junctions J0.., openings O1..)."""
    pieces = {}
    for k, w in walks.items():
        start_name, start_i = f"opening {tree.inlet}", 0
        for i, node in enumerate(w):
            end = f"junction {junction_of[node]}" if node in junction_of else None
            if i == len(w) - 1:
                end = f"opening {k}"
            if end is None:
                continue
            if i > start_i or end.startswith("opening"):
                key = (start_name, end)
                if key not in pieces:
                    seg = lumen.voxel_centre(lumen.vox[w[start_i:i + 1]])
                    ln = float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()) if len(seg) > 1 else 0.0
                    r = lumen.dist[tuple(lumen.vox[w[start_i:i + 1]].T)]
                    pieces[key] = {"from": start_name, "to": end, "length_m": ln,
                                   "median_radius_m": float(np.median(r)), "points_m": seg}
            start_name, start_i = end, i
    return [dict(id=i, **p) for i, p in enumerate(pieces.values())]
