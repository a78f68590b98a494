"""The serve's load boundary for model files: one clear InputError for anything wrong, never a traceback.

``load_model`` reads the JSON itself (rejecting non-finite numbers such as 1e400, NaN, and nesting deeper than
``MAX_DEPTH``), validates the ``haptic`` block (runtime/haptics.py), checks a keyed signature when a key is
given (required with ``require_signature``), then builds the CalibratedModel; an unexpected failure inside
(a wrong type where an object belongs, ``vessel: null``) is turned into an InputError naming the file.

Signatures: ``signature`` = {"alg": "hmac-sha256", "key_id": ..., "value": hex} over the canonical JSON
(core/hashing.py: sorted keys, no spaces) of the document without ``signature`` and ``content_sha256``, keyed
with the model sub-key of the local key file (hardware/keys.py). ``content_sha256`` stays a checksum against
accidents: anyone can recompute it, so it proves nothing about who wrote the file.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from pathlib import Path

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, canonical_json
from vascsim.core.jsonio import seal, write_json
from vascsim.core.modelfile import CalibratedModel
from vascsim.hardware.keys import MODEL_LABEL, subkey
from vascsim.runtime.haptics import validate_haptic

SIG_KEY = "signature"
SIG_ALG = "hmac-sha256"
MAX_DEPTH = 64
MAX_BYTES = 256 << 20


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text} is out of range (not finite)")
    return v


def _constant(name: str):
    raise ValueError(f"{name} is not allowed in vascsim JSON files")


def _depth(doc, limit: int) -> int:
    """Nesting depth, iteratively (no recursion), stopping past ``limit``."""
    stack = [(doc, 1)]
    deepest = 0
    while stack:
        x, d = stack.pop()
        deepest = max(deepest, d)
        if d > limit:
            return d
        if isinstance(x, dict):
            stack.extend((v, d + 1) for v in x.values())
        elif isinstance(x, list):
            stack.extend((v, d + 1) for v in x)
    return deepest


def read_model_json(path: str | Path) -> dict:
    path = Path(path)
    f = str(path)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise InputError(f"larger than {MAX_BYTES >> 20} MiB: not a model file", file=f)
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", file=f) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read as UTF-8 text ({type(e).__name__})", file=f) from None
    try:
        doc = json.loads(text, parse_float=_finite, parse_constant=_constant)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e.msg} (column {e.colno})", file=f, line=e.lineno) from None
    except RecursionError:
        raise InputError(f"JSON nested too deeply (more than {MAX_DEPTH} levels)", file=f) from None
    except ValueError as e:
        raise InputError(str(e), file=f) from None
    if _depth(doc, MAX_DEPTH) > MAX_DEPTH:
        raise InputError(f"JSON nested too deeply (more than {MAX_DEPTH} levels)", file=f)
    if not isinstance(doc, dict):
        raise InputError("a model file is a JSON object", file=f)
    return doc


def _signed_bytes(doc: dict) -> bytes:
    return canonical_json({k: v for k, v in doc.items() if k not in (SIG_KEY, HASH_KEY)})


def key_id(key: bytes) -> str:
    return hashlib.sha256(subkey(key, MODEL_LABEL)).hexdigest()[:16]


def signature(doc: dict, key: bytes) -> dict:
    mac = hmac.new(subkey(key, MODEL_LABEL), _signed_bytes(doc), "sha256").hexdigest()
    return {"alg": SIG_ALG, "key_id": key_id(key), "value": mac}


def check_signature(doc: dict, key: bytes | None, required: bool, file: str | None) -> bool:
    """True if signed and verified; InputError if the signature is wrong, or missing while required."""
    sig = doc.get(SIG_KEY)
    if sig is None:
        if required:
            raise InputError("model is not signed and --require-signature is set (vascsim model sign)", file=file,
                             field=SIG_KEY)
        return False
    if key is None:
        return False  # a signature we cannot check (no key): the checksum still applies
    if not isinstance(sig, dict) or sig.get("alg") != SIG_ALG or not isinstance(sig.get("value"), str):
        raise InputError(f"signature must be {{'alg': '{SIG_ALG}', 'key_id': ..., 'value': hex}}", file=file,
                         field=SIG_KEY)
    want = signature(doc, key)["value"]
    if not hmac.compare_digest(want.encode(), sig["value"].encode()):
        kid = sig.get("key_id")
        hint = " (signed with another key)" if isinstance(kid, str) and kid != key_id(key) else " (file altered?)"
        raise InputError("signature does not verify with this key" + hint, file=file, field=SIG_KEY)
    return True


def load_model(path: str | Path, key: bytes | None = None, require_signature: bool = False) -> CalibratedModel:
    f = str(path)
    doc = read_model_json(path)
    for k, types, what in (("parameters", dict, "an object"), ("vessel", dict, "an object"),
                           ("fit", (dict, type(None)), "an object or null")):
        if k in doc and not isinstance(doc[k], types):
            raise InputError(f"must be {what}, got {_jtype(doc[k])}", file=f, field=k)
    validate_haptic(doc.get("haptic"), f)
    check_signature(doc, key, require_signature, f)
    try:
        return CalibratedModel.from_dict(doc, file=f)
    except InputError:
        raise
    except RecursionError:
        raise InputError("JSON nested too deeply", file=f) from None
    except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError) as e:
        raise InputError(f"malformed model ({type(e).__name__}: {str(e)[:120]})", file=f) from None


def _jtype(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(v), "a number")


def sign_model_file(path: str | Path, key: bytes, out: str | Path | None = None) -> Path:
    """Check the model loads, add (or replace) its signature, reseal the checksum and write it."""
    load_model(path)
    doc = read_model_json(path)
    doc.pop(SIG_KEY, None)
    doc[SIG_KEY] = signature(doc, key)
    out = Path(out or path)
    write_json(out, seal(doc))
    return out
