"""A recording of the model's own output (serve --record, console --record) fits to round-off: the fit, the
model file and the report must say so, never fail on statistics that do not exist for zero residuals."""

import json

import numpy as np

from vascsim.calib.data import load_sessions
from vascsim.calib.fit import calibrate
from vascsim.calib.problem import Problem
from vascsim.calib.report import calibrated_model, write_report
from vascsim.calib.synth import synth_sessions
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel


def test_noise_free_model_output_fits_to_round_off_and_writes_valid_json(tmp_path):
    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    p = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    truth = synth_sessions(v, p, tmp_path / "s", insertions=2, sample_rate_hz=60.0, seed=3, noise_fraction=0.0,
                           radius_scale=np.ones(5))   # exactly the nominal model's force, no noise
    pb = Problem(v, p, load_sessions(truth["files"]))
    res = calibrate(pb)
    assert res.diagnostics.get("round_off_fit") is True and not res.diagnostics.get("flags")
    model = calibrated_model(pb, res)
    model.save(tmp_path / "m.json")                        # strict JSON: no NaN anywhere
    write_report(pb, res, model, tmp_path / "r")
    doc = json.loads((tmp_path / "r" / "report.json").read_text())
    assert "residual_lag1_autocorrelation" in doc
    assert "round-off" in (tmp_path / "r" / "report.md").read_text()
    # `serve --record` data refit from the served model's own parameters give residuals of exactly 0, where a
    # correlation or a runs test does not exist: said as n/a / null, not NaN in a JSON file
    import dataclasses

    from vascsim.calib.diagnostics import runs_test

    assert runs_test(np.zeros(20), np.ones((2, 10), bool))["z"] is None
    zero = dataclasses.replace(res, residuals=np.zeros_like(res.residuals))
    write_report(pb, zero, model, tmp_path / "r0")
    doc = json.loads((tmp_path / "r0" / "report.json").read_text())
    assert doc["residual_lag1_autocorrelation"] is None
    assert "lag-1 autocorrelation n/a" in (tmp_path / "r0" / "report.md").read_text()


def test_noise_free_data_of_a_changed_model_give_back_every_parameter(tmp_path):
    """Noise-free data of a model whose radii differ from the nominal (as `serve --record` of a calibrated
    model): the fit must reproduce that model -- no parameter held at the prior because round-off looks like a
    flat or non-quadratic loss (arithmetic noise is not a noise level)."""
    v = VesselModel.straight(np.linspace(3e-3, 2.4e-3, 5), 8e-3)
    p = Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    scale = np.array([1.03, 0.97, 1.02, 0.98, 1.01])
    truth = synth_sessions(v, p, tmp_path / "s", insertions=2, sample_rate_hz=60.0, seed=3, noise_fraction=0.0,
                           radius_scale=scale)
    pb = Problem(v, p, load_sessions(truth["files"]))
    res = calibrate(pb)
    assert res.diagnostics.get("round_off_fit") is True and res.converged
    assert not res.held, res.held
    for i, st in enumerate(k for k in res.estimates if k.startswith("radius_m[")):
        e = res.estimates[st]
        if e["identifiable"]:
            assert abs(e["estimate"] / (v.segment_radius_m[i] * scale[i]) - 1) < 1e-6, (st, e)
            assert e["ci95"][0] <= v.segment_radius_m[i] * scale[i] <= e["ci95"][1] or e["std_error"] < 1e-9, (st, e)
    vis = res.estimates["viscosity_Pa_s"]
    assert vis["identifiable"] and abs(vis["estimate"] / p.viscosity_Pa_s - 1) < 1e-6, vis
