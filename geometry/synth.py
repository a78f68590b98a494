"""Synthetic vessels with exact ground truth: straight, tapered, stenosis, curved arch, paper-like, and
Y-shaped bifurcations (``synth_bifurcation``: marching cubes of the exact distance function of three capped
cylinders, sub-voxel accurate).

Each is a centreline c(s), a radius profile r(s) sampled at the mesh rings (the surface is linear between
rings), and an open triangulated tube. The truth of a segment is the radius of the cylinder of equal volume,
sqrt(mean r(s)^2), integrated exactly over the piecewise-linear profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.frames import arc_length, bishop_frames

SYNTH_KINDS = ("straight", "tapered", "stenosis", "curved", "paper", "bifurcation")


@dataclass
class SynthVessel:
    """A synthetic tube: its mesh arrays (metres) and its exact profile."""

    kind: str
    vertices_m: np.ndarray      # (V, 3)
    faces: np.ndarray           # (F, 3) int, outward normals
    ring_s_m: np.ndarray        # (K,) arc length of each ring along the centreline
    ring_radius_m: np.ndarray   # (K,) radius of each ring
    centreline_m: np.ndarray    # (K, 3)
    carina_s_m: float | None = None      # bifurcations: depth of the carina along the route
    zone_m: float = 0.0                  # half-width of the zone around the carina where truth is undefined
    openings_m: dict | None = None       # bifurcations: name -> centre of each open end

    @property
    def route_length_m(self) -> float:
        return float(self.ring_s_m[-1])

    def radius_at(self, s_m) -> np.ndarray:
        return np.interp(s_m, self.ring_s_m, self.ring_radius_m)

    def segment_radius_m(self, segment_count: int) -> np.ndarray:
        """Exact equal-volume radius of each of ``segment_count`` equal segments."""
        edges = np.linspace(0.0, self.route_length_m, segment_count + 1)
        return np.array([math.sqrt(_mean_sq(self.ring_s_m, self.ring_radius_m, a, b))
                         for a, b in zip(edges[:-1], edges[1:])])

    def truth(self) -> dict:
        doc = {"kind": self.kind, "route_length_m": self.route_length_m, "units": "m",
               "profile": {"s_m": self.ring_s_m.tolist(), "radius_m": self.ring_radius_m.tolist()}}
        if self.carina_s_m is not None:
            doc["carina_s_m"] = self.carina_s_m
            doc["carina_zone_half_width_m"] = self.zone_m
            doc["openings_m"] = {k: list(map(float, v)) for k, v in self.openings_m.items()}
        return doc

    def outside_zone(self, segment_count: int) -> np.ndarray:
        """(N,) True for the segments wholly outside the carina zone (all True for plain tubes)."""
        e = np.linspace(0.0, self.route_length_m, segment_count + 1)
        if self.carina_s_m is None:
            return np.ones(segment_count, dtype=bool)
        return (e[1:] <= self.carina_s_m - self.zone_m) | (e[:-1] >= self.carina_s_m + self.zone_m)

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices_m, self.faces, process=False)


def _mean_sq(s, r, a, b) -> float:
    """Mean of r(s)^2 over [a, b] for piecewise-linear r (exact: r^2 is quadratic on each piece)."""
    knots = np.concatenate([[a], s[(s > a) & (s < b)], [b]])
    ra = np.interp(knots, s, r)
    r0, r1 = ra[:-1], ra[1:]
    h = np.diff(knots)
    return float(np.sum(h * (r0 * r0 + r0 * r1 + r1 * r1) / 3.0) / (b - a))


def _paper_segment_values(rng: np.random.Generator) -> np.ndarray:
    """Paper-like radii of 30 segments (m): about 3 mm, a sudden narrowing at segment 15, and thinner,
    more variable after segment 20 (segments numbered from 1 as in the paper's Fig. 7)."""
    r = np.empty(30)
    r[:14] = 3.0e-3 - 0.08e-3 * np.abs(np.sin(np.arange(14) * 0.7))
    r[14:20] = 2.3e-3 + 0.03e-3 * np.cos(np.arange(6))
    r[20:] = 1.95e-3 + 0.15e-3 * rng.uniform(-1.0, 1.0, 10)
    r[27] = 1.6e-3  # the second narrowing (collision peak at segment 28 in the paper's Fig. 8)
    return r


def _profile(kind: str, s: np.ndarray, length: float) -> np.ndarray:
    if kind in ("straight", "curved"):
        return np.full_like(s, 3.0e-3)
    if kind == "tapered":
        return 3.5e-3 + (2.0e-3 - 3.5e-3) * s / length
    if kind == "stenosis":
        return 3.0e-3 * (1.0 - 0.5 * np.exp(-0.5 * ((s - 0.5 * length) / 3.0e-3) ** 2))
    raise AssertionError(kind)


def synth_vessel(kind: str, ring_vertices: int = 64, seed: int = 7, *, bend_radius_m: float | None = None,
                 ring_step_m: float | None = None, irregular_seed: int | None = None,
                 radial_noise_m: float = 0.0) -> SynthVessel:
    """Build a synthetic vessel of ``kind`` (one of SYNTH_KINDS) with ``ring_vertices`` per ring.

    For ``curved`` only, any of the keywords builds the exact curve instead (two 15 mm legs and a half turn of
    ``bend_radius_m``, default 25 mm, radius 3 mm): rings every ``ring_step_m`` (default 1 mm) of exact arc
    length, their vertices on the exact tube; ``irregular_seed`` jitters the rings along the curve (up to a
    quarter step) and turns each by a random angle, an irregular triangulation like a scanned mesh's;
    ``radial_noise_m`` moves each vertex off the tube along its radius by a normal deviate of that standard
    deviation (a rough surface; the end rings stay exact). The truth (``route_length_m`` = 30 mm + pi * bend
    radius) is the smooth curve's length."""
    if kind == "bifurcation":
        return synth_bifurcation()
    if kind not in SYNTH_KINDS:
        raise InputError(f"unknown synthetic vessel {kind!r}; choose one of {', '.join(SYNTH_KINDS)}",
                         field="KIND")
    if ring_vertices < 8:
        raise InputError("need at least 8 vertices per ring", field="ring_vertices")
    if kind == "curved" and (bend_radius_m is not None or ring_step_m is not None or irregular_seed is not None
                             or radial_noise_m):
        return _exact_curve(ring_vertices, bend_radius_m or 25e-3, ring_step_m or 1e-3, irregular_seed,
                            radial_noise_m)
    if kind == "curved":
        leg, rc = 15e-3, 25e-3
        n_leg, n_arc = 16, 80
        a = np.linspace(0.0, leg, n_leg, endpoint=False)
        th = np.linspace(0.0, math.pi, n_arc, endpoint=False)
        b = np.linspace(0.0, leg, n_leg)
        p1 = np.stack([np.zeros_like(a), a, np.zeros_like(a)], 1)
        p2 = np.stack([rc - rc * np.cos(th), leg + rc * np.sin(th), np.zeros_like(th)], 1)
        p3 = np.stack([np.full_like(b, 2 * rc), leg - b, np.zeros_like(b)], 1)
        centre = np.concatenate([p1, p2, p3])
        s = arc_length(centre)
        radius = _profile(kind, s, s[-1])
    elif kind == "paper":
        seg_r = _paper_segment_values(np.random.default_rng(seed))
        seg_len = 1.5e-3
        length = 30 * seg_len
        ramp = 0.1e-3  # a sudden but finite step between segments
        knots_s, knots_r = [0.0], [seg_r[0]]
        for i in range(30):
            a, b = i * seg_len, (i + 1) * seg_len
            knots_s += [a + ramp / 2 if i else a, b - ramp / 2 if i < 29 else b]
            knots_r += [seg_r[i], seg_r[i]]
        ks, kr = np.array(knots_s[1:]), np.array(knots_r[1:])
        s = np.unique(np.concatenate([np.linspace(0, length, 301), ks]))
        radius = np.interp(s, ks, kr)
        centre = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    else:
        length = 40e-3
        s = np.linspace(0.0, length, 161)
        radius = _profile(kind, s, length)
        centre = np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    t, n, b, _, _ = bishop_frames(centre, s)
    phi = np.linspace(0.0, 2 * math.pi, ring_vertices, endpoint=False)
    ring = np.cos(phi)[None, :, None] * n[:, None, :] + np.sin(phi)[None, :, None] * b[:, None, :]
    verts = centre[:, None, :] + radius[:, None, None] * ring
    k, m = len(s), ring_vertices
    idx = np.arange(k * m).reshape(k, m)
    a0, a1 = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    b0, b1 = idx[1:], np.roll(idx[1:], -1, axis=1)
    # (n, b, t) is right-handed, so (a0, a1, b1) winds outward
    faces = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    return SynthVessel(kind, verts.reshape(-1, 3), faces.astype(np.int64), s, radius, centre)


def _tube_faces(k: int, m: int) -> np.ndarray:
    idx = np.arange(k * m).reshape(k, m)
    a0, a1 = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    b0, b1 = idx[1:], np.roll(idx[1:], -1, axis=1)
    # (n, b, t) is right-handed, so (a0, a1, b1) winds outward
    return np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3),
                           np.stack([a0, b1, b0], -1).reshape(-1, 3)]).astype(np.int64)


def _exact_curve(ring_vertices: int, rc: float, step: float, irregular_seed: int | None,
                 radial_noise_m: float = 0.0) -> SynthVessel:
    """The curved tube on its exact centreline (see ``synth_vessel``): legs along y at x = 0 and x = 2 rc."""
    if not (rc > 3.0e-3 and step > 0):
        raise InputError("bend radius must exceed the 3 mm tube radius and the ring step be positive",
                         field="bend_radius_m")
    leg, r = 15e-3, 3.0e-3
    total = 2 * leg + math.pi * rc
    k = max(3, int(math.ceil(total / step)) + 1)
    s = np.linspace(0.0, total, k)
    rng = np.random.default_rng(irregular_seed) if irregular_seed is not None else None
    if rng is not None:
        s[1:-1] += rng.uniform(-0.25, 0.25, k - 2) * (total / (k - 1))
    th = np.clip((s - leg) / rc, 0.0, math.pi)
    on_arc = (s > leg) & (s < leg + math.pi * rc)
    c = np.where(s[:, None] <= leg, np.stack([0 * s, s, 0 * s], 1),
                 np.where(on_arc[:, None], np.stack([rc - rc * np.cos(th), leg + rc * np.sin(th), 0 * s], 1),
                          np.stack([np.full_like(s, 2 * rc), leg - (s - leg - math.pi * rc), 0 * s], 1)))
    t = np.stack([np.sin(th), np.cos(th), 0 * s], 1)       # exact unit tangent (legs: th = 0 and pi)
    b = np.tile([0.0, 0.0, 1.0], (k, 1))
    n = np.cross(b, t)                                      # (n, b, t) right-handed
    phi = np.linspace(0.0, 2 * math.pi, ring_vertices, endpoint=False)[None, :]
    if rng is not None:
        phi = phi + rng.uniform(0.0, 2 * math.pi / ring_vertices, (k, 1))
    radial = np.full((k, ring_vertices), r)
    if radial_noise_m:
        noise = np.random.default_rng(irregular_seed).normal(0.0, radial_noise_m, radial.shape)
        noise[[0, -1]] = 0.0
        radial = radial + noise
    verts = c[:, None, :] + radial[..., None] * (np.cos(phi)[..., None] * n[:, None, :]
                                                 + np.sin(phi)[..., None] * b[:, None, :])
    return SynthVessel("curved", verts.reshape(-1, 3), _tube_faces(k, ring_vertices), s, np.full(k, r), c)


def bifurcation_sdf(x: np.ndarray, parent_radius_m: float, daughter_radii_m, angles_deg, lengths_m) -> np.ndarray:
    """Signed distance (m, negative inside) of a Y: a parent cylinder along +z ending at the origin and two
    daughters leaving it in the x-z plane at ``angles_deg`` from the parent's axis (+x side first), each
    capped round (a sphere) where they meet and cut flat at their open ends."""
    l0, l1, l2 = lengths_m
    branches = [(np.array([0.0, 0.0, -l0]), np.array([0.0, 0.0, 1.0]), l0, parent_radius_m)]
    for sgn, r, a, ln in ((1.0, daughter_radii_m[0], angles_deg[0], l1), (-1.0, daughter_radii_m[1], angles_deg[1], l2)):
        t = math.radians(a)
        branches.append((np.zeros(3), np.array([sgn * math.sin(t), 0.0, math.cos(t)]), ln, r))
    out = np.full(len(x), np.inf)
    for k, (p0, d, ln, r) in enumerate(branches):
        u = (x - p0) @ d
        # the open end is cut flat; the joint end (the parent's top, the daughters' start) is rounded
        uu = np.clip(u, 0.0, ln) if k else np.minimum(u, ln)
        cap = np.linalg.norm(x - p0 - uu[:, None] * d, axis=1) - r
        cut = (-u) if k == 0 else (u - ln)
        out = np.minimum(out, np.maximum(cap, cut))
    return out


def synth_bifurcation(parent_radius_m: float = 3.0e-3, daughter_radii_m=(2.4e-3, 1.8e-3),
                      angles_deg=(30.0, 40.0), lengths_m=(25e-3, 30e-3, 30e-3), voxel_m: float | None = None
                      ) -> SynthVessel:
    """A Y-shaped bifurcation with exact radii (see ``bifurcation_sdf``); the truth profile is along the route
    from the parent's open end through the first daughter. The carina zone (where a section belongs to both
    branches and no single radius is true) is one parent diameter either side of the carina."""
    import trimesh
    from skimage.measure import marching_cubes

    r0 = parent_radius_m
    r1, r2 = daughter_radii_m
    for v, name in ((r0, "parent_radius_m"), (r1, "daughter_radii_m"), (r2, "daughter_radii_m")):
        if not (v > 0):
            raise InputError("radii must be positive", field=name)
    if not all(5.0 <= a <= 80.0 for a in angles_deg):
        raise InputError("branch angles must lie within 5..80 degrees of the parent axis", field="angles_deg")
    h = voxel_m or min(r0, r1, r2) / 8.0
    l0, l1, l2 = lengths_m
    t1, t2 = math.radians(angles_deg[0]), math.radians(angles_deg[1])
    ends = [np.array([0, 0, -l0]), l1 * np.array([math.sin(t1), 0, math.cos(t1)]),
            l2 * np.array([-math.sin(t2), 0, math.cos(t2)])]
    pad = 2 * max(r0, r1, r2) + 2 * h
    lo = np.min(ends, axis=0) - pad
    hi = np.max(ends, axis=0) + pad
    n = np.ceil((hi - lo) / h).astype(int) + 1
    g = [lo[i] + h * np.arange(n[i]) for i in range(3)]
    X = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    f = bifurcation_sdf(X, r0, (r1, r2), angles_deg, lengths_m).reshape(tuple(n))
    verts, faces, _, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
    verts = verts + lo
    # remove the flat caps at the three open ends
    planes = [(np.array([0, 0, -1.0]), l0), (ends[1] / l1, l1), (ends[2] / l2, l2)]
    fv = verts[faces]
    drop = np.zeros(len(faces), dtype=bool)
    for nrm, off in planes:
        on = np.abs(fv @ nrm - off) < 1e-3 * h
        drop |= on.all(axis=1)
    mesh = trimesh.Trimesh(verts, faces[~drop], process=True)
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh)
    # route: parent end -> origin -> daughter 1 end; the carina: where the daughters' walls part
    k = 200
    s0 = np.linspace(0.0, l0, k, endpoint=False)
    s1 = np.linspace(0.0, l1, k)
    centre = np.concatenate([ends[0] + s0[:, None] * np.array([0, 0, 1.0]), s1[:, None] * (ends[1] / l1)])
    s = np.concatenate([s0, l0 + s1])
    radius = np.where(s < l0, r0, r1)
    ring_s = np.concatenate([s0, [l0, l0 + 1e-9], l0 + s1[1:]])
    ring_r = np.concatenate([np.full(k, r0), [r0, r1], np.full(k - 1, r1)])
    carina = l0 + (r1 + r2) / math.sin(t1 + t2)  # along daughter 1, where the two daughters' walls part
    return SynthVessel("bifurcation", np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64),
                       ring_s, ring_r, centre, carina_s_m=float(carina), zone_m=2.0 * r0,
                       openings_m={"parent": ends[0], "daughter_1": ends[1], "daughter_2": ends[2]})


def punch_hole(vertices_m: np.ndarray, faces: np.ndarray, centre_m, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A broken copy of a mesh: the faces whose centroid lies within ``radius_m`` of ``centre_m`` removed (a
    hole in the wall around a wall point), unreferenced vertices dropped. Returns (vertices (V', 3), faces)."""
    v = np.asarray(vertices_m, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    keep = np.linalg.norm(v[f].mean(axis=1) - np.asarray(centre_m, dtype=np.float64), axis=1) > radius_m
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def vertex_noise(vertices_m: np.ndarray, faces: np.ndarray, sd_m: float, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A noisy copy of a mesh: coincident vertices merged (so that the surface stays closed where it was), then
    each vertex moved by an isotropic Gaussian of ``sd_m`` per coordinate. Returns (vertices, faces)."""
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices_m, dtype=np.float64), np.asarray(faces, dtype=np.int64), process=False)
    m.merge_vertices()
    v = np.asarray(m.vertices) + np.random.default_rng(seed).normal(0.0, sd_m, (len(m.vertices), 3))
    return v, np.asarray(m.faces, dtype=np.int64)


def wall_point(model, segment: int, vertices_m: np.ndarray) -> np.ndarray:
    """The mesh vertex (3,) on the wall beside the middle of route segment ``segment`` of a VesselModel, along the
    centreline's normal (where `punch_hole` makes a hole in a test)."""
    s = model.segment_start_m[segment] + 0.5 * model.segment_length_m[segment]
    c = np.array([np.interp(s, model.centreline_s_m, model.centreline_m[:, j]) for j in range(3)])
    n = np.array([np.interp(s, model.centreline_s_m, model.normal[:, j]) for j in range(3)])
    d = vertices_m - c
    along = d @ n
    perp = np.linalg.norm(d - along[:, None] * n, axis=1)
    return vertices_m[np.argmin(np.where(along > 0, perp, np.inf))]
