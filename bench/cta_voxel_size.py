"""Label volume (CTA segmentation) -> vessel: radius error against the exact truth as a function of voxel size.

Synthetic label volumes (voxel centres inside the exact surface are labelled) of a straight tube (radius
3 mm) and of a Y bifurcation (parent 3 mm, daughters 2.4 and 1.8 mm at 30 and 40 degrees), saved as NIfTI
and built through `vessel build` (marching cubes after a 1-voxel Gaussian, then the mesh pipeline). Errors
are over the segments outside the end segments and, for the Y, outside one parent diameter of the carina.
Writes bench/results/cta_voxel_size.json.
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

from vascsim.geometry.build import build_vessel, load_mesh  # noqa: E402
from vascsim.geometry.synth import bifurcation_sdf, synth_bifurcation  # noqa: E402

VOXELS_MM = (0.2, 0.3, 0.4, 0.6, 0.8)


def _grid(lo, hi, h):
    n = np.ceil((hi - lo) / h).astype(int)
    axes = [lo[i] + (np.arange(n[i]) + 0.5) * h for i in range(3)]
    return n, np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def tube_case(h_mm, d: Path):
    import nibabel as nib

    h = h_mm * 1e-3
    lo, hi = np.array([0.0, -6e-3, -6e-3]), np.array([40e-3, 6e-3, 6e-3])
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


def y_case(h_mm, d: Path):
    """A Y whose three branches run out through the volume's z faces (those faces are the openings)."""
    import nibabel as nib

    h = h_mm * 1e-3
    l0, zt = 20e-3, 20e-3                                    # parent below z = 0, daughters up to z = zt
    t1, t2 = np.radians(30.0), np.radians(40.0)
    sv = synth_bifurcation(lengths_m=(l0, zt / np.cos(t1), zt / np.cos(t2)), voxel_m=0.5e-3)
    k = int(round((l0 + zt) / h))
    z = -l0 + np.arange(k + 1) * (l0 + zt) / k               # voxel centres on both end planes exactly
    xy_lo, xy_hi = -zt * np.tan(t2) - 4e-3, zt * np.tan(t1) + 4e-3
    xs = np.arange(xy_lo, xy_hi, h)
    ys = np.arange(-4e-3, 4e-3 + h / 2, h)
    X = np.stack(np.meshgrid(xs, ys, z, indexing="ij"), -1).reshape(-1, 3)
    f = bifurcation_sdf(X, 3e-3, (2.4e-3, 1.8e-3), (30.0, 40.0), (2 * l0, 2 * zt / np.cos(t1), 2 * zt / np.cos(t2)))
    vol = (f <= 0).reshape(len(xs), len(ys), len(z)).astype(np.uint8)
    aff = np.diag([h_mm, h_mm, (l0 + zt) / k * 1e3, 1.0])
    aff[:3, 3] = np.array([xs[0], ys[0], z[0]]) * 1e3
    p = d / f"y_{h_mm}.nii.gz"
    nib.save(nib.Nifti1Image(vol, aff), p)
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
            "min_wall_distance_m": m.build["lumen_check"]["min_wall_distance_m"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out")
    a = ap.parse_args()
    res = {"tube": [], "bifurcation": []}
    with tempfile.TemporaryDirectory() as d:
        for h in VOXELS_MM:
            t = tube_case(h, Path(d))
            res["tube"].append(t)
            print(f"tube  voxel {h:.1f} mm: radius {t['mean_rel_err']:+.2%} (max {t['max_abs_rel_err']:.2%}), "
                  f"length {t['route_length_m'] * 1e3:.2f} / 40 mm")
            y = y_case(h, Path(d))
            res["bifurcation"].append(y)
            print(f"Y     voxel {h:.1f} mm: radius outside zone {y['mean_rel_err_outside_zone']:+.2%} "
                  f"(max {y['max_abs_rel_err_outside_zone']:.2%}), inside max {y['max_abs_rel_err_inside_zone']:.1%}")
    write("cta_voxel_size", res, a.out)


if __name__ == "__main__":
    main()
