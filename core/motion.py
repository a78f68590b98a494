"""Generated catheter motions (depth and rotation per step), numpy only: used by the simulator, the
synthetic sessions and the virtual console. Depths in metres from the route's start, angles in radians.
"""

from __future__ import annotations

import math

import numpy as np

from vascsim.core.errors import InputError

PROFILES = ("push", "strokes", "rotate", "random")
SLIDE_LENGTH_M = 0.1   # the console's slide (seed paper: 100 mm)


def motion_profile(kind: str, steps: int, dt_s: float, route_length_m: float, *, speed_m_s: float = 0.01,
                   seed: int = 0, start_m: float = 0.0, end_m: float | None = None,
                   stroke_m: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """(depth_m (steps,), angle_rad (steps,)) of one insertion.

    push: constant speed from start to end. strokes: push-pull strokes of ``stroke_m`` forward and a
    third back (a trainee re-gripping on the slide), net advance until the end. rotate: constant push with a
    steady rotation of 1 rev/s. random: smooth random depth (band-limited) within the route.
    """
    if kind not in PROFILES:
        raise InputError(f"unknown motion profile {kind!r}; choose one of {', '.join(PROFILES)}", field="--profile")
    if steps < 2 or not dt_s > 0:
        raise InputError("need at least 2 steps and a positive dt", field="--steps")
    end = route_length_m * 0.98 if end_m is None else end_m
    t = np.arange(steps) * dt_s
    rng = np.random.default_rng(seed)
    angle = np.zeros(steps)
    if kind in ("push", "rotate"):
        depth = np.clip(start_m + speed_m_s * t, start_m, end)
        if kind == "rotate":
            angle = 2 * math.pi * t
    elif kind == "strokes":
        period = 2 * stroke_m / speed_m_s * (4 / 3)
        phase = (t % period) / period
        tri = np.where(phase < 0.75, phase / 0.75, 1.0 - (phase - 0.75) / 0.25 * (1 / 3))
        n_done = np.floor(t / period)
        depth = start_m + (n_done * (2 / 3) + tri * 1.0) * stroke_m
        depth = np.minimum(depth, end)
    else:
        k = max(4, steps // 50)
        knots = rng.uniform(start_m, end, k)
        knots[0] = start_m
        tk = np.linspace(0, t[-1], k)
        depth = np.interp(t, tk, knots)
        # smooth with a moving average (band-limit) and keep within the route
        w = max(1, steps // (4 * k))
        depth = np.convolve(np.pad(depth, w, mode="edge"), np.ones(2 * w + 1) / (2 * w + 1), mode="valid")
        depth = np.clip(depth, 0.0, end)
        angle = np.cumsum(rng.normal(0.0, 0.05, steps))
    return depth.astype(np.float64), angle.astype(np.float64)


def velocity_from_depth(depth_m: np.ndarray, dt_s: float) -> np.ndarray:
    """Central-difference velocity along the last axis (m/s)."""
    return np.gradient(np.asarray(depth_m, dtype=np.float64), dt_s, axis=-1)
