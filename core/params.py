"""Physical parameters of the force model: a flat JSON object of SI values (``params.json``).

Every key has a documented default (docs/model.md); an unknown key is an error, so a typo never passes
silently; a value read from a file must lie in its physical range (core/bounds.py). Values and their sources:
docs/model.md, section "Parameters".
"""

from __future__ import annotations

import difflib
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from vascsim.core.bounds import PARAMS as PARAMS_BOUNDS, check_number
from vascsim.core.errors import InputError
from vascsim.core.jsonio import read_json, write_json

MODES = ("paper", "physical")
VISCOSITY_MODELS = ("newtonian", "carreau")


@dataclass
class Params:
    """Force-model parameters, SI units.

    Attributes:
      viscosity_Pa_s: blood viscosity (Newtonian; the high-shear limit mu_inf with Carreau).
      catheter_radius_m: catheter outer radius (paper: 2.5 mm diameter).
      tip_radius_m: radius of the collision ball at the catheter tip.
      tip_bend_rad: angle of the catheter's bent tip against its shaft.
      tip_bend_length_m: length of the bent tip section.
      segment_pressure_drop_Pa: paper mode: the same pressure drop across every segment.
      flow_m3_s: physical mode: volume flow rate through the segments in series.
      shear_coefficient: k of the paper's eq. 6 (F = k eta v l); 0 switches shear drag off (both modes).
      flow_direction: +1 blood flows the way the catheter is inserted, -1 against it.
      blood_density_kg_m3: for the Reynolds number of the tip drag (physical mode).
      contact_stiffness_N_m: penalty stiffness of the tip-ball/wall contact.
      contact_damping_N_s_m: damping on the penetration rate.
      contact_smoothing_m: width of the quadratic onset of the penalty (keeps gradients smooth).
      friction_coefficient: Coulomb friction of the tip on the wall.
      friction_velocity_m_s: velocity scale of the smoothed (tanh) friction sign.
      force_offset_N: a constant added to the total force (a force sensor's offset; 0 for the model itself).
      viscosity_model: "newtonian" or "carreau" (physical mode only).
      carreau_mu0_Pa_s, carreau_lambda_s, carreau_n: Carreau parameters (Cho & Kensey 1991).
    """

    viscosity_Pa_s: float = 3.5e-3
    catheter_radius_m: float = 1.25e-3
    tip_radius_m: float = 1.25e-3
    tip_bend_rad: float = 0.22
    tip_bend_length_m: float = 5.0e-3
    segment_pressure_drop_Pa: float = 0.8
    flow_m3_s: float = 6.9e-6
    shear_coefficient: float = 2.0 * math.pi
    flow_direction: float = 1.0
    blood_density_kg_m3: float = 1060.0
    contact_stiffness_N_m: float = 200.0
    contact_damping_N_s_m: float = 0.5
    contact_smoothing_m: float = 5.0e-5
    friction_coefficient: float = 0.1
    friction_velocity_m_s: float = 1.0e-3
    force_offset_N: float = 0.0
    viscosity_model: str = "newtonian"
    carreau_mu0_Pa_s: float = 0.056
    carreau_lambda_s: float = 3.313
    carreau_n: float = 0.3568

    def __post_init__(self):
        self.validate()

    @classmethod
    def keys(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def validate(self, file: str | None = None) -> None:
        def bad(key, msg):
            raise InputError(msg, file=file, field=key)

        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "viscosity_model":
                if v not in VISCOSITY_MODELS:
                    bad(f.name, f"must be one of {list(VISCOSITY_MODELS)}, got {v!r}")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                bad(f.name, f"must be a number (SI units), got {v!r}")
            if not math.isfinite(v):
                bad(f.name, f"must be finite, got {v!r}")
            setattr(self, f.name, float(v))
        positive = ("viscosity_Pa_s", "catheter_radius_m", "tip_radius_m", "blood_density_kg_m3",
                    "contact_smoothing_m", "friction_velocity_m_s", "carreau_mu0_Pa_s", "carreau_lambda_s",
                    "carreau_n")
        for k in positive:
            if getattr(self, k) <= 0:
                bad(k, f"must be positive, got {getattr(self, k)!r}")
        for k in ("tip_bend_length_m", "contact_stiffness_N_m", "contact_damping_N_s_m", "friction_coefficient",
                  "shear_coefficient", "flow_m3_s", "segment_pressure_drop_Pa"):
            if getattr(self, k) < 0:
                bad(k, f"must not be negative, got {getattr(self, k)!r}")
        if self.flow_direction not in (1.0, -1.0):
            bad("flow_direction", f"must be +1 or -1, got {self.flow_direction!r}")

    @classmethod
    def from_dict(cls, doc: Any, file: str | None = None) -> "Params":
        if not isinstance(doc, dict):
            raise InputError("params must be a JSON object of SI values", file=file)
        known = set(cls.keys())
        for k in doc:
            if k not in known:
                close = difflib.get_close_matches(str(k), sorted(known), n=1, cutoff=0.6)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(f"unknown parameter{hint}; known: {', '.join(sorted(known))}", file=file,
                                 field=str(k))
        try:
            p = cls(**doc)
            p.check_plausible(file)
            return p
        except InputError as e:
            raise InputError(e.message, file=file, field=e.field) from None

    def check_plausible(self, file: str | None = None) -> None:
        """Every value within its physical range (core/bounds.py PARAMS); applied to what files hold."""
        for k, (lo, hi, why) in PARAMS_BOUNDS.items():
            check_number(getattr(self, k), lo, hi, file=file, field=k, why=why)

    @classmethod
    def load(cls, path: str | Path) -> "Params":
        return cls.from_dict(read_json(path), file=str(path))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    def replace(self, **changes) -> "Params":
        d = self.to_dict()
        d.update(changes)
        return Params.from_dict(d)
