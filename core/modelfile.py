"""The calibrated model file ``vascsim.model`` version 1 (docs/formats.md): what the runtime serves."""

from __future__ import annotations

import copy
import datetime as _dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vascsim.core.bounds import HAPTIC as HAPTIC_BOUNDS, check_number
from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY
from vascsim.core.jsonio import check_header, read_json_sha256, seal, verify_hash, write_json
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
    # where a loaded model came from (not part of its document): the file, the sha256 of its bytes as read
    # (``sha256sum``'s), and its own content_sha256 field
    file: str | None = field(default=None, compare=False, repr=False)
    file_sha256: str | None = field(default=None, compare=False, repr=False)
    content_sha256: str | None = field(default=None, compare=False, repr=False)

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
        """Validate a parsed model document; every problem is an InputError naming the file (and the field)."""
        try:
            return cls._from_dict(doc, file)
        except InputError as e:
            if e.file is None:
                raise InputError(e.message, file=file, line=e.line, field=e.field) from None
            raise
        except KeyError as e:
            raise InputError("missing key", file=file, field=str(e.args[0])) from None
        except RecursionError:
            raise InputError("JSON nested too deeply", file=file) from None
        except (TypeError, AttributeError, ValueError, IndexError, OverflowError) as e:
            raise InputError(f"malformed model document ({type(e).__name__}: {str(e)[:120]})", file=file) from None

    @classmethod
    def _from_dict(cls, doc: Any, file: str | None = None) -> "CalibratedModel":
        def bad(msg, fld):
            raise InputError(msg, file=file, field=fld)

        check_header(doc, FORMAT, (VERSION,), file)
        verify_hash(doc, file)
        for key in ("mode", "viscosity_Pa_s", "parameters", "vessel"):
            if key not in doc:
                bad("missing key", key)
        mode = doc["mode"]
        if mode not in MODES:
            bad(f"mode must be one of {list(MODES)}, got {mode!r}", "mode")
        for key, kind, what in (("parameters", dict, "a JSON object"), ("vessel", dict, "a JSON object"),
                                ("haptic", (dict, type(None)), "a JSON object or null"),
                                ("fit", (dict, type(None)), "a JSON object or null"),
                                ("created", str, "a string (ISO 8601 date)"),
                                ("signature", dict, "a JSON object {alg, key_id, value}")):
            if key in doc and not isinstance(doc[key], kind):
                bad(f"must be {what}, got {_jtype(doc[key])}", key)
        sig = doc.get("signature")
        if sig is not None:
            for k in ("alg", "key_id", "value"):
                if not isinstance(sig.get(k), str):
                    bad(f"must be a string, got {_jtype(sig.get(k))}", f"signature.{k}")
        pdoc = dict(doc["parameters"])
        v = pdoc.get("viscosity_Pa_s")
        if v is not None and not _is_number(v):
            bad(f"must be a number, got {v!r}", "parameters.viscosity_Pa_s")
        vis = doc["viscosity_Pa_s"]
        pdoc["viscosity_Pa_s"] = _estimate(vis, file, "viscosity_Pa_s")
        try:
            params = Params.from_dict(pdoc, file=file)
        except InputError as e:
            raise InputError(e.message, file=file, field=_prefix("parameters", e.field)) from None
        vdoc = copy.deepcopy(doc["vessel"])
        if "segments" not in vdoc:
            bad("missing key", "vessel.segments")
        if not isinstance(vdoc["segments"], list):
            bad(f"must be a list, got {_jtype(vdoc['segments'])}", "vessel.segments")
        stats = []
        for i, seg in enumerate(vdoc["segments"]):
            if not isinstance(seg, dict):
                bad(f"must be a JSON object, got {_jtype(seg)}", f"vessel.segments[{i}]")
            if "radius_m" not in seg:
                bad("missing key", f"vessel.segments[{i}].radius_m")
            r = seg["radius_m"]
            stats.append(r if isinstance(r, dict) else None)
            seg["radius_m"] = _estimate(r, file, f"vessel.segments[{i}].radius_m")
        try:
            vessel = VesselModel.from_dict(vdoc, file=file, verify=False)
        except InputError as e:
            raise InputError(e.message, file=file, field=_prefix("vessel", e.field)) from None
        haptic = dict(DEFAULT_HAPTIC)
        for k, v in (doc.get("haptic") or {}).items():
            if k not in DEFAULT_HAPTIC:
                bad(f"unknown key; known: {', '.join(DEFAULT_HAPTIC)}", f"haptic.{k}")
            lo, hi, why = HAPTIC_BOUNDS[k]
            haptic[k] = check_number(v, lo, hi, file=file, field=f"haptic.{k}", why=why)
        return cls(vessel, params, mode, haptic, doc.get("fit"), stats if any(stats) else None,
                   vis if isinstance(vis, dict) else None, file=file, content_sha256=doc.get(HASH_KEY))

    @classmethod
    def load(cls, path: str | Path) -> "CalibratedModel":
        """Read and verify a model.json (format, version, content hash, every field)."""
        doc, sha = read_json_sha256(path, "model file")
        model = cls.from_dict(doc, file=str(path))
        model.file_sha256 = sha
        return model


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _jtype(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(v), "a number")


def _prefix(outer: str, fld: str | None) -> str:
    return outer if not fld else f"{outer}.{fld}"


def _estimate(v, file, fld) -> float:
    """A number, or a fitted value {estimate, std_error, ci95, ...}: checks the types, returns the estimate."""
    if isinstance(v, dict):
        if "estimate" not in v:
            raise InputError("missing key", file=file, field=f"{fld}.estimate")
        se, ci = v.get("std_error"), v.get("ci95")
        if se is not None and not (_is_number(se) and se >= 0):
            raise InputError(f"must be a non-negative number or null, got {se!r}", file=file,
                             field=f"{fld}.std_error")
        if se is not None and not math.isfinite(se):
            raise InputError(f"must be finite, got {se!r}", file=file, field=f"{fld}.std_error")
        if ci is not None and not (isinstance(ci, list) and len(ci) == 2 and all(_is_number(x) for x in ci)
                                   and all(math.isfinite(x) for x in ci) and ci[0] <= ci[1]):
            raise InputError(f"must be [lo, hi] (two numbers, lo <= hi) or null, got {ci!r}", file=file,
                             field=f"{fld}.ci95")
        for key in ("identifiable", "held_at_prior"):
            if key in v and not isinstance(v[key], bool):
                raise InputError(f"must be true or false, got {v[key]!r}", file=file, field=f"{fld}.{key}")
        for key in ("reason", "interval"):
            if key in v and not isinstance(v[key], str):
                raise InputError(f"must be a string, got {v[key]!r}", file=file, field=f"{fld}.{key}")
        fld, v = f"{fld}.estimate", v["estimate"]
    if not _is_number(v):
        what = "a number" if fld.endswith(".estimate") else "a number or an object with 'estimate'"
        raise InputError(f"must be {what}, got {v!r}", file=file, field=fld)
    if not math.isfinite(v):
        raise InputError(f"must be finite, got {v!r}", file=file, field=fld)
    return float(v)
