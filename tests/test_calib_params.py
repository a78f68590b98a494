"""The typed parameter spec (calib/params.py) and the Problem's use of it."""

import math

import numpy as np
import pytest

from vascsim.calib import params as P
from vascsim.calib.data import Dataset
from vascsim.calib.problem import Problem
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel

# the on-disk contract: theta names, physical keys and units as reports, JSON and model files carry them
CONTRACT = [
    (P.scalar("viscosity"), "log_viscosity", "viscosity_Pa_s", "log", "Pa s", "viscosity"),
    (P.radius(3), "radius[3]", "radius_m[3]", "radius", "m", "the radius of segment 3"),
    (P.scalar("pressure_drop"), "log_pressure_drop", "segment_pressure_drop_Pa", "log", "Pa", "the segment pressure drop"),
    (P.scalar("flow"), "log_flow", "flow_m3_s", "log", "m^3/s", "the blood flow"),
    (P.scalar("contact_stiffness"), "log_contact_stiffness", "contact_stiffness_N_m", "log", "N/m",
     "the contact stiffness"),
    (P.scalar("friction"), "log_friction_coefficient", "friction_coefficient", "log", "1", "the friction coefficient"),
    (P.scalar("shear"), "log_shear_coefficient", "shear_coefficient", "log", "1", "the shear coefficient"),
    (P.scalar("offset"), "force_offset_N", "force_offset_N", "linear", "N", "the sensor offset"),
    (P.drift(1, 2), "drift[1,2]", "drift_N[1,2]", "linear", "N", "the offset drift [1,2]"),
    (P.sensor("lag_s"), "log_sensor_lag_s", "sensor_lag_s", "log", "s", "the sensor lag"),
    (P.sensor("window_s"), "log_sensor_window_s", "sensor_window_s", "log", "s", "the sample-averaging window"),
]


@pytest.mark.parametrize("p, name, key, transform, unit, label", CONTRACT, ids=[c[1] for c in CONTRACT])
def test_names_keys_labels_and_transforms_of_every_kind(p, name, key, transform, unit, label):
    assert (p.name, p.key, p.transform, p.unit, p.label) == (name, key, transform, unit, label)
    assert str(p) == name
    back = P.Param.from_name(name)              # names round-trip to the same typed parameter
    assert back == p and back.kind == p.kind and (back.segment, back.session, back.order) == (p.segment, p.session, p.order)
    assert P.as_param(name) is back and P.as_param(p) is p


def test_every_kind_is_covered_and_sensor_kinds_name_their_setting():
    assert {c[0].kind for c in CONTRACT} == set(P.KINDS)
    assert P.sensor("lag_s").sensor_key == "lag_s" and P.radius(0).sensor_key is None
    assert P.drift(0, 1).is_offset_like and P.scalar("offset").is_offset_like and not P.radius(0).is_offset_like


@pytest.mark.parametrize("bad", ["radius", "radius[]", "radius[-1]", "radius[3", "drift[0]", "drift[0,1,2]",
                                 "viscosity_Pa_s", "log_sensor_delay_s", ""])
def test_unknown_names_are_refused(bad):
    with pytest.raises(ValueError, match="names no fitted parameter"):
        P.Param.from_name(bad)


def test_indices_are_checked_against_the_kind():
    with pytest.raises(ValueError, match="unknown parameter kind"):
        P.Param("stiffness")
    with pytest.raises(ValueError, match="needs a non-negative integer segment"):
        P.Param("radius")
    with pytest.raises(ValueError, match="has no segment"):
        P.Param("viscosity", segment=2)
    with pytest.raises(ValueError, match="needs a non-negative integer order"):
        P.Param("drift", session=0)
    with pytest.raises(ValueError, match="unknown sensor value"):
        P.sensor("gain")
    with pytest.raises(Exception):
        P.radius(1).segment = 2            # frozen


def _problem(**kw):
    v = VesselModel.straight(np.linspace(3e-3, 2.2e-3, 6), 12e-3)
    B, T = 2, 120
    t = np.tile(np.arange(T) * 5e-3, (B, 1))
    depth = np.tile(np.linspace(0.0, v.route_length_m * 0.999, T), (B, 1))
    vel = np.gradient(depth, 5e-3, axis=1)
    ds = Dataset(depth, vel, np.zeros_like(depth), np.full_like(depth, 1e-4), t, np.ones_like(depth, dtype=bool))
    ds.session = np.arange(B)
    return Problem(v, Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3), ds, **kw)


def test_problem_spec_orders_theta_and_maps_it_to_physical_values():
    pb = _problem(fit=("viscosity", "radius", "offset", "shear"), sensor={"drift_order": 1})
    kinds = [p.kind for p in pb.spec]
    assert kinds == ["viscosity"] + ["radius"] * 6 + ["shear", "offset", "drift", "drift"]
    assert pb.names == [p.name for p in pb.spec] and pb.names[-2:] == ["drift[0,1]", "drift[1,1]"]
    assert pb.radius_index == [p.segment for p in pb.spec if p.kind == "radius"] == list(range(6))
    assert pb.drift_names == ["drift[0,1]", "drift[1,1]"]
    th = pb.theta0().copy()
    th[0] = math.log(4e-3)
    th[3] = 0.1
    th[-1] = 2e-5
    phys = pb.physical(th)
    assert list(phys) == [p.key for p in pb.spec]        # the physical keys, in theta's order
    assert phys["viscosity_Pa_s"] == pytest.approx(4e-3, rel=1e-12)
    R0, a = pb.R0[2], pb.a
    assert phys["radius_m[2]"] == pytest.approx(a + (R0 - a) * math.exp(0.1), rel=1e-12)   # R > a always
    assert phys["drift_N[1,1]"] == 2e-5
    # a sensor value fitted from now on joins the spec at the end
    pb.set_sensor(lag_s=0.01, fit=("lag_s",))
    assert pb.spec[-1] == P.sensor("lag_s") and pb.names[-1] == "log_sensor_lag_s"
    assert pb.physical(pb.theta0())["sensor_lag_s"] == pytest.approx(0.01)


def test_fit_result_pairs_each_param_with_its_estimate_and_refuses_a_missing_spec():
    from vascsim.calib.fit import FitResult

    spec = (P.scalar("viscosity"), P.radius(2))
    est = {"viscosity_Pa_s": {"estimate": 3.5e-3}, "radius_m[2]": {"estimate": 2e-3}}
    kw = dict(theta=np.zeros(2), std_error=np.zeros(2), covariance=np.eye(2), correlation=np.eye(2), estimates=est,
              not_identifiable={}, loss=0.0, residual_std_N=1.0, dof=1, iterations=1, evaluations=1, jacobians=1,
              converged=True, message="", seconds=0.0, backend="torch", method="lm", condition_number=1.0)
    res = FitResult(names=[p.name for p in spec], spec=spec, **kw)
    assert [(p.segment, st["estimate"]) for p, st in res.by_param()] == [(None, 3.5e-3), (2, 2e-3)]
    with pytest.raises(ValueError, match="spec does not describe its names"):
        FitResult(names=[p.name for p in spec], **kw).by_param()
