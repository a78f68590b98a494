"""Reading and writing the project's JSON documents with clear errors (JSON only, never pickle).

``read_json`` is the one strict reader of every JSON input (vessel, params, model, session sidecars, console
profiles, reports); standard library only, so the numpy-only runtime and console use it too.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, content_hash


MAX_DEPTH = 64          # nesting deeper than this is no vascsim document
MAX_BYTES = 256 << 20   # no vascsim JSON document is larger (a 100k-sample vessel is about 30 MB)


def read_json(path: str | Path, what: str = "JSON file", max_bytes: int | None = None) -> Any:
    """Parse a JSON file strictly (the one reader of every vascsim JSON input): no NaN/Infinity, no number
    that overflows a float (1e400) or integer of more than 300 digits, nesting at most MAX_DEPTH deep, at most
    ``max_bytes`` (default ``MAX_BYTES``); every failure is an InputError naming the file (and line). Memory is
    linear in the input (the bytes, the text, then the parsed document)."""
    return read_json_sha256(path, what, max_bytes)[0]


def read_json_sha256(path: str | Path, what: str = "JSON file", max_bytes: int | None = None) -> tuple[Any, str]:
    """``read_json`` that also returns the sha256 (hex) of the file's bytes as read (what ``sha256sum`` says)."""
    max_bytes = MAX_BYTES if max_bytes is None else max_bytes
    path = Path(path)
    f = str(path)
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > max_bytes:
                raise InputError(f"{size / 2**20:.0f} MiB is larger than the {max_bytes / 2**20:.0f} MiB limit "
                                 f"for a {what}", file=f)
            data = fh.read(size + 1)
            if len(data) > size:  # grew while being read, or not a regular file (size 0): read on up to the cap
                parts, total = [data], len(data)
                while total <= max_bytes:
                    block = fh.read(1 << 20)
                    if not block:
                        break
                    parts.append(block)
                    total += len(block)
                data = b"".join(parts)
    except FileNotFoundError:
        raise InputError("file not found", file=f) from None
    except IsADirectoryError:
        raise InputError(f"is a folder, not a {what}", file=f) from None
    except OSError as e:
        raise InputError(f"cannot read ({type(e).__name__}: {e.strerror or e})", file=f) from None
    if len(data) > max_bytes:  # grew while being read (or a pipe/device)
        raise InputError(f"larger than the {max_bytes / 2**20:.0f} MiB limit for a {what}", file=f)
    sha = hashlib.sha256(data).hexdigest()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise InputError(f"not UTF-8 text (byte {e.start})", file=f, line=line) from None
    del data
    if text.startswith("\ufeff"):
        text = text[1:]
    return parse_json(text, f), sha


def parse_json(text: str, file: str | None = None) -> Any:
    """``json.loads`` with read_json's checks (numbers, constants, nesting). Nesting is checked on the parsed
    document by an iterative walk (json's own parser turns runaway nesting into a RecursionError first), so
    no pass over the text costs more than the text itself."""
    try:
        doc = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float,
                         parse_int=_bounded_int)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e.msg} (column {e.colno})", file=file, line=e.lineno) from None
    except _BadNumber as e:
        pos = text.find(e.token)
        line = text.count("\n", 0, pos) + 1 if pos >= 0 else None
        raise InputError(str(e), file=file, line=line) from None
    except RecursionError:
        raise InputError(f"JSON nested deeper than {MAX_DEPTH} levels", file=file) from None
    if isinstance(doc, (dict, list)) and text.count("[") + text.count("{") > MAX_DEPTH \
            and depth(doc, MAX_DEPTH) > MAX_DEPTH:
        raise InputError(f"JSON nested deeper than {MAX_DEPTH} levels", file=file)
    return doc


def depth(doc: Any, limit: int = MAX_DEPTH) -> int:
    """Nesting depth of a parsed document (a scalar is 0, ``[]`` is 1), iteratively, stopping past ``limit``."""
    if not isinstance(doc, (dict, list)):
        return 0
    stack = [(doc, 1)]
    deepest = 0
    while stack:
        x, d = stack.pop()
        if d > deepest:
            deepest = d
            if d > limit:
                return d
        for v in (x.values() if isinstance(x, dict) else x):
            if isinstance(v, (dict, list)):
                stack.append((v, d + 1))
    return deepest


class _BadNumber(ValueError):
    def __init__(self, msg, token):
        super().__init__(msg)
        self.token = token


def _reject_constant(name: str):
    raise _BadNumber(f"{name} is not allowed in vascsim JSON files", name)


def _finite_float(tok: str) -> float:
    v = float(tok)
    if not math.isfinite(v):
        raise _BadNumber(f"number {tok} is out of range for a float (not finite: floats end at 1.8e308)", tok)
    return v


def _bounded_int(tok: str) -> int:
    if len(tok.lstrip("-")) > 300:
        raise _BadNumber(f"integer with {len(tok)} digits is out of range", tok)
    return int(tok)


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
