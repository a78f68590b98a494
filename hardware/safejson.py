"""Strict JSON for files the haptic link trusts (console profiles, model files): one clear InputError for
anything wrong, never a traceback. Rejects numbers that overflow (1e400), NaN/Infinity, nesting deeper than
``MAX_DEPTH`` (no RecursionError) and files larger than ``MAX_BYTES``."""

from __future__ import annotations

import json
import math
from pathlib import Path

from vascsim.core.errors import InputError

MAX_DEPTH = 64
MAX_BYTES = 256 << 20


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text} is out of range (not finite)")
    return v


def _constant(name: str):
    raise ValueError(f"{name} is not allowed in vascsim JSON files")


def depth(doc, limit: int = MAX_DEPTH) -> int:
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


def read_json_strict(path: str | Path, what: str = "file"):
    path = Path(path)
    f = str(path)
    try:
        if path.stat().st_size > MAX_BYTES:
            raise InputError(f"larger than {MAX_BYTES >> 20} MiB: not a {what}", file=f)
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
    if depth(doc, MAX_DEPTH) > MAX_DEPTH:
        raise InputError(f"JSON nested too deeply (more than {MAX_DEPTH} levels)", file=f)
    return doc
