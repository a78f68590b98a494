"""The force coil: force -> current -> command with saturation and slew limit, and the watchdog."""

from __future__ import annotations

import math
from dataclasses import dataclass

from vascsim.link.profile import ConsoleProfile


@dataclass
class CoilOutput:
    current_A: float
    force_N: float          # what the coil actually renders
    saturated: bool
    slew_limited: bool
    watchdog: bool          # the watchdog is ramping the current to zero
    velocity_limited: bool


CORRUPT_MARGIN = 0.1  # a FORCE more than 10% beyond the console's own force limit is corrupt, not a command


class Coil:
    """Console-side safety, as real haptic devices do: clamp, slew limit, velocity cut-off, watchdog.

    This is the firmware-side clamp: whatever the host sends, the current never exceeds the profile's
    ``max_current_A`` nor the force ``max_force_N``, and the slew never ``max_slew_A_s``. A commanded force that
    is not finite or lies beyond ``max_force_N * (1 + CORRUPT_MARGIN)`` (or a current beyond the same margin on
    ``max_current_A``) is physically impossible from a healthy host: ``command`` rejects it as corrupt (returns
    False) and it does not feed the watchdog.
    """

    def __init__(self, profile: ConsoleProfile):
        self.p = profile
        self.current_A = 0.0
        self.target_A = 0.0
        self.last_valid_s: float | None = None
        self.watchdog_since_s: float | None = None
        self.watchdog_from_A = 0.0
        self.host_slew_A_s: float | None = None   # the slew limit the host's last FORCE gave (A/s), if any

    def plausible(self, force_N: float, current_mA: float | None = None) -> bool:
        p = self.p
        if not (math.isfinite(force_N) and abs(force_N) <= p.max_force_N * (1.0 + CORRUPT_MARGIN)):
            return False
        return current_mA is None or abs(current_mA) <= p.max_current_A * 1000.0 * (1.0 + CORRUPT_MARGIN) + 1.0

    def command(self, force_N: float, now_s: float, current_mA: float | None = None, slew_N_s: float = 0.0) -> bool:
        """A FORCE frame arrived at now_s with this force (N): True if taken, False if rejected as corrupt.
        ``slew_N_s`` > 0: the host's slew limit, which the coil applies too (never above its own): a force that
        comes back after a gap or a watchdog ramp rises at most at the model's rate, measured at the coil."""
        if not self.plausible(force_N, current_mA):
            return False
        self.host_slew_A_s = slew_N_s / self.p.coil_N_per_A if slew_N_s > 0.0 and math.isfinite(slew_N_s) else None
        self.target_A = force_N / self.p.coil_N_per_A
        self.last_valid_s = now_s
        self.watchdog_since_s = None
        return True

    def step(self, now_s: float, dt_s: float, velocity_m_s: float = 0.0) -> CoilOutput:
        p = self.p
        sat = abs(self.target_A) > p.max_current_A
        target = max(-p.max_current_A, min(p.max_current_A, self.target_A))
        if abs(target * p.coil_N_per_A) > p.max_force_N:
            target = math.copysign(p.max_force_N / p.coil_N_per_A, target)
            sat = True
        vel = abs(velocity_m_s) > p.max_velocity_m_s
        if vel:
            target = 0.0
        wd = self.last_valid_s is None or (now_s - self.last_valid_s) >= p.watchdog_timeout_s
        if wd:
            if self.watchdog_since_s is None:
                self.watchdog_since_s = now_s
                self.watchdog_from_A = self.current_A
            # the ramp's first step is taken at once: with a ramp of one frame the command is 0 on detection
            frac = min(1.0, (now_s - self.watchdog_since_s + dt_s) / p.watchdog_ramp_s)
            self.current_A = self.watchdog_from_A * (1.0 - frac)
            self.target_A = 0.0
            return CoilOutput(self.current_A, self.current_A * p.coil_N_per_A, sat, False, True, vel)
        slew = p.max_slew_A_s if self.host_slew_A_s is None else min(p.max_slew_A_s, self.host_slew_A_s)
        max_step = slew * dt_s
        d = target - self.current_A
        slew = abs(d) > max_step
        self.current_A += max(-max_step, min(max_step, d))
        return CoilOutput(self.current_A, self.current_A * p.coil_N_per_A, sat, slew, False, vel)
