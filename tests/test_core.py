import json
import math

import numpy as np
import pytest

from vascsim.core.errors import InputError
from vascsim.core.params import Params
from vascsim.core.session import SessionWriter, read_session, write_session
from vascsim.core.vessel import VesselModel


def test_vessel_roundtrip_is_exact(tmp_path, curved_vessel):
    p = tmp_path / "v.json"
    curved_vessel.save(p)
    back = VesselModel.load(p)
    assert back == curved_vessel
    np.testing.assert_array_equal(back.segment_radius_m, curved_vessel.segment_radius_m)
    np.testing.assert_array_equal(back.kappa_normal_1_m, curved_vessel.kappa_normal_1_m)


def test_vessel_hash_detects_alteration(tmp_path, paper_vessel):
    p = tmp_path / "v.json"
    doc = paper_vessel.save(p)
    doc["segments"][3]["radius_m"] *= 1.01
    p.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="content hash"):
        VesselModel.load(p)


@pytest.mark.parametrize("radius,match", [
    ([1e-3, -1e-3, 1e-3], "radius must be positive"),
    ([1e-3, float("nan"), 1e-3], "not finite"),
    ([1e-3], "at least 2 segments"),
])
def test_vessel_validation(radius, match):
    with pytest.raises(InputError, match=match):
        VesselModel.straight(radius, 0.03)


def test_vessel_non_monotone_arc_length(paper_vessel):
    d = paper_vessel.to_dict()
    d["segments"][5]["start_m"] = d["segments"][4]["start_m"]
    with pytest.raises(InputError, match="contiguous"):
        VesselModel.from_dict(d, verify=False)


def test_curvature_of_arc(curved_vessel):
    mid = len(curved_vessel.centreline_s_m) // 2
    assert curved_vessel.curvature_1_m[mid] == pytest.approx(1 / 25e-3, rel=0.02)


def test_params_unknown_key_and_bad_values():
    with pytest.raises(InputError, match="unknown parameter"):
        Params.from_dict({"viscosty_Pa_s": 1.0})
    with pytest.raises(InputError, match="positive"):
        Params.from_dict({"viscosity_Pa_s": -1.0})
    with pytest.raises(InputError, match=r"\+1 or -1"):
        Params.from_dict({"flow_direction": 0.5})
    assert Params.from_dict({}).viscosity_Pa_s == 3.5e-3


def _write(tmp_path, text, name="s.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("body,line,field", [
    ("time_s,depth_m,force_N\n0,0,0\n0.1,nan,0\n", 3, "depth_m"),
    ("time_s,depth_m,force_N\n0,0,0\n0.2,0.01,0\n0.1,0.02,0\n", 4, "time_s"),
    ("time_s,depth_m\n0,0\n", 1, "force_N"),
    ("time_s,depth_m,force_N\n0,0,0\n0.1,45.0,0\n", 3, "depth_m"),
    ("time_s,depth_m,force_N\n0,0,0\n0.1,0.01,x\n", 3, "force_N"),
    ("time_s,depth_m,force_N\n0,0,0\n1000,0.01,0\n2000,0.02,0\n", 2, "time_s"),
])
def test_session_loader_errors_name_line_and_column(tmp_path, body, line, field):
    p = _write(tmp_path, "# sample_rate_hz: 10\n" + body)
    with pytest.raises(InputError) as e:
        read_session(p)
    assert e.value.file == str(p)
    assert e.value.line == line + 1
    assert e.value.field == field


def test_session_roundtrip_and_torn_last_row(tmp_path):
    p = tmp_path / "s.csv"
    t = np.arange(5) * 1e-3
    write_session(p, {"time_s": t, "depth_m": t * 0.01, "force_N": t * 2, "insertion_id": np.zeros(5, int)},
                  {"sensor": "test"})
    s = read_session(p)
    np.testing.assert_array_equal(s.time_s, t)
    assert s.metadata["sensor"] == "test" and s.metadata["version"] == 2 and s.version == 2
    good = p.read_text()
    with open(p, "a") as f:
        f.write("0.006,0.0")  # a recording killed mid-row...
    with pytest.raises(InputError, match="does not match its finalised sidecar"):
        read_session(p)     # ... cannot be a finalised one: a complete sidecar must match the file
    _unfinalise(p)          # what a killed recorder leaves
    s = read_session(p)
    assert len(s) == 5 and "not finalised" in s.warnings[0]
    assert "row_crc32" in s.warnings[1] and "line 7" in s.warnings[1].replace("lines", "line")


def _rows(text):
    return text.splitlines(keepends=True)


def _unfinalise(p):
    """Mark a session's sidecar as a recorder that was killed before closing leaves it."""
    from vascsim.core.session import sidecar_path

    sc = sidecar_path(p)
    doc = json.loads(sc.read_text())
    doc["status"] = "incomplete"
    for k in ("rows", "sha256", "finished"):
        doc.pop(k, None)
    sc.write_text(json.dumps(doc))


def test_torn_or_corrupted_rows_are_dropped_never_misread(tmp_path):
    p = tmp_path / "s.csv"
    t = np.arange(6) * 0.125
    write_session(p, {"time_s": t, "depth_m": t * 0.01, "force_N": 0.25 + t})
    _unfinalise(p)  # as a killed recorder leaves it (a finalised file must match its sidecar)
    full = p.read_text()
    lines = _rows(full)
    # a cut inside the last field of the last row (its check): dropped, the 5 rows before it kept
    for cut in range(2, len(lines[-1]) - 1):  # 1 would cut only the newline (below)
        p.write_text("".join(lines[:-1]) + lines[-1][:-cut])
        s = read_session(p)
        assert len(s) == 5 and s.warnings, cut
        np.testing.assert_array_equal(s.force_N, 0.25 + t[:5])
    # the last row complete but for its newline: verified by its check and kept
    p.write_text(full[:-1])
    s = read_session(p)
    assert len(s) == 6 and len(s.warnings) == 1 and "not finalised" in s.warnings[0]
    # a corrupted digit in a middle row: that row is dropped, the others kept
    bad = lines[3].replace("0.01", "0.02", 1) if "0.01" in lines[3] else lines[3].replace("2", "3", 1)
    p.write_text("".join(lines[:3] + [bad] + lines[4:]))
    s = read_session(p)
    assert len(s) == 5 and "line" in s.warnings[-1] and "4" in s.warnings[-1]
    assert 0.25 + t[2] not in s.force_N
    # a file without the check column: an unterminated last line is dropped with a warning
    q = tmp_path / "plain.csv"
    q.write_text("time_s,depth_m,force_N\n0,0,0.5\n0.1,0.001,0.25")  # the last value might be 0.25... or cut
    s = read_session(q)
    assert len(s) == 1 and "partial row" in s.warnings[0]


def test_session_v2_is_read_by_standard_tools(tmp_path):
    import csv

    pacsv = pytest.importorskip("pyarrow.csv")
    p = tmp_path / "s.csv"
    t = np.arange(7) * 1e-3
    cols = {"insertion_id": np.array([0, 0, 0, 1, 1, 1, 1]), "time_s": t, "depth_m": t * 0.5, "force_N": -t}
    write_session(p, cols, {"source": "test"})
    check_standard_csv(p, cols)
    assert list(csv.DictReader(open(p)))[0]["time_s"] == "0.0"
    assert pacsv.read_csv(p).num_rows == 7


def check_standard_csv(path, expected=None):
    """numpy, pyarrow and csv read ``path`` with default options (expected: {column: values})."""
    import csv

    pacsv = pytest.importorskip("pyarrow.csv")
    g = np.genfromtxt(path, names=True, delimiter=",")
    with open(path, newline="") as f:
        header = next(csv.reader(f))
    rows = list(csv.DictReader(open(path, newline="")))
    table = pacsv.read_csv(path)
    assert table.column_names == header and list(rows[0]) == header and len(g.dtype.names) == len(header)
    assert table.num_rows == len(rows) == np.atleast_1d(g).shape[0]
    assert all(len(r) == len(header) and None not in r.values() for r in rows)
    if all(pa_type_is_numeric(table.schema.field(k).type) for k in header):
        plain = np.loadtxt(path, skiprows=1, delimiter=",", ndmin=2)
        assert plain.shape == (len(rows), len(header))
    for k, v in (expected or {}).items():
        np.testing.assert_allclose(np.atleast_1d(g[k]), v)
        np.testing.assert_allclose(table.column(k).to_numpy(), v)
        np.testing.assert_allclose([float(r[k]) for r in rows], v)
    return header


def pa_type_is_numeric(t):
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_null(t)


def test_session_v1_still_loads(tmp_path):
    p = _write(tmp_path, "# format: vascsim.session 1\n# sensor: old\ntime_s,depth_m,force_N\n0,0,0\n0.1,0.01,0.5\n")
    s = read_session(p)
    assert s.version == 1 and s.metadata["sensor"] == "old" and len(s) == 2 and s.force_N[1] == 0.5


def test_several_insertions_need_insertion_id(tmp_path):
    p = _write(tmp_path, "time_s,depth_m,force_N\n0,0,0\n0.1,0.01,0\n0,0,0\n0.1,0.01,0\n")
    with pytest.raises(InputError, match="insertion_id"):
        read_session(p)
    p = _write(tmp_path, "time_s,depth_m,force_N,insertion_id\n0,0,0,0\n0.1,0.01,0,0\n0,0,0,1\n0.1,0.01,0,1\n",
               "ids.csv")
    assert len(read_session(p).insertions()) == 2


def test_writer_refuses_existing_file_and_a_second_writer(tmp_path):
    p = tmp_path / "rec.csv"
    write_session(p, {"time_s": [0.0], "depth_m": [0.0], "force_N": [0.0]})
    with pytest.raises(InputError, match="exists; pass --overwrite"):
        write_session(p, {"time_s": [0.0], "depth_m": [0.0], "force_N": [0.0]})
    w = SessionWriter(p, ["time_s", "depth_m", "force_N"], overwrite=True)
    with pytest.raises(InputError, match="locked"):
        SessionWriter(p, ["time_s", "depth_m", "force_N"], overwrite=True)
    w.write_row([0.0, 0.0, 0.0])
    w.close()
    assert len(read_session(p)) == 1


def test_parquet_sessions(tmp_path):
    pytest.importorskip("pyarrow")
    p = tmp_path / "s.parquet"
    t = np.arange(50) * 1e-3
    write_session(p, {"insertion_id": np.repeat([0, 1], 25), "time_s": np.tile(t[:25], 2), "depth_m": t * 0.1,
                      "force_N": t}, {"source": "test"})
    s = read_session(p)
    assert len(s) == 50 and len(s.insertions()) == 2 and s.metadata["source"] == "test"
    np.testing.assert_array_equal(s.force_N, t)


def test_streaming_reader_memory_within_3x_file_size(tmp_path):
    import tracemalloc

    p = tmp_path / "big.csv"
    n = 60_000
    rng = np.random.default_rng(0)
    t = np.arange(n) * 1e-3
    write_session(p, {"time_s": t, "depth_m": rng.uniform(0, 0.1, n), "force_N": rng.normal(0, 0.01, n),
                      "angle_rad": rng.uniform(-1, 1, n), "velocity_m_s": rng.normal(0, 0.01, n),
                      "drag_N": rng.normal(0, 1e-5, n)})
    size = p.stat().st_size
    tracemalloc.start()
    s = read_session(p)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(s) == n
    assert peak < 3 * size, (peak, size)


def test_json_rejects_overflow_nesting_and_bad_types(tmp_path, paper_vessel):
    import os
    import stat

    from vascsim.core.jsonio import read_json, write_json
    from vascsim.core.modelfile import CalibratedModel

    for text, match in (('{"a": 1e400}', "out of range"), ("[" * 5000 + "]" * 5000, "nested"),
                        ('{"a": NaN}', "NaN"), ('{"a": 1' + "0" * 400 + "}", "out of range")):
        p = _write(tmp_path, text, "x.json")
        with pytest.raises(InputError, match=match) as e:
            read_json(p)
        assert e.value.file == str(p)
    m = tmp_path / "m.json"
    doc = CalibratedModel(paper_vessel, Params(), "paper").save(m)
    old = os.umask(0o022)
    try:
        write_json(tmp_path / "mode.json", {"a": 1})
        assert stat.S_IMODE((tmp_path / "mode.json").stat().st_mode) == 0o644
    finally:
        os.umask(old)
    from vascsim.core.jsonio import seal

    for key, value in (("parameters", 5), ("vessel", []), ("haptic", {"drag_gain": "x"})):
        bad = seal({**doc, key: value})
        with pytest.raises(InputError) as e:
            CalibratedModel.from_dict(bad, file="m.json")
        assert e.value.file == "m.json"


def test_session_writer_blocks_are_readable_before_close(tmp_path):
    p = tmp_path / "rec.csv"
    w = SessionWriter(p, ["time_s", "depth_m", "force_N"], block_rows=10)
    for k in range(25):
        w.write_row([k * 1e-3, k * 1e-4, 0.0])
    s = read_session(p)  # writer still open: the two flushed blocks are there
    assert len(s) == 20
    w.close()
    assert len(read_session(p)) == 25


# ---- malformed model and vessel documents: always one InputError naming the file and the field ----------------

def _small_model_doc():
    from vascsim.core.modelfile import CalibratedModel

    v = VesselModel.straight([1.0e-3, 1.1e-3, 1.2e-3], 0.03, samples=8)
    stats = [None, {"estimate": 1.1e-3, "std_error": 1e-5, "ci95": [1.08e-3, 1.12e-3], "identifiable": True,
                    "interval": "laplace"}, None]
    vis = {"estimate": 3.5e-3, "std_error": None, "ci95": None, "identifiable": False, "held_at_prior": True,
           "reason": "blood-flow force below the noise"}
    return CalibratedModel(v, Params(), "paper", radius_stats=stats, viscosity_stats=vis).to_dict()


def _edited(doc, path, value):
    """A copy of doc with doc[path...] set to value (deleted for _DEL), resealed so only the edit is wrong."""
    import copy

    from vascsim.core.jsonio import seal

    d = copy.deepcopy(doc)
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is _DEL:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    d.pop("content_sha256", None)
    return seal(d)


_DEL = object()


def test_fitted_model_roundtrips_through_a_file(tmp_path):
    from vascsim.core.modelfile import CalibratedModel

    doc = _small_model_doc()
    p = tmp_path / "model.json"
    p.write_text(json.dumps(doc))
    m = CalibratedModel.load(p)
    assert m.radius_stats[1]["ci95"] == [1.08e-3, 1.12e-3] and m.radius_stats[0] is None
    assert m.vessel.segment_radius_m[1] == 1.1e-3
    assert m.viscosity_stats["held_at_prior"] is True and m.params.viscosity_Pa_s == 3.5e-3


@pytest.mark.parametrize("path,value,field", [
    (("haptic",), [1, 2], "haptic"),
    (("haptic",), "x", "haptic"),
    (("haptic", "drag_gain"), "300", "haptic.drag_gain"),
    (("haptic", "max_froce_N"), 1.0, "haptic.max_froce_N"),
    (("vessel",), None, "vessel"),
    (("vessel",), [], "vessel"),
    (("parameters",), "x", "parameters"),
    (("parameters", "shear_coefficient"), "x", "parameters.shear_coefficient"),
    (("parameters", "viscosity_Pa_s"), "x", "parameters.viscosity_Pa_s"),
    (("viscosity_Pa_s",), "0.0035", "viscosity_Pa_s"),
    (("viscosity_Pa_s", "estimate"), "0.0035", "viscosity_Pa_s.estimate"),
    (("viscosity_Pa_s",), {"std_error": 1e-4}, "viscosity_Pa_s.estimate"),
    (("viscosity_Pa_s", "ci95"), "wide", "viscosity_Pa_s.ci95"),
    (("viscosity_Pa_s", "held_at_prior"), "yes", "viscosity_Pa_s.held_at_prior"),
    (("fit",), 5, "fit"),
    (("created",), 5, "created"),
    (("signature",), "abc", "signature"),
    (("signature",), {"alg": "hmac-sha256", "key_id": "k", "value": 5}, "signature.value"),
    (("mode",), _DEL, "mode"),
    (("parameters",), _DEL, "parameters"),
    (("viscosity_Pa_s",), _DEL, "viscosity_Pa_s"),
    (("vessel",), _DEL, "vessel"),
    (("vessel", "segments"), None, "vessel.segments"),
    (("vessel", "segments", 0), 7, "vessel.segments[0]"),
    (("vessel", "segments", 0, "radius_m"), _DEL, "vessel.segments[0].radius_m"),
    (("vessel", "segments", 1, "radius_m", "std_error"), "x", "vessel.segments[1].radius_m.std_error"),
    (("vessel", "segments", 2, "length_m"), "0.01", "vessel.segments[2].length_m"),
    (("vessel", "centreline"), None, "vessel.centreline"),
    (("vessel", "centreline", "s_m"), ["0"] * 8, "vessel.centreline.s_m[0]"),
    (("vessel", "route_length_m"), "x", "vessel.route_length_m"),
    (("vessel", "name"), ["a"], "vessel.name"),
    (("vessel", "build"), "x", "vessel.build"),
    (("vessel", "source"), [["a", 1]], "vessel.source"),
])
def test_malformed_model_is_one_input_error_naming_file_and_field(tmp_path, path, value, field):
    from vascsim.core.modelfile import CalibratedModel

    bad = _edited(_small_model_doc(), path, value)
    with pytest.raises(InputError) as e:
        CalibratedModel.from_dict(bad, file="model.json")
    assert (e.value.file, e.value.field) == ("model.json", field), str(e.value)
    assert "\n" not in str(e.value) and "Error:" not in str(e.value)
    p = tmp_path / "model.json"                       # the same through load() from a file
    p.write_text(json.dumps(bad))
    with pytest.raises(InputError) as e:
        CalibratedModel.load(p)
    assert (e.value.file, e.value.field) == (str(p), field)


@pytest.mark.parametrize("doc", [None, [], "model", 5, {"format": "vascsim.model"}])
def test_model_document_that_is_not_a_model_object(doc):
    from vascsim.core.modelfile import CalibratedModel

    with pytest.raises(InputError) as e:
        CalibratedModel.from_dict(doc, file="m.json")
    assert e.value.file == "m.json"


_ROUTE = {"from_opening": 0, "to_opening": 2, "inlet_opening": 0, "opening_count": 3,
          "junctions": [{"junction": 0, "depth_m": 0.01, "radius_m": 1e-3, "point_m": [0.01, 0.0, 0.0]}]}


@pytest.mark.parametrize("path,value,field", [
    (("route_length_m",), "x", "route_length_m"),
    (("route_length_m",), 0.5, "route_length_m"),          # not the segments' total
    (("segment_count",), "3", "segment_count"),
    (("segment_count",), 4, "segment_count"),
    (("name",), 5, "name"),
    (("source",), "x", "source"),
    (("build",), [1], "build"),
    (("extra",), 3, "extra"),
    (("segments",), {"0": {}}, "segments"),
    (("segments", 1, "index"), "1", "segments[1].index"),
    (("segments", 1, "radius_m"), None, "segments[1].radius_m"),
    (("segments", 1, "start_m"), _DEL, "segments[1].start_m"),
    (("centreline",), "x", "centreline"),
    (("centreline", "point_m"), [["a", "b", "c"]] * 8, "centreline.point_m[0][0]"),
    (("centreline", "tangent"), _DEL, "centreline.tangent"),
    (("centreline",), _DEL, "centreline"),
    (("route",), [0, 2], "route"),
    (("route", "opening_count"), "3", "route.opening_count"),
    (("route", "to_opening"), 5, "route.to_opening"),         # beyond opening_count
    (("route", "junctions", 0, "depth_m"), "0.01", "route.junctions[0].depth_m"),
    (("route", "junctions", 0, "junction"), 1.5, "route.junctions[0].junction"),
    (("route", "junctions", 0, "point_m"), [0.0, 0.0], "route.junctions[0].point_m"),
])
def test_malformed_vessel_is_one_input_error_naming_the_field(path, value, field):
    v = VesselModel.straight([1.0e-3, 1.1e-3, 1.2e-3], 0.03, samples=8)
    v.route = _ROUTE
    doc = v.to_dict()
    assert VesselModel.from_dict(doc, file="v.json").route == _ROUTE
    with pytest.raises(InputError) as e:
        VesselModel.from_dict(_edited(doc, path, value), file="v.json")
    assert (e.value.file, e.value.field) == ("v.json", field), str(e.value)


# ---- plausibility bounds: numbers only, physical ranges (issue 21 item 8) --------------------------------------

def _vessel_doc():
    return VesselModel.straight([1.0e-3, 1.1e-3, 1.2e-3], 0.03, samples=8).to_dict()


@pytest.mark.parametrize("key,value,field", [
    ("s_m", lambda a: a[:3] + [True] + a[4:], "centreline.s_m[3]"),
    ("kappa_normal_1_m", lambda a: [True] * len(a), "centreline.kappa_normal_1_m[0]"),
    ("point_m", lambda a: a[:2] + [[a[2][0], True, 0.0]] + a[3:], "centreline.point_m[2][1]"),
    ("point_m", lambda a: a[:2] + [[a[2][0], None, 0.0]] + a[3:], "centreline.point_m[2][1]"),
    ("normal", lambda a: a[:5] + [[0.0, 1e30, 0.0]] + a[6:], "centreline.normal[5]"),
    ("tangent", lambda a: [[2.0, 0.0, 0.0]] + a[1:], "centreline.tangent[0]"),
    ("kappa_binormal_1_m", lambda a: a[:4] + [1e30] + a[5:], "centreline.kappa_binormal_1_m[4]"),
    ("kappa_normal_1_m", lambda a: a[:1] + [-1e5] + a[2:], "centreline.kappa_normal_1_m[1]"),
    ("point_m", lambda a: a[:6] + [[a[6][0], 0.0, 1e6]] + a[7:], "centreline.point_m[6][2]"),
])
def test_vessel_arrays_hold_plausible_numbers_only(key, value, field):
    from vascsim.core.jsonio import seal

    doc = _vessel_doc()
    doc["centreline"][key] = value(doc["centreline"][key])
    with pytest.raises(InputError) as e:
        VesselModel.from_dict(seal(doc), file="v.json")
    assert (e.value.file, e.value.field) == ("v.json", field), str(e.value)


def test_vessel_in_mm_read_as_metres_is_refused():
    from vascsim.core.jsonio import seal

    doc = _vessel_doc()
    doc["segments"][1]["radius_m"] = 1.1        # 1.1 mm written as m
    with pytest.raises(InputError, match="mm") as e:
        VesselModel.from_dict(seal(doc), file="v.json")
    assert e.value.field == "segments[1].radius_m"
    doc = _vessel_doc()
    doc["route"] = {"from_opening": 0, "to_opening": 1, "junctions": [{"depth_m": 0.01, "radius_m": 1e300}]}
    with pytest.raises(InputError) as e:
        VesselModel.from_dict(seal(doc), file="v.json")
    assert e.value.field == "route.junctions[0].radius_m"


def test_every_parameter_has_a_range_and_a_file_outside_it_is_refused(tmp_path):
    from vascsim.core.bounds import PARAMS

    assert set(PARAMS) == set(Params.keys()) - {"viscosity_model"}
    d = Params().to_dict()
    for k, (lo, hi, _) in PARAMS.items():
        assert lo <= d[k] <= hi, k                  # the defaults are plausible
        if k == "flow_direction":
            continue
        for v in (hi * 10 + 1.0, 1e308, True):
            p = tmp_path / "p.json"
            p.write_text(json.dumps({k: v}))
            with pytest.raises(InputError) as e:
                Params.load(p)
            assert (e.value.file, e.value.field) == (str(p), k), (k, v, str(e.value))
    assert Params(contact_stiffness_N_m=1e7).contact_stiffness_N_m == 1e7   # code may (tests of limits do)


def test_model_with_absurd_values_is_refused_by_both_loaders(tmp_path, paper_vessel):
    from vascsim.core.jsonio import seal
    from vascsim.core.modelfile import CalibratedModel
    from vascsim.runtime.modelload import load_model

    doc = CalibratedModel(paper_vessel, Params(), "paper").to_dict()
    for path, value, field in (
            (("parameters", "contact_stiffness_N_m"), 1e308, "parameters.contact_stiffness_N_m"),
            (("parameters", "tip_radius_m"), True, "parameters.tip_radius_m"),
            (("viscosity_Pa_s",), 1e3, "parameters.viscosity_Pa_s"),
            (("haptic", "drag_gain"), 1e308, "haptic.drag_gain"),
            (("haptic", "offset_N"), True, "haptic.offset_N"),
            (("vessel", "segments", 2, "radius_m"), {"estimate": 2.0, "std_error": 0.1, "ci95": [1.8, 2.2]},
             "vessel.segments[2].radius_m"),
            (("vessel", "centreline", "normal", 3), [0.0, 0.0, 1e30], "vessel.centreline.normal[3]")):
        d = _edited(doc, path, value)
        if path[0] == "vessel":
            d["vessel"] = seal({k: v for k, v in d["vessel"].items() if k != "content_sha256"})
            d = seal({k: v for k, v in d.items() if k != "content_sha256"})
        p = tmp_path / "m.json"
        p.write_text(json.dumps(d))
        for load in (CalibratedModel.load, load_model):
            with pytest.raises(InputError) as e:
                load(p)
            assert e.value.file == str(p) and e.value.field == field, (load, str(e.value))


def test_one_strict_json_reader_with_a_size_cap_and_linear_memory(tmp_path, monkeypatch):
    import tracemalloc

    import vascsim.core.jsonio as jsonio
    from vascsim.hardware import safejson

    p = tmp_path / "big.json"
    # more brackets than the fast path allows, and one long string (issue 21: 11.6 GB for 100 MB before)
    p.write_text(json.dumps({"a": [[0.0, 1.0, 2.0]] * 70, "name": "x" * (8 << 20)}))
    size = p.stat().st_size
    tracemalloc.start()
    doc = jsonio.read_json(p)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert len(doc["name"]) == 8 << 20 and peak < 3.5 * size, (peak, size)
    # the console side reads with the same reader (profiles and model files alike)
    assert safejson.read_json_strict(p, "console profile")["a"] == doc["a"]
    monkeypatch.setattr(jsonio, "MAX_BYTES", 1 << 20)
    for read in (lambda q: jsonio.read_json(q, "vessel file", max_bytes=1 << 20),
                 lambda q: safejson.read_json_strict(q, "console profile")):
        with pytest.raises(InputError, match=r"larger than the 1 MiB limit") as e:
            read(p)
        assert e.value.file == str(p)
    q = tmp_path / "deep.json"
    for n, ok in ((64, True), (65, False)):
        q.write_text("[" * n + "]" * n)
        if ok:
            jsonio.read_json(q)
        else:
            with pytest.raises(InputError, match="nested deeper than 64"):
                jsonio.read_json(q)
    q.write_text(json.dumps(["[" * 75, "{" * 75]))
    assert jsonio.read_json(q) == ["[" * 75, "{" * 75]   # brackets inside strings do not nest
    q.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match="UTF-8"):
        jsonio.read_json(q)
