"""Console profile (JSON): encoder resolutions, directions, slide, coil constant, limits, watchdog."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from vascsim.core.errors import InputError
from vascsim.core.jsonio import write_json
from vascsim.link.protocol import Hello


@dataclass
class ConsoleProfile:
    """Attributes (SI): counts_per_m (x4 quadrature, translation), counts_per_rev (x4, rotation), the
    directions (+1/-1), slide_length_m (the seed paper's 100 mm), coil_N_per_A, max_current_A,
    max_force_N, max_slew_A_s (coil current slew limit), max_velocity_m_s (forces off above),
    watchdog_timeout_s (coil ramps to zero when no valid FORCE frame came for this long),
    watchdog_ramp_s (duration of that ramp), frame_rate_hz."""

    counts_per_m: float = 200_000.0
    counts_per_rev: float = 4096.0
    translation_direction: int = 1
    rotation_direction: int = 1
    slide_length_m: float = 0.1
    coil_N_per_A: float = 2.0
    max_current_A: float = 1.5
    max_force_N: float = 2.5
    max_slew_A_s: float = 500.0
    max_velocity_m_s: float = 0.5
    watchdog_timeout_s: float = 0.003
    watchdog_ramp_s: float = 0.001
    frame_rate_hz: float = 1000.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"must be a finite number, got {v!r}", field=f.name)
        for k in ("translation_direction", "rotation_direction"):
            if getattr(self, k) not in (1, -1):
                raise InputError("must be +1 or -1", field=k)
        for f in fields(self):
            if not f.name.endswith("direction") and getattr(self, f.name) <= 0:
                raise InputError("must be positive", field=f.name)

    @classmethod
    def load(cls, path: str | Path | None) -> "ConsoleProfile":
        if path is None:
            return cls()
        from vascsim.core.jsonio import read_json  # the one strict reader

        doc = read_json(path, "console profile")
        if not isinstance(doc, dict):
            raise InputError("a console profile is a JSON object", file=str(path))
        known = {f.name for f in fields(cls)}
        for k in doc:
            if k not in known:
                raise InputError(f"unknown key; known: {', '.join(sorted(known))}", file=str(path), field=k)
        try:
            return cls(**doc)
        except InputError as e:
            raise InputError(e.message, file=str(path), field=e.field) from None

    def save(self, path) -> None:
        write_json(path, asdict(self))

    def depth_m(self, count: int) -> float:
        return self.translation_direction * count / self.counts_per_m

    def angle_rad(self, count: int) -> float:
        return self.rotation_direction * count * (2 * math.pi / self.counts_per_rev)

    def hello(self) -> Hello:
        return Hello(self.counts_per_m, self.counts_per_rev, self.slide_length_m, self.coil_N_per_A,
                     self.max_current_A, self.max_force_N, int(self.watchdog_timeout_s * 1e6),
                     self.translation_direction < 0, self.rotation_direction < 0)
