"""The force sensor between the model force and the recorded ``force_N``: a first-order lag (time constant
``lag_s``), sample averaging (an integrating ADC: each sample the mean of the last ``window_s``) and a slow
offset drift (per session, Legendre polynomials of order 1..``drift_order`` in the session's normalised time;
order 0, the constant offset, is the model's ``force_offset_N``).

The lag and the averaging are linear, causal and time invariant: applied to the model force and, the same way,
to each column of its Jacobian. Between samples the input is taken as linear (first-order hold), which makes
both exact for piecewise-linear force: the lag is y_n = a y_{n-1} + b0 x_n + b1 x_{n-1}, a = exp(-dt/tau),
b0 = 1 - tau (1 - a) / dt, b1 = tau (1 - a) / dt - a; the averaging an FIR of the hat function's integral.
The sensor starts settled (y_0 = x_0). numpy/scipy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter, lfilter_zi

MAX_DRIFT_ORDER = 3


@dataclass
class Sensor:
    lag_s: float = 0.0          # first-order time constant, s
    window_s: float = 0.0       # averaging window of each sample (integrating ADC), s
    drift_order: int = 0        # per-session polynomial order of the offset drift (0: constant offset only)
    source: dict = field(default_factory=dict)   # "lag_s" / "window_s" / "drift_order" -> where it came from
    fitted: list = field(default_factory=list)   # of "lag_s", "window_s": fitted (log_sensor_<key>) from these starts

    @property
    def is_identity(self) -> bool:
        return self.lag_s <= 0 and self.window_s <= 0 and self.drift_order <= 0

    @property
    def filters(self) -> bool:
        return self.lag_s > 0 or self.window_s > 0 or bool(self.fitted)

    def to_dict(self) -> dict:
        return {"lag_s": self.lag_s, "window_s": self.window_s, "drift_order": self.drift_order,
                "source": dict(self.source), "fitted": list(self.fitted)}


def lag_coefficients(dt: float, tau: float) -> tuple[float, float, float]:
    """(b0, b1, a) of the first-order-hold discretisation of 1 / (1 + s tau) at sample interval dt."""
    a = math.exp(-dt / tau)
    g = tau * (1.0 - a) / dt
    return 1.0 - g, g - a, a


def _hat_integral(u):
    """Antiderivative of the hat function max(0, 1 - |u|), 0 at u = -1."""
    u = np.asarray(u, dtype=np.float64)
    return np.where(u < -1, 0.0, np.where(u < 0, (u + 1) ** 2 / 2, np.where(u < 1, 1 - (1 - u) ** 2 / 2, 1.0)))


MAX_WINDOW_SAMPLES = 1.0e4   # an averaging window longer than this many sample intervals is refused


def window_taps(dt: float, window: float) -> np.ndarray:
    """FIR taps h_k (k = 0..K) with y_n = sum_k h_k x_{n-k}: the mean over [t_n - window, t_n] of the linear
    interpolation of the samples. Sums to 1."""
    q = window / dt
    if not q <= MAX_WINDOW_SAMPLES:   # a trial step of the fit far out (or a window declared in ms as s)
        from vascsim.core.errors import InputError

        raise InputError(f"a sample-averaging window of {window:.3g} s is {q:.3g} sample intervals: beyond any "
                         "sensor's", field="sensor_window_s")
    K = int(math.ceil(q)) + 1
    k = np.arange(K + 1)
    # x(t_n - s) = sum_k x_{n-k} hat(s/dt - k); mean over s in [0, window]
    h = (_hat_integral(q - k) - _hat_integral(-k.astype(float))) / q
    return h / h.sum()


def apply_filter(x: np.ndarray, dt: float, lag_s: float = 0.0, window_s: float = 0.0, axis: int = 0,
                 every: int = 1) -> np.ndarray:
    """The sensor's lag and averaging applied along ``axis`` (default 0) of x; causal, settled at the first
    value. ``every`` > 1: only the outputs at indices every - 1, 2 every - 1, ... (the samples of a signal given
    at ``every`` points per sample interval; dt is then the fine interval)."""
    y = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    if y.shape[0] == 0 or not dt > 0:
        return np.moveaxis(y[every - 1::every].copy(), 0, axis)
    if lag_s > 0:
        b0, b1, a = lag_coefficients(dt, lag_s)
        b, aa = np.array([b0, b1]), np.array([1.0, -a])
        zi = lfilter_zi(b, aa)
        zi = zi.reshape((1,) + (1,) * (y.ndim - 1)) * y[:1]
        y, _ = lfilter(b, aa, y, axis=0, zi=zi)
    if window_s > 0:     # the FIR at the outputs asked for only; before the first value, the first value
        h = window_taps(dt, window_s)
        idx = np.arange(every - 1, y.shape[0], every)
        acc = h[0] * y[idx]
        for k in range(1, h.size):
            acc += h[k] * y[np.maximum(idx - k, 0)]
        y = acc
    elif every > 1:
        y = y[every - 1::every]
    return np.moveaxis(y, 0, axis)


def filter_adjoint(g: np.ndarray, dt: float, lag_s: float = 0.0, window_s: float = 0.0) -> np.ndarray:
    """The transpose of ``apply_filter`` (T,) or (T, k), for reverse-mode products: column by column of the
    filter's (T, T) matrix, which is built once (T up to a few thousand)."""
    g = np.asarray(g, dtype=np.float64)
    T = g.shape[0]
    M = apply_filter(np.eye(T), dt, lag_s, window_s)
    return M.T @ g


def legendre_basis(u: np.ndarray, order: int) -> np.ndarray:
    """(len(u), order) Legendre polynomials P_1..P_order at u in [-1, 1]."""
    cols = []
    p0, p1 = np.ones_like(u), u.copy()
    for k in range(1, order + 1):
        cols.append(p1)
        p0, p1 = p1, ((2 * k + 1) * u * p1 - k * p0) / (k + 1)
    return np.stack(cols, axis=-1) if cols else np.zeros(u.shape + (0,))


def drift_basis(time_s: np.ndarray, mask: np.ndarray, session: np.ndarray, order: int) -> np.ndarray:
    """(B, T, S * order) drift columns: column s * order + k - 1 is P_k of session s's normalised time
    (its samples' time range mapped to [-1, 1]) on the insertions of session s, 0 elsewhere."""
    B, T = time_s.shape
    sessions = np.unique(session)
    S = sessions.size
    out = np.zeros((B, T, S * order))
    if order <= 0:
        return out
    for si, s in enumerate(sessions):
        rows = np.flatnonzero(session == s)
        t = time_s[rows][mask[rows]]
        lo, hi = float(t.min()), float(t.max())
        span = hi - lo if hi > lo else 1.0
        u = np.clip(2 * (time_s[rows] - lo) / span - 1, -1, 1)
        out[rows, :, si * order:(si + 1) * order] = legendre_basis(u, order) * mask[rows][..., None]
    return out


def sample_interval(time_s: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(B,) median sample interval of each insertion (s); 0 where it has fewer than 2 samples."""
    out = np.zeros(time_s.shape[0])
    for b in range(time_s.shape[0]):
        t = time_s[b, mask[b]]
        if t.size > 1:
            d = np.diff(t)
            d = d[d > 0]
            out[b] = float(np.median(d)) if d.size else 0.0
    return out


def declared_sensor(meta: dict) -> dict:
    """sensor_lag_s / sensor_window_s declared in a session's metadata (or a "sensor" object with lag_s /
    window_s), NaN if not declared."""
    out = {"lag_s": math.nan, "window_s": math.nan}
    sub = meta.get("sensor") if isinstance(meta.get("sensor"), dict) else {}
    for key, names in (("lag_s", ("sensor_lag_s",)), ("window_s", ("sensor_window_s", "adc_window_s"))):
        for src, ks in ((meta, names), (sub, (key,) + names)):
            for k in ks:
                if k in src:
                    try:
                        v = float(src[k])
                    except (TypeError, ValueError):
                        continue
                    if math.isfinite(v) and v >= 0:
                        out[key] = v
    return out
