"""Session recordings (docs/formats.md): the session CSV, version 2 (version 1 still read), and Parquet.

Version 2: plain CSV, the header row first, one row per sample, so that csv, numpy, pyarrow and pandas read it
with default options. Required columns ``time_s, depth_m, force_N``; optional ``angle_rad, velocity_m_s,
insertion_id``; any other column is kept and ignored by the fit. vascsim's writers add a last column
``row_crc32``: the CRC-32 (decimal) of the row's text before its last comma, so a torn or corrupted row is
detected, dropped with a warning, and the rest kept. Metadata lives in a JSON sidecar ``<file>.json``.
Version 1 files carry ``# key: value`` lines before the header instead. ``.parquet`` files hold the same
columns (pyarrow, imported only for them).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.hashing import file_sha256

FORMAT = "vascsim.session"
VERSION = 2
REQUIRED = ("time_s", "depth_m", "force_N")
OPTIONAL = ("angle_rad", "velocity_m_s", "insertion_id")
CRC_COLUMN = "row_crc32"
SIDECAR_SUFFIX = ".json"

# Plausibility limits used to guess wrong units from magnitudes.
MAX_DEPTH_M = 2.0        # no catheter route is longer than 2 m; larger values are probably mm
MAX_FORCE_N = 50.0       # catheter forces are below a few N; larger values are probably mN
MAX_STEP_S = 60.0        # samples more than a minute apart suggest ms or us time stamps

_CHUNK_ROWS = 16384      # rows parsed at a time by the streaming reader
_MAX_WARNED_ROWS = 5     # corrupted rows named one by one in the warnings, then counted


def sidecar_path(path: str | Path) -> Path:
    """The metadata sidecar of a session file: ``session.csv`` -> ``session.csv.json``."""
    p = Path(path)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def row_crc32(text: str | bytes) -> int:
    """CRC-32 of a row's fields as written (the text before its ``row_crc32`` field, without the comma)."""
    return zlib.crc32(text.encode("utf-8") if isinstance(text, str) else text)


@dataclass
class Session:
    """One session file: columns as float64 arrays (insertion_id as int64), in file order.

    ``metadata``: the sidecar's content (version 2) or the ``# key: value`` lines (version 1);
    ``warnings``: rows dropped (torn or failing their check) and other notes; ``version``: 1 or 2.
    """

    time_s: np.ndarray
    depth_m: np.ndarray
    force_N: np.ndarray | None = None
    angle_rad: np.ndarray | None = None
    velocity_m_s: np.ndarray | None = None
    insertion_id: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    path: str | None = None
    warnings: list[str] = field(default_factory=list)
    version: int = VERSION

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    def insertions(self) -> list[np.ndarray]:
        """Row indices of each insertion (by ``insertion_id``; one insertion if the column is absent)."""
        if self.insertion_id is None:
            return [np.arange(len(self))]
        ids = self.insertion_id
        return [np.flatnonzero(ids == i) for i in dict.fromkeys(ids.tolist())]

    def velocity(self) -> np.ndarray:
        """Catheter velocity (m/s): the column if present, else a central difference of depth per insertion."""
        if self.velocity_m_s is not None:
            return self.velocity_m_s
        v = np.zeros(len(self))
        for rows in self.insertions():
            if len(rows) >= 2:
                v[rows] = np.gradient(self.depth_m[rows], self.time_s[rows])
        return v

    def column(self, name: str) -> np.ndarray | None:
        """Any column by name (required, optional or extra); None if absent."""
        if name in REQUIRED or name in OPTIONAL:
            return getattr(self, name)
        return self.extra.get(name)


# ---- reading ----------------------------------------------------------------------------------------------
def read_session(path: str | Path, *, require_force: bool = True) -> Session:
    """Read and validate a session file (CSV version 1 or 2, or Parquet), in memory about the size of the
    columns (a streaming reader: peak within 3x the file size). Errors name file, line and column."""
    path = Path(path)
    fname = str(path)
    if not path.exists():
        raise InputError("file not found", file=fname)
    if path.is_dir():
        raise InputError("is a folder, not a session file", file=fname)
    if path.suffix.lower() == ".parquet":
        header, cols, lines, warnings, metadata, version = _read_parquet(path)
        header_line = None
    else:
        header, header_line, cols, lines, warnings, metadata, version = _read_csv(path, require_force)
    lines = _drop_fault_rows(fname, metadata, cols, lines, warnings)
    return _validate(fname, header, header_line, cols, lines, warnings, metadata, version, require_force)


def _read_sidecar(path: Path, warnings: list[str]) -> dict:
    sc = sidecar_path(path)
    if not sc.exists():
        return {}
    from vascsim.core.jsonio import read_json

    doc = read_json(sc)
    if not isinstance(doc, dict):
        raise InputError("a session sidecar is a JSON object", file=str(sc))
    if doc.get("format") not in (None, FORMAT):
        warnings.append(f"{sc}: format {doc.get('format')!r} is not {FORMAT!r}; read as metadata anyway")
    return doc


def _count_lines(path: Path, sha: bool = False) -> tuple[int, str | None]:
    """(number of newlines + 1, sha256 of the bytes if ``sha``) in one pass."""
    n = 0
    h = hashlib.sha256() if sha else None
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            n += block.count(b"\n")
            if h is not None:
                h.update(block)
    return n + 1, (h.hexdigest() if h is not None else None)


def _check_status(fname: str, metadata: dict, sha: str | None, rows: int, dropped: list, warnings: list) -> None:
    """What the sidecar says of the recording: finalised ones must match the file, others are said."""
    status = metadata.get("status")
    sc = sidecar_path(fname)
    if status == STATUS_COMPLETE:
        want_sha, want_rows = metadata.get("sha256"), metadata.get("rows")
        if (isinstance(want_sha, str) and sha is not None and want_sha != sha) or (
                isinstance(want_rows, int) and want_rows != rows):
            bad = f"; lines {', '.join(map(str, dropped[:_MAX_WARNED_ROWS]))} fail their {CRC_COLUMN}" if dropped \
                else ""
            raise InputError(f"does not match its finalised sidecar {sc} (it says {want_rows} rows, sha256 "
                             f"{str(want_sha)[:12]}...; the file has {rows} rows, sha256 {str(sha)[:12]}...{bad}): "
                             f"changed or cut after it was recorded (if on purpose, delete the sidecar)", file=fname)
    elif status == STATUS_INCOMPLETE:
        warnings.append(f"{fname}: the recording was not finalised (its sidecar says status 'incomplete': the "
                        f"recorder was killed or crashed, or is still writing); read up to its last whole row")
    elif status == STATUS_FAILED:
        st = metadata.get("stopped_at") if isinstance(metadata.get("stopped_at"), dict) else {}
        warnings.append(f"{fname}: the recording stopped early (its sidecar says status 'failed': "
                        f"{st.get('error', 'a write failed')}, after row {st.get('row')} at time_s "
                        f"{st.get('time_s')}); read the rows before it")


def _drop_fault_rows(fname, metadata, cols, lines, warnings):
    """Leave out rows the recorder flagged as model faults (their non-finite values were written as 0)."""
    ff = metadata.get("fault_flag") if isinstance(metadata, dict) else None
    if not isinstance(ff, dict) or ff.get("column") not in cols or not isinstance(ff.get("bit"), int) \
            or isinstance(ff.get("bit"), bool):
        return lines
    fl = np.nan_to_num(cols[ff["column"]]).astype(np.int64)
    bad = (fl & ff["bit"]) != 0
    if not bad.any():
        return lines
    keep = ~bad
    first = ", ".join(str(int(x)) for x in lines[bad][:_MAX_WARNED_ROWS])
    warnings.append(f"{fname}: left out {int(bad.sum())} row(s) flagged as model faults (a non-finite force "
                    f"written as 0, bit {ff['bit']} of '{ff['column']}'; lines {first}"
                    f"{' ...' if bad.sum() > _MAX_WARNED_ROWS else ''}); kept the other {int(keep.sum())}")
    for k in cols:
        cols[k] = cols[k][keep]
    return lines[keep]


def _check_header(fname, header, header_line, require_force):
    need = REQUIRED if require_force else REQUIRED[:2]
    for col in need:
        if col not in header:
            guess = [h for h in header if h.split("_")[0] == col.split("_")[0]]
            hint = f" (found {guess[0]!r}: vascsim wants SI columns named with their unit)" if guess else ""
            raise InputError(f"missing required column '{col}'{hint}", file=fname, line=header_line, field=col)
    if len(set(header)) != len(header):
        dup = [h for h in header if header.count(h) > 1][0]
        raise InputError("duplicate column", file=fname, line=header_line, field=dup)


def _read_csv(path: Path, require_force: bool):
    fname = str(path)
    warnings: list[str] = []
    metadata: dict[str, Any] = {}
    version = VERSION
    try:
        side, side_error = _read_sidecar(path, warnings), None
    except InputError as e:  # an error only for a version 2 file (a version 1 file has its metadata inside)
        side, side_error = {}, e
    capacity, sha = _count_lines(path, sha=side.get("status") == STATUS_COMPLETE)
    with open(path, "rb") as f:
        header = None
        lineno = 0
        for raw in f:
            lineno += 1
            s = raw.strip()
            if lineno == 1 and s.startswith(b"\xef\xbb\xbf"):
                s = s[3:]
            if not s:
                continue
            try:
                text = s.decode("utf-8")
            except UnicodeDecodeError as e:
                raise InputError(f"not UTF-8 text (byte {e.start})", file=fname, line=lineno) from None
            if text.startswith("#"):
                version = 1
                if ":" in text:
                    k, v = text[1:].split(":", 1)
                    metadata[k.strip()] = v.strip()
                continue
            header = [h.strip() for h in text.split(",")]
            break
        if header is None:
            raise InputError("no header row (expected columns time_s, depth_m, force_N)", file=fname)
        header_line = lineno
        if version == 2:
            if side_error is not None:
                raise side_error
            metadata = side
        has_crc = bool(header) and header[-1] == CRC_COLUMN
        names = header[:-1] if has_crc else header
        _check_header(fname, names, header_line, require_force)
        ncol = len(header)
        cols = {n: np.empty(capacity, dtype=np.float64) for n in names}
        lines = np.empty(capacity, dtype=np.int64)
        state = {"n": 0, "dropped": 0, "dropped_lines": [], "partial": 0}
        chunk: list[tuple[int, bytes]] = []
        last: tuple[int, bytes] | None = None
        for raw in f:
            lineno += 1
            if last is not None:
                chunk.append(last)
                if len(chunk) >= _CHUNK_ROWS:
                    _parse_chunk(fname, chunk, names, ncol, has_crc, cols, lines, state)
                    chunk = []
            last = (lineno, raw)
        if last is not None:
            ln, raw = last
            if raw.endswith(b"\n") or (has_crc and raw.strip()):
                chunk.append(last)  # a row with its check is verified like any other
            elif raw.strip():
                state["partial"] = 1
                warnings.append(f"{fname}:{ln}: file ends in a partial row (an interrupted recording?) with no "
                                f"{CRC_COLUMN} to verify it: dropped it, kept the rows before it")
        _parse_chunk(fname, chunk, names, ncol, has_crc, cols, lines, state)
    n = state["n"]
    if version == 2:
        _check_status(fname, metadata, sha, n + state["dropped"] + state["partial"], state["dropped_lines"],
                      warnings)
    if state["dropped"]:
        shown = ", ".join(str(x) for x in state["dropped_lines"][:_MAX_WARNED_ROWS])
        more = f" and {state['dropped'] - _MAX_WARNED_ROWS} more" if state["dropped"] > _MAX_WARNED_ROWS else ""
        warnings.append(f"{fname}: dropped {state['dropped']} row(s) that fail their {CRC_COLUMN} check (torn or "
                        f"corrupted; lines {shown}{more}); kept the other {n}")
    for a in cols.values():
        a.resize(n, refcheck=False)
    lines.resize(n, refcheck=False)
    return names, header_line, cols, lines, warnings, metadata, version


def _parse_chunk(fname, chunk, names, ncol, has_crc, cols, lines, state):
    """Parse (line number, raw bytes) rows into the preallocated columns at ``state['n']``."""
    good_ln: list[int] = []
    good_parts: list[list[bytes]] = []
    for ln, raw in chunk:
        s = raw.strip()
        if not s or s.startswith(b"#"):
            continue
        if has_crc:
            cut = s.rfind(b",")
            ok = cut > 0 and s.count(b",") == ncol - 1
            if ok:
                tail = s[cut + 1:]
                ok = tail.isdigit() and int(tail) == zlib.crc32(s[:cut])
            if not ok:
                state["dropped"] += 1
                state["dropped_lines"].append(ln)
                continue
            parts = s[:cut].split(b",")
        else:
            parts = s.split(b",")
            if len(parts) != ncol:
                raise InputError(f"expected {ncol} values, found {len(parts)}", file=fname, line=ln)
        good_ln.append(ln)
        good_parts.append(parts)
    if not good_parts:
        return
    k0 = state["n"]
    k1 = k0 + len(good_parts)
    lines[k0:k1] = good_ln
    tokens = np.array(good_parts, dtype=np.bytes_)
    for j, name in enumerate(names):
        col = tokens[:, j]
        try:
            vals = np.char.strip(col).astype(np.float64)
        except ValueError:
            vals = _parse_slow(fname, col, name, good_ln)
        cols[name][k0:k1] = vals
    state["n"] = k1


def _parse_slow(fname, col, name, line_numbers) -> np.ndarray:
    out = np.empty(len(col))
    for r, tok in enumerate(col):
        t = tok.decode("utf-8", "replace").strip()
        try:
            out[r] = float(t)
        except ValueError:
            if name in REQUIRED or name in OPTIONAL:
                raise InputError(f"not a number: {t!r}", file=fname, line=line_numbers[r], field=name) from None
            out[r] = math.nan  # another column: kept, ignored by the fit
    return out


def _read_parquet(path: Path):
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise InputError("reading .parquet sessions needs pyarrow (pip install pyarrow)", file=str(path)) from None
    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - any pyarrow failure is a bad file here
        raise InputError(f"not a readable Parquet file ({str(e).splitlines()[0]})", file=str(path)) from None
    warnings: list[str] = []
    metadata = _read_sidecar(path, warnings)
    sha = file_sha256(path) if metadata.get("status") == STATUS_COMPLETE else None
    _check_status(str(path), metadata, sha, table.num_rows, [], warnings)
    header = [n for n in table.column_names if n != CRC_COLUMN]
    _check_header(str(path), header, None, False)
    cols = {}
    for n in header:
        try:
            cols[n] = table.column(n).to_numpy(zero_copy_only=False).astype(np.float64)
        except (TypeError, ValueError):
            if n in REQUIRED or n in OPTIONAL:
                raise InputError("column is not numeric", file=str(path), field=n) from None
            cols[n] = np.full(table.num_rows, np.nan)
    lines = np.arange(1, table.num_rows + 1)  # "line" = row number in a Parquet file
    return header, cols, lines, warnings, metadata, VERSION


def _validate(fname, header, header_line, cols, row_lines, warnings, metadata, version, require_force) -> Session:
    _check_header(fname, header, header_line, require_force)
    if not len(row_lines):
        raise InputError("no data rows after the header", file=fname, line=header_line)
    for name in header:
        if name in REQUIRED or name in OPTIONAL:
            bad = np.flatnonzero(~np.isfinite(cols[name]))
            if bad.size:
                raise InputError(f"value is {cols[name][bad[0]]!r} (NaN or infinite)", file=fname,
                                 line=int(row_lines[bad[0]]), field=name)
    t = cols["time_s"]
    ids = None
    if "insertion_id" in cols:
        idf = cols["insertion_id"]
        bad = np.flatnonzero(idf != np.round(idf))
        if bad.size:
            raise InputError("insertion_id must be an integer", file=fname, line=int(row_lines[bad[0]]),
                             field="insertion_id")
        ids = idf.astype(np.int64)
        del cols["insertion_id"]
    # time must increase within each insertion
    if ids is None:
        groups = [np.arange(len(t))]
    else:
        order = np.argsort(ids, kind="stable")
        cuts = np.flatnonzero(np.diff(ids[order])) + 1
        groups = np.split(order, cuts)
    for rows_g in groups:
        dt = np.diff(t[rows_g])
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            r = rows_g[bad[0] + 1]
            hint = "" if ids is not None else " (several insertions in one file need an insertion_id column)"
            raise InputError(f"time is not increasing ({t[rows_g[bad[0]]]!r} then {t[r]!r}){hint}", file=fname,
                             line=int(row_lines[r]), field="time_s")
        if dt.size and np.median(dt) > MAX_STEP_S:
            raise InputError(f"median sample spacing {np.median(dt):g} s: time looks like ms or us, not seconds",
                             file=fname, line=int(row_lines[rows_g[0]]), field="time_s")
    d = cols["depth_m"]
    big = np.flatnonzero(np.abs(d) > MAX_DEPTH_M)
    if big.size:
        raise InputError(f"depth {d[big[0]]!r} m is implausible (> {MAX_DEPTH_M} m): is the column in mm?",
                         file=fname, line=int(row_lines[big[0]]), field="depth_m")
    if "force_N" in cols:
        f = cols["force_N"]
        big = np.flatnonzero(np.abs(f) > MAX_FORCE_N)
        if big.size:
            raise InputError(f"force {f[big[0]]!r} N is implausible (> {MAX_FORCE_N} N): is the column in mN?",
                             file=fname, line=int(row_lines[big[0]]), field="force_N")
    if "angle_rad" in cols:
        a = cols["angle_rad"]
        if a.size > 1 and np.max(np.abs(np.diff(a))) > 90.0:
            i = int(np.argmax(np.abs(np.diff(a)))) + 1
            raise InputError("angle jumps by more than 90 rad between samples: is the column in degrees?",
                             file=fname, line=int(row_lines[i]), field="angle_rad")
    extra = {k: v for k, v in cols.items() if k not in REQUIRED and k not in OPTIONAL}
    return Session(time_s=t, depth_m=d, force_N=cols.get("force_N"), angle_rad=cols.get("angle_rad"),
                   velocity_m_s=cols.get("velocity_m_s"), insertion_id=ids, extra=extra, metadata=metadata,
                   path=fname, warnings=warnings, version=version)


# ---- writing ----------------------------------------------------------------------------------------------
FAULT_BIT = 0x80      # in a recording's flags column: a non-finite value of the row (a model fault) written as 0
FLUSH_S = 0.02        # live recorders hand rows to the OS at least this often: a crash (SIGKILL) loses no more
FSYNC_S = 1.0         # ... and fsync at least this often: what a power cut can lose
STATUS_INCOMPLETE, STATUS_COMPLETE, STATUS_FAILED = "incomplete", "complete", "failed"
_SIDECAR_RESERVE = 4096  # live recorders pad their sidecar so that its last version fits in place on a full disk


def format_value(v) -> str:
    """A value as written: integers as integers, floats as the shortest text that round-trips."""
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def format_row(values) -> str:
    """The CSV text of one row (without its check and newline)."""
    return ",".join(format_value(v) for v in values)


def _open_exclusive(path: Path, overwrite: bool):
    """Open ``path`` for writing, refusing an existing file unless ``overwrite``, under an exclusive
    non-blocking lock (a second writer on the same path fails instead of interleaving rows)."""
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; pass --overwrite", file=str(path))
    if path.is_dir():
        raise InputError("is a folder", file=str(path))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o666)
    try:
        import fcntl

        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except ImportError:  # no fcntl (Windows): no lock
        pass
    except OSError:
        os.close(fd)
        raise InputError("another writer holds this file (locked); choose another path", file=str(path)) from None
    os.ftruncate(fd, 0)
    return fd


def _sidecar_doc(columns: list[str], metadata: dict | None, check: bool) -> dict:
    meta = dict(metadata or {})
    for k in ("format", "version", "columns", "status", "rows", "sha256", "started", "finished", "stopped_at",
              "events", "fault_flag", "fault_rows"):
        if k in meta:
            raise InputError(f"metadata key {k!r} is reserved", field=k)
    doc = {"format": FORMAT, "version": VERSION, "columns": list(columns) + ([CRC_COLUMN] if check else [])}
    if check:
        doc["row_check"] = f"{CRC_COLUMN}: CRC-32 (decimal) of the row's text before its last comma"
    doc.update(meta)
    return doc


def _utc_now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _os_error(e: OSError) -> str:
    import errno

    name = errno.errorcode.get(e.errno, type(e).__name__) if e.errno else type(e).__name__
    return f"{name}: {e.strerror or e}"


class SessionWriter:
    """Crash-safe session writer (CSV version 2, or Parquet for a ``.parquet`` path).

    ``columns``: names in order (``time_s`` and ``depth_m`` required); ``metadata``: JSON-able values for the
    sidecar ``<path>.json``; ``overwrite``: replace an existing file (else InputError). Every CSV row ends with
    its ``row_crc32``. Rows are buffered and handed to the OS (one ``write`` per block) when ``block_rows`` are
    waiting or, with ``flush_s``, when the last flush is ``flush_s`` seconds old (live recorders: ``FLUSH_S``,
    so a killed process loses at most that much); fsynced (``fsync``) at most every ``fsync_s`` and at close.

    The sidecar is written when the file is opened (``status: "incomplete"``, ``started``) and finalised by
    ``close`` (``status: "complete"``, ``rows``, ``sha256`` of the file's bytes, ``finished``). A failed write
    (full disk, EIO) never raises: the writer stops, cuts the file back to its last whole row, says on
    ``log`` (stderr) and in the sidecar (``status: "failed"``, ``stopped_at {row, time_s, error}``) where the
    recording stopped, and counts the rows it could not keep (``rows_lost``); ``failed`` is then that dict.
    ``fault_flag = (column, bit)``: a row holding a non-finite value is written with 0 there and ``bit`` set in
    ``column`` (readers leave such rows out, with a warning). ``event(dict)``: a note (a model hot swap) kept
    in the sidecar's ``events`` with the row it precedes. Holds an exclusive lock (``fcntl.flock``) on the
    file until closed. A Parquet file is complete only once closed (recorders write CSV).
    """

    def __init__(self, path: str | Path, columns: list[str], metadata: dict | None = None, *,
                 overwrite: bool = False, block_rows: int = 500, fsync: bool = True, flush_s: float | None = None,
                 fsync_s: float = FSYNC_S, fault_flag: tuple[str, int] | None = None, log=None):
        for c in ("time_s", "depth_m"):
            if c not in columns:
                raise InputError(f"a session needs the column {c!r}", field=c)
        if CRC_COLUMN in columns:
            raise InputError(f"{CRC_COLUMN!r} is added by the writer", field=CRC_COLUMN)
        if len(set(columns)) != len(columns):
            raise InputError("duplicate column name", field=str(columns))
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = list(columns)
        self.block_rows = max(1, int(block_rows))
        self.fsync = fsync
        self.flush_s = flush_s
        self.fsync_s = fsync_s
        self.parquet = self.path.suffix.lower() == ".parquet"
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self._t_col = self.columns.index("time_s")
        self._fault = None
        if fault_flag is not None:
            if fault_flag[0] not in self.columns:
                raise InputError("the fault flag's column is not a column", field=str(fault_flag[0]))
            self._fault = (self.columns.index(fault_flag[0]), int(fault_flag[1]))
        self._buf: list = []
        self._buf_t = None
        self.rows_written = 0        # rows handed to the OS (in the file)
        self.last_time_s = None      # time_s of the last of them
        self.rows_lost = 0           # rows given after a failed write (not recorded)
        self.fault_rows = 0
        self.failed: dict | None = None
        self.events: list[dict] = []
        self._sha = hashlib.sha256()
        self._good_bytes = 0
        self._sidecar = sidecar_path(self.path)
        self._sidecar_size = 0
        self._reserve = _SIDECAR_RESERVE if flush_s is not None else 0
        self._fd = _open_exclusive(self.path, overwrite)
        try:
            doc = _sidecar_doc(self.columns, metadata, check=not self.parquet)
            doc["status"] = STATUS_INCOMPLETE
            doc["started"] = _utc_now()
            if self._fault is not None:
                doc["fault_flag"] = {"column": fault_flag[0], "bit": self._fault[1],
                                     "meaning": "a value of this row was not finite (a model fault) and is "
                                                "written as 0; readers leave the row out"}
            self._doc = doc
            err = self._write_sidecar()
            if err:
                raise InputError(err, file=str(self.path))
            self._f = os.fdopen(self._fd, "wb", buffering=0)
        except BaseException:
            os.close(self._fd)
            raise
        if self.parquet:
            self._pq = None
        else:
            head = (",".join(self.columns + [CRC_COLUMN]) + "\n").encode()
            try:
                self._write_all(head)  # a disk that cannot take the header: an error now, nothing recorded
            except OSError as e:
                self._f.close()
                raise InputError(f"cannot write ({_os_error(e)})", file=str(self.path)) from None
            except BaseException:
                self._f.close()
                raise
            self._sha.update(head)
            self._good_bytes = len(head)
            self._flush_file(force=True)
        now = time.monotonic()
        self._last_flush = self._last_fsync = now

    # ---- rows --------------------------------------------------------------------------------------------
    def write_row(self, values) -> None:
        """Append one row (values in column order)."""
        if len(values) != len(self.columns):
            raise InputError(f"expected {len(self.columns)} values, got {len(values)}", file=str(self.path))
        if self.failed is not None:
            self.rows_lost += 1
            return
        if self._fault is not None:
            values = self._finite(values)
        if self.parquet:
            self._buf.append(tuple(values))
        else:
            text = format_row(values)
            self._buf.append(f"{text},{zlib.crc32(text.encode())}")
        self._buf_t = values[self._t_col]
        if len(self._buf) >= self.block_rows or (
                self.flush_s is not None and time.monotonic() - self._last_flush >= self.flush_s):
            self.flush()

    def _finite(self, values):
        out = None
        for i, v in enumerate(values):
            if isinstance(v, (float, np.floating)) and not math.isfinite(v):
                if out is None:
                    out = list(values)
                out[i] = 0.0
        if out is None:
            return values
        j, bit = self._fault
        out[j] = int(out[j]) | bit
        self.fault_rows += 1
        return out

    def flush_due_in(self) -> float | None:
        """Seconds until the buffered rows are due (``flush_s``); None when nothing waits or no ``flush_s``."""
        if not self._buf or self.flush_s is None:
            return None
        return self.flush_s - (time.monotonic() - self._last_flush)

    def event(self, ev: dict) -> None:
        """Keep a note in the sidecar's ``events`` (rewritten now), with ``row``: the index of the next row."""
        ev = {"row": self.rows_written + len(self._buf), **ev}
        self.events.append(ev)
        self._doc["events"] = self.events
        err = self._write_sidecar()
        if err:
            self.log(f"{self.path}: {err} (the event is kept for the final sidecar)")

    def write_columns(self, columns: dict) -> None:
        """Append whole columns at once (arrays of one length, keyed by the writer's column names)."""
        arrays = [np.asarray(columns[c]) for c in self.columns]
        n = len(arrays[0]) if arrays else 0
        if any(len(a) != n for a in arrays):
            raise InputError("columns of different lengths", file=str(self.path))
        if self.parquet:
            self.flush()
            self._write_parquet_block(arrays)
            self.rows_written += n
            if n:
                self.last_time_s = float(arrays[self._t_col][-1])
            return
        fmt = [(lambda a: [str(int(x)) for x in a.tolist()]) if a.dtype.kind in "iub"
               else (lambda a: [repr(float(x)) for x in a.tolist()]) for a in arrays]
        step = max(self.block_rows, 10_000)
        for k in range(0, n, step):
            texts = [",".join(r) for r in zip(*(f(a[k:k + step]) for f, a in zip(fmt, arrays)))]
            self._buf.extend(f"{t},{zlib.crc32(t.encode())}" for t in texts)
            self._buf_t = arrays[self._t_col][min(k + step, n) - 1]
            self.flush()

    def _write_parquet_block(self, arrays):
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({c: pa.array(np.ascontiguousarray(a)) for c, a in zip(self.columns, arrays)})
        if self._pq is None:
            self._pq = pq.ParquetWriter(self._f, table.schema, compression="zstd")
        self._pq.write_table(table)

    def flush(self) -> None:
        """Hand the buffered rows to the OS as one block (a failed write: see the class)."""
        if self.failed is not None:
            self.rows_lost += len(self._buf)
            self._buf.clear()
            return
        if self._buf:
            n = len(self._buf)
            try:
                if self.parquet:
                    cols = list(zip(*self._buf))
                    self._write_parquet_block([np.asarray(c) for c in cols])
                else:
                    data = ("\n".join(self._buf) + "\n").encode()
                    self._write_all(data)
                    self._sha.update(data)
                    self._good_bytes += len(data)
            except OSError as e:
                self._fail(e)
                return
            self.rows_written += n
            self.last_time_s = float(self._buf_t)
            self._buf.clear()
        self._flush_file()

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = self._f.write(view)
            if not n:
                raise OSError(28, "write returned 0 bytes")
            view = view[n:]

    def _flush_file(self, force: bool = False):
        now = time.monotonic()
        self._last_flush = now
        if self.fsync and (force or now - self._last_fsync >= self.fsync_s):
            self._last_fsync = now
            try:
                self._f.flush()
                os.fsync(self._f.fileno())
            except OSError as e:
                self._fail(e)

    def _fail(self, e: OSError) -> None:
        """A write failed: stop here, keep the whole rows written so far, say where in the sidecar and the log."""
        if self.failed is not None:
            return
        self.rows_lost += len(self._buf)
        self._buf.clear()
        err = _os_error(e)
        t = self.last_time_s
        self.failed = {"row": self.rows_written, "time_s": t, "error": err}
        if not self.parquet:
            try:  # a block written in part leaves a torn row: cut the file back to its last whole row
                os.ftruncate(self._f.fileno(), self._good_bytes)
            except (OSError, ValueError):
                pass
        self._doc.update(status=STATUS_FAILED, stopped_at=dict(self.failed), rows=self.rows_written)
        if not self.parquet:
            self._doc["sha256"] = self._sha.hexdigest()
        note = self._write_sidecar()
        when = "before its first row" if t is None else f"after row {self.rows_written} (time_s {t!r})"
        self.log(f"{self.path}: recording stopped {when}: {err}; the {self.rows_written} rows before it are "
                 f"kept, later rows are not recorded" + (f"; {note}" if note else ""))

    def _write_sidecar(self) -> str:
        """Write the sidecar atomically ('' on success); on a full disk, in place into the space it already
        holds (live recorders pad it); else the reason, as text."""
        from vascsim.core.jsonio import _umask

        text = json.dumps(self._doc, indent=1, allow_nan=False) + "\n"
        data = text.encode() + b" " * self._reserve
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(prefix=self._sidecar.name + ".", suffix=".tmp", dir=self._sidecar.parent)
            with os.fdopen(fd, "wb") as f:
                os.fchmod(f.fileno(), 0o666 & ~_umask())
                f.write(data)
            os.replace(tmp, self._sidecar)
            self._sidecar_size = len(data)
            return ""
        except OSError as e:
            if tmp is not None and os.path.exists(tmp):
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
            first = _os_error(e)
        body = text.encode()
        if 0 < len(body) <= self._sidecar_size:
            try:
                with open(self._sidecar, "r+b") as f:
                    f.write(body + b" " * (self._sidecar_size - len(body)))
                    f.flush()
                    os.fsync(f.fileno())
                return ""
            except OSError:
                pass
        return f"could not write its sidecar {self._sidecar} ({first})"

    def close(self) -> None:
        """Flush, close (releases the lock) and finalise the sidecar (status, rows, sha256, finished)."""
        if self._f.closed:
            return
        self.flush()
        try:
            if self.parquet:
                if self.failed is None:
                    if self._pq is None:  # no rows: still a valid file with the columns
                        self._write_parquet_block([np.zeros(0) for _ in self.columns])
                    self._pq.close()
            elif self.failed is None and self.fsync:
                os.fsync(self._f.fileno())
        except OSError as e:
            self._fail(e)
        try:
            self._f.close()
        except OSError as e:
            self._fail(e)
        if self.failed is not None:
            self._doc["rows_not_recorded"] = self.rows_lost
        else:
            self._doc.update(status=STATUS_COMPLETE, rows=self.rows_written,
                             sha256=file_sha256(self.path) if self.parquet else self._sha.hexdigest())
        self._doc["finished"] = _utc_now()
        if self._fault is not None:
            self._doc["fault_rows"] = self.fault_rows
        err = self._write_sidecar()
        if err and self.failed is None:
            self.failed = {"row": self.rows_written, "time_s": self.last_time_s, "error": err}
            self.log(f"{self.path}: the recording's {self.rows_written} rows are complete but {err}: it reads as "
                     f"not finalised")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _Stop:
    pass


class BackgroundWriter:
    """A live recorder: a ``SessionWriter`` fed from a queue by its own thread, so that a real-time loop never
    waits on the disk nor stops for it. Rows are handed to the OS every ``flush_s`` (a killed process loses at
    most that, plus what the queue holds: microseconds); a failed write stops the recording only (the
    writer's log and sidecar say where), never the loop. ``failed``: True once the recording stopped early;
    ``failure``: ``{row, time_s, error}``."""

    def __init__(self, path: str | Path, columns: list[str], metadata: dict | None = None, *,
                 overwrite: bool = False, flush_s: float = FLUSH_S, fsync_s: float = FSYNC_S,
                 fault_flag: tuple[str, int] | None = None, log=None):
        import queue
        import threading

        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.writer = SessionWriter(path, columns, metadata, overwrite=overwrite, block_rows=1 << 20,
                                    flush_s=flush_s, fsync_s=fsync_s, fault_flag=fault_flag, log=self.log)
        self.q = queue.SimpleQueue()
        self._empty = queue.Empty
        self._error: dict | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="vascsim-recorder")
        self.thread.start()

    @property
    def failed(self) -> bool:
        return self.writer.failed is not None or self._error is not None

    @property
    def failure(self) -> dict | None:
        return self.writer.failed or self._error

    def put(self, row) -> None:
        """Queue one row (values in column order); never blocks."""
        if self._error is None:
            self.q.put(row)

    def event(self, **ev) -> None:
        """Queue a note for the sidecar's ``events`` (placed before the next row put after it)."""
        if self._error is None:
            self.q.put(ev)

    def _run(self):
        w, get = self.writer, self.q.get
        try:
            while True:
                due = w.flush_due_in()
                try:
                    item = get() if due is None else get(timeout=max(due, 0.0))
                except self._empty:
                    w.flush()
                    continue
                if isinstance(item, dict):
                    w.event(item)
                elif isinstance(item, _Stop):
                    break
                else:
                    w.write_row(item)
            w.close()
        except Exception as e:  # noqa: BLE001 - a bug here must stop the recording only, and say so
            self._error = {"row": w.rows_written, "time_s": w.last_time_s, "error": f"{type(e).__name__}: {e}"}
            self.log(f"{w.path}: recording stopped after row {w.rows_written}: {type(e).__name__}: {e}")
            try:
                w.close()
            except Exception:  # noqa: BLE001
                pass

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finalise the sidecar, stop the thread."""
        self.q.put(_Stop())
        self.thread.join(timeout=timeout_s)
        if self.thread.is_alive() and self._error is None:
            self._error = {"row": self.writer.rows_written, "time_s": self.writer.last_time_s,
                           "error": f"the disk did not take the last rows within {timeout_s:g} s"}
            self.log(f"{self.writer.path}: recording not finalised: {self._error['error']}")


def write_csv_table(path: str | Path, columns: dict[str, np.ndarray], *, overwrite: bool = False) -> Path:
    """A plain CSV table (header first, no check column, no sidecar) of whole columns, e.g. per-segment
    values; integers written as integers, floats so that they round-trip."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; pass --overwrite", file=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = [np.asarray(v) for v in columns.values()]
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(",".join(columns) + "\n")
        for row in zip(*(a.tolist() for a in arrays)):
            f.write(format_row(row) + "\n")
    return path


def write_session(path: str | Path, columns: dict[str, np.ndarray], metadata: dict | None = None, *,
                  overwrite: bool = False) -> Path:
    """Write whole columns at once (``columns`` in order, each (N,); time_s and depth_m required) as CSV
    version 2 with its sidecar, or Parquet for a ``.parquet`` path. Returns the path."""
    with SessionWriter(path, list(columns), metadata, overwrite=overwrite, block_rows=10_000, fsync=False) as w:
        w.write_columns(columns)
    return Path(path)
