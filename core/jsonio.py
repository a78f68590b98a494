"""Reading and writing the project's JSON documents with clear errors (JSON only, never pickle)."""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, content_hash


MAX_DEPTH = 64  # nesting deeper than this is no vascsim document


def read_json(path: str | Path) -> Any:
    """Parse a JSON file strictly: no NaN/Infinity, no number that overflows a float (1e400), nesting at
    most MAX_DEPTH deep; every failure is an InputError naming the file (and line)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", file=str(path)) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read as UTF-8 text ({type(e).__name__})", file=str(path)) from None
    return parse_json(text, str(path))


def parse_json(text: str, file: str | None = None) -> Any:
    """``json.loads`` with read_json's checks."""
    _check_depth(text, file)
    try:
        return json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float,
                          parse_int=_bounded_int)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e.msg} (column {e.colno})", file=file, line=e.lineno) from None
    except _BadNumber as e:
        line = text.count("\n", 0, max(text.find(e.token), 0)) + 1 if e.token in text else None
        raise InputError(str(e), file=file, line=line) from None
    except RecursionError:
        raise InputError("JSON nested too deeply", file=file) from None


class _BadNumber(ValueError):
    def __init__(self, msg, token):
        super().__init__(msg)
        self.token = token


def _reject_constant(name: str):
    raise _BadNumber(f"{name} is not allowed in vascsim JSON files", name)


def _finite_float(tok: str) -> float:
    v = float(tok)
    if not math.isfinite(v):
        raise _BadNumber(f"number {tok} is out of range for a float (finite values up to 1.8e308)", tok)
    return v


def _bounded_int(tok: str) -> int:
    if len(tok.lstrip("-")) > 300:
        raise _BadNumber(f"integer with {len(tok)} digits is out of range", tok)
    return int(tok)


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _check_depth(text: str, file: str | None) -> None:
    """Refuse nesting deeper than MAX_DEPTH before parsing (brackets inside strings do not count)."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return
    b = np.frombuffer(_STRING.sub("", text).encode("utf-8", "replace"), dtype=np.uint8)
    step = ((b == ord("[")) | (b == ord("{"))).astype(np.int32) - ((b == ord("]")) | (b == ord("}")))
    if step.size and int(np.cumsum(step).max()) > MAX_DEPTH:
        raise InputError(f"JSON nested deeper than {MAX_DEPTH} levels", file=file)


def write_json(path: str | Path, doc: Any, *, indent: int | None = 1) -> None:
    """Write atomically (temporary file, then rename) so that a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a written document is as readable as any file
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=indent, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_header(doc: Any, fmt: str, versions: tuple[int, ...], file: str | None) -> None:
    if not isinstance(doc, dict):
        raise InputError(f"expected a JSON object of format '{fmt}'", file=file)
    if doc.get("format") != fmt:
        raise InputError(f"format is {doc.get('format')!r}, expected {fmt!r}", file=file, field="format")
    if doc.get("version") not in versions:
        raise InputError(f"unsupported version {doc.get('version')!r} (this vascsim reads {list(versions)})",
                         file=file, field="version")


def verify_hash(doc: dict, file: str | None) -> None:
    want = doc.get(HASH_KEY)
    if not isinstance(want, str):
        raise InputError("missing content hash", file=file, field=HASH_KEY)
    got = content_hash(doc)
    if got != want:
        raise InputError(f"content hash does not verify (file altered?): stored {want[:12]}..., "
                         f"computed {got[:12]}...", file=file, field=HASH_KEY)


def seal(doc: dict) -> dict:
    """Return ``doc`` with its content hash set."""
    doc = {k: v for k, v in doc.items() if k != HASH_KEY}
    doc[HASH_KEY] = content_hash(doc)
    return doc
