from pathlib import Path

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.data import MESH_DIR
from vascsim.geometry.build import build_vessel, load_mesh
from vascsim.geometry.synth import synth_vessel

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "vessels"


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    out = {}
    for kind in ("straight", "tapered", "stenosis", "curved"):
        sv = synth_vessel(kind, ring_vertices=64)
        p = d / f"{kind}.stl"
        sv.trimesh().export(p)
        out[kind] = (p, sv)
    return out


@pytest.mark.parametrize("kind", ["straight", "tapered", "stenosis", "curved"])
@pytest.mark.parametrize("n", [10, 30, 100])
def test_synthetic_tubes_within_one_percent(meshes, kind, n):
    p, sv = meshes[kind]
    m = build_vessel(p, units="m", segment_count=n)
    assert m.segment_count == n
    np.testing.assert_allclose(m.segment_radius_m, sv.segment_radius_m(n), rtol=0.01)
    assert m.route_length_m == pytest.approx(sv.route_length_m, rel=0.01)


def test_paper_vessel_and_same_route_whatever_n(tmp_path):
    sv = synth_vessel("paper")
    p = tmp_path / "paper.ply"
    sv.trimesh().export(p)
    a = build_vessel(p, units="m", segment_count=30)
    np.testing.assert_allclose(a.segment_radius_m, sv.segment_radius_m(30), rtol=0.01)
    b = build_vessel(p, units="m", segment_length_m=0.45e-3)
    assert b.segment_count == 100
    assert b.route_length_m == pytest.approx(a.route_length_m, rel=1e-9)
    # the jump at segment 15 (index 14)
    assert a.segment_radius_m[14] < 0.85 * a.segment_radius_m[13]


def test_inward_normals_and_mm_units_are_repaired(tmp_path):
    sv = synth_vessel("tapered")
    mesh = sv.trimesh()
    mesh.vertices = mesh.vertices * 1e3
    mesh.invert()
    p = tmp_path / "mm.obj"
    mesh.export(p)
    m = build_vessel(p, units="mm", segment_count=10)
    np.testing.assert_allclose(m.segment_radius_m, sv.segment_radius_m(10), rtol=0.01)
    assert any("inward" in r for r in m.build["repairs"])
    with pytest.raises(InputError, match="is the mesh in mm"):
        build_vessel(p, units="m")


def test_bad_meshes_are_rejected_with_a_reason(tmp_path):
    (tmp_path / "empty.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(InputError, match="no triangles"):
        load_mesh(tmp_path / "empty.stl")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01garbage")
    with pytest.raises(InputError):
        load_mesh(tmp_path / "junk.ply")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="NaN"):
        load_mesh(tmp_path / "nan.obj", units="m")
    with pytest.raises(InputError, match="not found"):
        load_mesh(tmp_path / "missing.stl")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(InputError, match="unsupported"):
        load_mesh(tmp_path / "x.txt")


def test_disconnected_pieces_need_a_choice(tmp_path):
    import trimesh

    a = synth_vessel("straight", ring_vertices=16).trimesh()
    b = a.copy()
    b.apply_translation([0, 0.02, 0])
    p = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(p)
    with pytest.raises(InputError, match="disconnected pieces"):
        build_vessel(p, units="m")
    m = build_vessel(p, units="m", start=0, end=1, segment_count=5)
    assert m.route_length_m == pytest.approx(0.04, rel=0.01)


def test_closed_surface_gets_a_clear_answer():
    with pytest.raises(InputError, match="closed surface"):
        build_vessel(MESH_DIR / "cerebral_aneurysm_beamadapter.obj")


@pytest.fixture(scope="module")
def bundled():
    return {("carotid", 0, 2): build_vessel(MESH_DIR / "carotids_beamadapter.stl", units="mm", start=0, end=2),
            ("phantom", 3, 7): build_vessel(MESH_DIR / "vascular_phantom_beamadapter.obj", units="mm",
                                            start=3, end=7)}


@pytest.mark.parametrize("key,lo,hi", [(("carotid", 0, 2), 1.5e-3, 9e-3), (("phantom", 3, 7), 1.0e-3, 6e-3)])
def test_bundled_routes_stay_in_the_lumen(bundled, key, lo, hi):
    m = bundled[key]
    assert m.segment_count == 30
    assert np.all(m.segment_radius_m > lo) and np.all(m.segment_radius_m < hi)
    chk = m.build["lumen_check"]
    # every centreline sample between the openings at least 0.3 mm inside the wall (exact mesh distance)
    assert chk["min_wall_distance_m"] >= 0.3e-3
    # curvature no tighter than the lumen: radius of curvature at least 0.9 x the local lumen radius
    assert chk["min_curvature_radius_over_lumen_radius"] >= 0.9
    assert m.route["from_opening"] == key[1] and m.route["to_opening"] == key[2]
    assert len(m.route["junctions"]) >= 1
    assert m.build["branch_cut_sections"]["count"] > 0


def test_carotid_daughter_radius_is_not_inflated_past_the_carina(bundled):
    # issue 15: segments 12-18 were 35% too wide (+87% at segment 16: 5.2 mm where the daughter is 2.8 mm),
    # sections through both branches interpolated; VMTK's sections are back to the daughter's size by 46 mm
    m = bundled[("carotid", 0, 2)]
    j = m.route["junctions"][0]["depth_m"]
    daughter = m.segment_radius_m[m.segment_start_m > j + 9e-3]
    assert daughter.size >= 12 and np.all(daughter < 3.0e-3)
    assert m.build["unclosed_sections"]["count"] < 0.1 * m.build["unclosed_sections"]["of"]


def test_default_route_starts_at_the_inlet():
    from vascsim.geometry.build import load_mesh, pick_inlet

    loaded = load_mesh(MESH_DIR / "vascular_phantom_beamadapter.obj", units="mm")
    assert pick_inlet(loaded) == 0     # all openings equally wide: the one apart from the others
    loaded = load_mesh(MESH_DIR / "carotids_beamadapter.stl", units="mm")
    assert pick_inlet(loaded) == 0     # the widest


@pytest.mark.parametrize("bend_mm, noise_mm", [(25, 0.0), (8, 0.0), (8, 0.2)])
def test_route_length_of_faceted_curved_tubes_is_the_exact_length(tmp_path, bend_mm, noise_mm):
    # coarse irregular facets like the carotid's (10 per ring, 1.9 mm rings), a tight bend (8 mm for a 3 mm
    # lumen), a rough surface: the route is the smooth curve's length within 0.5% (-0.4% at worst measured;
    # without the re-centring passes it is -1.2%), and it runs from one opening's centre to the other's
    import math

    sv = synth_vessel("curved", ring_vertices=10, ring_step_m=1.9e-3, irregular_seed=2,
                      bend_radius_m=bend_mm * 1e-3, radial_noise_m=noise_mm * 1e-3)
    assert sv.route_length_m == pytest.approx(30e-3 + math.pi * bend_mm * 1e-3, rel=1e-12)
    if noise_mm == 0:   # the vertices lie on the exact tube
        from scipy.spatial import cKDTree

        rc, th = bend_mm * 1e-3, np.linspace(0, math.pi, 20001)
        leg = np.linspace(0, 15e-3, 2001)
        c = np.concatenate([np.stack([0 * leg, leg, 0 * leg], 1),
                            np.stack([rc - rc * np.cos(th), 15e-3 + rc * np.sin(th), 0 * th], 1),
                            np.stack([0 * leg + 2 * rc, leg, 0 * leg], 1)])

        d, _ = cKDTree(c).query(sv.vertices_m)
        assert np.all(np.abs(d - 3e-3) < 0.02e-3)
    p = tmp_path / "c.stl"
    sv.trimesh().export(p)
    ops = load_mesh(p, units="m").openings
    a = int(np.argmin([np.linalg.norm(o.centroid_m - sv.centreline_m[0]) for o in ops]))
    m = build_vessel(p, units="m", start=a, end=1 - a, segment_count=10)
    assert m.route_length_m == pytest.approx(sv.route_length_m, rel=0.005)
    np.testing.assert_allclose(m.centreline_m[[0, -1]], sv.centreline_m[[0, -1]], atol=0.05e-3)


@pytest.fixture(scope="module")
def yshape(tmp_path_factory):
    from vascsim.geometry.synth import synth_bifurcation

    sv = synth_bifurcation(voxel_m=0.3e-3, lengths_m=(20e-3, 25e-3, 25e-3))
    p = tmp_path_factory.mktemp("y") / "y.stl"
    sv.trimesh().export(p)
    loaded = load_mesh(p, units="m")
    ids = {k: int(np.argmin([np.linalg.norm(o.centroid_m - c) for o in loaded.openings]))
           for k, c in sv.openings_m.items()}
    return sv, p, ids


def test_synthetic_bifurcation_radii_within_one_percent_outside_the_carina(yshape):
    sv, p, ids = yshape
    assert ids["parent"] == 0 and len(set(ids.values())) == 3
    m = build_vessel(p, units="m", start=ids["parent"], end=ids["daughter_1"], segment_count=30)
    out = sv.outside_zone(30)
    truth = sv.segment_radius_m(30)
    np.testing.assert_allclose(m.segment_radius_m[out], truth[out], rtol=0.01)
    # inside the zone: the route's own lumen, not the two branches together (within 15%)
    np.testing.assert_allclose(m.segment_radius_m[~out], truth[~out], rtol=0.15)
    assert m.route_length_m == pytest.approx(sv.route_length_m, rel=0.005)   # -0.3% (bench/vmtk_compare.py)
    assert m.build["lumen_check"]["min_wall_distance_m"] > 0.3e-3
    (j,) = m.route["junctions"]
    assert abs(j["depth_m"] - 20e-3) < 3e-3


def test_vessel_json_keeps_the_route_and_old_files_load(yshape, tmp_path):
    from vascsim.core.vessel import VesselModel

    sv, p, ids = yshape
    m = build_vessel(p, units="m", start=ids["parent"], end=ids["daughter_2"], segment_count=10)
    m.save(tmp_path / "v.json")
    back = VesselModel.load(tmp_path / "v.json")
    assert back == m and back.route == m.route and back.route["to_opening"] == ids["daughter_2"]
    assert m.with_radii(m.segment_radius_m * 1.1).route == m.route
    old = VesselModel.straight([1e-3, 2e-3], 0.01)
    assert old.route is None and "route" not in old.to_dict()
    d = m.to_dict()
    d["route"]["junctions"][0]["depth_m"] = 1.0
    with pytest.raises(InputError, match="depth must be a number within the route"):
        VesselModel.from_dict(d, verify=False)


@pytest.mark.skipif(not (SHARED / "aortic_arch_lowtort_cathsim.stl").exists(), reason="CathSim mesh absent")
def test_cathsim_arch_follows_the_lumen_to_its_closed_end():
    # a thick-walled phantom: its two openings are the rims of one end (docs/geometry.md)
    m = build_vessel(SHARED / "aortic_arch_lowtort_cathsim.stl", units="m")
    assert any("concentric" in r for r in m.build["repairs"])
    assert 0.2 < m.route_length_m < 0.4
    assert np.all(m.segment_radius_m > 8e-3) and np.all(m.segment_radius_m < 25e-3)


def test_one_opening_gives_a_blind_ended_route(tmp_path):
    import trimesh

    sv = synth_vessel("straight", ring_vertices=32)
    mesh = sv.trimesh()
    mesh.merge_vertices()
    v = np.asarray(mesh.vertices)
    last = np.flatnonzero(np.isclose(v[:, 0], v[:, 0].max()))
    ring = last[np.argsort(np.arctan2(v[last, 2], v[last, 1]))]
    c = len(v)
    caps = np.stack([ring, np.roll(ring, -1), np.full(len(ring), c)], 1)
    capped = trimesh.Trimesh(np.vstack([v, [[v[:, 0].max(), 0, 0]]]), np.vstack([mesh.faces, caps]), process=False)
    trimesh.repair.fix_winding(capped)
    p = tmp_path / "blind.stl"
    capped.export(p)
    m = build_vessel(p, units="m", segment_count=10)
    assert m.route_length_m == pytest.approx(sv.route_length_m, rel=0.1)
    np.testing.assert_allclose(m.segment_radius_m[1:-1], 3e-3, rtol=0.02)


def test_no_tube_like_part_is_rejected(tmp_path):
    import trimesh

    x, y = np.meshgrid(np.linspace(0, 0.02, 11), np.linspace(0, 0.02, 11))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    idx = np.arange(121).reshape(11, 11)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "plate.stl")
    with pytest.raises(InputError, match="no tube-like part"):
        build_vessel(tmp_path / "plate.stl", units="m")


def _tube_volume(h_mm, r_mm=3.0, length_mm=30.0):
    n = [int(np.ceil(length_mm / h_mm)), int(np.ceil(4 * r_mm / h_mm)), int(np.ceil(4 * r_mm / h_mm))]
    x, y, z = [(np.arange(k) + 0.5) * h_mm - off for k, off in zip(n, (0.0, 2 * r_mm, 2 * r_mm))]
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")
    return (Y ** 2 + Z ** 2 <= r_mm ** 2).astype(np.uint8)


@pytest.mark.parametrize("h_mm,tol", [(0.3, 0.02), (0.6, 0.03)])
def test_label_volumes_nifti_and_nrrd(tmp_path, h_mm, tol):
    nib = pytest.importorskip("nibabel")
    nrrd = pytest.importorskip("nrrd")
    pytest.importorskip("skimage")
    vol = _tube_volume(h_mm)
    nib.save(nib.Nifti1Image(vol, np.diag([h_mm, h_mm, h_mm, 1.0])), tmp_path / "tube.nii.gz")
    m = build_vessel(tmp_path / "tube.nii.gz", segment_count=6)
    assert m.source["units"] == "mm"
    np.testing.assert_allclose(m.segment_radius_m[1:-1], 3e-3, rtol=tol)
    assert m.route_length_m == pytest.approx(30e-3, rel=0.02)
    nrrd.write(str(tmp_path / "tube.nrrd"), vol, {"space directions": np.diag([h_mm] * 3),
                                                   "space units": ["mm", "mm", "mm"]})
    n = build_vessel(tmp_path / "tube.nrrd", segment_count=6)
    np.testing.assert_allclose(n.segment_radius_m, m.segment_radius_m, rtol=1e-6)
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.uint8), np.eye(4)), tmp_path / "empty.nii")
    with pytest.raises(InputError, match="no vessel"):
        build_vessel(tmp_path / "empty.nii")
    closed = np.zeros((20, 20, 20), np.uint8)
    closed[5:15, 5:15, 5:15] = 1
    nib.save(nib.Nifti1Image(closed, np.eye(4)), tmp_path / "closed.nii")
    with pytest.raises(InputError, match="crop the volume"):
        build_vessel(tmp_path / "closed.nii")


def test_vtk_surface_and_vmtk_centreline_inputs(tmp_path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import numpy_to_vtk

    from vascsim.geometry.readers import is_vmtk_centreline, vessel_from_centreline

    sv = synth_vessel("tapered", ring_vertices=48)
    pd = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(sv.vertices_m * 1e3, deep=True))
    pd.SetPoints(pts)
    cells = vtk.vtkCellArray()
    for f in sv.faces:
        cells.InsertNextCell(3, [int(i) for i in f])
    pd.SetPolys(cells)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "tube.vtp"))
    w.SetInputData(pd)
    w.Write()
    m = build_vessel(tmp_path / "tube.vtp", units="mm", segment_count=10)
    np.testing.assert_allclose(m.segment_radius_m, sv.segment_radius_m(10), rtol=0.01)
    # a VMTK-style centreline: a polyline with MaximumInscribedSphereRadius (mm)
    c = vtk.vtkPolyData()
    cp = vtk.vtkPoints()
    cp.SetData(numpy_to_vtk(sv.centreline_m * 1e3, deep=True))
    c.SetPoints(cp)
    line = vtk.vtkCellArray()
    line.InsertNextCell(len(sv.centreline_m), list(range(len(sv.centreline_m))))
    c.SetLines(line)
    r = numpy_to_vtk(sv.ring_radius_m * 1e3, deep=True)
    r.SetName("MaximumInscribedSphereRadius")
    c.GetPointData().AddArray(r)
    w.SetFileName(str(tmp_path / "cl.vtp"))
    w.SetInputData(c)
    w.Write()
    assert is_vmtk_centreline(tmp_path / "cl.vtp") and not is_vmtk_centreline(tmp_path / "tube.vtp")
    v = vessel_from_centreline(tmp_path / "cl.vtp", units="mm", segment_count=10)
    np.testing.assert_allclose(v.segment_radius_m, sv.segment_radius_m(10), rtol=1e-3)
    assert v.route_length_m == pytest.approx(sv.route_length_m, rel=1e-6)


def test_voxelised_bifurcation_label_volume(tmp_path):
    """A Y segmentation running out through the volume's z faces: radii within 2% of the exact truth outside
    one parent diameter of the carina at 0.3 mm voxels (bench/cta_voxel_size.py: 0.8% measured)."""
    nib = pytest.importorskip("nibabel")
    pytest.importorskip("skimage")
    from vascsim.geometry.synth import bifurcation_sdf, synth_bifurcation

    h, l0, zt = 0.3e-3, 20e-3, 20e-3
    t1, t2 = np.radians(30.0), np.radians(40.0)
    sv = synth_bifurcation(lengths_m=(l0, zt / np.cos(t1), zt / np.cos(t2)), voxel_m=0.5e-3)
    k = int(round((l0 + zt) / h))
    z = -l0 + np.arange(k + 1) * (l0 + zt) / k
    xs = np.arange(-zt * np.tan(t2) - 4e-3, zt * np.tan(t1) + 4e-3, h)
    ys = np.arange(-4e-3, 4e-3 + h / 2, h)
    X = np.stack(np.meshgrid(xs, ys, z, indexing="ij"), -1).reshape(-1, 3)
    f = bifurcation_sdf(X, 3e-3, (2.4e-3, 1.8e-3), (30.0, 40.0), (2 * l0, 2 * zt / np.cos(t1), 2 * zt / np.cos(t2)))
    aff = np.diag([h * 1e3, h * 1e3, (l0 + zt) / k * 1e3, 1.0])
    aff[:3, 3] = np.array([xs[0], ys[0], z[0]]) * 1e3
    nib.save(nib.Nifti1Image((f <= 0).reshape(len(xs), len(ys), len(z)).astype(np.uint8), aff), tmp_path / "y.nii")
    loaded = load_mesh(tmp_path / "y.nii")
    assert len(loaded.openings) == 3
    ids = {n: int(np.argmin([np.linalg.norm(o.centroid_m - c) for o in loaded.openings]))
           for n, c in sv.openings_m.items()}
    m = build_vessel(tmp_path / "y.nii", segment_count=30, start=ids["parent"], end=ids["daughter_1"])
    out = sv.outside_zone(30)
    out[[0, -1]] = False
    np.testing.assert_allclose(m.segment_radius_m[out], sv.segment_radius_m(30)[out], rtol=0.02)
    assert m.route_length_m == pytest.approx(sv.route_length_m, rel=0.01)
    assert m.build["lumen_check"]["min_wall_distance_m"] > 0.3e-3


def test_cli_tree_openings_and_route_record(tmp_path, capsys):
    from vascsim.cli import main
    from vascsim.core.vessel import VesselModel

    car = str(MESH_DIR / "carotids_beamadapter.stl")
    assert main(["vessel", "tree", car, "--units", "mm"]) == 0
    out = capsys.readouterr().out
    assert "inlet: opening 0" in out and "junctions (1)" in out and "splits to openings 1; 2" in out
    assert "junction 0 -> opening 2" in out
    assert main(["vessel", "openings", car, "--units", "mm"]) == 0
    assert capsys.readouterr().out.splitlines()[0].rstrip().endswith("inlet")
    assert main(["vessel", "tree", car, "--units", "mm", "--inlet", "9"]) == 2
    assert "opening 9 does not exist" in capsys.readouterr().err
    assert main(["vessel", "build", car, "--units", "mm", "--segments", "10", "-o", str(tmp_path / "v.json")]) == 0
    err = capsys.readouterr().err
    assert "route: opening 0 -> 2 (inlet 0); junctions passed at" in err and "inside the wall" in err
    v = VesselModel.load(tmp_path / "v.json")
    assert v.route["from_opening"] == 0 and len(v.route["junctions"]) == 1
    assert main(["vessel", "info", str(tmp_path / "v.json")]) == 0
    assert "junctions at" in capsys.readouterr().err


def test_severe_stenosis_narrower_than_the_voxels(tmp_path):
    """A 93% stenosis (0.2 mm throat, 3 mm tube): the voxel graph breaks at the default pitch (0.5 mm); the
    build halves the pitch until the path goes through, says so, and the radii stay exact."""
    import math

    import trimesh

    from vascsim.core.frames import bishop_frames
    from vascsim.geometry.synth import _mean_sq

    s = np.linspace(0, 0.02, 161)
    r = 3e-3 * (1 - 0.933 * np.exp(-0.5 * ((s - 0.01) / 1.5e-3) ** 2))
    c = np.stack([s, 0 * s, 0 * s], 1)
    _, n, b, _, _ = bishop_frames(c, s)
    phi = np.linspace(0, 2 * math.pi, 64, endpoint=False)
    ring = np.cos(phi)[None, :, None] * n[:, None, :] + np.sin(phi)[None, :, None] * b[:, None, :]
    v = (c[:, None, :] + r[:, None, None] * ring).reshape(-1, 3)
    idx = np.arange(len(s) * 64).reshape(len(s), 64)
    a0, a1, b0, b1 = idx[:-1], np.roll(idx[:-1], -1, axis=1), idx[1:], np.roll(idx[1:], -1, axis=1)
    f = np.concatenate([np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)])
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "narrow.stl")
    m = build_vessel(tmp_path / "narrow.stl", units="m", segment_count=20)
    assert any("narrow lumen" in x for x in m.build["repairs"])
    e = np.linspace(0, 0.02, 21)
    truth = np.array([math.sqrt(_mean_sq(s, r, lo, hi)) for lo, hi in zip(e[:-1], e[1:])])
    np.testing.assert_allclose(m.segment_radius_m, truth, rtol=0.01)
    assert m.build["lumen_check"]["min_wall_distance_m"] > 0.1e-3
