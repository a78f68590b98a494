"""Session recordings: the session CSV (fixed contract, version 1; docs/formats.md).

Required columns ``time_s, depth_m, force_N``; optional ``angle_rad, velocity_m_s, insertion_id``; any other
column is kept and ignored by the fit. ``# key: value`` lines before the header are metadata.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vascsim.core.errors import InputError

REQUIRED = ("time_s", "depth_m", "force_N")
OPTIONAL = ("angle_rad", "velocity_m_s", "insertion_id")

# Plausibility limits used to guess wrong units from magnitudes.
MAX_DEPTH_M = 2.0        # no catheter route is longer than 2 m; larger values are probably mm
MAX_FORCE_N = 50.0       # catheter forces are below a few N; larger values are probably mN
MAX_STEP_S = 60.0        # samples more than a minute apart suggest ms or us time stamps


@dataclass
class Session:
    """One session file: columns as float64 arrays (insertion_id as int64), in file order."""

    time_s: np.ndarray
    depth_m: np.ndarray
    force_N: np.ndarray | None = None
    angle_rad: np.ndarray | None = None
    velocity_m_s: np.ndarray | None = None
    insertion_id: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    path: str | None = None
    warnings: list[str] = field(default_factory=list)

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


def read_session(path: str | Path, *, require_force: bool = True) -> Session:
    """Read and validate a session CSV. Errors name file, line and column."""
    path = Path(path)
    fname = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError("file not found", file=fname) from None
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", file=fname) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"not UTF-8 text (byte {e.start})", file=fname) from None
    warnings: list[str] = []
    lines = text.split("\n")
    partial = not text.endswith("\n") and text != ""
    metadata: dict[str, str] = {}
    lineno = 0
    header = None
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            if ":" in s:
                k, v = s[1:].split(":", 1)
                metadata[k.strip()] = v.strip()
            continue
        header = [h.strip() for h in s.split(",")]
        break
    if header is None:
        raise InputError("no header row (expected columns time_s, depth_m, force_N)", file=fname)
    header_line = lineno
    need = REQUIRED if require_force else REQUIRED[:2]
    for col in need:
        if col not in header:
            guess = [h for h in header if h.split("_")[0] == col.split("_")[0]]
            hint = f" (found {guess[0]!r}: vascsim wants SI columns named with their unit)" if guess else ""
            raise InputError(f"missing required column '{col}'{hint}", file=fname, line=header_line, field=col)
    if len(set(header)) != len(header):
        dup = [h for h in header if header.count(h) > 1][0]
        raise InputError("duplicate column", file=fname, line=header_line, field=dup)
    ncol = len(header)
    rows: list[list[str]] = []
    row_lines: list[int] = []
    body = lines[header_line:]
    last_index = len(body) - 1
    for k, line in enumerate(body):
        ln = header_line + 1 + k
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split(",")
        if k == last_index and partial:
            if len(parts) != ncol:
                warnings.append(f"{fname}:{ln}: file ends in a partial row (an interrupted recording?); "
                                f"kept the {len(rows)} complete rows before it")
                break
        if len(parts) != ncol:
            raise InputError(f"expected {ncol} values, found {len(parts)}", file=fname, line=ln)
        rows.append(parts)
        row_lines.append(ln)
    if not rows:
        raise InputError("no data rows after the header", file=fname, line=header_line)
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = np.empty(len(rows))
        for r, parts in enumerate(rows):
            tok = parts[j].strip()
            try:
                v = float(tok)
            except ValueError:
                if name in REQUIRED or name in OPTIONAL:
                    raise InputError(f"not a number: {tok!r}", file=fname, line=row_lines[r], field=name) from None
                v = math.nan
            if not math.isfinite(v) and (name in REQUIRED or name in OPTIONAL):
                raise InputError(f"value is {tok} (NaN or infinite)", file=fname, line=row_lines[r], field=name)
            vals[r] = v
        cols[name] = vals
    t = cols["time_s"]
    ids = None
    if "insertion_id" in cols:
        idf = cols["insertion_id"]
        bad = np.flatnonzero(idf != np.round(idf))
        if bad.size:
            raise InputError("insertion_id must be an integer", file=fname, line=row_lines[bad[0]],
                             field="insertion_id")
        ids = idf.astype(np.int64)
    # time must increase within each insertion
    group = ids if ids is not None else np.zeros(len(t), dtype=np.int64)
    for gid in dict.fromkeys(group.tolist()):
        rows_g = np.flatnonzero(group == gid)
        dt = np.diff(t[rows_g])
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            r = rows_g[bad[0] + 1]
            raise InputError(f"time is not increasing ({t[rows_g[bad[0]]]!r} then {t[r]!r})", file=fname,
                             line=row_lines[r], field="time_s")
        if dt.size and np.median(dt) > MAX_STEP_S:
            raise InputError(f"median sample spacing {np.median(dt):g} s: time looks like ms or us, not seconds",
                             file=fname, line=row_lines[rows_g[0]], field="time_s")
    d = cols["depth_m"]
    big = np.flatnonzero(np.abs(d) > MAX_DEPTH_M)
    if big.size:
        raise InputError(f"depth {d[big[0]]!r} m is implausible (> {MAX_DEPTH_M} m): is the column in mm?",
                         file=fname, line=row_lines[big[0]], field="depth_m")
    if "force_N" in cols:
        f = cols["force_N"]
        big = np.flatnonzero(np.abs(f) > MAX_FORCE_N)
        if big.size:
            raise InputError(f"force {f[big[0]]!r} N is implausible (> {MAX_FORCE_N} N): is the column in mN?",
                             file=fname, line=row_lines[big[0]], field="force_N")
    if "angle_rad" in cols:
        a = cols["angle_rad"]
        if a.size > 1 and np.max(np.abs(np.diff(a))) > 90.0:
            i = int(np.argmax(np.abs(np.diff(a)))) + 1
            raise InputError("angle jumps by more than 90 rad between samples: is the column in degrees?",
                             file=fname, line=row_lines[i], field="angle_rad")
    extra = {k: v for k, v in cols.items() if k not in REQUIRED and k not in OPTIONAL}
    return Session(time_s=t, depth_m=d, force_N=cols.get("force_N"), angle_rad=cols.get("angle_rad"),
                   velocity_m_s=cols.get("velocity_m_s"), insertion_id=ids, extra=extra, metadata=metadata,
                   path=fname, warnings=warnings)


def format_row(values) -> str:
    return ",".join(repr(float(v)) if not isinstance(v, (int, np.integer)) else str(int(v)) for v in values)


class SessionWriter:
    """Crash-safe session CSV writer: rows are buffered and written in blocks, each flushed and fsynced.

    After a kill the file holds every complete block; a loader reports a trailing partial row.
    """

    def __init__(self, path: str | Path, columns: list[str], metadata: dict[str, str] | None = None,
                 block_rows: int = 500, fsync: bool = True, *, overwrite: bool = False):
        for c in ("time_s", "depth_m"):
            if c not in columns:
                raise InputError(f"a session needs the column {c!r}", field=c)
        self.path = Path(path)
        if self.path.exists() and not overwrite:  # minimal version (link); tool's SessionWriter replaces it
            raise InputError("exists; pass --overwrite", file=str(self.path))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns = list(columns)
        self.block_rows = block_rows
        self.fsync = fsync
        self._buf: list[str] = []
        self._f = open(self.path, "w", encoding="utf-8", newline="\n")
        head = io.StringIO()
        head.write("# format: vascsim.session 1\n")
        for k, v in (metadata or {}).items():
            head.write(f"# {k}: {v}\n")
        head.write(",".join(self.columns) + "\n")
        self._f.write(head.getvalue())
        self._flush_file()
        self.rows_written = 0

    def write_row(self, values) -> None:
        self._buf.append(format_row(values))
        if len(self._buf) >= self.block_rows:
            self.flush()

    def flush(self) -> None:
        if self._buf:
            self._f.write("\n".join(self._buf) + "\n")
            self.rows_written += len(self._buf)
            self._buf.clear()
        self._flush_file()

    def _flush_file(self):
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_session(path: str | Path, columns: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> None:
    """Write whole columns at once (``columns`` in order; time_s and depth_m required)."""
    names = list(columns)
    arrays = [np.asarray(columns[n]) for n in names]
    with SessionWriter(path, names, metadata, block_rows=10_000, fsync=False, overwrite=True) as w:
        for row in zip(*arrays):
            w.write_row(row)
