"""Vessel inputs a user can trust (issue 22, items 3, 4, 6-CTA, 7): one radius convention for VMTK centreline
files, an exact lumen check on noisy and folded meshes, sub-voxel CTA surfaces, curvature of built bends."""

import math
import subprocess
import sys

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.core.frames import arc_length, bishop_frames
from vascsim.geometry.build import build_vessel, load_mesh
from vascsim.geometry.synth import synth_vessel

LEG, R_TUBE = 15e-3, 3e-3


# ---- curvature (item 7) ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bend(tmp_path_factory):
    """straight 15 mm, a half turn of radius 30 mm, straight 15 mm (tube radius 3 mm), built."""
    out = {}
    for key, kw in (("fine", dict(ring_vertices=24)),
                    ("faceted", dict(ring_vertices=10, ring_step_m=1.9e-3, irregular_seed=1))):
        p = tmp_path_factory.mktemp("bend") / f"{key}.stl"
        synth_vessel("curved", bend_radius_m=30e-3, **kw).trimesh().export(p)
        out[key] = build_vessel(p, units="m", segment_count=30)
    return out


@pytest.mark.parametrize("key", ["fine", "faceted"])
def test_curvature_of_a_built_bend_is_the_exact_one(bend, key):
    m = bend[key]
    rc = 30e-3
    s, k = m.centreline_s_m, m.curvature_1_m
    on_arc = (s > LEG) & (s < LEG + math.pi * rc)
    # a step of curvature is blurred over the smoothing width (one lumen radius) either side: judge 2 radii away
    far = (np.abs(s - LEG) > 2 * R_TUBE) & (np.abs(s - LEG - math.pi * rc) > 2 * R_TUBE)
    assert np.all(k[far & ~on_arc] <= 3.0)                                   # true 0
    np.testing.assert_allclose(k[far & on_arc], 1 / rc, rtol=0.10)           # true 33.3 1/m
    assert m.build["lumen_check"]["min_curvature_radius_m"] == pytest.approx(rc, rel=0.10)
    assert m.build["curvature_smoothing_m"] == pytest.approx(R_TUBE, rel=0.05)


def test_kernel_grid_holds_the_curvature_of_the_file(bend):
    """The kernels read k1, k2 on a uniform grid of max(64, 2M) cells (docs/model.md): within 3 1/m of the
    file's own samples interpolated at any depth."""
    from vascsim.core.forcemodel import _interp_grid, curvature_grid

    m = bend["fine"]
    inv_ds, g1, g2 = curvature_grid(m)
    assert len(g1) == max(64, 2 * len(m.centreline_s_m))
    d = np.linspace(0.0, m.route_length_m, 5001)
    for g, k in ((g1, m.kappa_normal_1_m), (g2, m.kappa_binormal_1_m)):
        assert np.abs(_interp_grid(inv_ds, g, d) - np.interp(d, m.centreline_s_m, k)).max() < 3.0


def test_smoothed_curvature_of_a_wiggly_trace():
    """A 30 mm arc traced with 20 um of noise every 0.3 mm: central differences read hundreds of 1/m, the
    derivative-of-Gaussian curvature (3 mm) is within 5%."""
    rc = 30e-3
    th = np.linspace(0, 1.5, 151)
    p = np.stack([rc * np.cos(th), rc * np.sin(th), 0 * th], 1)
    p += np.random.default_rng(0).normal(0, 20e-6, p.shape)
    s = arc_length(p)
    raw = np.hypot(*bishop_frames(p, s)[3:])
    t, n, b, k1, k2 = bishop_frames(p, s, smooth_m=3e-3)
    mid = (s > 6e-3) & (s < s[-1] - 6e-3)
    assert np.abs(raw[mid] - 1 / rc).max() > 100.0
    np.testing.assert_allclose(np.hypot(k1, k2)[mid], 1 / rc, rtol=0.05)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    assert np.abs(np.einsum("ij,ij->i", t, n)).max() < 1e-9


# ---- lumen check (item 4) ----------------------------------------------------------------------------------
def _noisy_folded_tube(tmp_path):
    """A straight 3 mm tube with 0.3 mm vertex noise (end rings exact) and one triangle folded over (a vertex
    reflected across the opposite edge and pushed 0.6 mm inward: its normal points into the lumen)."""
    sv = synth_vessel("straight", ring_vertices=32)
    v = sv.vertices_m.copy()
    ring = np.arange(len(v)) // 32
    inner = (ring > 0) & (ring < ring.max())
    v[inner] += np.random.default_rng(5).normal(0, 0.3e-3, (int(inner.sum()), 3))
    f = sv.faces
    c = v[f].mean(axis=1)
    j = int(np.argmin(np.abs(c[:, 0] - 20e-3) + np.abs(c[:, 1]) + np.abs(c[:, 2] - R_TUBE)))
    a, b, q = f[j]
    mid = 0.5 * (v[b] + v[q])
    v[a] = 2 * mid - v[a]                                   # across the opposite edge: the triangle flips
    v[a, 1:] *= 1 - 0.6e-3 / np.linalg.norm(v[a, 1:])       # and 0.6 mm inward
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    path = tmp_path / "noisy.stl"
    mesh.export(path)
    return path, j


def test_lumen_check_is_exact_on_a_noisy_mesh_with_a_folded_triangle(tmp_path):
    from vascsim.geometry.lumen import Lumen, _face_normals, closest_on_triangles

    path, j = _noisy_folded_tube(tmp_path)
    loaded = load_mesh(path, units="m")
    mesh = loaded.mesh
    lumen = Lumen(mesh.vertices, mesh.faces, loaded.openings)
    lumen.orient()
    x = np.linspace(2e-3, 38e-3, 61)
    axis = np.stack([x, 0 * x, 0 * x], 1)
    tri = mesh.vertices[mesh.faces]

    def brute(p):
        d = np.array([np.linalg.norm(q - closest_on_triangles(np.broadcast_to(q, (len(tri), 3)), tri[:, 0],
                                                                 tri[:, 1], tri[:, 2]), axis=1) for q in p])
        return d.min(axis=1), d.argmin(axis=1)

    exact, nearest = brute(axis)
    d = lumen.wall_distance(axis)
    assert np.all(d > 0)                                    # every axis point is inside: never negative
    np.testing.assert_allclose(d, exact, rtol=0, atol=1e-12)
    # the nearest triangle's normal would have put some of them outside (what the old check did)
    fn = _face_normals(mesh.vertices, mesh.faces) * lumen.orientation
    c = np.array([closest_on_triangles(axis[i:i + 1], *tri[nearest[i]][:, None, :])[0] for i in range(len(axis))])
    assert np.any(((axis - c) * fn[nearest]).sum(1) > 0)
    # the winding number near +-1 inside, 0 outside; outside points get negative distances
    assert np.all(np.abs(np.abs(lumen.winding_number(axis)) - 1) < 0.05)
    out = np.stack([x[::6], 0 * x[::6] + 4.5e-3, 0 * x[::6]], 1)
    assert np.all(lumen.wall_distance(out) < 0)
    assert np.all(np.abs(lumen.winding_number(out)) < 0.05)
    # and the build says so
    m = build_vessel(path, units="m", segment_count=10)
    chk = m.build["lumen_check"]["min_wall_distance_m"]
    assert chk > 0
    inner = m.centreline_m[1:-1]
    closest = inner[np.argsort(lumen.wall_distance(inner))[:8]]
    assert chk == pytest.approx(brute(closest)[0].min(), abs=1e-12)


# ---- VMTK centreline files (item 3) ------------------------------------------------------------------------
def _write_centreline(path, pts_m, mis_m, area_m2=None, closed=None):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import numpy_to_vtk

    c = vtk.vtkPolyData()
    cp = vtk.vtkPoints()
    cp.SetData(numpy_to_vtk(np.ascontiguousarray(pts_m * 1e3), deep=True))
    c.SetPoints(cp)
    line = vtk.vtkCellArray()
    line.InsertNextCell(len(pts_m), list(range(len(pts_m))))
    c.SetLines(line)
    for name, arr in (("MaximumInscribedSphereRadius", mis_m * 1e3), ("CenterlineSectionArea",
                      None if area_m2 is None else area_m2 * 1e6), ("CenterlineSectionClosed", closed)):
        if arr is not None:
            a = numpy_to_vtk(np.ascontiguousarray(arr, dtype=np.float64), deep=True)
            a.SetName(name)
            c.GetPointData().AddArray(a)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(c)
    w.Write()


def _dense_centreline(sv, k=401):
    s = np.linspace(0, sv.route_length_m, k)
    p = np.stack([np.interp(s, arc_length(sv.centreline_m), sv.centreline_m[:, j]) for j in range(3)], 1)
    return p, sv.radius_at(s)


def test_centreline_alone_honours_closed_flags_and_says_its_convention(tmp_path):
    pytest.importorskip("vtk")
    from vascsim.geometry.readers import vessel_from_centreline

    sv = synth_vessel("tapered", ring_vertices=48)
    p, r = _dense_centreline(sv)
    area = math.pi * r ** 2
    closed = np.ones(len(p))
    bad = np.arange(150, 170)
    area[bad], closed[bad] = 40 * area[bad], 0.0           # open sections: whole-surface areas run wild
    area[[60, 61, 250]] = 0.0                              # empty ones
    _write_centreline(tmp_path / "cl.vtp", p, 0.8 * r, area, closed)
    v = vessel_from_centreline(tmp_path / "cl.vtp", units="mm", segment_count=10)
    np.testing.assert_allclose(v.segment_radius_m, sv.segment_radius_m(10), rtol=2e-3)
    assert v.build["radius_convention"] == "whole_surface_section_area"
    assert v.build["dropped_sections"] == {"unclosed": 20, "empty": 3, "of": len(p)}
    assert not v.build["reversed"]
    assert any("WHOLE plane section" in n for n in v.build["repairs"])
    # sphere radii only: said, and sqrt(mean r^2) of them
    _write_centreline(tmp_path / "mis.vtp", p, r)
    v = vessel_from_centreline(tmp_path / "mis.vtp", units="mm", segment_count=10)
    assert v.build["radius_convention"] == "inscribed_sphere"
    np.testing.assert_allclose(v.segment_radius_m, sv.segment_radius_m(10), rtol=2e-3)
    # a file written from the narrow end is reversed (the route starts at the wider end) and said
    _write_centreline(tmp_path / "rev.vtp", p[::-1].copy(), r[::-1].copy())
    v = vessel_from_centreline(tmp_path / "rev.vtp", units="mm", segment_count=10)
    assert v.build["reversed"] and any("reversed" in n for n in v.build["repairs"])
    np.testing.assert_allclose(v.segment_radius_m, sv.segment_radius_m(10), rtol=2e-3)
    # --from/--to choose openings of a surface: refused for a file alone
    with pytest.raises(InputError, match="--surface"):
        vessel_from_centreline(tmp_path / "cl.vtp", units="mm", start=0, end=1)


def test_centreline_with_its_surface_takes_the_mesh_path(tmp_path):
    pytest.importorskip("vtk")
    from vascsim.geometry.readers import surface_beside, vessel_from_centreline

    sv = synth_vessel("stenosis", ring_vertices=32)
    mm = sv.trimesh()
    mm.vertices = mm.vertices * 1e3
    mm.export(tmp_path / "tube.stl")
    # the file's own radii are deliberately wrong: with the surface they must not be used
    p, r = _dense_centreline(sv)
    _write_centreline(tmp_path / "tube_centerline.vtp", p[::-1].copy(), 0.5 * r[::-1])
    assert surface_beside(tmp_path / "tube_centerline.vtp") == tmp_path / "tube.stl"
    mesh = build_vessel(tmp_path / "tube.stl", units="mm", segment_count=12, start=0, end=1)
    v = vessel_from_centreline(tmp_path / "tube_centerline.vtp", units="mm", segment_count=12)
    np.testing.assert_allclose(v.segment_radius_m, mesh.segment_radius_m, rtol=1e-12)
    assert v.build["radius_convention"] == "branch_cut_section_area"
    assert v.build["centreline_file"]["reversed"]
    assert any("runs from opening 1 to 0" in n for n in v.build["repairs"])
    # --from/--to are honoured as the surface's openings
    w = vessel_from_centreline(tmp_path / "tube_centerline.vtp", units="mm", segment_count=12, start=1, end=0)
    assert w.route["from_opening"] == 1
    np.testing.assert_allclose(w.segment_radius_m, mesh.segment_radius_m[::-1], rtol=0.01)
    # the CLI: --surface, the convention printed; --from alone refused with exit 2 and one line
    _write_centreline(tmp_path / "alone.vtp", p, r)
    env = {"RERUN_TELEMETRY": "0", "PYTHONPATH": ":".join(sys.path)}
    run = lambda *a: subprocess.run([sys.executable, "-m", "vascsim", "vessel", "build", *a],  # noqa: E731
                                    capture_output=True, text=True, env=env)
    r1 = run(str(tmp_path / "alone.vtp"), "--surface", str(tmp_path / "tube.stl"), "--units", "mm",
             "--segments", "12", "-o", str(tmp_path / "a.json"))
    assert r1.returncode == 0, r1.stderr
    assert "radius convention: branch_cut_section_area" in r1.stderr
    r2 = run(str(tmp_path / "alone.vtp"), "--from", "0", "--units", "mm", "-o", str(tmp_path / "b.json"))
    assert r2.returncode == 2 and "--surface" in r2.stderr and "Traceback" not in r2.stderr


# ---- label volumes (item 6, CTA) ---------------------------------------------------------------------------
def _label_tube(tmp_path, h_mm, offset, r_mm=3.0):
    nib = pytest.importorskip("nibabel")
    h = h_mm * 1e-3
    lo = np.array([0.0, -6e-3, -6e-3]) + np.asarray(offset) * h
    n = np.ceil((np.array([30e-3, 6e-3, 6e-3]) - lo) / h).astype(int)
    ax = [lo[i] + (np.arange(n[i]) + 0.5) * h for i in range(3)]
    X = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
    # a tube through (15, 0, 0) mm a few degrees off the x axis: not aligned with the grid, so its digitisation
    # averages out along it; it runs out through the x faces (the openings)
    d = np.array([1.0, math.tan(math.radians(5)), math.tan(math.radians(3))])
    d /= np.linalg.norm(d)
    x0 = X - np.array([15e-3, 0.0, 0.0])
    rr = np.linalg.norm(x0 - (x0 @ d)[..., None] * d, axis=-1)
    vol = (rr <= r_mm * 1e-3).astype(np.uint8)
    aff = np.diag([h_mm, h_mm, h_mm, 1.0])
    aff[:3, 3] = lo * 1e3 + 0.5 * h_mm
    p = tmp_path / f"tube_{h_mm}_{offset[0]:.2f}.nii.gz"
    nib.save(nib.Nifti1Image(vol, aff), p)
    return p


def test_cta_radius_bias_at_coarse_voxels(tmp_path):
    """0.8 mm voxels, a 3 mm tube at an angle to the grid, three grid placements: mean radius within 2%."""
    pytest.importorskip("skimage")
    errs = []
    for off in ((0.0, 0.0, 0.0), (0.37, 0.71, 0.13), (0.83, 0.29, 0.55)):
        m = build_vessel(_label_tube(tmp_path, 0.8, off), segment_count=12)
        errs.append(float(np.mean(m.segment_radius_m[2:-2])) / 3e-3 - 1)
        assert any("encloses the labelled" in r for r in m.build["repairs"])
    assert abs(np.mean(errs)) <= 0.02


def test_volume_level_encloses_the_labelled_volume():
    from vascsim.geometry.readers import subvoxel_field, volume_level

    g = np.arange(40) - 19.5
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    ball = (X ** 2 + Y ** 2 + Z ** 2) <= 6.3 ** 2
    f = subvoxel_field(ball, 1.0)
    c = volume_level(f, int(ball.sum()))
    assert 0.3 < c < 0.7
    # a Gaussian alone (no deconvolution) would need a lower level for the same volume
    from scipy import ndimage

    assert volume_level(ndimage.gaussian_filter(ball.astype(float), 1.0), int(ball.sum())) < c
