"""Calibration: fit viscosity and per-segment radius corrections to recorded forces (torch or JAX)."""

from vascsim.calib.data import Dataset, load_sessions
from vascsim.calib.fit import FitResult, calibrate

__all__ = ["Dataset", "load_sessions", "FitResult", "calibrate"]
