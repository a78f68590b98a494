"""Haptic mapping and host-side safety (docs/runtime.md).

The blood-flow forces are about 1e-5 N, far below what a hand feels, so each physical component is scaled by
an explicit gain before rendering: rendered = g_drag drag + g_shear shear + g_contact contact + offset. With every
gain 1 the rendered force is the physical force. Then: NaN/inf guard (fault, 0 N), clamp to max_force_N,
slew-rate limit max_slew_N_s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class HapticMap:
    drag_gain: float = 300.0
    shear_gain: float = 300.0
    contact_gain: float = 1.0
    offset_N: float = 0.0
    max_force_N: float = 2.0
    max_slew_N_s: float = 200.0

    @classmethod
    def from_model(cls, haptic: dict, gain: float | None = None) -> "HapticMap":
        h = cls(**{k: float(v) for k, v in haptic.items() if k in cls.__dataclass_fields__})
        if gain is not None:
            h.drag_gain = h.shear_gain = h.contact_gain = float(gain)
            h.offset_N = 0.0
        return h


class Safety:
    """Clamp, slew limit and NaN guard. ``apply`` returns (force_N, clamped, fault)."""

    def __init__(self, hmap: HapticMap):
        self.h = hmap
        self.last = 0.0
        self.clamps = 0
        self.faults = 0

    def apply(self, force: float, dt_s: float):
        h = self.h
        if not math.isfinite(force):
            self.faults += 1
            self.last = 0.0
            return 0.0, False, True
        clamped = False
        if force > h.max_force_N:
            force, clamped = h.max_force_N, True
        elif force < -h.max_force_N:
            force, clamped = -h.max_force_N, True
        step = h.max_slew_N_s * max(dt_s, 1e-4)
        if force - self.last > step:
            force, clamped = self.last + step, True
        elif self.last - force > step:
            force, clamped = self.last - step, True
        if clamped:
            self.clamps += 1
        self.last = force
        return force, clamped, False
