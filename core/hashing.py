"""Content hashes of JSON documents and files (sha256)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

HASH_KEY = "content_sha256"


def canonical_json(doc: Any) -> bytes:
    """Deterministic JSON bytes: sorted keys, no spaces, floats as Python repr (round-trips exactly)."""
    return json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def content_hash(doc: dict) -> str:
    """sha256 of the canonical JSON of ``doc`` without its own ``content_sha256`` key."""
    body = {k: v for k, v in doc.items() if k != HASH_KEY}
    return hashlib.sha256(canonical_json(body)).hexdigest()


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
