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

import math
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vascsim.core.errors import InputError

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


def _count_lines(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            n += block.count(b"\n")
    return n + 1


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
    capacity = _count_lines(path)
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
            metadata = _read_sidecar(path, warnings)
        has_crc = bool(header) and header[-1] == CRC_COLUMN
        names = header[:-1] if has_crc else header
        _check_header(fname, names, header_line, require_force)
        ncol = len(header)
        cols = {n: np.empty(capacity, dtype=np.float64) for n in names}
        lines = np.empty(capacity, dtype=np.int64)
        state = {"n": 0, "dropped": 0, "dropped_lines": []}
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
                warnings.append(f"{fname}:{ln}: file ends in a partial row (an interrupted recording?) with no "
                                f"{CRC_COLUMN} to verify it: dropped it, kept the rows before it")
        _parse_chunk(fname, chunk, names, ncol, has_crc, cols, lines, state)
    n = state["n"]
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
    for k in ("format", "version", "columns"):
        if k in meta:
            raise InputError(f"metadata key {k!r} is reserved", field=k)
    doc = {"format": FORMAT, "version": VERSION, "columns": list(columns) + ([CRC_COLUMN] if check else [])}
    if check:
        doc["row_check"] = f"{CRC_COLUMN}: CRC-32 (decimal) of the row's text before its last comma"
    doc.update(meta)
    return doc


class SessionWriter:
    """Crash-safe session writer (CSV version 2, or Parquet for a ``.parquet`` path).

    ``columns``: names in order (``time_s`` and ``depth_m`` required); ``metadata``: JSON-able values for the
    sidecar ``<path>.json``; ``overwrite``: replace an existing file (else InputError). Rows are buffered and
    written in blocks of ``block_rows``, each flushed (and fsynced if ``fsync``); every CSV row ends with its
    ``row_crc32``. After a kill the file holds every complete block; a loader drops a torn last row with a
    warning. Holds an exclusive lock (``fcntl.flock``) on the file until closed. A Parquet file is complete
    only once closed (recorders write CSV).
    """

    def __init__(self, path: str | Path, columns: list[str], metadata: dict | None = None, *,
                 overwrite: bool = False, block_rows: int = 500, fsync: bool = True):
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
        self.parquet = self.path.suffix.lower() == ".parquet"
        self._buf: list = []
        self.rows_written = 0
        self._fd = _open_exclusive(self.path, overwrite)
        from vascsim.core.jsonio import write_json

        write_json(sidecar_path(self.path), _sidecar_doc(self.columns, metadata, check=not self.parquet))
        if self.parquet:
            self._pq = None
            self._f = os.fdopen(self._fd, "wb")
        else:
            self._f = os.fdopen(self._fd, "w", encoding="utf-8", newline="\n")
            self._f.write(",".join(self.columns + [CRC_COLUMN]) + "\n")
            self._flush_file()

    def write_row(self, values) -> None:
        """Append one row (values in column order)."""
        if len(values) != len(self.columns):
            raise InputError(f"expected {len(self.columns)} values, got {len(values)}", file=str(self.path))
        if self.parquet:
            self._buf.append(tuple(values))
        else:
            text = format_row(values)
            self._buf.append(f"{text},{zlib.crc32(text.encode())}")
        if len(self._buf) >= self.block_rows:
            self.flush()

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
            return
        fmt = [(lambda a: [str(int(x)) for x in a.tolist()]) if a.dtype.kind in "iub"
               else (lambda a: [repr(float(x)) for x in a.tolist()]) for a in arrays]
        step = max(self.block_rows, 10_000)
        for k in range(0, n, step):
            texts = [",".join(r) for r in zip(*(f(a[k:k + step]) for f, a in zip(fmt, arrays)))]
            self._buf.extend(f"{t},{zlib.crc32(t.encode())}" for t in texts)
            self.flush()

    def _write_parquet_block(self, arrays):
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.table({c: pa.array(np.ascontiguousarray(a)) for c, a in zip(self.columns, arrays)})
        if self._pq is None:
            self._pq = pq.ParquetWriter(self._f, table.schema, compression="zstd")
        self._pq.write_table(table)

    def flush(self) -> None:
        """Write the buffered rows as one block."""
        if self._buf:
            if self.parquet:
                cols = list(zip(*self._buf))
                self._write_parquet_block([np.asarray(c) for c in cols])
            else:
                self._f.write("\n".join(self._buf) + "\n")
            self.rows_written += len(self._buf)
            self._buf.clear()
        self._flush_file()

    def _flush_file(self):
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        """Flush and close (releases the lock)."""
        if not self._f.closed:
            self.flush()
            if self.parquet:
                if self._pq is None:  # no rows: still a valid file with the columns
                    self._write_parquet_block([np.zeros(0) for _ in self.columns])
                self._pq.close()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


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
