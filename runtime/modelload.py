"""The serve's load boundary for model files: one clear InputError for anything wrong, never a traceback.

``load_model`` reads the JSON strictly (core/jsonio.py, the one reader: no 1e400, NaN, nesting deeper than 64
levels or file above the size cap),
validates the ``haptic`` block (runtime/haptics.py), checks a keyed signature when a key is
given (required with ``require_signature``), then builds the CalibratedModel; an unexpected failure inside
(a wrong type where an object belongs, ``vessel: null``) is turned into an InputError naming the file.

Signatures: ``signature`` = {"alg": "hmac-sha256", "key_id": ..., "value": hex} over the canonical JSON
(core/hashing.py: sorted keys, no spaces) of the document without ``signature`` and ``content_sha256``, keyed
with the model sub-key of the local key file (link/keys.py). ``content_sha256`` stays a checksum against
accidents: anyone can recompute it, so it proves nothing about who wrote the file.
"""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, canonical_json
from vascsim.core.jsonio import read_json_sha256, seal, write_json
from vascsim.core.modelfile import CalibratedModel
from vascsim.link.keys import MODEL_LABEL, subkey
from vascsim.runtime.haptics import validate_haptic

SIG_KEY = "signature"
SIG_ALG = "hmac-sha256"


def read_model_json(path: str | Path) -> dict:
    return _read_model_json(path)[0]


def _read_model_json(path: str | Path) -> tuple[dict, str]:
    """(document, sha256 of the file's bytes as read)."""
    doc, sha = read_json_sha256(path, "model file")
    if not isinstance(doc, dict):
        raise InputError("a model file is a JSON object", file=str(path))
    return doc, sha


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
    doc, sha = _read_model_json(path)
    for k, types, what in (("parameters", dict, "an object"), ("vessel", dict, "an object"),
                           ("fit", (dict, type(None)), "an object or null")):
        if k in doc and not isinstance(doc[k], types):
            raise InputError(f"must be {what}, got {_jtype(doc[k])}", file=f, field=k)
    validate_haptic(doc.get("haptic"), f)
    check_signature(doc, key, require_signature, f)
    try:
        model = CalibratedModel.from_dict(doc, file=f)
        model.file_sha256 = sha  # the bytes checked are the bytes served: sha256sum of the file as loaded
        return model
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
