"""Catheter velocity from encoder counts: a filtered derivative that does not amplify quantisation.

The raw difference quotient of a 5 um encoder at 1 kHz jumps in steps of 5 mm/s; a first-order low-pass
(cut-off ``cutoff_hz``, default 20 Hz) on the difference quotient, using the console's own time stamps, keeps
the noise below about 1 mm/s at the cost of about 8 ms of lag (docs/runtime.md).
"""

from __future__ import annotations

import math


class VelocityFilter:
    def __init__(self, cutoff_hz: float = 20.0):
        self.tau = 1.0 / (2.0 * math.pi * cutoff_hz)
        self.v = 0.0
        self.last_d: float | None = None
        self.last_t: float | None = None

    def reset(self) -> None:
        self.v = 0.0
        self.last_d = None
        self.last_t = None

    def update(self, depth_m: float, time_s: float) -> float:
        if self.last_t is None:
            self.last_d, self.last_t = depth_m, time_s
            return 0.0
        dt = time_s - self.last_t
        if dt <= 0.0 or dt > 0.1:  # stale or restarted console: start again
            self.last_d, self.last_t = depth_m, time_s
            self.v = 0.0
            return 0.0
        raw = (depth_m - self.last_d) / dt
        a = dt / (self.tau + dt)
        self.v += a * (raw - self.v)
        self.last_d, self.last_t = depth_m, time_s
        return self.v
