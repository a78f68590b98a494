"""Centreline geometry: arc length, tangents, parallel-transport (Bishop) frames and curvature.

A Bishop frame (T, N, B) turns no more than needed about the tangent, so the catheter's rotation angle,
measured from N, stays smooth along the route. Its curvatures k1 = T'.N and k2 = T'.B (1/m) give the
curvature vector T' = k1 N + k2 B, and |T'| = sqrt(k1^2 + k2^2).
"""

from __future__ import annotations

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


def bishop_frames(points_m: np.ndarray, s_m: np.ndarray):
    """Tangent, normal, binormal (M, 3 each) and Bishop curvatures k1, k2 (M,) in 1/m."""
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
    dt = np.gradient(t, s_m, axis=0, edge_order=2) if m > 2 else np.gradient(t, s_m, axis=0)
    k1 = np.einsum("ij,ij->i", dt, n)
    k2 = np.einsum("ij,ij->i", dt, bn)
    return t, n, bn, k1, k2
