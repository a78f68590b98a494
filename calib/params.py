"""The fitted parameters, typed: what each entry of theta is.

A ``Param`` names its ``kind`` (one of ``KINDS``), the segment (radius), the session and Legendre order
(drift) it belongs to, and carries what each kind means: the map from theta to the physical value
(``transform``: "log" exp(theta); "radius" R = a + (R0 - a) exp(theta), always wider than the catheter a;
"linear" theta itself), the SI ``unit``, the ``label`` for messages ("the radius of segment 3"), the
``name`` of theta's entry and the ``key`` of its physical value. ``name`` and ``key`` are the strings the
reports, JSON documents and model files carry ("radius[3]" / "radius_m[3]", "log_viscosity" /
"viscosity_Pa_s", "drift[0,1]" / "drift_N[0,1]"): that contract is fixed; ``Param.from_name`` reads a name
back (the only parser of these strings).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache


@dataclass(frozen=True)
class Kind:
    """What every parameter of one kind shares. ``name`` / ``key`` / ``label`` are format strings over the
    parameter's ``segment``, ``session`` and ``order``; ``column``: the packed parameter row's column a scalar
    kind is placed in (core.forcemodel.PARAM_COLUMNS; None: not in the row); ``group``: the --fit group."""

    name: str
    key: str
    transform: str        # "log", "radius" or "linear"
    unit: str             # SI unit of the physical value
    label: str
    group: str
    column: str | None = None


KINDS: dict[str, Kind] = {
    "viscosity": Kind("log_viscosity", "viscosity_Pa_s", "log", "Pa s", "viscosity", "viscosity", "viscosity_Pa_s"),
    "radius": Kind("radius[{segment}]", "radius_m[{segment}]", "radius", "m", "the radius of segment {segment}",
                   "radius"),
    "pressure_drop": Kind("log_pressure_drop", "segment_pressure_drop_Pa", "log", "Pa", "the segment pressure drop",
                          "flow", "segment_pressure_drop_Pa"),
    "flow": Kind("log_flow", "flow_m3_s", "log", "m^3/s", "the blood flow", "flow", "flow_m3_s"),
    "contact_stiffness": Kind("log_contact_stiffness", "contact_stiffness_N_m", "log", "N/m", "the contact stiffness",
                              "stiffness", "contact_stiffness_N_m"),
    "friction": Kind("log_friction_coefficient", "friction_coefficient", "log", "1", "the friction coefficient",
                     "friction", "friction_coefficient"),
    "shear": Kind("log_shear_coefficient", "shear_coefficient", "log", "1", "the shear coefficient", "shear",
                  "shear_coefficient"),
    "offset": Kind("force_offset_N", "force_offset_N", "linear", "N", "the sensor offset", "offset", "force_offset_N"),
    "drift": Kind("drift[{session},{order}]", "drift_N[{session},{order}]", "linear", "N",
                  "the offset drift [{session},{order}]", "drift"),
    "sensor_lag": Kind("log_sensor_lag_s", "sensor_lag_s", "log", "s", "the sensor lag", "sensor"),
    "sensor_window": Kind("log_sensor_window_s", "sensor_window_s", "log", "s", "the sample-averaging window",
                          "sensor"),
}
# the indices each kind needs (the others are None)
_INDEXED = {"radius": ("segment",), "drift": ("session", "order")}
# the sensor setting (calib.sensor.Sensor attribute) of each sensor kind
SENSOR_KEYS = {"sensor_lag": "lag_s", "sensor_window": "window_s"}


@dataclass(frozen=True)
class Param:
    """One entry of theta: ``kind`` (a key of KINDS), ``segment`` (radius), ``session`` and ``order`` (drift,
    Legendre order 1..p); ``name``: theta's name for it (derived; the on-disk string)."""

    kind: str
    segment: int | None = None
    session: int | None = None
    order: int | None = None
    name: str = field(init=False)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown parameter kind {self.kind!r}; choose from {', '.join(KINDS)}")
        need = _INDEXED.get(self.kind, ())
        for f in ("segment", "session", "order"):
            v = getattr(self, f)
            if (f in need) != (v is not None) or (v is not None and not (isinstance(v, int) and v >= 0)):
                raise ValueError(f"a {self.kind} parameter " + (f"needs a non-negative integer {f}" if f in need
                                                                else f"has no {f}") + f", got {v!r}")
        object.__setattr__(self, "name", KINDS[self.kind].name.format(**self._fields()))

    def _fields(self):
        return {"segment": self.segment, "session": self.session, "order": self.order}

    @property
    def meta(self) -> Kind:
        return KINDS[self.kind]

    @property
    def key(self) -> str:
        """The physical value's name in estimates, reports and model files ("radius_m[3]", "viscosity_Pa_s")."""
        return self.meta.key.format(**self._fields())

    @property
    def label(self) -> str:
        """For messages: "viscosity", "the radius of segment 3", "the sensor offset"."""
        return self.meta.label.format(**self._fields())

    @property
    def transform(self) -> str:
        return self.meta.transform

    @property
    def unit(self) -> str:
        return self.meta.unit

    @property
    def group(self) -> str:
        """The --fit group it belongs to ("viscosity", "radius", "flow", "offset", "drift", "sensor", ...)."""
        return self.meta.group

    @property
    def column(self) -> str | None:
        return self.meta.column

    @property
    def is_log(self) -> bool:
        return self.meta.transform == "log"

    @property
    def sensor_key(self) -> str | None:
        """"lag_s" / "window_s" for a fitted sensor value (calib.sensor.Sensor's attribute), else None."""
        return SENSOR_KEYS.get(self.kind)

    @property
    def is_offset_like(self) -> bool:
        """A force added to the model's (the sensor offset and its drift coefficients), in N."""
        return self.kind in ("offset", "drift")

    def __str__(self) -> str:
        return self.name

    @staticmethod
    def from_name(name: str) -> "Param":
        """The parameter a theta name denotes ("radius[3]", "drift[0,1]", "log_viscosity"); ValueError if none."""
        return _from_name(str(name))


def radius(segment: int) -> Param:
    return Param("radius", segment=int(segment))


def drift(session: int, order: int) -> Param:
    return Param("drift", session=int(session), order=int(order))


def sensor(key: str) -> Param:
    """The fitted sensor value ``key`` ("lag_s" or "window_s")."""
    for kind, k in SENSOR_KEYS.items():
        if k == key:
            return Param(kind)
    raise ValueError(f"unknown sensor value {key!r}; choose {', '.join(SENSOR_KEYS.values())}")


_SCALAR_BY_NAME = {k.name: kind for kind, k in KINDS.items() if kind not in _INDEXED}
_RADIUS = re.compile(r"radius\[(\d+)\]")
_DRIFT = re.compile(r"drift\[(\d+),(\d+)\]")


@lru_cache(maxsize=4096)
def _from_name(name: str) -> Param:
    if name in _SCALAR_BY_NAME:
        return Param(_SCALAR_BY_NAME[name])
    m = _RADIUS.fullmatch(name)
    if m:
        return radius(int(m.group(1)))
    m = _DRIFT.fullmatch(name)
    if m:
        return drift(int(m.group(1)), int(m.group(2)))
    raise ValueError(f"{name!r} names no fitted parameter (e.g. log_viscosity, radius[3], drift[0,1])")


def as_param(p) -> Param:
    """A Param as it is, a theta name read as one."""
    return p if isinstance(p, Param) else _from_name(str(p))


def scalar(kind: str) -> Param:
    """The parameter of a kind without indices (viscosity, offset, contact_stiffness, ...)."""
    return Param(kind)


def find(spec, kind: str) -> int | None:
    """Index of the first parameter of ``kind`` in ``spec`` (a sequence of Param), None where there is none."""
    for j, p in enumerate(spec):
        if p.kind == kind:
            return j
    return None
