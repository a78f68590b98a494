"""Local key files for the keyed link and for model signatures (docs/protocol.md, docs/runtime.md).

A key file holds one line: the key in hex, at least 16 bytes (32 hex digits; ``vascsim keygen`` writes 32
random bytes). It must not be readable by group or others (like ssh keys). One file may serve both uses: each
use gets its own sub-key, HMAC-SHA256(file key, label), so a link tag can never pass as a model signature.

The link is keyed by default: without ``--key``, ``serve`` and ``console`` use the user's link key
(``default_link_key_path``: ``$VASCSIM_LINK_KEY``, else ``$XDG_CONFIG_HOME/vascsim/link.key``, else
``~/.config/vascsim/link.key``), created on first use with mode 0600 in a 0700 folder.
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path

from vascsim.core.errors import InputError

LINK_LABEL = b"vascsim link v1"
KEY_ENV = "VASCSIM_LINK_KEY"   # a path: overrides the default link key file (tests, several users' rigs)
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
    """32 random bytes as hex, mode 0600. The file appears whole or not at all (written beside it, then linked
    into place), so a second process starting at the same moment reads a complete key or creates none."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError("exists; pass --overwrite", file=str(path))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise InputError(f"cannot create ({e.strerror})", file=str(path)) from None
    try:
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(secrets.token_hex(32) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o600)
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)        # atomic, and fails if another process created it meanwhile
            except FileExistsError:
                raise InputError("exists; pass --overwrite", file=str(path)) from None
            except OSError as e:
                raise InputError(f"cannot create ({e.strerror})", file=str(path)) from None
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass


def default_link_key_path() -> Path:
    """The user's link key: ``$VASCSIM_LINK_KEY``, else ``$XDG_CONFIG_HOME/vascsim/link.key``, else
    ``~/.config/vascsim/link.key``."""
    env = os.environ.get(KEY_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or ""
    base = Path(base).expanduser() if base and Path(base).is_absolute() else Path.home() / ".config"
    return base / "vascsim" / "link.key"


def link_key_on_first_use(path: str | Path | None = None) -> tuple[bytes, Path, bool]:
    """(key, its file, created now): the default link key file, created (32 random bytes, mode 0600, its folder
    0700) when it does not exist yet. Both ends of a link on one machine so pair with no key flags."""
    path = Path(path) if path is not None else default_link_key_path()
    created = False
    if not path.exists():
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"cannot create the folder of the link key ({e.strerror})", file=str(path),
                             field="link key") from None
        try:
            write_new_key(path)
            created = True
        except InputError:
            if not path.exists():        # not a race with the other end: a real failure
                raise
    return load_key(path, field="link key"), path, created


def link_key_for_cli(key_file: str | None, insecure: bool) -> tuple[bytes | None, str]:
    """The link sub-key ``serve``/``console`` use, and the words their start line says about it.

    ``--key FILE``: that file; ``--insecure``: no key (said loudly); neither: the user's link key, created on
    first use, so that ``serve`` then ``console`` on one machine pair with no key flags."""
    if insecure and key_file:
        raise InputError("--insecure (an unkeyed link) and --key FILE contradict each other", field="--insecure")
    if insecure:
        return None, ("UNKEYED (--insecure): anyone who can put bytes on this port or line can set the force; "
                      "frames are checked by CRC-16 only")
    if key_file:
        return subkey(load_key(key_file), LINK_LABEL), f"keyed (key {key_file})"
    key, path, created = link_key_on_first_use()
    return subkey(key, LINK_LABEL), f"keyed (key {path}{', created now' if created else ''})"
