"""Plane cross-sections of a triangle mesh: the closed loop around a point, its area and centroid."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Section:
    valid: bool
    area_m2: float = float("nan")
    centroid_m: np.ndarray | None = None
    max_radius_m: float = float("nan")
    clipped: int = 0          # how many other branches' lumens were cut off this section
    max_wall_distance_m: float = float("nan")   # farthest wall point of the loop from the origin, in its plane


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) with (k, 3) or (3,) (np.cross has a large fixed overhead)."""
    b = np.broadcast_to(b, a.shape)
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _components(n: int, a: np.ndarray, b: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of n nodes joined by edges (a, b): (count, labels 0..count-1).

    Label propagation with pointer jumping: O(log n) passes of vectorised minimum."""
    lab = np.arange(n)
    if a.size:
        while True:
            new = lab.copy()
            np.minimum.at(new, a, lab[b])
            np.minimum.at(new, b, lab[a])
            new = new[new]
            new = new[new]
            if np.array_equal(new, lab):
                break
            lab = new
    uniq, labels = np.unique(lab, return_inverse=True)
    return len(uniq), labels


class Slicer:
    """Cross-sections of one mesh. Arrays are copied once; each call is vectorised over the faces."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray,
                 face_adjacency: np.ndarray):
        self.v = np.asarray(vertices, dtype=np.float64)
        self.f = np.asarray(faces, dtype=np.int64)
        self.fn = np.asarray(face_normals, dtype=np.float64)
        self.adj = np.asarray(face_adjacency, dtype=np.int64)
        self.centroids = self.v[self.f].mean(axis=1)
        # each face's largest distance from its centroid to a vertex
        self.extent = np.linalg.norm(self.v[self.f] - self.centroids[:, None, :], axis=2).max(axis=1) * (1 + 1e-9)
        # the three neighbours of each face (-1 where an edge has none)
        nb = [[] for _ in range(len(self.f))]
        for a, b in self.adj:
            nb[a].append(b)
            nb[b].append(a)
        k = max((len(x) for x in nb), default=0)
        self.nbr = np.full((len(self.f), max(k, 1)), -1, dtype=np.int64)
        for i, x in enumerate(nb):
            self.nbr[i, :len(x)] = x

    def section(self, origin: np.ndarray, normal: np.ndarray, max_distance_m: float | None = None,
                owner=None, own_radius_m: float | None = None) -> Section:
        """The smallest closed loop of the plane (origin, normal) that winds once around ``origin``.

        ``owner``: optional callable, (k, 3) points -> (k,) bool, True where a point of the wall belongs
        to the route's own branch (False: a sibling branch's lumen, at a bifurcation). The loop's pieces
        that belong to a sibling are cut off and the gaps closed by straight chords, as a branch-clipped
        surface is capped: the section of the route's own lumen. With ``own_radius_m`` (the inscribed
        radius at the origin) the rule applies only to loops wider than 1.1 times it, i.e. where the plane
        reaches beyond the own tube (a plain tube's sections are never cut).
        """
        o = np.asarray(origin, dtype=np.float64)
        nrm = np.asarray(normal, dtype=np.float64)
        ln = float(np.linalg.norm(nrm))
        if not (ln > 0 and np.isfinite(ln)):
            return Section(False)
        nrm = nrm / ln
        # faces the plane can cross: centroid within the face's own extent of the plane, and within reach
        dc = (self.centroids - o) @ nrm
        cand = np.flatnonzero(np.abs(dc) <= self.extent)
        if max_distance_m is not None and cand.size:
            r2 = ((self.centroids[cand] - o) ** 2).sum(1)
            cand = cand[r2 < max_distance_m ** 2]
        if cand.size < 3:
            return Section(False)
        df_all = (self.v[self.f[cand]] - o) @ nrm          # (c, 3)
        df_all = np.where(df_all == 0.0, 1e-15, df_all)
        crossing = (df_all.min(axis=1) < 0) & (df_all.max(axis=1) > 0)
        fi = cand[crossing]
        if fi.size < 3:
            return Section(False)
        tri = self.v[self.f[fi]]          # (k, 3, 3)
        dd = df_all[crossing]            # (k, 3)
        pts = []
        for a, b in ((0, 1), (1, 2), (2, 0)):
            sc = (dd[:, a] < 0) != (dd[:, b] < 0)
            den = dd[:, a] - dd[:, b]
            t = dd[:, a] / np.where(sc, den, 1.0)
            p = tri[:, a] + t[:, None] * (tri[:, b] - tri[:, a])
            pts.append((sc, p))
        # each crossing face has exactly two sign-changing edges
        mask = np.stack([m for m, _ in pts], 1)
        allp = np.stack([p for _, p in pts], 1)  # (k, 3 edges, 3)
        order = np.argsort(~mask, axis=1, kind="stable")[:, :2]
        p1 = np.take_along_axis(allp, order[:, 0:1, None], 1)[:, 0]
        p2 = np.take_along_axis(allp, order[:, 1:2, None], 1)[:, 0]
        # orient every piece so that the face's outward normal lies to the right of travel
        e = p2 - p1
        m = self.fn[fi] - (self.fn[fi] @ nrm)[:, None] * nrm
        flip = np.einsum("ij,ij->i", _cross(e, nrm), m) < 0
        p1, p2 = np.where(flip[:, None], p2, p1), np.where(flip[:, None], p1, p2)
        # connected pieces: adjacent crossing faces
        local = -np.ones(len(self.f), dtype=np.int64)
        local[fi] = np.arange(fi.size)
        nbl = np.where(self.nbr[fi] >= 0, local[np.maximum(self.nbr[fi], 0)], -1)   # (k, m)
        ii, jj = np.nonzero(nbl >= 0)
        la, lb = ii, nbl[ii, jj]
        half = la < lb                     # each adjacency once
        la, lb = la[half], lb[half]
        ncomp, labels = _components(fi.size, la, lb)
        # in-plane coordinates
        nx, ny, nz = nrm
        u = np.array([0.0, nz, -ny])            # nrm x (1, 0, 0)
        if u @ u < 0.01:
            u = np.array([-nz, 0.0, nx])        # nrm x (0, 1, 0)
        u /= math.sqrt(u @ u)
        w = np.array([ny * u[2] - nz * u[1], nz * u[0] - nx * u[2], nx * u[1] - ny * u[0]])
        x1 = np.stack([(p1 - o) @ u, (p1 - o) @ w], 1)
        x2 = np.stack([(p2 - o) @ u, (p2 - o) @ w], 1)
        cross = x1[:, 0] * x2[:, 1] - x1[:, 1] * x2[:, 0]
        dot = (x1 * x2).sum(1)
        ang = np.arctan2(cross, dot)
        wind = np.bincount(labels, weights=ang, minlength=ncomp) / (2 * np.pi)
        area = 0.5 * np.bincount(labels, weights=cross, minlength=ncomp)
        # a closed loop of crossing faces is a cycle: as many adjacencies as faces (an open arc has one less)
        nodes = np.bincount(labels, minlength=ncomp)
        links = np.bincount(labels[la], minlength=ncomp)
        best = None
        for c in range(ncomp):
            closed = links[c] == nodes[c] and abs(abs(wind[c]) - 1.0) < 0.2
            # a loop broken by a crack in the mesh (an unconnected edge) still winds almost exactly once
            nearly = links[c] >= nodes[c] - 2 and abs(abs(wind[c]) - 1.0) < 0.03
            if (closed or nearly) and abs(area[c]) > 0:
                if best is None or abs(area[c]) < abs(area[best]):
                    best = c
        if best is None:
            return Section(False)
        sel = labels == best
        y1, y2 = x1[sel], x2[sel]
        clipped = 0
        wide = own_radius_m is None or abs(area[best]) > np.pi * (1.1 * own_radius_m) ** 2
        if owner is not None and wide:
            mid = 0.5 * (y1 + y2)
            own = np.asarray(owner(o + mid[:, :1] * u + mid[:, 1:] * w), dtype=bool)
            if not own.all():
                if own.sum() < 3:
                    return Section(False)
                y1, y2 = y1[own], y2[own]
                clipped = 1
        crs = y1[:, 0] * y2[:, 1] - y1[:, 1] * y2[:, 0]
        if clipped:
            # close the gaps left by the cut-off pieces with chords
            y1, y2, crs = _close_loop(y1, y2)
        a = 0.5 * crs.sum()
        if abs(a) <= 0:
            return Section(False)
        cx = np.sum((y1[:, 0] + y2[:, 0]) * crs) / (6.0 * a)
        cy = np.sum((y1[:, 1] + y2[:, 1]) * crs) / (6.0 * a)
        centroid = o + cx * u + cy * w
        rmax = float(np.sqrt(((y1 - [cx, cy]) ** 2).sum(1)).max())
        return Section(True, float(abs(a)), centroid, rmax, clipped, float(np.sqrt((y1 ** 2).sum(1)).max()))


def _close_loop(y1: np.ndarray, y2: np.ndarray):
    """Add the chords that join the loose ends of a loop with pieces cut out.

    Loose ends are the end points not matched by a start point, and vice versa; each loose end is joined
    to the nearest loose start."""
    from scipy.spatial import cKDTree

    tol = 1e-9 * max(1.0, float(np.abs(y1).max()))
    te, ts = cKDTree(y2), cKDTree(y1)
    d_start, _ = te.query(y1)          # a start matched by some end?
    d_end, _ = ts.query(y2)
    loose_s = y1[d_start > tol]
    loose_e = y2[d_end > tol]
    if len(loose_s) and len(loose_e):
        _, j = cKDTree(loose_s).query(loose_e)
        y1 = np.concatenate([y1, loose_e])
        y2 = np.concatenate([y2, loose_s[j]])
    crs = y1[:, 0] * y2[:, 1] - y1[:, 1] * y2[:, 0]
    return y1, y2, crs
