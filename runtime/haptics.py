"""Haptic mapping and host-side safety (docs/runtime.md).

The blood-flow forces are about 1e-5 N, far below what a hand feels, so each physical component is scaled by
an explicit gain before rendering: rendered = g_drag drag + g_shear shear + g_contact contact + offset. With every
gain 1 the rendered force is the physical force. Then: NaN/inf guard (fault, 0 N), clamp to the force limit,
slew-rate limit.

Limits no file can raise: the hard limits come from the console profile (``max_force_N``, the coil's
``max_current_A * coil_N_per_A``, ``max_slew_A_s * coil_N_per_A``); a model's ``haptic`` block can only lower
them (``HardLimits.effective``). The block is validated on load and on every hot swap (``validate_haptic``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vascsim.core.errors import InputError

HAPTIC_KEYS = ("drag_gain", "shear_gain", "contact_gain", "offset_N", "max_force_N", "max_slew_N_s")
MAX_GAIN = 1e6   # the blood-flow forces are ~1e-5 N: a gain above 1e6 is a typo, not a mapping


def validate_haptic(block, file: str | None = None) -> dict:
    """The model's ``haptic`` block -> a dict of floats; InputError on a wrong type, unknown key, non-finite,
    negative gain, or non-positive limit. Missing keys take the defaults of ``HapticMap``."""
    if block is None:
        return {}
    if not isinstance(block, dict):
        raise InputError(f"must be a JSON object, got {type(block).__name__}", file=file, field="haptic")
    out = {}
    for k, v in block.items():
        fld = f"haptic.{k}"
        if k not in HAPTIC_KEYS:
            raise InputError(f"unknown key; known: {', '.join(HAPTIC_KEYS)}", file=file, field=fld)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"must be a number, got {type(v).__name__}", file=file, field=fld)
        v = float(v)
        if not math.isfinite(v):
            raise InputError("must be finite", file=file, field=fld)
        if k.endswith("_gain") and not 0.0 <= v <= MAX_GAIN:
            raise InputError(f"must be between 0 and {MAX_GAIN:g}, got {v!r}", file=file, field=fld)
        if k.startswith("max_") and not v > 0.0:
            raise InputError(f"must be positive, got {v!r}", file=file, field=fld)
        out[k] = v
    return out


@dataclass(frozen=True)
class HardLimits:
    """What the console can take: from its profile (and its HELLO), never from a model file."""

    max_force_N: float
    max_slew_N_s: float
    max_current_A: float
    coil_N_per_A: float

    @classmethod
    def from_profile(cls, p) -> "HardLimits":
        return cls(min(p.max_force_N, p.max_current_A * p.coil_N_per_A), p.max_slew_A_s * p.coil_N_per_A,
                   p.max_current_A, p.coil_N_per_A)


@dataclass
class HapticMap:
    drag_gain: float = 300.0
    shear_gain: float = 300.0
    contact_gain: float = 1.0
    offset_N: float = 0.0
    max_force_N: float = 2.0
    max_slew_N_s: float = 200.0

    @classmethod
    def from_model(cls, haptic: dict, gain: float | None = None, limits: HardLimits | None = None,
                   file: str | None = None) -> "HapticMap":
        h = cls(**validate_haptic(haptic, file))
        if gain is not None:
            if not (math.isfinite(gain) and 0.0 <= gain <= MAX_GAIN):
                raise InputError(f"must be between 0 and {MAX_GAIN:g}", field="--gain")
            h.drag_gain = h.shear_gain = h.contact_gain = float(gain)
            h.offset_N = 0.0
        if limits is not None:
            h = h.limited(limits)
        return h

    def limited(self, lim: HardLimits) -> "HapticMap":
        """The same mapping with its limits lowered to the hard ones (never raised) and the offset inside."""
        f = min(self.max_force_N, lim.max_force_N)
        return HapticMap(self.drag_gain, self.shear_gain, self.contact_gain, max(-f, min(f, self.offset_N)), f,
                         min(self.max_slew_N_s, lim.max_slew_N_s))


class Safety:
    """Clamp, slew limit and NaN guard. ``apply(force_N, dt_s)`` returns (force_N, clamped, fault); ``dt_s`` is
    the time since the last frame on the host's own clock (never the console's stamps, which a forged or odd
    frame could space out), so the force moves at most ``max_slew_N_s * dt_s`` per frame."""

    def __init__(self, hmap: HapticMap):
        if not (hmap.max_force_N > 0 and hmap.max_slew_N_s > 0):  # a programming error, not user input
            raise ValueError("safety limits must be positive")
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
        step = h.max_slew_N_s * min(max(dt_s, 0.0), 0.01)
        if force - self.last > step:
            force, clamped = self.last + step, True
        elif self.last - force > step:
            force, clamped = self.last - step, True
        if clamped:
            self.clamps += 1
        self.last = force
        return force, clamped, False
