"""One-call helpers of the public API (docs/api.md); the classes they return are documented where they live.
Everything is in SI units. Heavy libraries (Warp, torch, JAX) are imported only when a helper runs."""

from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def _vessel(v):
    from vascsim.core.vessel import VesselModel

    return v if isinstance(v, VesselModel) else VesselModel.load(v)


def _params(p):
    from vascsim.core.params import Params

    if p is None:
        return Params()
    if isinstance(p, Params):
        return p
    if isinstance(p, dict):
        return Params.from_dict(p)
    return Params.load(p)


def load_vessel(path):
    """Read and verify a vessel.json -> VesselModel (segments' ``start_m``, ``length_m``, ``radius_m``, the
    centreline with its frames)."""
    from vascsim.core.vessel import VesselModel

    return VesselModel.load(path)


def load_model(path):
    """Read and verify a calibrated model.json -> CalibratedModel (vessel, params, haptic mapping, fit)."""
    from vascsim.core.modelfile import CalibratedModel

    return CalibratedModel.load(path)


def load_params(path_or_dict=None):
    """Params from a params.json path, a dict of SI values, or the defaults (None)."""
    return _params(path_or_dict)


def simulate(vessel, params=None, *, profile="push", batch=16, steps=2000, dt_s=1e-3, mode="paper", seed=0,
             device=None):
    """Run ``batch`` generated insertions of ``steps`` steps (``dt_s`` s each) through the Warp kernels.

    ``vessel``: VesselModel or vessel.json path; ``params``: Params, dict, params.json or None (defaults);
    ``profile``: push, strokes, rotate or random. Returns ``(time_s, depth_m, forces)``: time_s (T,) in s,
    depth_m (B, T) in m and a ``Forces`` whose arrays (B, T) hold ``force_N`` (positive resists insertion),
    ``drag_N``, ``shear_N``, ``contact_N``, ``segment`` (0-based; -1 outside the route) and more.
    """
    from vascsim import Simulator
    from vascsim.kernels.simulator import motion_batch

    v = _vessel(vessel)
    sim = Simulator(v, _params(params), mode, device=device)
    depth, angle = motion_batch(profile, batch, steps, dt_s, v, seed=seed)
    return np.arange(steps) * dt_s, depth, sim.rollout(depth, None, angle, dt_s=dt_s)


def load_sessions(paths, force_column=None, force_gain=None):
    """Session files (paths or glob patterns; CSV or Parquet) -> Dataset of padded (B, T) arrays, one row per
    insertion: depth_m, velocity_m_s, angle_rad, force_N, time_s and mask (a real sample); ``force_column``:
    another column as the force (divided by the haptic gain ``force_gain`` or the recording's)."""
    from vascsim.calib.data import load_sessions as _load

    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = []
    for p in paths:
        hits = sorted(glob.glob(str(p)))
        files += hits if hits else [str(p)]
    return _load(files, force_column=force_column, force_gain=force_gain)


@dataclass
class Calibration:
    """What :func:`calibrate` returns: the ``problem`` (vessel, start params, data), the ``result``
    (FitResult: estimates with std errors and 95% intervals, correlation, convergence) and the ``model``
    (CalibratedModel, ready to save or serve)."""

    problem: object
    result: object
    model: object

    @property
    def estimates(self) -> dict:
        """name (SI, e.g. ``viscosity_Pa_s``, ``radius_m[3]``) -> {estimate, std_error, ci95}."""
        return self.result.estimates

    @property
    def converged(self) -> bool:
        return bool(self.result.converged)

    def save(self, path) -> Path:
        """Write the model.json."""
        self.model.save(path)
        return Path(path)

    def plot(self, out_dir, truth=None) -> list[Path]:
        """Write the report plots (calib/plots.py) into ``out_dir``; ``truth``: a truth.json dict or path."""
        from vascsim.calib.plots import write_plots

        if isinstance(truth, (str, Path)):
            from vascsim.core.jsonio import read_json

            truth = read_json(truth)
        return write_plots(self.problem, self.result, out_dir, truth)


def calibrate(vessel, sessions, params=None, *, fit="auto", fix=(), mode="paper", backend="torch", method="lm",
              starts=8, smoothness=0.0, robust="auto", radius_accuracy=0.05, shear_uncertainty=0.0,
              max_evaluations=200, device="cpu", progress=False, prior=None, sensor=None,
              force_column=None, force_gain=None) -> Calibration:
    """Fit viscosity and per-segment radius corrections (and the sensor offset, contact and more) to recorded
    forces in one call, with the same defaults as `vascsim calibrate` (docs/calibration.md).

    ``vessel``: VesselModel or vessel.json; ``sessions``: session file paths or globs, or a Dataset;
    ``params``: starting and fixed values (Params, dict, params.json or None); ``fit`` / ``fix``: parameter groups
    (comma string or sequence; "auto": viscosity, radii, offset, plus contact stiffness and friction when the data
    hold contact); ``robust``: "auto" | "huber" | "off"; ``radius_accuracy``: the mesh's relative radius accuracy
    (1 sd); ``shear_uncertainty``: relative 1-sd uncertainty of the shear coefficient carried into the intervals;
    ``prior``: an earlier fit (model.json path, dict, CalibratedModel or Calibration) whose identified viscosity,
    shear coefficient, contact stiffness and friction become Gaussian priors; ``sensor``: {"lag_s", "window_s",
    "drift_order"} of the force sensor (default: the sessions' metadata, else estimated where the data call for it);
    ``force_column`` / ``force_gain``: fit another column (e.g. a console recording's ``sensor_force_N``) divided
    by the haptic gain.
    Returns a :class:`Calibration`. A fit that did not converge is returned with ``converged`` False (check it);
    a fit that cannot proceed raises ``vascsim.calib.fit.FitError`` with the reason.
    """
    from vascsim.calib.data import Dataset
    from vascsim.calib.fit import calibrate as _fit
    from vascsim.calib.problem import Problem, parse_groups
    from vascsim.calib.report import calibrated_model

    data = sessions if isinstance(sessions, Dataset) else load_sessions(sessions, force_column=force_column,
                                                                        force_gain=force_gain)
    if isinstance(prior, Calibration):
        prior = prior.model
    pb = Problem(_vessel(vessel), _params(params), data, mode=mode, fit=parse_groups(fit), fix=parse_groups(fix),
                 smoothness=smoothness, device=device, prior=prior, sensor=sensor)
    res = _fit(pb, backend=backend, method=method, starts=starts, max_iterations=max_evaluations, progress=progress,
               shear_uncertainty=shear_uncertainty, robust=robust, radius_accuracy=radius_accuracy)
    return Calibration(pb, res, calibrated_model(pb, res))


def view(path, *, vessel=None, save=None, web=False, overwrite=False):
    """Open any vascsim file (or a .rrd) in a local rerun viewer with analytics off, or ``save`` a .rrd.
    Returns the saved path or None."""
    from vascsim.views.rerun_views import view_file

    return view_file(path, vessel_path=vessel, save=save, web=web, overwrite=overwrite)
