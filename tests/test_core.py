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


def test_session_roundtrip_and_partial_row(tmp_path):
    p = tmp_path / "s.csv"
    t = np.arange(5) * 1e-3
    write_session(p, {"time_s": t, "depth_m": t * 0.01, "force_N": t * 2, "insertion_id": np.zeros(5, int)},
                  {"sensor": "test"})
    s = read_session(p)
    np.testing.assert_array_equal(s.time_s, t)
    assert s.metadata["sensor"] == "test"
    with open(p, "a") as f:
        f.write("0.006,0.0")  # a recording killed mid-row
    s = read_session(p)
    assert len(s) == 5 and "partial row" in s.warnings[0]


def test_session_writer_blocks_are_readable_before_close(tmp_path):
    p = tmp_path / "rec.csv"
    w = SessionWriter(p, ["time_s", "depth_m", "force_N"], block_rows=10)
    for k in range(25):
        w.write_row([k * 1e-3, k * 1e-4, 0.0])
    s = read_session(p)  # writer still open: the two flushed blocks are there
    assert len(s) == 20
    w.close()
    assert len(read_session(p)) == 25
