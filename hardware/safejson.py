"""Strict JSON for files the haptic link trusts (console profiles, model files): the one strict reader of
core/jsonio.py (no 1e400, NaN/Infinity, nesting deeper than ``MAX_DEPTH``, files larger than ``MAX_BYTES``),
one clear InputError for anything wrong, never a traceback. Kept as a name for the console side."""

from __future__ import annotations

from pathlib import Path

from vascsim.core.jsonio import MAX_BYTES, MAX_DEPTH, depth, read_json

__all__ = ["MAX_BYTES", "MAX_DEPTH", "depth", "read_json_strict"]


def read_json_strict(path: str | Path, what: str = "file"):
    """``core.jsonio.read_json``: ``what`` names the kind of file in the size-cap message."""
    return read_json(path, what)
