"""Recorded sessions as padded (B, T) arrays, one row per insertion (pads carry weight 0)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vascsim.core.errors import InputError
from vascsim.core.hashing import file_sha256
from vascsim.core.session import read_session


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

    @property
    def sample_count(self) -> int:
        return int(self.mask.sum())


def load_sessions(paths) -> Dataset:
    """Read session CSVs (each may hold several insertions) into one padded dataset."""
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("no session files given", field="--data")
    rows = []
    sha, warns = {}, []
    for p in paths:
        s = read_session(p, require_force=True)
        sha[p] = file_sha256(p)
        warns += s.warnings
        vel = s.velocity()
        ang = s.angle_rad if s.angle_rad is not None else np.zeros(len(s))
        for idx in s.insertions():
            rows.append((s.depth_m[idx], vel[idx], ang[idx], s.force_N[idx], s.time_s[idx]))
    T = max(len(r[0]) for r in rows)
    B = len(rows)
    out = [np.zeros((B, T)) for _ in range(5)]
    mask = np.zeros((B, T), dtype=bool)
    for b, r in enumerate(rows):
        n = len(r[0])
        for k in range(5):
            out[k][b, :n] = r[k]
        mask[b, :n] = True
        out[0][b, n:] = -1.0  # outside the route: zero force, weight 0
    return Dataset(out[0], out[1], out[2], out[3], out[4], mask, paths, sha, warns)
