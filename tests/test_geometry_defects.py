"""Broken and unusual vessel meshes (issue 22): holes in the wall, wrong units, a lumen with one open end and
side pouches, vertex noise."""

from pathlib import Path

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.data import MESH_DIR
from vascsim.geometry.build import build_vessel, load_mesh
from vascsim.geometry.synth import punch_hole, synth_vessel, vertex_noise, wall_point

CAROTID = MESH_DIR / "carotids_beamadapter.stl"
ARCH = next((p for p in (Path(__file__).resolve().parents[2] / "shared" / "data" / "vessels",
                         Path("/work/shared/data/vessels"))
             if (p / "aortic_arch_lowtort_cathsim.stl").exists()), None)


def _save(tmp_path, name, v, f):
    import trimesh

    p = tmp_path / name
    trimesh.Trimesh(v, f, process=False).export(p)
    return p




def _branch_zone(model):
    """Segments overlapping the stretch from each junction on the route to two junction radii past it."""
    a, b = model.segment_start_m, model.segment_start_m + model.segment_length_m
    z = np.zeros(model.segment_count, dtype=bool)
    for j in model.route["junctions"]:
        z |= (b > j["depth_m"]) & (a < j["depth_m"] + 2 * j["radius_m"])
    return z


def _same_vessel(m, base, centre_m):
    """A repaired mesh gives the clean mesh's openings, inlet, route (0.5%) and radii (1%), the hole said."""
    assert m.route["opening_count"] == base.route["opening_count"]
    assert (m.route["from_opening"], m.route["to_opening"], m.route["inlet_opening"]) == \
           (base.route["from_opening"], base.route["to_opening"], base.route["inlet_opening"])
    assert m.route_length_m == pytest.approx(base.route_length_m, rel=0.005)
    np.testing.assert_allclose(m.segment_radius_m, base.segment_radius_m, rtol=0.01)
    holes = m.build["wall_holes"]
    assert len(holes) == 1 and holes[0]["action"] == "filled"
    assert np.linalg.norm(np.array(holes[0]["position_m"]) - centre_m) < 3e-3
    assert any("hole in the wall at" in r for r in m.build["repairs"])


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    d = tmp_path_factory.mktemp("tube")
    sv = synth_vessel("straight", ring_vertices=32)
    base = build_vessel(_save(d, "tube.stl", sv.vertices_m, sv.faces), units="m", segment_count=10)
    wall = sv.vertices_m.reshape(len(sv.ring_s_m), -1, 3)[len(sv.ring_s_m) // 2, 3]
    return d, sv, base, wall


def test_small_hole_in_a_synthetic_tube_is_filled(tube):
    d, sv, base, wall = tube
    v, f = punch_hole(sv.vertices_m, sv.faces, wall, 2e-3)
    m = build_vessel(_save(d, "hole2.stl", v, f), units="m", segment_count=10)
    _same_vessel(m, base, wall)


@pytest.mark.parametrize("radius_mm, says", [(4, "the wall has a hole at (20.0, "),
                                             (8, "the vessel is cut through at (20.0, ")])
def test_large_holes_in_a_synthetic_tube_are_refused_where_they_are(tube, radius_mm, says):
    # a 4 mm hole spans nearly half the 3 mm tube's circumference; an 8 mm one cuts it in two
    d, sv, base, wall = tube
    v, f = punch_hole(sv.vertices_m, sv.faces, wall, radius_mm * 1e-3)
    with pytest.raises(InputError, match=r"mm") as e:
        build_vessel(_save(d, f"hole{radius_mm}.stl", v, f), units="m", segment_count=10)
    assert says in str(e.value)


@pytest.fixture(scope="module")
def carotid():
    import trimesh

    mesh = trimesh.load(CAROTID, process=False)
    mesh.merge_vertices()
    return np.asarray(mesh.vertices) * 1e-3, np.asarray(mesh.faces), build_vessel(CAROTID, units="mm")


@pytest.mark.parametrize("segment, radius_mm", [(6, 2), (6, 4), (21, 2)])
def test_holes_in_the_carotid_wall_do_not_change_the_route(carotid, tmp_path, segment, radius_mm):
    # issue 22: a 2 mm hole became opening 3 and a junction; a 4 mm hole became the inlet (route 72 mm, radii 49%)
    v0, f0, base = carotid
    w = wall_point(base, segment, v0)
    v, f = punch_hole(v0, f0, w, radius_mm * 1e-3)
    m = build_vessel(_save(tmp_path, "hole.stl", v * 1e3, f), units="mm")
    _same_vessel(m, base, w)


def test_a_hole_too_large_to_fill_is_refused_at_the_cli(carotid, tmp_path, capsys):
    from vascsim.cli import main

    v0, f0, base = carotid
    w = wall_point(base, 6, v0)
    v, f = punch_hole(v0, f0, w, 8e-3)
    p = _save(tmp_path, "hole8.stl", v * 1e3, f)
    assert main(["vessel", "build", str(p), "--units", "mm", "-o", str(tmp_path / "v.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "hole at (" in err and "Traceback" not in err
    x = [float(t) for t in err.split("hole at (")[1].split(")")[0].split(",")]
    assert np.linalg.norm(np.array(x) * 1e-3 - w) < 5e-3     # the position, mm in the mesh frame
    assert not (tmp_path / "v.json").exists()


def test_mesh_in_cm_is_refused_with_the_likely_unit_and_cm_builds(carotid, tmp_path, capsys):
    from vascsim.cli import main

    v0, f0, base = carotid
    p = _save(tmp_path, "cm.stl", v0 * 1e2, f0)
    with pytest.raises(InputError, match=r"radii 0.31-0.48 mm with --units mm.*is the mesh in cm\? use --units cm"):
        load_mesh(p, units="mm")
    guessed = load_mesh(p)                     # no --units: the extents alone say mm, the radii say cm
    assert guessed.units == "cm" and any("radii fit cm" in r for r in guessed.repairs)
    assert max(o.radius_m for o in guessed.openings) == pytest.approx(4.84e-3, rel=0.01)
    assert main(["vessel", "openings", str(p), "--units", "cm"]) == 0
    assert main(["vessel", "openings", str(p), "--units", "mm"]) == 2
    assert "use --units cm" in capsys.readouterr().err
    m = build_vessel(p, units="cm", segment_count=10)
    assert m.route_length_m == pytest.approx(base.route_length_m, rel=1e-3)


def _pouch_tube(tmp_path, pouch_radius_m=3.0e-3):
    """A straight 3 mm tube (40 mm, open ends) with a closed side pouch at x = 20 mm (marching cubes)."""
    import trimesh
    from skimage.measure import marching_cubes

    h = 0.3e-3
    g = [np.arange(-2e-3, 42e-3 + h, h), np.arange(-5e-3, 16e-3, h), np.arange(-5e-3, 5e-3 + h, h)]
    X = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    tube = np.maximum(np.hypot(X[:, 1], X[:, 2]) - 3e-3, np.maximum(-X[:, 0], X[:, 0] - 40e-3))
    c = np.array([20e-3, 9e-3, 0.0])
    pouch = np.linalg.norm(X - c, axis=1) - pouch_radius_m
    neck = np.maximum(np.hypot(X[:, 0] - 20e-3, X[:, 2]) - 2.5e-3, np.maximum(-X[:, 1], X[:, 1] - 9e-3))
    f = np.minimum(tube, np.minimum(pouch, neck)).reshape([len(x) for x in g])
    v, fa, _, _ = marching_cubes(f, 0.0, spacing=(h, h, h))
    v = v + np.array([x[0] for x in g])
    on_cap = (np.abs(v[fa][:, :, 0]) < 1e-3 * h).all(1) | (np.abs(v[fa][:, :, 0] - 40e-3) < 1e-3 * h).all(1)
    mesh = trimesh.Trimesh(v, fa[~on_cap], process=True)
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh)
    p = tmp_path / "pouch.stl"
    mesh.export(p)
    return p


def test_a_side_pouch_along_the_route_is_flagged_per_segment(tmp_path, capsys):
    from vascsim.cli import main

    p = _pouch_tube(tmp_path)
    out = tmp_path / "v.json"
    assert main(["vessel", "build", str(p), "--units", "m", "--segments", "10", "-o", str(out)]) == 0
    capsys.readouterr()
    from vascsim.core.vessel import VesselModel

    v = VesselModel.load(out)
    flagged = [w["segment"] for w in v.build["widenings"]]
    assert flagged and set(flagged) <= {4, 5}            # the pouch is at 20 mm of 40: segments 4 and 5
    assert all(w["max_wall_distance_over_radius"] > 1.6 for w in v.build["widenings"])
    np.testing.assert_allclose(v.segment_radius_m[[0, 1, 8, 9]], 3e-3, rtol=0.02)   # away from it: the tube
    assert main(["vessel", "info", str(out)]) == 0
    assert "flag: segment" in capsys.readouterr().err


@pytest.mark.skipif(ARCH is None, reason="CathSim mesh absent")
def test_cathsim_arch_tree_and_build(tmp_path, capsys):
    # issue 22: `vessel tree` crashed (ValueError: indices out of range); segments 17-20 widen with no cut
    from vascsim.cli import main

    arch = str(ARCH / "aortic_arch_lowtort_cathsim.stl")
    assert main(["vessel", "tree", arch, "--units", "m"]) == 0
    out = capsys.readouterr().out
    assert "the inner of two concentric rims" in out and "one branch: opening 1 -> its closed end" in out
    assert main(["vessel", "build", arch, "--units", "m", "-o", str(tmp_path / "arch.json")]) == 0
    from vascsim.core.vessel import VesselModel

    v = VesselModel.load(tmp_path / "arch.json")
    flagged = {w["segment"] for w in v.build["widenings"]}
    assert {17, 19} <= flagged <= set(range(15, 23))


def test_vertex_noise_keeps_the_route_and_the_tube_radii(carotid, tmp_path):
    # 0.3 mm Gaussian noise per vertex: same openings, inlet, route and junction; segments outside the branch
    # zone within 6% (the noise of a section's area over 2-3 rings of 10 vertices). The branch zone itself moves
    # more (bench/geometry_defects.py measures it; docs/geometry.md, "Noise")
    v0, f0, base = carotid
    v, f = vertex_noise(v0, f0, 0.3e-3, seed=101)
    m = build_vessel(_save(tmp_path, "noisy.stl", v * 1e3, f), units="mm")
    assert (m.route["from_opening"], m.route["to_opening"], m.route["inlet_opening"]) == (0, 2, 0)
    assert len(m.route["junctions"]) == 1 and m.build["wall_holes"] == []
    assert abs(m.route["junctions"][0]["depth_m"] - base.route["junctions"][0]["depth_m"]) < 2e-3
    assert m.route_length_m == pytest.approx(base.route_length_m, rel=0.01)
    z = _branch_zone(base)
    np.testing.assert_allclose(m.segment_radius_m[~z], base.segment_radius_m[~z], rtol=0.06)


@pytest.mark.parametrize("seed", [100, 102, 104])
def test_vertex_noise_barely_moves_the_branch_zone(carotid, tmp_path, seed):
    # issue 22 item 6: under 0.3 mm vertex noise the carotid's branch-zone segments (12-15) moved 18.3%, 10.1% and
    # 8.5% on these seeds (the owner rule followed the medial paths, which wander by up to 1 mm in the wide
    # junction); with the Hermite-bridged route and the siblings starting outside 1.3 x the route's lumen 6.1%,
    # 4.4%, 6.4%; with the route's radius past the junction at least the smooth step down to the daughter's
    # 4.0%, 4.0%, 4.3% (bench/geometry_defects.py: at most 5.4% over 13 seeds). 5% fails the step-less rule on
    # seeds 100 and 104 (segment 14)
    v0, f0, base = carotid
    v, f = vertex_noise(v0, f0, 0.3e-3, seed=seed)
    m = build_vessel(_save(tmp_path, "noisy.stl", v * 1e3, f), units="mm")
    z = _branch_zone(base)
    assert list(np.flatnonzero(z)) == [12, 13, 14, 15]
    np.testing.assert_allclose(m.segment_radius_m[z], base.segment_radius_m[z], rtol=0.05)


def test_vertex_noise_does_not_turn_an_opening_into_a_hole(carotid, tmp_path):
    # seed 106: the noise lengthens the internal carotid's rim (perimeter radius 4.40 mm, equal-area radius
    # 3.37 mm), so against its perimeter the lumen behind it was 0.70 x its size, the opening test's limit, and
    # the mesh was refused as a hole that cannot be filled. Judged on the rim's area: 0.91
    v0, f0, base = carotid
    v, f = vertex_noise(v0, f0, 0.3e-3, seed=106)
    p = _save(tmp_path, "noisy106.stl", v * 1e3, f)
    loaded = load_mesh(p, units="mm")
    assert len(loaded.openings) == 3 and loaded.holes == []
    m = build_vessel(p, units="mm", loaded=loaded)
    assert (m.route["from_opening"], m.route["to_opening"], m.route["inlet_opening"]) == (0, 2, 0)
    z = _branch_zone(base)
    np.testing.assert_allclose(m.segment_radius_m[z], base.segment_radius_m[z], rtol=0.06)   # 5.4%
