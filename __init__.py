"""vascsim: a simulator for vascular interventional surgery training (every quantity in SI units).

The public API (docs/api.md), loaded lazily so that ``import vascsim`` stays light::

    import vascsim
    vessel = vascsim.build_vessel("paper.stl", units="m")           # mesh -> VesselModel (30 segments)
    t, depth, f = vascsim.simulate(vessel, profile="strokes", batch=8, steps=1000)
    vascsim.synth_sessions(vessel, vascsim.Params(), "sessions/")    # sessions with a sensor model
    cal = vascsim.calibrate(vessel, "sessions/*.csv")                # viscosity and radii, 95% intervals
    cal.save("model.json"); cal.plot("report/")

Stages (one direction of imports): ``core`` (numpy only) <- ``geometry`` / ``kernels`` <- ``calib``;
``core`` <- ``runtime``; ``core`` <- ``hardware``.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> (module, attribute): resolved on first use
_API = {
    # vessels
    "VesselModel": ("vascsim.core.vessel", "VesselModel"),
    "build_vessel": ("vascsim.api", "build_vessel"),
    "synth_vessel": ("vascsim.geometry.synth", "synth_vessel"),
    "load_vessel": ("vascsim.api", "load_vessel"),
    # parameters and models
    "Params": ("vascsim.core.params", "Params"),
    "load_params": ("vascsim.api", "load_params"),
    "CalibratedModel": ("vascsim.core.modelfile", "CalibratedModel"),
    "load_model": ("vascsim.api", "load_model"),
    # simulation
    "Simulator": ("vascsim.kernels.simulator", "Simulator"),
    "Forces": ("vascsim.kernels.simulator", "Forces"),
    "motion_batch": ("vascsim.kernels.simulator", "motion_batch"),
    "simulate": ("vascsim.api", "simulate"),
    # sessions
    "Session": ("vascsim.core.session", "Session"),
    "read_session": ("vascsim.core.session", "read_session"),
    "write_session": ("vascsim.core.session", "write_session"),
    "SessionWriter": ("vascsim.core.session", "SessionWriter"),
    "synth_sessions": ("vascsim.calib.synth", "synth_sessions"),
    "load_sessions": ("vascsim.api", "load_sessions"),
    # calibration
    "calibrate": ("vascsim.api", "calibrate"),
    "calibrate_many": ("vascsim.api", "calibrate_many"),
    "Calibration": ("vascsim.api", "Calibration"),
    "write_plots": ("vascsim.calib.plots", "write_plots"),
    # views and errors
    "view": ("vascsim.api", "view"),
    "InputError": ("vascsim.core.errors", "InputError"),
}

__all__ = ["__version__", *_API]



def __getattr__(name: str):
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'vascsim' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    if module == "vascsim.kernels.simulator":
        from vascsim._env import init_warp

        init_warp()  # quiet: no banner, no module-load lines, no no-GPU warning (unless VASCSIM_VERBOSE=1)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
