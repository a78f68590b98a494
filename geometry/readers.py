"""Other inputs to `vessel build`: VTK surfaces (.vtp, .vtk), segmentation label volumes (NIfTI, NRRD),
and VMTK / 3D Slicer centreline files (.vtp polylines with MaximumInscribedSphereRadius).

vtk, nibabel, pynrrd and scikit-image are imported only when such a file is read (the geometry extra).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vascsim.core.errors import InputError

VTK_SUFFIXES = (".vtp", ".vtk")
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr")


def suffix_of(path) -> str:
    name = str(path).lower()
    return ".nii.gz" if name.endswith(".nii.gz") else Path(name).suffix


def _need(module: str, package: str, fname: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(f"reading this file needs the Python package {package!r} "
                         f"(pip install 'vascsim[geometry]')", file=fname) from None


def read_vtk_polydata(path):
    """The vtkPolyData of a .vtp (XML) or legacy .vtk file."""
    fname = str(path)
    vtk = _need("vtk", "vtk", fname)
    vtk.vtkObject.GlobalWarningDisplayOff()   # a bad file is reported below, in one line
    if suffix_of(path) == ".vtp":
        r = vtk.vtkXMLPolyDataReader()
    else:
        r = vtk.vtkPolyDataReader()
    r.SetFileName(fname)
    r.Update()
    pd = r.GetOutput()
    if pd is None or pd.GetNumberOfPoints() == 0:
        raise InputError("not a readable VTK polydata file (no points)", file=fname)
    return pd


def vtk_surface(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) in file units and triangles (F, 3) of a VTK surface (polygons triangulated)."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    pd = read_vtk_polydata(path)
    tf = vtk.vtkTriangleFilter()
    tf.SetInputData(pd)
    tf.Update()
    out = tf.GetOutput()
    if out.GetNumberOfPolys() == 0:
        raise InputError("the VTK file holds no surface polygons (a centreline file? it has "
                         f"{pd.GetNumberOfLines()} lines)", file=str(path))
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(np.float64)
    cells = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return v, cells.astype(np.int64)


def is_vmtk_centreline(path) -> bool:
    """True for a .vtp/.vtk polyline file with a MaximumInscribedSphereRadius point array."""
    if suffix_of(path) not in VTK_SUFFIXES:
        return False
    pd = read_vtk_polydata(path)
    return pd.GetNumberOfLines() > 0 and pd.GetNumberOfPolys() == 0 and \
        pd.GetPointData().GetArray("MaximumInscribedSphereRadius") is not None


def read_vmtk_centreline(path, units: str | None, cell: int | None = None) -> dict:
    """One polyline of a VMTK / Slicer centreline file, in metres.

    Returns a dict: ``points_m`` (K, 3), ``mis_radius_m`` (K,), ``area_m2`` (K,) or None (a section-area
    array: CenterlineSectionArea, SectionArea or Area), ``closed`` (K,) bool or None
    (CenterlineSectionClosed), ``units``, ``cell`` (which polyline) and ``cells`` (how many the file has).
    ``cell``: default the longest (VMTK writes one per source-target pair)."""
    from vtk.util.numpy_support import vtk_to_numpy

    fname = str(path)
    pd = read_vtk_polydata(path)
    pts = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
    rad = vtk_to_numpy(pd.GetPointData().GetArray("MaximumInscribedSphereRadius")).astype(np.float64)
    area = closed = None
    for name in ("CenterlineSectionArea", "SectionArea", "Area"):
        arr = pd.GetPointData().GetArray(name)
        if arr is not None:
            area = vtk_to_numpy(arr).astype(np.float64)
            break
    arr = pd.GetPointData().GetArray("CenterlineSectionClosed")
    if arr is not None:
        closed = vtk_to_numpy(arr).astype(np.float64) > 0
    la = pd.GetLines()
    off = vtk_to_numpy(la.GetOffsetsArray())
    conn = vtk_to_numpy(la.GetConnectivityArray())
    lines = [conn[off[i]:off[i + 1]] for i in range(len(off) - 1)]
    lines = [c for c in lines if len(c) >= 2]
    if not lines:
        raise InputError("the centreline file holds no polyline of 2 or more points", file=fname)
    if cell is None:
        cell = int(np.argmax([np.linalg.norm(np.diff(pts[c], axis=0), axis=1).sum() for c in lines]))
    if not (0 <= cell < len(lines)):
        raise InputError(f"polyline {cell} does not exist (the file has {len(lines)})", file=fname)
    c = lines[cell]
    if units is None:
        ext = float(np.ptp(pts[c], axis=0).max())
        units = "mm" if ext > 2.0 else "m"
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}.get(units)
    if scale is None:
        raise InputError(f"units must be mm, cm or m, got {units!r}", field="--units")
    p, r = pts[c] * scale, rad[c] * scale
    if not np.all(np.isfinite(p)) or not np.all(np.isfinite(r)) or not np.all(r > 0):
        bad = int(np.flatnonzero(~(np.isfinite(p).all(axis=1) & np.isfinite(r) & (r > 0)))[0])
        raise InputError(f"point {int(c[bad])}: centreline points must be finite and MaximumInscribedSphereRadius "
                         f"positive", file=fname, field="MaximumInscribedSphereRadius")
    return {"points_m": p, "mis_radius_m": r, "area_m2": None if area is None else area[c] * scale * scale,
            "closed": None if closed is None else closed[c], "units": units, "cell": cell, "cells": len(lines)}


def label_volume_surface(path, label: int | None = None, smooth_voxels: float = 1.0):
    """Surface of a segmentation label volume: vertices (V, 3) in the file's world units (mm for NIfTI and
    NRRD unless they say otherwise), triangles (F, 3), and the unit.

    Voxels with value ``label`` (default: any non-zero) are the lumen. The mask is smoothed by a Gaussian of
    ``smooth_voxels`` voxels with its curvature shift undone (``subvoxel_field``), and the level surface that
    encloses the labelled voxels' volume (``volume_level``, near 0.5) taken by marching cubes; the vessel's
    ends are where it meets the volume's faces (left open: the openings)."""
    from scipy import ndimage

    fname = str(path)
    suf = suffix_of(path)
    if suf in (".nii", ".nii.gz"):
        nib = _need("nibabel", "nibabel", fname)
        try:
            img = nib.load(fname)
            data = np.asarray(img.dataobj)
            affine = np.asarray(img.affine, dtype=np.float64)
            unit = img.header.get_xyzt_units()[0]
            unit = "mm" if unit in (None, "unknown") else unit   # NIfTI's default spatial unit
        except Exception as e:
            raise InputError(f"not a readable NIfTI file ({type(e).__name__}: {str(e)[:100]})", file=fname) from None
    else:
        nrrd = _need("nrrd", "pynrrd", fname)
        try:
            data, hdr = nrrd.read(fname)
        except Exception as e:
            raise InputError(f"not a readable NRRD file ({type(e).__name__}: {str(e)[:100]})", file=fname) from None
        affine = np.eye(4)
        if "space directions" in hdr and hdr["space directions"] is not None:
            affine[:3, :3] = np.asarray(hdr["space directions"], dtype=np.float64).T
        elif "spacings" in hdr:
            affine[:3, :3] = np.diag(np.asarray(hdr["spacings"], dtype=np.float64))
        if "space origin" in hdr:
            affine[:3, 3] = np.asarray(hdr["space origin"], dtype=np.float64)
        units = hdr.get("space units")
        unit = (units[0] if units else "mm") or "mm"
    if data.ndim != 3:
        raise InputError(f"a label volume must be 3-D, this one has shape {data.shape}", file=fname)
    if unit not in ("mm", "m", "meter", "micron"):
        raise InputError(f"unsupported spatial unit {unit!r} (use mm or m)", file=fname)
    unit = {"meter": "m"}.get(unit, unit)
    mask = (data == label) if label is not None else (data != 0)
    if mask.sum() < 8:
        raise InputError("the label volume holds no vessel (fewer than 8 labelled voxels)", file=fname)
    _need("skimage", "scikit-image", fname)
    from skimage.measure import marching_cubes

    f = subvoxel_field(mask, smooth_voxels)
    level = volume_level(f, int(mask.sum())) if smooth_voxels > 0 else 0.5
    verts, faces, _, _ = marching_cubes(f, level)
    v = verts @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:
        faces = faces[:, ::-1]
    if unit == "micron":
        v, unit = v * 1e-3, "mm"
    label_volume_surface.last_level = level
    return v, faces.astype(np.int64), unit


def subvoxel_field(mask: np.ndarray, sigma_voxels: float = 1.0) -> np.ndarray:
    """A smooth field (same shape) whose 0.5 level is a sub-voxel estimate of a binary mask's boundary.

    A Gaussian of ``sigma_voxels`` removes the voxel staircase but moves the 0.5 level of a curved boundary
    inwards by about sigma^2 / 2R (3.6% of the radius for a 3 mm vessel in 0.8 mm voxels): the first-order
    deconvolution g - (sigma^2 / 2) lap g (lap: the discrete Laplacian, in voxel units) undoes that shift
    while the high spatial frequencies (the staircase, single flipped voxels) stay filtered."""
    from scipy import ndimage

    m = mask.astype(np.float64)
    if sigma_voxels <= 0:
        return m
    g = ndimage.gaussian_filter(m, sigma_voxels, mode="nearest")
    lap = sum(ndimage.correlate1d(g, [1.0, -2.0, 1.0], axis=a, mode="nearest") for a in range(g.ndim))
    return g - 0.5 * sigma_voxels ** 2 * lap


def volume_level(f: np.ndarray, voxels: int, lo: float = 0.3, hi: float = 0.7) -> float:
    """The level c (within [lo, hi]) at which the region f > c holds ``voxels`` voxels of volume, counted with
    sub-voxel partial volumes clip(1/2 + (f - c) / |grad f|, 0, 1): the labelled voxels' count is an unbiased
    estimate of the lumen's volume, so the surface is placed where it encloses that volume (marching cubes
    of a binary or smoothed mask at 0.5 encloses 1-6% less at 2-4 voxels of radius)."""
    band = (f > 0.02) & (f < 0.98)
    above = float(np.count_nonzero(f >= 0.98))
    fb = f[band]
    gr = np.linalg.norm(np.stack([x[band] for x in np.gradient(f)]), axis=0)
    gr = np.maximum(gr, 1e-6)

    def vol(c):
        return above + float(np.clip(0.5 + (fb - c) / gr, 0.0, 1.0).sum())

    if vol(lo) < voxels:
        return lo
    if vol(hi) > voxels:
        return hi
    a, b = lo, hi
    for _ in range(40):
        c = 0.5 * (a + b)
        if vol(c) > voxels:
            a = c
        else:
            b = c
    return 0.5 * (a + b)


CENTRELINE_SUFFIXES = ("_centerlines", "_centerline", "_centrelines", "_centreline", "_cl", "-centerlines",
                       "-centerline", "-centreline", "-cl", ".centerline", ".centreline")
SURFACE_SUFFIXES = (".stl", ".obj", ".ply", ".vtp", ".vtk")

CONVENTIONS = {
    "branch_cut_section_area": "branch-cut equal-area radius along the route: sqrt(mean A / pi) of the route's "
                               "own cross-sections, a sibling branch's lumen cut off at bifurcations (the mesh "
                               "path; docs/geometry.md)",
    "whole_surface_section_area": "the file's CenterlineSectionArea: equal-area radius of the WHOLE plane section "
                                  "(at a bifurcation it holds the sibling's lumen too: up to +47% at the carotid "
                                  "carina against the branch-cut convention); give the surface (--surface) for "
                                  "the branch-cut convention",
    "inscribed_sphere": "the file's MaximumInscribedSphereRadius (sqrt(mean r^2)): the largest ball inside the "
                        "lumen, below the equal-area radius wherever a section is not a circle (up to 19% "
                        "below the mesh build on the carotid); give the surface (--surface) for the "
                        "branch-cut convention",
}


def surface_beside(path) -> Path | None:
    """The surface mesh beside a centreline file: the same stem (or the stem without a centreline suffix such
    as ``_centerline`` or ``_cl``) with a surface suffix, not itself a centreline file. None if there is none."""
    path = Path(path)
    stem = path.name[:-len(suffix_of(path))] if suffix_of(path) else path.name
    stems = [stem] + [stem[:-len(s)] for s in CENTRELINE_SUFFIXES if stem.lower().endswith(s) and len(stem) > len(s)]
    for st in stems:
        for suf in SURFACE_SUFFIXES:
            for cand in (path.with_name(st + suf), path.with_name(st + suf.upper())):
                if cand.is_file() and cand.resolve() != path.resolve() and not is_vmtk_centreline(cand):
                    return cand
    return None


def _wider_end_first(r: np.ndarray, s: np.ndarray, band_m: float) -> bool | None:
    """True when the polyline's end is wider than its start (mean inscribed radius over ``band_m`` of
    length at each end, more than 5% apart); None when the ends are too alike to tell."""
    a = float(np.mean(r[s <= min(band_m, 0.25 * s[-1])]))
    b = float(np.mean(r[s >= s[-1] - min(band_m, 0.25 * s[-1])]))
    if abs(a - b) <= 0.05 * max(a, b):
        return None
    return b > a


def vessel_from_centreline(path, *, units=None, segment_count=30, segment_length_m=None, name=None,
                           start: int | None = None, end: int | None = None, surface=None, find_surface=True):
    """A VesselModel from a VMTK / Slicer centreline file (.vtp/.vtk polyline with MaximumInscribedSphereRadius).

    With its surface (``surface``, or one found beside the file by ``surface_beside``) the vessel is built by
    the mesh path between the openings at the centreline's ends (or ``start``/``end``): the branch-cut
    equal-area radius, the one convention of every mesh and label volume. Alone, the radii follow the
    file's own convention, recorded in ``build.radius_convention`` and said in ``build.repairs``: section
    areas where the file has them (only closed, non-empty sections: ``CenterlineSectionClosed`` honoured, the
    others interpolated between their neighbours; equal volume sqrt(mean A / pi)), else the inscribed-sphere
    radius (sqrt(mean r^2)). A file that runs from its narrower end is reversed
    so the route starts at the wider end, the inlet, and said. ``start``/``end`` choose openings of a surface:
    refused without one."""
    if surface is None and find_surface:
        surface = surface_beside(path)
    if surface is not None:
        return _centreline_on_surface(path, surface, units=units, segment_count=segment_count,
                                      segment_length_m=segment_length_m, name=name, start=start, end=end)
    if start is not None or end is not None:
        raise InputError("--from/--to choose openings of a surface mesh, and a centreline file alone has none: "
                         "give the vessel's surface with --surface MESH (or put it beside the file with the "
                         "same stem) to build between chosen openings, or drop --from/--to",
                         file=str(path), field="--from" if start is not None else "--to")
    return _centreline_alone(path, units=units, segment_count=segment_count, segment_length_m=segment_length_m,
                             name=name)


def _centreline_alone(path, *, units, segment_count, segment_length_m, name):
    from vascsim.core.frames import arc_length, bishop_frames, resample_uniform
    from vascsim.core.hashing import file_sha256
    from vascsim.core.vessel import VesselModel
    from vascsim.geometry.build import CURVATURE_SCALE

    fname = str(path)
    c = read_vmtk_centreline(path, units)
    p, r, a, closed, units = c["points_m"], c["mis_radius_m"], c["area_m2"], c["closed"], c["units"]
    notes = []
    if c["cells"] > 1:
        notes.append(f"the file holds {c['cells']} polylines: used the longest ({c['cell']})")
    s = arc_length(p)
    keep = np.concatenate([[True], np.diff(s) > 0])
    p, r, s = p[keep], r[keep], s[keep]
    a = a[keep] if a is not None else None
    closed = closed[keep] if closed is not None else None
    if len(p) < 2:
        raise InputError("the centreline has fewer than 2 distinct points", file=fname)
    length = float(s[-1])
    dropped = {"unclosed": 0, "empty": 0, "of": int(len(p))}
    convention = "inscribed_sphere"
    if a is not None:
        good = np.isfinite(a) & (a > 0)
        dropped["empty"] = int((~good).sum())
        if closed is not None:
            dropped["unclosed"] = int((good & ~closed).sum())
            good &= closed
        if good.sum() >= max(2, 0.5 * len(a)):
            convention = "whole_surface_section_area"
            if not good.all():
                a = np.interp(s, s[good], a[good])
                notes.append(f"{dropped['unclosed']} unclosed (CenterlineSectionClosed = 0) and {dropped['empty']} "
                             f"empty or zero-area sections of {len(good)} dropped: their areas interpolated between "
                             f"the closed ones on either side")
        else:
            notes.append(f"only {int(good.sum())} of {len(good)} sections are closed and non-empty: the section "
                         f"areas are not used")
            a = None
    wider = _wider_end_first(r, s, 2.0 * float(np.median(r)))
    reversed_ = bool(wider)
    if wider is None:
        notes.append("the file's two ends are equally wide (within 5%): its direction is kept (depth 0 at its "
                     "first point)")
    if reversed_:
        p, r = p[::-1].copy(), r[::-1].copy()
        a = a[::-1].copy() if a is not None else None
        s = arc_length(p)
        notes.append("the file runs from its narrower end to its wider one: reversed, so the route starts at the "
                     "wider end (the inlet, as for a mesh)")
    if segment_length_m is not None:
        if not (segment_length_m > 0):
            raise InputError("segment length must be positive", field="--segment-length-m")
        segment_count = max(2, int(round(length / segment_length_m)))
    if segment_count is None or segment_count < 2:
        raise InputError(f"need at least 2 segments, got {segment_count}", field="--segments")
    quantity = a if a is not None else math.pi * r ** 2
    q = np.linspace(0, length, 40 * segment_count + 1)
    aq = np.interp(q, s, quantity)
    edges = np.linspace(0, length, segment_count + 1)
    idx = np.clip(np.searchsorted(edges, 0.5 * (q[1:] + q[:-1])) - 1, 0, segment_count - 1)
    mid = 0.5 * (aq[1:] + aq[:-1])
    mean_a = np.bincount(idx, weights=mid, minlength=segment_count) / np.bincount(idx, minlength=segment_count)
    pts = resample_uniform(p, max(64, len(p)))[1]
    ss = arc_length(pts)
    scale = CURVATURE_SCALE * float(np.median(r))
    t, n, b, k1, k2 = bishop_frames(pts, ss, smooth_m=scale)
    seg = ss[-1] / segment_count
    notes.insert(0, "radii: " + CONVENTIONS[convention])
    return VesselModel(np.arange(segment_count) * seg, np.full(segment_count, seg), np.sqrt(mean_a / math.pi),
                       ss, pts, t, n, b, k1, k2, name=name or Path(path).stem,
                       source={"centreline_sha256": file_sha256(path), "centreline_file": Path(path).name,
                               "units": units},
                       build={"segment_count": segment_count, "segment_length_m": seg,
                              "method": "VMTK centreline: " + ("section areas" if a is not None
                                                               else "maximum inscribed sphere radius"),
                              "radius_convention": convention, "dropped_sections": dropped,
                              "reversed": reversed_, "polyline": c["cell"], "curvature_smoothing_m": scale,
                              "repairs": notes})


def _centreline_on_surface(path, surface, *, units, segment_count, segment_length_m, name, start, end):
    """The mesh path between the openings of ``surface`` at the centreline's two ends (see
    ``vessel_from_centreline``)."""
    from vascsim.core.hashing import file_sha256
    from vascsim.geometry.build import build_vessel, load_mesh, pick_inlet

    fname = str(path)
    loaded = load_mesh(surface, units)
    c = read_vmtk_centreline(path, loaded.units)
    p = c["points_m"]
    ops = loaded.openings
    notes = [f"centreline file {Path(path).name} with its surface {Path(surface).name}: the vessel is built from "
             f"the surface (branch-cut sections), the file's own radii are not used"]
    if len(ops) < 2:
        raise InputError(f"the surface {Path(surface).name} has {len(ops)} opening(s): building along the "
                         f"centreline needs two (or build the centreline file alone with no surface beside it)",
                         file=str(surface))
    ends = []
    for e in (p[0], p[-1]):
        d = np.array([np.linalg.norm(o.centroid_m - e) / o.radius_m for o in ops])
        ends.append(int(np.argmin(d)))
        if d.min() > 2.0:
            o = ops[int(np.argmin(d))]
            raise InputError(f"the centreline's end at ({', '.join(f'{x * 1e3:.1f}' for x in e)}) mm is "
                             f"{d.min() * o.radius_m * 1e3:.1f} mm from the nearest opening of "
                             f"{Path(surface).name} (opening {o.index}, radius {o.radius_m * 1e3:.2f} mm): not "
                             f"this surface's centreline, or not in its units", file=fname)
    if ends[0] == ends[1]:
        raise InputError(f"both ends of the centreline are at opening {ends[0]} of {Path(surface).name}",
                         file=fname)
    if start is None and end is None:
        inlet = pick_inlet(loaded)
        a, b = ends
        if b == inlet or (a != inlet and ops[b].radius_m > ops[a].radius_m):
            a, b = b, a
        start, end = a, b
        how = "the openings at the centreline's ends, from the " + ("inlet" if a == inlet else "wider one")
    else:
        how = "--from/--to"
        if start is None:
            start = ends[1] if end == ends[0] else ends[0]
        if end is None:
            end = ends[1] if start == ends[0] else ends[0]
    if (start, end) == (ends[1], ends[0]):
        notes.append(f"the file runs from opening {ends[0]} to {ends[1]}: the route runs the other way, from "
                     f"opening {start} ({how})")
    elif (start, end) != (ends[0], ends[1]):
        notes.append(f"the route ({how}: openings {start} -> {end}) is not the centreline's "
                     f"({ends[0]} -> {ends[1]})")
    model = build_vessel(surface, units=loaded.units, segment_count=segment_count, segment_length_m=segment_length_m,
                         start=start, end=end, name=name or Path(path).stem, loaded=loaded)
    model.build["repairs"] = notes + model.build.get("repairs", [])
    model.build["radius_convention"] = "branch_cut_section_area"
    model.build["centreline_file"] = {"file": Path(path).name, "sha256": file_sha256(path), "polyline": c["cell"],
                                      "openings_at_ends": ends,
                                      "reversed": bool((start, end) == (ends[1], ends[0]))}
    return model
