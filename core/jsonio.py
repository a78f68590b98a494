"""Reading and writing the project's JSON documents with clear errors (JSON only, never pickle)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from vascsim.core.errors import InputError
from vascsim.core.hashing import HASH_KEY, content_hash


def read_json(path: str | Path) -> Any:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", file=str(path)) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read as UTF-8 text ({type(e).__name__})", file=str(path)) from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e.msg} (column {e.colno})", file=str(path), line=e.lineno) from None
    except ValueError as e:
        raise InputError(str(e), file=str(path)) from None


def _reject_constant(name: str):
    raise ValueError(f"{name} is not allowed in vascsim JSON files")


def write_json(path: str | Path, doc: Any, *, indent: int | None = 1) -> None:
    """Write atomically (temporary file, then rename) so that a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=indent, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
