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


def read_vmtk_centreline(path, units: str | None, cell: int | None = None):
    """Centreline points (K, 3) in metres, MIS radius (K,) in metres and section area (K,) m^2 or None.

    ``cell``: which polyline (VMTK writes one per source-target pair); default the longest."""
    from vtk.util.numpy_support import vtk_to_numpy

    fname = str(path)
    pd = read_vtk_polydata(path)
    pts = vtk_to_numpy(pd.GetPoints().GetData()).astype(np.float64)
    rad = vtk_to_numpy(pd.GetPointData().GetArray("MaximumInscribedSphereRadius")).astype(np.float64)
    area = None
    for name in ("CenterlineSectionArea", "SectionArea", "Area"):
        arr = pd.GetPointData().GetArray(name)
        if arr is not None:
            area = vtk_to_numpy(arr).astype(np.float64)
            break
    la = pd.GetLines()
    off = vtk_to_numpy(la.GetOffsetsArray())
    conn = vtk_to_numpy(la.GetConnectivityArray())
    lines = [conn[off[i]:off[i + 1]] for i in range(len(off) - 1)]
    if cell is None:
        cell = int(np.argmax([np.linalg.norm(np.diff(pts[c], axis=0), axis=1).sum() for c in lines]))
    if not (0 <= cell < len(lines)):
        raise InputError(f"polyline {cell} does not exist (the file has {len(lines)})", file=fname, field="--from")
    c = lines[cell]
    if units is None:
        ext = float(np.ptp(pts[c], axis=0).max())
        units = "mm" if ext > 2.0 else "m"
    scale = 1e-3 if units == "mm" else 1.0
    p, r = pts[c] * scale, rad[c] * scale
    a = None if area is None else area[c] * scale * scale
    if not np.all(np.isfinite(p)) or not np.all(r > 0):
        raise InputError("centreline points must be finite and MaximumInscribedSphereRadius positive", file=fname,
                         field="MaximumInscribedSphereRadius")
    return p, r, a, units


def label_volume_surface(path, label: int | None = None, smooth_voxels: float = 1.0):
    """Surface of a segmentation label volume: vertices (V, 3) in the file's world units (mm for NIfTI and
    NRRD unless they say otherwise), triangles (F, 3), and the unit.

    Voxels with value ``label`` (default: any non-zero) are the lumen. The mask is smoothed by a Gaussian of
    ``smooth_voxels`` voxels and its 0.5 level surface taken by marching cubes; the vessel's ends are where
    it meets the volume's faces (left open: the openings)."""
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
    from skimage.measure import marching_cubes  # noqa: F401 (checked early for a clear message)

    f = ndimage.gaussian_filter(mask.astype(np.float64), smooth_voxels, mode="nearest") if smooth_voxels > 0 \
        else mask.astype(np.float64)
    verts, faces, _, _ = marching_cubes(f, 0.5)
    v = verts @ affine[:3, :3].T + affine[:3, 3]
    if np.linalg.det(affine[:3, :3]) < 0:
        faces = faces[:, ::-1]
    if unit == "micron":
        v, unit = v * 1e-3, "mm"
    return v, faces.astype(np.int64), unit


def vessel_from_centreline(path, *, units=None, segment_count=30, segment_length_m=None, name=None):
    """A VesselModel from a VMTK / Slicer centreline: radii from the section areas when the file has them
    (equal-volume: sqrt(mean A / pi)), else from the maximum inscribed sphere radius (sqrt(mean r^2))."""
    from vascsim.core.frames import arc_length, bishop_frames, resample_uniform
    from vascsim.core.hashing import file_sha256
    from vascsim.core.vessel import VesselModel

    p, r, a, units = read_vmtk_centreline(path, units)
    s = arc_length(p)
    keep = np.concatenate([[True], np.diff(s) > 0])
    p, r, s = p[keep], r[keep], s[keep]
    a = a[keep] if a is not None else None
    length = float(s[-1])
    if segment_length_m is not None:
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
    t, n, b, k1, k2 = bishop_frames(pts, ss)
    seg = ss[-1] / segment_count
    return VesselModel(np.arange(segment_count) * seg, np.full(segment_count, seg), np.sqrt(mean_a / math.pi),
                       ss, pts, t, n, b, k1, k2, name=name or Path(path).stem,
                       source={"centreline_sha256": file_sha256(path), "centreline_file": Path(path).name,
                               "units": units},
                       build={"segment_count": segment_count, "segment_length_m": seg,
                              "method": "VMTK centreline: " + ("section areas" if a is not None
                                                               else "maximum inscribed sphere radius"),
                              "repairs": []})
