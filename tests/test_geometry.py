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


@pytest.mark.parametrize("name,lo,hi", [("carotids_beamadapter.stl", 1.5e-3, 9e-3),
                                        ("vascular_phantom_beamadapter.obj", 1.0e-3, 6e-3)])
def test_bundled_real_meshes_have_plausible_radii(name, lo, hi):
    m = build_vessel(MESH_DIR / name, units="mm")
    assert m.segment_count == 30
    assert np.all(m.segment_radius_m > lo) and np.all(m.segment_radius_m < hi)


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
