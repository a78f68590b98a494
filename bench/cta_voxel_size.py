"""Label volume (CTA segmentation) -> vessel: radius error against the exact truth as a function of voxel size,
and the stability of the branch-zone segments under flipped boundary voxels.

Synthetic label volumes (voxel centres inside the exact surface are labelled) of a straight tube (radius
3 mm) and of a Y bifurcation (parent 3 mm, daughters 2.4 and 1.8 mm at 30 and 40 degrees), saved as NIfTI
and built through `vessel build` (readers.label_volume_surface: a 1-voxel Gaussian with its curvature shift
undone, marching cubes at the level that encloses the labelled volume; then the mesh pipeline). Each case is
voxelised on GRID_OFFSETS grids shifted by random sub-voxel amounts (where the grid falls on the rim changes
a digitised radius by 1-2% at 0.8 mm: the bias is the mean over grids, the spread is reported). Errors are
over the segments outside the end segments and, for the Y, outside one parent diameter of the carina.
Flips: on the Y at FLIP_VOXELS_MM, FLIP_COUNTS random boundary voxels (labelled voxels with an unlabelled
6-neighbour and vice versa) change label; the change of each carina-zone segment's radius from the unflipped
build is reported (max over FLIP_SEEDS seeds). The bundled carotid, voxelised (centres inside its capped
surface, by ray parity) and cropped so that its vessels run out through the volume's faces, is built from the
common to the internal carotid and compared with its own mesh build, with and without flipped voxels (carina
zone: the segments within one common-carotid diameter of the junction). Writes
bench/results/cta_voxel_size.json (about 5 minutes).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.data import MESH_DIR  # noqa: E402
from vascsim.geometry.build import build_vessel, load_mesh  # noqa: E402
from vascsim.geometry.synth import bifurcation_sdf, synth_bifurcation  # noqa: E402

VOXELS_MM = (0.2, 0.3, 0.4, 0.6, 0.8)
GRID_OFFSETS = 3
FLIP_VOXELS_MM = (0.4, 0.8)
FLIP_COUNTS = (200, 1000, 2000)
FLIP_SEEDS = 2


def _grid(lo, hi, h):
    n = np.ceil((hi - lo) / h).astype(int)
    axes = [lo[i] + (np.arange(n[i]) + 0.5) * h for i in range(3)]
    return n, np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def tube_case(h_mm, d: Path, offset=(0.0, 0.0, 0.0)):
    import nibabel as nib

    h = h_mm * 1e-3
    lo, hi = np.array([0.0, -6e-3, -6e-3]) + np.asarray(offset) * h, np.array([40e-3, 6e-3, 6e-3])
    n, x = _grid(lo, hi, h)
    vol = ((x[:, 1] ** 2 + x[:, 2] ** 2) <= (3e-3) ** 2).reshape(tuple(n)).astype(np.uint8)
    aff = np.diag([h_mm, h_mm, h_mm, 1.0])
    aff[:3, 3] = lo * 1e3 + 0.5 * h_mm
    p = d / f"tube_{h_mm}.nii.gz"
    nib.save(nib.Nifti1Image(vol, aff), p)
    t0 = time.perf_counter()
    m = build_vessel(p, segment_count=20)
    err = m.segment_radius_m[1:-1] / 3e-3 - 1
    return {"voxel_mm": h_mm, "build_s": time.perf_counter() - t0, "mean_rel_err": float(err.mean()),
            "max_abs_rel_err": float(np.abs(err).max()), "route_length_m": m.route_length_m,
            "route_length_truth_m": 40e-3}


def y_volume(h_mm, d: Path, offset=(0.0, 0.0), flips: int = 0, seed: int = 0):
    """The Y's label volume as NIfTI (path, SynthVessel): its three branches run out through the volume's z faces
    (those faces are the openings); the x-y grid shifted by ``offset`` voxels; ``flips`` boundary voxels
    flipped."""
    import nibabel as nib

    h = h_mm * 1e-3
    l0, zt = 20e-3, 20e-3                                    # parent below z = 0, daughters up to z = zt
    t1, t2 = np.radians(30.0), np.radians(40.0)
    sv = synth_bifurcation(lengths_m=(l0, zt / np.cos(t1), zt / np.cos(t2)), voxel_m=0.5e-3)
    k = int(round((l0 + zt) / h))
    z = -l0 + np.arange(k + 1) * (l0 + zt) / k               # voxel centres on both end planes exactly
    xy_lo, xy_hi = -zt * np.tan(t2) - 4e-3, zt * np.tan(t1) + 4e-3
    xs = np.arange(xy_lo, xy_hi, h) + offset[0] * h
    ys = np.arange(-4e-3, 4e-3 + h / 2, h) + offset[1] * h
    X = np.stack(np.meshgrid(xs, ys, z, indexing="ij"), -1).reshape(-1, 3)
    f = bifurcation_sdf(X, 3e-3, (2.4e-3, 1.8e-3), (30.0, 40.0), (2 * l0, 2 * zt / np.cos(t1), 2 * zt / np.cos(t2)))
    vol = (f <= 0).reshape(len(xs), len(ys), len(z)).astype(np.uint8)
    changed = (np.zeros((0, 3)), np.zeros(0))
    if flips:
        new = flip_boundary_voxels(vol, flips, seed)
        ix = np.argwhere(new != vol)
        changed = (np.stack([xs[ix[:, 0]], ys[ix[:, 1]], z[ix[:, 2]]], 1),
                   new[tuple(ix.T)].astype(np.float64) - vol[tuple(ix.T)])
        vol = new
    aff = np.diag([h_mm, h_mm, (l0 + zt) / k * 1e3, 1.0])
    aff[:3, 3] = np.array([xs[0], ys[0], z[0]]) * 1e3
    p = d / f"y_{h_mm}_{flips}_{seed}.nii.gz"
    nib.save(nib.Nifti1Image(vol, aff), p)
    return p, sv, changed


def boundary_voxels(vol: np.ndarray) -> np.ndarray:
    """The label boundary: voxels with a 6-neighbour of the other label, off the volume's faces (bool mask)."""
    from scipy import ndimage

    m = vol > 0
    st = ndimage.generate_binary_structure(3, 1)
    edge = (m & ~ndimage.binary_erosion(m, st)) | (~m & ndimage.binary_dilation(m, st))
    edge[[0, -1]] = edge[:, [0, -1]] = edge[:, :, [0, -1]] = False
    return edge


def flip_boundary_voxels(vol: np.ndarray, count: int, seed: int) -> np.ndarray:
    """``count`` random voxels of the label boundary (a 6-neighbour of the other label; not on the volume's
    faces, which hold the openings) change label."""
    idx = np.argwhere(boundary_voxels(vol))
    pick = idx[np.random.default_rng(seed).choice(len(idx), size=min(count, len(idx)), replace=False)]
    out = vol.copy()
    out[tuple(pick.T)] = 1 - out[tuple(pick.T)]
    return out


def y_case(h_mm, d: Path, offset=(0.0, 0.0), flips: int = 0, seed: int = 0):
    """The Y built parent -> daughter 1: errors outside and inside the carina zone, and the radii; with flips,
    ``label_move``: the relative radius change per segment that the flipped labels imply (their net voxel count
    around the segment's stretch of the route, each voxel given to the nearest centreline sample, so in the
    carina zone the sibling's flips count too; as a volume change of the segment's equal-volume cylinder)."""
    p, sv, (fp, fs) = y_volume(h_mm, d, offset, flips, seed)
    loaded = load_mesh(p)
    ids = {k: int(np.argmin([np.linalg.norm(o.centroid_m - c) for o in loaded.openings]))
           for k, c in sv.openings_m.items()}
    t0 = time.perf_counter()
    m = build_vessel(p, segment_count=30, start=ids["parent"], end=ids["daughter_1"])
    out = sv.outside_zone(30)
    out[[0, -1]] = False
    err = m.segment_radius_m / sv.segment_radius_m(30) - 1
    return {"voxel_mm": h_mm, "build_s": time.perf_counter() - t0, "openings": len(loaded.openings),
            "mean_rel_err_outside_zone": float(err[out].mean()),
            "max_abs_rel_err_outside_zone": float(np.abs(err[out]).max()),
            "max_abs_rel_err_inside_zone": float(np.abs(err[~out]).max()),
            "route_length_m": m.route_length_m, "route_length_truth_m": sv.route_length_m,
            "min_wall_distance_m": m.build["lumen_check"]["min_wall_distance_m"],
            "radius_m": m.segment_radius_m.tolist(), "zone": (~sv.outside_zone(30)).tolist(),
            "label_move": _label_move(m, fp, fs, h_mm * 1e-3).tolist()}


def _label_move(m, pts, sign, h):
    """(N,) relative radius change implied by voxels added (+1) or removed (-1) at pts: each counted in the
    segment of the nearest centreline sample; dR/R = dV / (2 pi R^2 L)."""
    n = m.segment_count
    if len(pts) == 0:
        return np.zeros(n)
    from scipy.spatial import cKDTree

    _, i = cKDTree(m.centreline_m).query(pts)
    seg = m.segment_index(m.centreline_s_m[i])
    dv = np.bincount(seg[seg >= 0], weights=sign[seg >= 0], minlength=n) * h ** 3
    return dv / (2 * np.pi * m.segment_radius_m ** 2 * m.segment_length_m)


CAROTID = "carotids_beamadapter.stl"
CAROTID_VOXELS_MM = (0.4, 0.8)


def inside_by_scanlines(tris: np.ndarray, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Voxel centres (len(xs), len(ys), len(zs)) inside a closed triangle surface (T, 3, 3): for each (x, y)
    column, the z of its crossings with the triangles, inside between odd and even crossings (ray parity)."""
    out = np.zeros((len(xs), len(ys), len(zs)), dtype=bool)
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    lo, hi = tris[:, :, :2].min(axis=1), tris[:, :, :2].max(axis=1)
    for i, x in enumerate(xs):
        sel = (lo[:, 0] <= x) & (hi[:, 0] >= x)
        if not sel.any():
            continue
        A, B, C, ylo, yhi = a[sel], b[sel], c[sel], lo[sel, 1], hi[sel, 1]
        for j, y in enumerate(ys):
            t = (ylo <= y) & (yhi >= y)
            if not t.any():
                continue
            p, q, r = A[t], B[t], C[t]
            # barycentric coordinates of (x, y) in the projected triangle
            d = (q[:, 1] - r[:, 1]) * (p[:, 0] - r[:, 0]) + (r[:, 0] - q[:, 0]) * (p[:, 1] - r[:, 1])
            ok = np.abs(d) > 1e-30
            with np.errstate(divide="ignore", invalid="ignore"):
                l1 = ((q[:, 1] - r[:, 1]) * (x - r[:, 0]) + (r[:, 0] - q[:, 0]) * (y - r[:, 1])) / d
                l2 = ((r[:, 1] - p[:, 1]) * (x - r[:, 0]) + (p[:, 0] - r[:, 0]) * (y - r[:, 1])) / d
            l3 = 1 - l1 - l2
            hit = ok & (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
            z = np.sort(l1[hit] * p[hit, 2] + l2[hit] * q[hit, 2] + l3[hit] * r[hit, 2])
            out[i, j] = (np.searchsorted(z, zs) % 2) == 1
    return out


def carotid_volume(h_mm, d: Path, offset, flips: int = 0, seed: int = 0):
    """The bundled carotid voxelised (voxel centres inside its capped surface), cropped so that its three
    vessels run out through the volume's faces: the common carotid (opening 0) and the internal (opening 2) at
    their own y planes, the external through a z plane 1.5 mm below its rim. Returns the NIfTI path."""
    import nibabel as nib

    from vascsim.geometry.lumen import Lumen

    loaded = load_mesh(MESH_DIR / CAROTID, units="mm")
    lumen = Lumen(loaded.mesh.vertices, loaded.mesh.faces, loaded.openings)
    tris = lumen._closed_surface()
    ops = loaded.openings
    h = h_mm * 1e-3
    lo, hi = loaded.mesh.bounds
    y0, y1 = ops[2].centroid_m[1] + 0.3e-3, ops[0].centroid_m[1] - 0.3e-3
    z1 = ops[1].centroid_m[2] - 1.5e-3
    xs = np.arange(lo[0] - h, hi[0] + h, h) + offset[0] * h
    ys = np.arange(y0, y1, h) + offset[1] * h
    ys = ys[ys < y1]
    zs = np.arange(lo[2] - h, z1, h) + offset[2] * h
    zs = zs[zs < z1]
    vol = inside_by_scanlines(tris, xs, ys, zs).astype(np.uint8)
    if flips:
        vol = flip_boundary_voxels(vol, flips, seed)
    aff = np.diag([h_mm, h_mm, h_mm, 1.0])
    aff[:3, 3] = np.array([xs[0], ys[0], zs[0]]) * 1e3
    p = d / f"carotid_{h_mm}_{flips}_{seed}.nii.gz"
    nib.save(nib.Nifti1Image(vol, aff), p)
    return p, int(boundary_voxels(vol).sum())


def carotid_case(h_mm, d: Path, offset=(0.0, 0.0, 0.0), flips: int = 0, seed: int = 0, reference=None):
    """The carotid's label volume built from the common carotid to the internal (openings matched by centre)
    against the mesh build of the same route (``reference``): per-segment radii and errors."""
    p, nb = carotid_volume(h_mm, d, offset, flips, seed)
    first = load_mesh(MESH_DIR / CAROTID, units="mm").openings
    loaded = load_mesh(p)
    a, b = (int(np.argmin([np.linalg.norm(o.centroid_m - first[k].centroid_m) for o in loaded.openings]))
            for k in (0, 2))
    m = build_vessel(p, segment_count=30, start=a, end=b)
    out = {"voxel_mm": h_mm, "flipped": flips, "boundary_voxels": nb, "radius_m": m.segment_radius_m.tolist()}
    if reference is not None:
        out["rel_err"] = (m.segment_radius_m / reference.segment_radius_m - 1).tolist()
    return out


def _summary(rows, key):
    v = np.array([r[key] for r in rows])
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out")
    ap.add_argument("--flips-only", action="store_true", help="only the flipped-voxel runs (to cta_voxel_size_flips)")
    a = ap.parse_args()
    res = {"grid_offsets": GRID_OFFSETS, "tube": [], "bifurcation": [], "flips": []}
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as d:
        for h in (() if a.flips_only else VOXELS_MM):
            offs = [np.zeros(3)] + [rng.uniform(0, 1, 3) for _ in range(GRID_OFFSETS - 1)]
            ts = [tube_case(h, Path(d), o) for o in offs]
            ys = [y_case(h, Path(d), o[:2]) for o in offs]
            t = {"voxel_mm": h, "grids": ts, "mean_rel_err": _summary(ts, "mean_rel_err"),
                 "max_abs_rel_err": max(x["max_abs_rel_err"] for x in ts)}
            y = {"voxel_mm": h, "grids": ys, "mean_rel_err_outside_zone": _summary(ys, "mean_rel_err_outside_zone"),
                 "max_abs_rel_err_outside_zone": max(x["max_abs_rel_err_outside_zone"] for x in ys),
                 "max_abs_rel_err_inside_zone": max(x["max_abs_rel_err_inside_zone"] for x in ys)}
            res["tube"].append(t)
            res["bifurcation"].append(y)
            tm, ym = t["mean_rel_err"], y["mean_rel_err_outside_zone"]
            print(f"tube  voxel {h:.1f} mm: radius {tm['mean']:+.2%} over {GRID_OFFSETS} grids "
                  f"({tm['min']:+.2%} .. {tm['max']:+.2%}; max segment {t['max_abs_rel_err']:.2%})", flush=True)
            print(f"Y     voxel {h:.1f} mm: radius outside zone {ym['mean']:+.2%} ({ym['min']:+.2%} .. {ym['max']:+.2%}; "
                  f"max segment {y['max_abs_rel_err_outside_zone']:.2%}), inside max "
                  f"{y['max_abs_rel_err_inside_zone']:.1%}", flush=True)
        import nibabel as nib

        for h in FLIP_VOXELS_MM:
            nb = int(boundary_voxels(np.asarray(nib.load(y_volume(h, Path(d))[0]).dataobj)).sum())
            base = y_case(h, Path(d))
            r0, zone = np.array(base["radius_m"]), np.array(base["zone"])
            for n in FLIP_COUNTS:
                moves = []
                for seed in range(FLIP_SEEDS):
                    f = y_case(h, Path(d), flips=n, seed=seed)
                    rel = np.array(f["radius_m"]) / r0 - 1
                    lab = np.array(f["label_move"])
                    moves.append({"seed": seed, "max_abs_zone_move": float(np.abs(rel[zone]).max()),
                                  "max_abs_zone_label_move": float(np.abs(lab[zone]).max()),
                                  "max_abs_zone_move_beyond_labels": float(np.abs(rel - lab)[zone].max()),
                                  "zone_label_moves": lab[zone].tolist(),
                                  "max_abs_move_outside_zone": float(np.abs(rel[~zone][1:-1]).max()),
                                  "zone_moves": rel[zone].tolist()})
                row = {"voxel_mm": h, "flipped": n, "boundary_voxels": nb, "flipped_fraction": n / nb, "seeds": moves,
                       "max_abs_zone_move": max(m["max_abs_zone_move"] for m in moves),
                       "max_abs_move_outside_zone": max(m["max_abs_move_outside_zone"] for m in moves),
                       "max_abs_zone_label_move": max(m["max_abs_zone_label_move"] for m in moves),
                       "max_abs_zone_move_beyond_labels": max(m["max_abs_zone_move_beyond_labels"] for m in moves),
                       "zone_segments": int(zone.sum())}
                res["flips"].append(row)
                print(f"Y     voxel {h:.1f} mm, {n} flipped boundary voxels ({n / nb:.0%} of {nb}): carina-zone segments move up to "
                      f"{row['max_abs_zone_move']:.1%} ({row['zone_segments']} segments, {FLIP_SEEDS} seeds), others "
                      f"{row['max_abs_move_outside_zone']:.1%}; the flipped voxels' net volume around the zone "
                      f"segments is up to {row['max_abs_zone_label_move']:.1%} of radius", flush=True)
        # the bundled carotid voxelised, against its own mesh build (common -> internal carotid)
        ref = build_vessel(MESH_DIR / CAROTID, units="mm", start=0, end=2, segment_count=30)
        jd = ref.route["junctions"][0]["depth_m"]
        reach = 2.0 * load_mesh(MESH_DIR / CAROTID, units="mm").openings[0].radius_m   # one CCA diameter
        e = ref.segment_edges_m
        zone = (e[1:] > jd - reach) & (e[:-1] < jd + reach)
        res["carotid"] = {"zone_segments": np.flatnonzero(zone).tolist(), "junction_depth_m": jd, "bias": [],
                          "flips": []}
        for h in CAROTID_VOXELS_MM:
            offs = [np.zeros(3)] + [rng.uniform(0, 1, 3) for _ in range(GRID_OFFSETS - 1)]
            rows = [carotid_case(h, Path(d), o, reference=ref) for o in offs]
            err = np.array([r["rel_err"] for r in rows])
            inner = np.zeros(30, dtype=bool)
            inner[1:-1] = True
            row = {"voxel_mm": h, "grids": rows,
                   "mean_rel_err_outside_zone": float(err[:, inner & ~zone].mean()),
                   "max_abs_rel_err_outside_zone": float(np.abs(err[:, inner & ~zone]).max()),
                   "mean_rel_err_inside_zone": float(err[:, zone].mean()),
                   "max_abs_rel_err_inside_zone": float(np.abs(err[:, zone]).max())}
            res["carotid"]["bias"].append(row)
            print(f"carotid voxel {h:.1f} mm against its mesh build: radius outside the carina zone "
                  f"{row['mean_rel_err_outside_zone']:+.2%} (max {row['max_abs_rel_err_outside_zone']:.1%}), inside "
                  f"{row['mean_rel_err_inside_zone']:+.2%} (max {row['max_abs_rel_err_inside_zone']:.1%}), "
                  f"{GRID_OFFSETS} grids", flush=True)
            r0 = np.array(rows[0]["radius_m"])
            for n in FLIP_COUNTS:
                mv = []
                for seed in range(FLIP_SEEDS):
                    f = carotid_case(h, Path(d), offs[0], flips=n, seed=seed)
                    mv.append(np.array(f["radius_m"]) / r0 - 1)
                mv = np.array(mv)
                fr = {"voxel_mm": h, "flipped": n, "boundary_voxels": rows[0]["boundary_voxels"],
                      "flipped_fraction": n / rows[0]["boundary_voxels"], "moves": mv.tolist(),
                      "max_abs_zone_move": float(np.abs(mv[:, zone]).max()),
                      "max_abs_move_outside_zone": float(np.abs(mv[:, inner & ~zone]).max())}
                res["carotid"]["flips"].append(fr)
                print(f"carotid voxel {h:.1f} mm, {n} flipped boundary voxels ({fr['flipped_fraction']:.0%} of "
                      f"{fr['boundary_voxels']}): carina-zone segments move up to {fr['max_abs_zone_move']:.1%} "
                      f"({int(zone.sum())} segments, {FLIP_SEEDS} seeds), others {fr['max_abs_move_outside_zone']:.1%}",
                      flush=True)
    write("cta_voxel_size_flips" if a.flips_only else "cta_voxel_size", res, a.out)


if __name__ == "__main__":
    main()
