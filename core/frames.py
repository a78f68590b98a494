"""Centreline geometry: arc length, tangents, parallel-transport (Bishop) frames and curvature.

A Bishop frame (T, N, B) turns no more than needed about the tangent, so the catheter's rotation angle,
measured from N, stays smooth along the route. Its curvatures k1 = T'.N and k2 = T'.B (1/m) give the
curvature vector T' = k1 N + k2 B, and |T'| = sqrt(k1^2 + k2^2).

Curvature is a second derivative: on a centreline traced from a mesh, differences between neighbouring
samples read the tracing's wiggles (tens of um over a few mm already give tens of 1/m). With ``smooth_m``
the curvature vector comes from derivative-of-Gaussian filters of width ``smooth_m`` in arc
length (``smoothed_derivatives``), whose error on a circle of radius R is a factor exp(sigma^2 / 2R^2) and
which blur a sudden change of curvature over about 2 sigma either side.
"""

from __future__ import annotations

import math

import numpy as np


def arc_length(points_m: np.ndarray) -> np.ndarray:
    """Cumulative chord length (m) of a polyline (M, 3)."""
    seg = np.linalg.norm(np.diff(points_m, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_uniform(points_m: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline to ``count`` points equally spaced in arc length. Returns (s_m, points_m)."""
    s = arc_length(points_m)
    s_new = np.linspace(0.0, s[-1], count)
    pts = np.stack([np.interp(s_new, s, points_m[:, k]) for k in range(3)], axis=1)
    return arc_length(pts), pts


def _gaussian_kernels(k: float) -> tuple[int, np.ndarray, np.ndarray]:
    """Half width r and the first- and second-derivative-of-Gaussian weights (2r + 1,) for a width of k
    samples, normalised so that they are exact on polynomials up to degree 2 (sum w1 i = 1, sum w2 i^2 = 2,
    both sum to 0: a constant offset, e.g. the mesh's coordinates, does not leak into a derivative)."""
    r = max(1, int(math.ceil(4.0 * k)))
    i = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (i / k) ** 2)
    g /= g.sum()
    w1 = i * g
    w1 /= (w1 * i).sum()
    w2 = (i * i - (g * i * i).sum()) * g
    w2 /= 0.5 * (w2 * i * i).sum()
    return r, w1, w2


def smoothed_derivatives(points_m: np.ndarray, sigma_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First and second derivatives (M, 3 each; 1 and 1/m) of a polyline (M, 3) with respect to its arc
    length, after a Gaussian of width ``sigma_m`` (m) in arc length, at the polyline's own samples; also its
    arc length (M,). The ends are held by odd reflection (a straight end stays straight; the curvature goes
    to 0 at an end). sigma is capped at a sixth of the length."""
    p = np.asarray(points_m, dtype=np.float64)
    s = arc_length(p)
    length = float(s[-1])
    sigma = min(float(sigma_m), length / 6.0)
    h = min(sigma / 8.0, length / 64.0)
    q = np.linspace(0.0, length, max(3, int(math.ceil(length / h)) + 1))
    h = q[1] - q[0]
    x = np.stack([np.interp(q, s, p[:, j]) for j in range(3)], axis=1)
    r, w1, w2 = _gaussian_kernels(sigma / h)
    pad = min(r, len(x) - 1)
    xp = np.concatenate([2 * x[0] - x[1:pad + 1][::-1], x, 2 * x[-1] - x[-pad - 1:-1][::-1]])
    xp = np.pad(xp, ((r - pad, r - pad), (0, 0)), mode="edge")
    d1 = np.stack([np.correlate(xp[:, j], w1, mode="valid") for j in range(3)], axis=1) / h
    d2 = np.stack([np.correlate(xp[:, j], w2, mode="valid") for j in range(3)], axis=1) / (h * h)
    back = lambda a: np.stack([np.interp(s, q, a[:, j]) for j in range(3)], axis=1)  # noqa: E731
    return back(d1), back(d2), s


def curvature_vectors(points_m: np.ndarray, sigma_m: float) -> np.ndarray:
    """Curvature vector dT/ds (M, 3; 1/m) of a polyline after the Gaussian of ``smoothed_derivatives``:
    (p'' - (p''.T) T) / |p'|^2, T = p' / |p'|."""
    d1, d2, _ = smoothed_derivatives(points_m, sigma_m)
    sp = np.maximum(np.linalg.norm(d1, axis=1), 1e-300)
    t = d1 / sp[:, None]
    return (d2 - np.einsum("ij,ij->i", d2, t)[:, None] * t) / (sp * sp)[:, None]


def bishop_frames(points_m: np.ndarray, s_m: np.ndarray, smooth_m: float | None = None,
                  curve_m: np.ndarray | None = None):
    """Tangent, normal, binormal (M, 3 each) and Bishop curvatures k1, k2 (M,) in 1/m.

    The tangent is the polyline's own (central differences), so cross-sections cut perpendicular to it are
    those of the points. The curvature: without ``smooth_m``, central differences of the tangent (exact for a
    finely sampled smooth curve); with ``smooth_m`` (m), the curvature vector of the derivative-of-Gaussian
    filters of that width (``curvature_vectors``), of ``curve_m`` (M, 3) when given (a better-located trace of
    the same centreline, sample for sample, e.g. the centroids of its cross-sections), made perpendicular to
    the tangent and resolved on N and B."""
    p = np.asarray(points_m, dtype=np.float64)
    d = np.gradient(p, s_m, axis=0, edge_order=2) if len(p) > 2 else np.gradient(p, s_m, axis=0)
    t = d / np.linalg.norm(d, axis=1, keepdims=True)
    m = len(t)
    n = np.zeros_like(t)
    # first normal: the axis least aligned with the first tangent, made perpendicular
    axis = np.eye(3)[np.argmin(np.abs(t[0]))]
    n[0] = axis - t[0] * (axis @ t[0])
    n[0] /= np.linalg.norm(n[0])
    for k in range(1, m):
        a, b = t[k - 1], t[k]
        v = np.cross(a, b)
        c = float(a @ b)
        s = float(np.linalg.norm(v))
        nk = n[k - 1]
        if s > 1e-12:
            kx = v / s
            # Rodrigues: rotate the previous normal by the angle between the two tangents
            nk = nk * c + np.cross(kx, nk) * s + kx * (kx @ nk) * (1 - c)
        nk = nk - b * (nk @ b)
        n[k] = nk / np.linalg.norm(nk)
    bn = np.cross(t, n)
    if smooth_m is not None and m > 3:
        dt = curvature_vectors(p if curve_m is None else np.asarray(curve_m, dtype=np.float64), smooth_m)
        dt = dt - np.einsum("ij,ij->i", dt, t)[:, None] * t
    else:
        dt = np.gradient(t, s_m, axis=0, edge_order=2) if m > 2 else np.gradient(t, s_m, axis=0)
    k1 = np.einsum("ij,ij->i", dt, n)
    k2 = np.einsum("ij,ij->i", dt, bn)
    return t, n, bn, k1, k2
