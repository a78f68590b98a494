"""Calibration: fit viscosity and per-segment radius corrections to recorded forces (torch or JAX).

Names are imported on first use, so that ``vascsim.calib.batched`` (numpy + warp) imports where SciPy is absent.
"""

_NAMES = {"Dataset": "vascsim.calib.data", "load_sessions": "vascsim.calib.data", "FitResult": "vascsim.calib.fit",
          "calibrate": "vascsim.calib.fit"}

__all__ = list(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        import importlib

        return getattr(importlib.import_module(_NAMES[name]), name)
    raise AttributeError(f"module 'vascsim.calib' has no attribute {name!r}")
