"""Plausibility bounds: the physical range of every number a params, vessel or model file holds (SI units).

A file is refused (one InputError naming the file and the field) when a value is a JSON ``true``/``false`` or
string where a number belongs, or lies outside its range below: a valid-looking but absurd value (a stiffness
of 1e308 N/m, a normal of length 1e30, a radius in mm read as m) is a typo or a unit mistake, never a vessel.
The ranges are wide (they bound what is physical for a catheter in a human vessel, or a bench model of one,
not what is typical); they apply to what is read from files (``from_dict``), not to objects built in code.
"""

from __future__ import annotations

import math

from vascsim.core.errors import InputError

# key: (lowest, highest, why) -- inclusive
PARAMS = {
    "viscosity_Pa_s": (1e-5, 10.0, "air 1.8e-5 .. honey 10 Pa s; blood 3.5e-3"),
    "catheter_radius_m": (1e-4, 1e-2, "0.2 .. 20 mm diameter"),
    "tip_radius_m": (1e-4, 1e-2, "0.2 .. 20 mm diameter"),
    "tip_bend_rad": (0.0, math.pi, "0 .. 180 degrees"),
    "tip_bend_length_m": (0.0, 0.1, "0 .. 10 cm"),
    "segment_pressure_drop_Pa": (0.0, 2e4, "at most the whole arterial pressure (150 mmHg)"),
    "flow_m3_s": (0.0, 1e-3, "at most 60 L/min (cardiac output is about 5)"),
    "shear_coefficient": (0.0, 1e3, "k of eq. 6; 2 pi / ln(R/a) is about 7"),
    "flow_direction": (-1.0, 1.0, "+1 or -1"),
    "blood_density_kg_m3": (500.0, 3000.0, "blood 1060 kg/m^3"),
    "contact_stiffness_N_m": (0.0, 1e6, "0 .. 1 N per micrometre"),
    "contact_damping_N_s_m": (0.0, 1e3, ""),
    "contact_smoothing_m": (1e-9, 1e-2, "1 nm .. 1 cm"),
    "friction_coefficient": (0.0, 5.0, ""),
    "friction_velocity_m_s": (1e-9, 10.0, ""),
    "force_offset_N": (-50.0, 50.0, "a sensor offset within the session files' 50 N"),
    "carreau_mu0_Pa_s": (1e-5, 10.0, "blood 0.056 Pa s"),
    "carreau_lambda_s": (1e-6, 1e3, "blood 3.3 s"),
    "carreau_n": (0.01, 2.0, "blood 0.36"),
}

# vessel files (and the vessel inside a model file)
MAX_ROUTE_M = 2.0           # no catheter route is longer (the session files' depth limit)
MAX_RADIUS_M = 0.05         # an aorta is about 15 mm; larger is a unit mistake
MAX_COORDINATE_M = 10.0     # a centreline point in the mesh frame (a scanner's frame is within a metre)
MAX_CURVATURE_1_M = 1e4     # a radius of curvature of 0.1 mm, a tenth of a catheter's
UNIT_TOLERANCE = 1e-3       # tangent, normal, binormal: unit vectors

# the model's haptic block (runtime/haptics.py HapticMap; the console profile still limits the force)
HAPTIC = {
    "drag_gain": (0.0, 1e6, "the blood-flow forces are about 1e-5 N"),
    "shear_gain": (0.0, 1e6, "the blood-flow forces are about 1e-5 N"),
    "contact_gain": (0.0, 1e6, ""),
    "offset_N": (-50.0, 50.0, ""),
    # a model can only lower the console profile's limits: a high value here is harmless, 1e308 is still a typo
    "max_force_N": (1e-6, 1e4, "the console profile's limit applies anyway"),
    "max_slew_N_s": (1e-6, 1e7, "the console profile's limit applies anyway"),
}


def is_number(v) -> bool:
    """A JSON number (not ``true``/``false``, which Python counts as integers)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_number(v, lo: float, hi: float, *, file=None, field=None, why: str = "", unit: str = "") -> float:
    """``v`` as a float if it is a finite number within [lo, hi], else an InputError naming file and field."""
    if not is_number(v):
        got = "true/false" if isinstance(v, bool) else type(v).__name__
        raise InputError(f"must be a number, got {got} {v!r}"[:160], file=file, field=field)
    x = float(v)
    if not math.isfinite(x):
        raise InputError(f"must be finite, got {v!r}", file=file, field=field)
    if not lo <= x <= hi:
        raise InputError(f"{x!r}{unit} is outside the plausible range [{lo:g}, {hi:g}]{unit}"
                         + (f" ({why})" if why else ""), file=file, field=field)
    return x


def check_array(a, lo: float, hi: float, *, file=None, field=None, why: str = "") -> None:
    """Every value of a float array within [lo, hi] (finite), else an InputError naming the first bad index."""
    import numpy as np

    a = np.asarray(a, dtype=np.float64)
    bad = ~(np.isfinite(a) & (a >= lo) & (a <= hi))
    if bad.any():
        idx = np.unravel_index(int(np.flatnonzero(bad.ravel())[0]), a.shape)
        at = "".join(f"[{i}]" for i in idx)
        raise InputError(f"{field}{at} = {a[idx]!r} is outside the plausible range [{lo:g}, {hi:g}]"
                         + (f" ({why})" if why else ""), file=file, field=f"{field}{at}" if field else None)


def numbers_only(x, *, file=None, field=None) -> None:
    """A JSON array (nested lists) holds numbers only: ``true``, strings, null or objects are named by index.
    One pass over the values (a 100k-sample centreline takes milliseconds)."""
    stack = [(x, "")]
    while stack:
        v, at = stack.pop()
        if type(v) is not list:
            if not is_number(v):
                _not_a_number(v, file, f"{field}{at}")
            continue
        if all(type(w) is float or type(w) is int for w in v):
            continue
        inner = []
        for i, w in enumerate(v):
            if type(w) is list:
                inner.append((w, f"{at}[{i}]"))
            elif not (type(w) is float or type(w) is int):
                _not_a_number(w, file, f"{field}{at}[{i}]")
        stack.extend(reversed(inner))  # the first bad value is the one named


def _not_a_number(v, file, field):
    got = "true/false" if isinstance(v, bool) else ("null" if v is None else type(v).__name__)
    raise InputError(f"must be a number, found {got} {v!r}"[:160], file=file, field=field)
