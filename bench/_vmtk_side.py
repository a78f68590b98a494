"""Run inside a VMTK 1.5.2 environment (Python 3.12; see bench/vmtk_compare.py). Not imported by vascsim.

Usage: python _vmtk_side.py job.json out.json. The job gives an STL surface (mm), the route's source and
target points and the other openings' points (opening centroids, mm). Writes, for the route: the VMTK
centreline points, MaximumInscribedSphereRadius, CenterlineSectionArea and CenterlineSectionClosed, on the
whole surface and on the surface clipped to the route's branch groups (vmtkbranchclipper); for the tree from
the route's start: the points of the bifurcation (blanked) groups of vmtkbranchextractor.
"""

import json
import sys

import numpy as np
import vtk
from vmtk import vmtkscripts
from vtk.util.numpy_support import vtk_to_numpy


def read_stl(path):
    r = vtk.vtkSTLReader()
    r.SetFileName(path)
    r.Update()
    clean = vtk.vtkCleanPolyData()
    clean.SetInputData(r.GetOutput())
    clean.Update()
    return clean.GetOutput()


def profile_ids(surface, points):
    """VMTK's open-profile index of each opening (matched by the cap centres to the given centroids)."""
    from vmtk import vtkvmtk

    tri = vtk.vtkTriangleFilter()
    tri.SetInputData(surface)
    tri.Update()
    cap = vtkvmtk.vtkvmtkCapPolyData()
    cap.SetInputConnection(tri.GetOutputPort())
    cap.SetDisplacement(0.0)
    cap.SetInPlaneDisplacement(0.0)
    cap.Update()
    ids = cap.GetCapCenterIds()
    out = cap.GetOutput()
    centres = np.array([out.GetPoint(ids.GetId(i)) for i in range(ids.GetNumberOfIds())])
    return [int(np.argmin(np.linalg.norm(centres - np.asarray(p), axis=1))) for p in points], centres


def centerlines(surface, source, targets, step, reuse=None):
    """VMTK centrelines from the open profile nearest ``source`` to those nearest ``targets`` (capped ends).
    ``reuse``: an earlier vmtkCenterlines run on the same surface (its Delaunay tessellation and Voronoi
    diagram are reused)."""
    (src,), _ = profile_ids(surface, [source])
    tgt, _ = profile_ids(surface, targets)
    c = vmtkscripts.vmtkCenterlines()
    c.Surface = surface
    c.SeedSelectorName = "profileidlist"
    c.SourceIds = [src]
    c.TargetIds = tgt
    c.AppendEndPoints = 1
    c.Resampling = 1
    c.ResamplingStepLength = step
    if reuse is not None:
        c.DelaunayTessellation = reuse.DelaunayTessellation
        c.VoronoiDiagram = reuse.VoronoiDiagram
        c.PoleIds = reuse.PoleIds
    c.Execute()
    return c


def sections(surface, cl):
    sec = vmtkscripts.vmtkCenterlineSections()
    sec.Surface = surface
    sec.Centerlines = cl
    sec.Execute()
    pd = sec.Centerlines.GetPointData()
    return (vtk_to_numpy(pd.GetArray("CenterlineSectionArea")).tolist(),
            vtk_to_numpy(pd.GetArray("CenterlineSectionClosed")).tolist())


def cells_of(pd):
    off = vtk_to_numpy(pd.GetLines().GetOffsetsArray())
    conn = vtk_to_numpy(pd.GetLines().GetConnectivityArray())
    return [conn[off[i]:off[i + 1]] for i in range(len(off) - 1)]


def main():
    job = json.load(open(sys.argv[1]))
    surface = read_stl(job["surface_stl_mm"])
    step = job.get("step_mm", 0.2)
    run = centerlines(surface, job["source_mm"], [job["target_mm"]], step)
    cl = run.Centerlines
    pts = vtk_to_numpy(cl.GetPoints().GetData())
    area, closed = sections(surface, cl)
    out = {"points_mm": pts.tolist(),
           "mis_radius_mm": vtk_to_numpy(cl.GetPointData().GetArray("MaximumInscribedSphereRadius")).tolist(),
           "section_area_mm2": area, "section_closed": closed,
           "cells": [c.tolist() for c in cells_of(cl)]}
    # VMTK's centreline smoothing at its defaults (100 iterations, factor 0.1): the Voronoi path zigzags
    copy = vtk.vtkPolyData()
    copy.DeepCopy(cl)
    sm = vmtkscripts.vmtkCenterlineSmoothing()
    sm.Centerlines = copy
    sm.Execute()
    out["smoothed_points_mm"] = vtk_to_numpy(sm.Centerlines.GetPoints().GetData()).tolist()
    # the tree from the route's start to every other opening, one at a time,
    # split into groups: the route is one of its paths, its bifurcations are where the others leave it
    app = vtk.vtkAppendPolyData()
    app.AddInputData(cl)
    reached = 1
    for t in job["others_mm"]:
        one = centerlines(surface, job["source_mm"], [t], step).Centerlines
        if one is not None and one.GetNumberOfPoints() > 1:
            app.AddInputData(one)
            reached += 1
    out["tree_outlets_reached"] = reached
    out["bifurcation_points_mm"] = []
    if reached >= 2:
        app.Update()
        be = vmtkscripts.vmtkBranchExtractor()
        be.Centerlines = app.GetOutput()
        be.RadiusArrayName = "MaximumInscribedSphereRadius"
        be.Execute()
        t = be.Centerlines
        tp = vtk_to_numpy(t.GetPoints().GetData())
        blank = vtk_to_numpy(t.GetCellData().GetArray("Blanking"))
        gid = vtk_to_numpy(t.GetCellData().GetArray("GroupIds"))
        cells = cells_of(t)
        out["bifurcation_points_mm"] = [tp[c].tolist() for c, b in zip(cells, blank) if b]
        # the route's groups: those whose centreline lies along the route (within 1 mm)
        keep = set()
        for c, g in zip(cells, gid):
            d = np.linalg.norm(tp[c][:, None, :] - pts[None], axis=2).min(axis=1)
            if np.mean(d < 1.0) > 0.5:
                keep.add(int(g))
        out["route_groups"] = sorted(keep)
        bc = vmtkscripts.vmtkBranchClipper()
        bc.Surface = surface
        bc.Centerlines = t
        bc.GroupIdsArrayName = "GroupIds"
        bc.RadiusArrayName = "MaximumInscribedSphereRadius"
        bc.BlankingArrayName = "Blanking"
        bc.GroupIds = sorted(keep)
        bc.InsideOut = 0   # keep the listed groups
        bc.Interactive = 0
        bc.Execute()
        out["clipped_cells"] = int(bc.Surface.GetNumberOfCells())
        out["surface_cells"] = int(surface.GetNumberOfCells())
        if out["clipped_cells"] > 0 and job.get("clipped_vtp"):
            w = vtk.vtkXMLPolyDataWriter()
            w.SetFileName(job["clipped_vtp"])
            w.SetInputData(bc.Surface)
            w.Write()
        if out["clipped_cells"] > 0:
            # vtkvmtkPolyDataCenterlineSections can crash on a clipped surface: run it in a child process
            import subprocess
            import tempfile
            from pathlib import Path

            with tempfile.TemporaryDirectory() as d:
                sp, cp, op = Path(d) / "s.vtp", Path(d) / "c.vtp", Path(d) / "o.json"
                for data, path in ((bc.Surface, sp), (cl, cp)):
                    w = vtk.vtkXMLPolyDataWriter()
                    w.SetFileName(str(path))
                    w.SetInputData(data)
                    w.Write()
                r = subprocess.run([sys.executable, __file__, "--sections", str(sp), str(cp), str(op)],
                                   capture_output=True)
                if r.returncode == 0:
                    ca, cc = json.loads(op.read_text())
                    out["clipped_section_area_mm2"], out["clipped_section_closed"] = ca, cc
                else:
                    out["clipped_sections_failed"] = f"vmtkcenterlinesections exit code {r.returncode}"
    json.dump(out, open(sys.argv[2], "w"))


def read_vtp(path):
    r = vtk.vtkXMLPolyDataReader()
    r.SetFileName(path)
    r.Update()
    return r.GetOutput()


if __name__ == "__main__":
    if sys.argv[1] == "--sections":
        surf = read_vtp(sys.argv[2])
        tri = vtk.vtkTriangleFilter()
        tri.SetInputData(surf)
        clean = vtk.vtkCleanPolyData()
        clean.SetInputConnection(tri.GetOutputPort())
        clean.Update()
        json.dump(sections(clean.GetOutput(), read_vtp(sys.argv[3])), open(sys.argv[4], "w"))
    else:
        main()
