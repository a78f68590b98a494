"""Local key files for the keyed link and for model signatures (docs/protocol.md, docs/runtime.md).

A key file holds one line: the key in hex, at least 16 bytes (32 hex digits; ``vascsim keygen`` writes 32
random bytes). It must not be readable by group or others (like ssh keys). One file may serve both uses: each
use gets its own sub-key, HMAC-SHA256(file key, label), so a link tag can never pass as a model signature.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path

from vascsim.core.errors import InputError

LINK_LABEL = b"vascsim link v1"
MODEL_LABEL = b"vascsim model signature v1"


def load_key(path: str | Path, field: str = "--key") -> bytes:
    path = Path(path)
    try:
        st = path.stat()
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise InputError("key file not found", file=str(path), field=field) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read the key file ({type(e).__name__})", file=str(path), field=field) from None
    if os.name == "posix" and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise InputError(f"key file is accessible by group or others (mode {stat.S_IMODE(st.st_mode):o}); "
                         "chmod 600 it", file=str(path), field=field)
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise InputError("a key file holds one line of hex digits", file=str(path), field=field) from None
    if len(key) < 16:
        raise InputError(f"key has {len(key)} bytes; at least 16 needed (vascsim keygen writes 32)",
                         file=str(path), field=field)
    return key


def subkey(key: bytes, label: bytes) -> bytes:
    return hmac.digest(key, label, "sha256")


def write_new_key(path: str | Path, overwrite: bool = False) -> None:
    """32 random bytes as hex, created with mode 0600."""
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise InputError("exists; pass --overwrite", file=str(path)) from None
    except OSError as e:
        raise InputError(f"cannot create ({e.strerror})", file=str(path)) from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o600)
