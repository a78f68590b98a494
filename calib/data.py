"""Recorded sessions as padded (B, T) arrays, one row per insertion (pads carry weight 0)."""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.hashing import file_sha256
from vascsim.core.session import read_session
from vascsim.calib.sensor import declared_sensor


@dataclass
class Dataset:
    depth_m: np.ndarray       # (B, T)
    velocity_m_s: np.ndarray  # (B, T)
    angle_rad: np.ndarray     # (B, T)
    force_N: np.ndarray       # (B, T)
    time_s: np.ndarray        # (B, T)
    mask: np.ndarray          # (B, T) bool: a real sample
    files: list[str] = field(default_factory=list)
    sha256: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    contact_flag: np.ndarray | None = None   # (B, T) bool from a flags (bit 1) or contact column, if any
    noise_N: np.ndarray | None = None        # (B,) declared sensor noise sd per insertion (NaN: not declared)
    session: np.ndarray | None = None        # (B,) index of the file (session) each insertion came from
    lag_s: np.ndarray | None = None          # (B,) declared sensor lag (s; NaN: not declared)
    window_s: np.ndarray | None = None       # (B,) declared sample-averaging window (s; NaN: not declared)

    @property
    def sample_count(self) -> int:
        return int(self.mask.sum())


NOISE_KEYS = ("sensor_noise_N", "noise_N", "noise_std_N", "noise")


def declared_noise(meta: dict) -> float:
    """Sensor noise sd (N) declared in a session's metadata, NaN if none (``noise`` may be a number in N or a
    JSON object with ``std_N``)."""
    for k in NOISE_KEYS:
        if k in meta:
            v = meta[k]
            if isinstance(v, dict):
                v = v.get("std_N", v.get("noise_std_N"))
            try:
                x = float(v)
            except (TypeError, ValueError):
                continue
            if math.isfinite(x) and x > 0:
                return x
    sensor = meta.get("sensor")
    if isinstance(sensor, dict):
        return declared_noise(sensor)
    return math.nan


GAIN_KEYS = ("haptic_gain", "force_gain", "gain")


def load_sessions(paths, force_column: str | None = None, force_gain: float | None = None) -> Dataset:
    """Read session CSVs (each may hold several insertions) into one padded dataset.

    ``force_column``: fit another column than ``force_N`` (e.g. a console recording's ``sensor_force_N``, the
    handle sensor's reading of the rendered force): divided by the haptic gain (``force_gain``, else the
    session metadata's ``haptic_gain``; required for a rendered or sensed column), its declared noise too."""
    paths = [str(p) for p in paths]
    if force_gain is not None and not (isinstance(force_gain, (int, float)) and math.isfinite(force_gain)
                                       and force_gain > 0):
        raise InputError(f"must be a positive number (the haptic gain: rendered N per physical N), not "
                         f"{force_gain!r}", field="--force-gain")
    if not paths:
        raise InputError("no session files given", field="--data")
    rows = []
    sha, warns = {}, []
    for fi, p in enumerate(paths):
        s = read_session(p, require_force=True)
        sha[p] = file_sha256(p)
        warns += s.warnings
        vel = s.velocity()
        ang = s.angle_rad if s.angle_rad is not None else np.zeros(len(s))
        flag = None
        if "flags" in s.extra:
            fl = np.nan_to_num(s.extra["flags"]).astype(np.int64)
            flag = (fl & 2) > 0
        elif "contact" in s.extra:
            flag = np.nan_to_num(s.extra["contact"]) > 0
        noise = declared_noise(s.metadata)
        sens = declared_sensor(s.metadata)
        if force_column and force_column != "force_N":
            if force_column not in s.extra:
                raise InputError(f"no column {force_column!r} (columns: force_N, {', '.join(s.extra) or 'none other'})",
                                 file=p, field="--force-column")
            gain = force_gain
            for k in GAIN_KEYS:
                if gain is None and k in s.metadata:
                    try:
                        gain = float(s.metadata[k])
                    except (TypeError, ValueError):
                        raise InputError(f"metadata {k} must be a number, not {s.metadata[k]!r}", file=p,
                                         field=k) from None
            if gain is None:
                if force_column in ("sensor_force_N", "rendered_force_N"):
                    raise InputError(f"{force_column} is the rendered force times the haptic gain, and the recording "
                                     "does not say the gain: pass --force-gain (the host's serve --gain)", file=p,
                                     field="--force-gain")
                gain = 1.0
            if not (math.isfinite(gain) and gain > 0):
                raise InputError(f"the haptic gain must be positive, not {gain!r}", file=p, field="--force-gain")
            col = np.asarray(s.extra[force_column], dtype=np.float64)
            if not np.all(np.isfinite(col)):
                bad = int(np.flatnonzero(~np.isfinite(col))[0])
                raise InputError(f"row {bad + 1}: {force_column} is not a number", file=p, field=force_column)
            s.force_N = col / gain
            n_decl = s.metadata.get("sensor_force_noise_N")
            try:
                noise = float(n_decl) / gain if n_decl is not None and float(n_decl) > 0 else noise / gain
            except (TypeError, ValueError):
                noise = noise / gain
        for idx in s.insertions():
            rows.append((s.depth_m[idx], vel[idx], ang[idx], s.force_N[idx], s.time_s[idx],
                         None if flag is None else flag[idx], noise, fi, sens["lag_s"], sens["window_s"]))
    T = max(len(r[0]) for r in rows)
    B = len(rows)
    out = [np.zeros((B, T)) for _ in range(5)]
    mask = np.zeros((B, T), dtype=bool)
    flags = np.zeros((B, T), dtype=bool) if any(r[5] is not None for r in rows) else None
    for b, r in enumerate(rows):
        n = len(r[0])
        for k in range(5):
            out[k][b, :n] = r[k]
        mask[b, :n] = True
        out[0][b, n:] = -1.0  # outside the route: zero force, weight 0
        if flags is not None and r[5] is not None:
            flags[b, :n] = r[5]
    noise = np.array([r[6] for r in rows])
    return Dataset(out[0], out[1], out[2], out[3], out[4], mask, paths, sha, warns, flags, noise,
                   np.array([r[7] for r in rows]), np.array([r[8] for r in rows]), np.array([r[9] for r in rows]))
