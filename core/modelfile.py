"""The calibrated model file ``vascsim.model`` version 1 (docs/formats.md): what the runtime serves."""

from __future__ import annotations

import copy
import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.jsonio import check_header, read_json, seal, verify_hash, write_json
from vascsim.core.params import MODES, Params
from vascsim.core.vessel import VesselModel

FORMAT = "vascsim.model"
VERSION = 1

DEFAULT_HAPTIC = {
    # The physical blood-flow forces are about 1e-5 N: too small to feel. Each component is scaled by its
    # gain before the safety stage (docs/runtime.md). gain 1 renders the physical value.
    "drag_gain": 300.0,
    "shear_gain": 300.0,
    "contact_gain": 1.0,
    "offset_N": 0.0,
    "max_force_N": 2.0,
    "max_slew_N_s": 200.0,
}


@dataclass
class CalibratedModel:
    """What the runtime serves: a vessel, the force-model parameters (SI), the haptic mapping and, after a
    fit, its estimates. ``radius_stats``: per segment ``{estimate, std_error, ci95}`` (m) or None;
    ``viscosity_stats``: likewise in Pa s."""

    vessel: VesselModel
    params: Params
    mode: str = "paper"
    haptic: dict = field(default_factory=lambda: dict(DEFAULT_HAPTIC))
    fit: dict | None = None          # estimates, errors, correlations, provenance (None: nominal model)
    radius_stats: list | None = None  # per segment {estimate, std_error, ci95} where fitted
    viscosity_stats: dict | None = None

    def to_dict(self) -> dict[str, Any]:
        vdoc = self.vessel.to_dict()
        if self.radius_stats:
            vdoc = copy.deepcopy(vdoc)
            for seg, st in zip(vdoc["segments"], self.radius_stats):
                if st is not None:
                    seg["radius_m"] = st
            vdoc = seal(vdoc)
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "mode": self.mode,
            "viscosity_Pa_s": self.viscosity_stats if self.viscosity_stats else self.params.viscosity_Pa_s,
            "parameters": self.params.to_dict(),
            "haptic": self.haptic,
            "vessel": vdoc,
            "fit": self.fit,
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        }
        return seal(doc)

    def save(self, path: str | Path) -> dict:
        """Write the sealed document atomically (mode 0644 under the usual umask); returns it."""
        doc = self.to_dict()
        write_json(path, doc)
        return doc

    @classmethod
    def from_dict(cls, doc: Any, file: str | None = None) -> "CalibratedModel":
        """Validate a parsed model document; every problem is an InputError naming the file and field."""
        try:
            return cls._from_dict(doc, file)
        except InputError:
            raise
        except (TypeError, AttributeError, ValueError, IndexError, OverflowError) as e:
            raise InputError(f"malformed model document ({type(e).__name__}: {e})", file=file) from None

    @classmethod
    def _from_dict(cls, doc: Any, file: str | None = None) -> "CalibratedModel":
        check_header(doc, FORMAT, (VERSION,), file)
        verify_hash(doc, file)
        mode = doc.get("mode")
        if mode not in MODES:
            raise InputError(f"mode must be one of {list(MODES)}, got {mode!r}", file=file, field="mode")
        try:
            for key, kind in (("parameters", dict), ("vessel", dict), ("haptic", (dict, type(None)))):
                if key in doc and not isinstance(doc[key], kind):
                    raise InputError(f"must be a JSON object, got {type(doc[key]).__name__}", file=file, field=key)
            pdoc = dict(doc["parameters"])
            vis = doc["viscosity_Pa_s"]
            pdoc["viscosity_Pa_s"] = _estimate(vis, file, "viscosity_Pa_s")
            params = Params.from_dict(pdoc, file=file)
            vdoc = copy.deepcopy(doc["vessel"])
            stats = []
            if not isinstance(vdoc.get("segments", []), list):
                raise InputError("must be a list", file=file, field="vessel.segments")
            for i, seg in enumerate(vdoc.get("segments", [])):
                if not isinstance(seg, dict):
                    raise InputError("must be a JSON object", file=file, field=f"vessel.segments[{i}]")
                r = seg.get("radius_m")
                stats.append(r if isinstance(r, dict) else None)
                seg["radius_m"] = _estimate(r, file, f"vessel.segments[{i}].radius_m")
            vessel = VesselModel.from_dict(vdoc, file=file, verify=False)
            haptic = dict(DEFAULT_HAPTIC)
            haptic.update(doc.get("haptic") or {})
            for k, v in haptic.items():
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise InputError("must be a finite number", file=file, field=f"haptic.{k}")
        except KeyError as e:
            raise InputError(f"missing key {e.args[0]!r}", file=file) from None
        return cls(vessel, params, mode, haptic, doc.get("fit"), stats if any(stats) else None,
                   vis if isinstance(vis, dict) else None)

    @classmethod
    def load(cls, path: str | Path) -> "CalibratedModel":
        """Read and verify a model.json (format, version, content hash, every field)."""
        return cls.from_dict(read_json(path), file=str(path))


def _estimate(v, file, fld) -> float:
    if isinstance(v, dict):
        v = v.get("estimate")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"must be a number or an object with 'estimate', got {v!r}", file=file, field=fld)
    return float(v)
