"""One-call helpers of the public API (docs/api.md), and the one place each pipeline is assembled: the CLI,
the demo and the examples call these. Everything is in SI units. Heavy libraries (Warp, torch, JAX) are
imported only when a helper runs.

Long calls report progress (``progress``): ``True`` (the default) prints a line on stderr for every phase that
takes more than a second, then a line every few seconds while it runs; ``False`` is silent; a callable
receives each line (a str) instead."""

from __future__ import annotations

import contextlib
import glob
import json
import math
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vascsim.core.errors import InputError


# ---- progress ---------------------------------------------------------------------------------------------
class _Tap:
    """sys.stderr while a phase runs: forwards everything and notes when something was last written."""

    def __init__(self, stream, progress):
        self._stream, self._progress = stream, progress

    def write(self, s):
        if s.strip():
            self._progress.last_output = time.monotonic()
        return self._stream.write(s)

    def __getattr__(self, name):
        return getattr(self._stream, name)


class Progress:
    """Progress lines of long phases. ``sink``: True (stderr), False/None (silent) or a callable(str).

    ``with progress.phase("fitting"):`` says ``fitting ...`` once the phase has run ``after_s`` seconds with
    nothing else printed, then ``fitting: still running (N s)`` every ``every_s`` seconds of silence, and
    ``fitting: done in N s`` at the end when it said anything."""

    def __init__(self, sink=True, after_s: float = 1.0, every_s: float = 5.0):
        if isinstance(sink, Progress):
            sink = sink.sink
        self.sink = sink
        self.after_s, self.every_s = after_s, every_s
        self.last_output = time.monotonic()

    @property
    def on(self) -> bool:
        return bool(self.sink)

    def say(self, msg: str) -> None:
        if not self.sink:
            return
        if callable(self.sink):
            self.sink(msg)
        else:
            stream = sys.stderr._stream if isinstance(sys.stderr, _Tap) else sys.stderr
            print(msg, file=stream, flush=True)
        self.last_output = time.monotonic()

    @contextlib.contextmanager
    def phase(self, name: str):
        if not self.sink:
            yield
            return
        t0 = time.monotonic()
        self.last_output = t0
        said = [False]
        stop = threading.Event()

        def beat():
            nxt = self.after_s
            while not stop.wait(0.2):
                quiet = time.monotonic() - self.last_output
                if quiet >= nxt:
                    el = time.monotonic() - t0
                    self.say(f"{name} ..." if not said[0] else f"{name}: still running ({el:.0f} s)")
                    said[0] = True
                    nxt = self.every_s

        tap = None
        if self.sink is True and not isinstance(sys.stderr, _Tap):
            tap = sys.stderr = _Tap(sys.stderr, self)
        th = threading.Thread(target=beat, daemon=True)
        th.start()
        ok = False
        try:
            yield
            ok = True
        finally:
            stop.set()
            th.join()
            if tap is not None and sys.stderr is tap:
                sys.stderr = tap._stream
            if said[0] and ok:  # a failure says why itself
                self.say(f"{name}: done in {time.monotonic() - t0:.1f} s")


def _init_warp():
    import vascsim.kernels.simulator  # noqa: F401  (sets Warp's log level)
    from vascsim._env import init_warp

    init_warp()


# ---- argument names: CLI flags in errors raised below the API, API names for API callers ------------------
_API_NAMES = {"--data": "sessions", "--fit": "fit", "--fix": "fix", "--mode": "mode", "--backend": "backend",
              "--method": "method", "--starts": "starts", "--smoothness": "smoothness", "--robust": "robust",
              "--radius-accuracy": "radius_accuracy", "--shear-uncertainty": "shear_uncertainty",
              "--max-evaluations": "max_evaluations", "--device": "device", "--params": "params",
              "--vessel": "vessel", "--out": "path", "--report": "out_dir", "--profile": "profile",
              "--batch": "batch", "--steps": "steps", "--dt-s": "dt_s", "--trajectory": "trajectory",
              "--overwrite": "overwrite=True", "--segments": "segment_count", "--units": "units", "--save": "save",
              "--web": "web", "--web-port": "web_port", "--port": "grpc_port", "--insertion": "insertion",
              "--segment-length-m": "segment_length_m", "--from": "start", "--to": "end"}


def _api_text(s: str) -> str:
    """Rewrite the CLI flags named in a message as the API's argument names."""
    return re.sub(r"--[a-z][a-z0-9-]*", lambda m: _API_NAMES.get(m.group(0), m.group(0)), s)


@contextlib.contextmanager
def _api_names():
    """Errors raised inside name the API's arguments (``radius_accuracy``) instead of the CLI's flags."""
    try:
        yield
    except InputError as e:
        raise InputError(_api_text(e.message), file=e.file, line=e.line,
                         field=_API_NAMES.get(e.field, e.field) if e.field else None) from None
    except Exception as e:
        if type(e).__name__ != "FitError":
            raise
        raise type(e)(_api_text(str(e))) from None


def _choice(value, choices, name):
    if value not in choices:
        raise InputError(f"{value!r} is not one of {', '.join(map(str, choices))}", field=name)


def _positive_int(value, name, minimum=1):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InputError(f"must be an integer >= {minimum}, not {value!r}", field=name)


def _finite_number(value, name, minimum=None):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value) \
            or (minimum is not None and value < minimum):
        raise InputError(f"must be a finite number{'' if minimum is None else f' >= {minimum:g}'}, not {value!r}",
                         field=name)


def finite_json(x):
    """A copy of a JSON-able document with every non-finite float (NaN, inf) replaced by None: vascsim never
    writes non-finite JSON (a value that is undefined is null)."""
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_json(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return finite_json(x.tolist())
    return x


def _scrub(d: dict) -> None:
    """finite_json in place (a dict the model file or the report will carry)."""
    clean = finite_json(d)
    d.clear()
    d.update(clean)


def check_writable(path, overwrite: bool, field: str = "--out", suffixes=None, folder=False) -> Path:
    """``path`` may be written: the right suffix, and not an existing output unless ``overwrite``
    (a folder counts as existing output when it holds files). Raises InputError naming ``field``."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise InputError(f"{p} must end in {' or '.join(suffixes)}", field=field)
    if overwrite:
        return p
    if folder:
        if p.is_file():
            raise InputError(f"{p} is a file, not a folder", field=field)
        if p.is_dir() and any(p.iterdir()):
            raise InputError(f"{p} exists and holds files; pass --overwrite to replace them", field=field)
    elif p.exists():
        raise InputError(f"{p} exists; pass --overwrite to replace it", field=field)
    return p


# ---- loading ------------------------------------------------------------------------------------------------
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


def session_files(paths) -> list[str]:
    """Paths or glob patterns -> files (a pattern that matches nothing is kept, so that reading it names it)."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    files = []
    for p in paths:
        hits = sorted(glob.glob(str(p)))
        files += hits if hits else [str(p)]
    return files


def load_sessions(paths, force_column=None, force_gain=None):
    """Session files (paths or glob patterns; CSV or Parquet) -> Dataset of padded (B, T) arrays, one row per
    insertion: depth_m, velocity_m_s, angle_rad, force_N, time_s and mask (a real sample); ``force_column``:
    another column as the force (divided by the haptic gain ``force_gain`` or the recording's)."""
    from vascsim.calib.data import load_sessions as _load

    return _load(session_files(paths), force_column=force_column, force_gain=force_gain)


def build_vessel(mesh, *, units=None, segment_count=30, segment_length_m=None, start=None, end=None,
                 progress=True, **options):
    """Surface mesh (STL/OBJ/PLY/VTP/VTK) or label volume -> VesselModel along one route (docs/geometry.md):
    ``geometry.build.build_vessel`` with progress on stderr while it runs (``progress``: True, False or a
    callable(str)); ``options``: its other keywords (refine_iterations, name)."""
    from vascsim.geometry.build import build_vessel as _build

    with _api_names(), Progress(progress).phase(f"building the vessel from {Path(str(mesh)).name}"):
        return _build(mesh, units=units, segment_count=segment_count, segment_length_m=segment_length_m,
                      start=start, end=end, **options)


# ---- simulation ---------------------------------------------------------------------------------------------
def simulate(vessel, params=None, *, profile="push", batch=16, steps=2000, dt_s=1e-3, mode="paper", seed=0,
             device=None, progress=True):
    """Run ``batch`` generated insertions of ``steps`` steps (``dt_s`` s each) through the Warp kernels.

    ``vessel``: VesselModel or vessel.json path; ``params``: Params, dict, params.json or None (defaults);
    ``profile``: push, strokes, rotate or random. Returns ``(time_s, depth_m, forces)``: time_s (T,) in s,
    depth_m (B, T) in m and a ``Forces`` whose arrays (B, T) hold ``force_N`` (positive resists insertion),
    ``drag_N``, ``shear_N``, ``contact_N``, ``segment`` (0-based; -1 outside the route) and more.
    """
    with _api_names():
        return run_simulation(vessel, params, profile=profile, batch=batch, steps=steps, dt_s=dt_s, mode=mode, seed=seed,
                              device=device, progress=progress)


def run_simulation(vessel, params=None, *, profile="push", batch=16, steps=2000, dt_s=1e-3, mode="paper", seed=0,
                   device=None, progress=True):
    """:func:`simulate` with the CLI's flag names in its errors (what ``vascsim simulate`` calls)."""
    _choice(profile, ("push", "strokes", "rotate", "random"), "--profile")
    _choice(mode, ("paper", "physical"), "--mode")
    _positive_int(batch, "--batch")
    _positive_int(steps, "--steps", 2)
    _finite_number(dt_s, "--dt-s")
    if dt_s <= 0:
        raise InputError(f"must be positive, not {dt_s!r}", field="--dt-s")
    _init_warp()
    from vascsim.kernels.simulator import Simulator, motion_batch

    prog = Progress(progress)
    v = _vessel(vessel)
    sim = Simulator(v, _params(params), mode, device=device)
    depth, angle = motion_batch(profile, batch, steps, dt_s, v, seed=seed)
    with prog.phase(f"simulating {batch} x {steps} steps"):
        f = sim.rollout(depth, None, angle, dt_s=dt_s)
    return np.arange(steps) * dt_s, depth, f


def simulate_session(vessel, session, params=None, *, mode="paper", device=None, progress=True):
    """Replay a recorded trajectory (a Session or a session file: time_s, depth_m[, angle_rad,
    velocity_m_s]) through the kernels. Returns ``(time_s, depth_m, forces, insertion_id)``, each (1, N)."""
    from vascsim.core.session import Session, read_session

    with _api_names():
        _init_warp()
        from vascsim.kernels.simulator import Simulator

        s = session if isinstance(session, Session) else read_session(session, require_force=False)
        v = _vessel(vessel)
        sim = Simulator(v, _params(params), mode, device=device)
        d = s.depth_m[None, :]
        with Progress(progress).phase(f"simulating {len(s)} samples"):
            f = sim.rollout(d, s.velocity()[None, :], None if s.angle_rad is None else s.angle_rad[None, :])
        ids = (s.insertion_id if s.insertion_id is not None else np.zeros(len(s), dtype=np.int64))[None, :]
        return s.time_s[None, :], d, f, ids


NPZ_FORMAT = "vascsim.forces"


def forces_npz(time_s, depth_m, forces, *, vessel=None, params=None, mode=None, dt_s=None, profile=None,
               **provenance) -> dict:
    """The arrays of forces.npz (docs/formats.md), each (B, T): time_s, depth_m, every output of the
    simulator, with its bit field ``flags`` split into named boolean arrays; and its provenance, so that the
    file opens on its own: ``provenance_json`` (a JSON string: format, vessel_sha256, mode, params, dt_s,
    profile and any ``provenance`` keyword) and ``vessel_json`` (the vessel.json document) when ``vessel`` is
    given. Both are plain unicode arrays (np.load with allow_pickle=False reads them)."""
    out = {"time_s": np.ascontiguousarray(np.broadcast_to(time_s, depth_m.shape)), "depth_m": depth_m}
    for k, v in forces.as_dict().items():
        if k == "flags":
            out["outside_route"] = (v & 1) != 0
            out["wall_contact"] = (v & 2) != 0
            out["reynolds_out_of_range"] = (v & 4) != 0
        else:
            out[k] = v
    prov = {"format": NPZ_FORMAT, "version": 1, "mode": mode, "dt_s": dt_s, "profile": profile, **provenance}
    if params is not None:
        prov["params"] = _params(params).to_dict()
    if vessel is not None:
        from vascsim.core.hashing import HASH_KEY

        vdoc = _vessel(vessel).to_dict()
        prov["vessel_sha256"] = vdoc.get(HASH_KEY)
        prov["vessel_name"] = vdoc.get("name")
        out["vessel_json"] = np.array(json.dumps(vdoc, allow_nan=False))
    out["provenance_json"] = np.array(json.dumps(finite_json(prov), allow_nan=False))
    return out


def save_forces(path, time_s, depth_m, forces, *, overwrite=False, **provenance) -> Path:
    """Write forces.npz (see :func:`forces_npz`; ``provenance``: its keywords); refuses to replace a file
    unless ``overwrite``."""
    p = check_writable(path, overwrite, "--out", (".npz",))
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp.npz")
    np.savez_compressed(tmp, **forces_npz(time_s, depth_m, forces, **provenance))
    tmp.replace(p)
    return p


# ---- calibration --------------------------------------------------------------------------------------------
MIN_SAMPLES_PER_PARAMETER = 10
MIN_DOF = 30


def check_data_sufficiency(problem) -> None:
    """Enough samples to fit ``problem``'s parameters (before any fitting): at least
    MIN_SAMPLES_PER_PARAMETER samples per parameter and MIN_DOF degrees of freedom, finite forces and depths,
    and a tip that passes through the route. Raises InputError (naming the files) with what to do."""
    d = problem.data
    m = int(d.sample_count)
    n = len(problem.names)
    files = ", ".join(str(f) for f in d.files[:3]) + (" ..." if len(d.files) > 3 else "")
    need = max(MIN_SAMPLES_PER_PARAMETER * n, n + MIN_DOF)
    if n == 0:
        raise InputError(f"nothing to fit (every parameter is held or not seen by the data: "
                         f"{'; '.join(f'{k}: {v}' for k, v in list(problem.not_identifiable.items())[:3])})",
                         file=files)
    if m < need:
        raise InputError(f"{m} samples for {n} parameters: too few to fit (need at least {need}: "
                         f"{MIN_SAMPLES_PER_PARAMETER} per parameter and {MIN_DOF} to spare); record longer "
                         "sessions or fit fewer parameters (--fit, --fix)", file=files)
    f = d.force_N[d.mask]
    z = d.depth_m[d.mask]
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(z))):
        raise InputError("non-finite force_N or depth_m values", file=files)
    inside = (z >= 0) & (z <= problem.vessel.route_length_m)
    if inside.sum() < need:
        raise InputError(f"{int(inside.sum())} of {m} samples lie on the route (0..{problem.vessel.route_length_m:.4g} m): "
                         f"too few to fit {n} parameters (is depth_m in metres, from the route's start?)",
                         file=files)


def _hint(res, flag: str) -> str:
    return (res.hint or "").replace("max_iterations", flag)


def _met_tolerance(res) -> bool:
    """The solver's own verdict on its final polish: scipy's messages end "... condition is satisfied." when
    a tolerance was met (status > 0) and "The maximum number of function evaluations is exceeded." when not."""
    return bool(res.converged) or "condition is satisfied" in str(res.message)


@dataclass
class Calibration:
    """What :func:`calibrate` returns: the ``problem`` (vessel, start params, data), the ``result``
    (FitResult: estimates with std errors and 95% intervals, correlation, convergence), the ``model``
    (CalibratedModel, ready to save or serve), the session ``files`` and the ``notes`` about the data."""

    problem: object
    result: object
    model: object
    files: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def estimates(self) -> dict:
        """name (SI, e.g. ``viscosity_Pa_s``, ``radius_m[3]``) -> {estimate, std_error, ci95}."""
        return self.result.estimates

    @property
    def converged(self) -> bool:
        """The solver met its tolerance (False: it stopped at its evaluation limit; see ``hint``)."""
        return bool(self.result.converged)

    @property
    def hint(self) -> str:
        """What to change when the fit did not converge (API argument names)."""
        return _api_text(_hint(self.result, "max_evaluations"))

    def save(self, path, overwrite=False) -> Path:
        """Write the model.json; refuses to replace a file unless ``overwrite``."""
        p = check_writable(path, overwrite, "path")
        self.model.save(p)
        return p

    def write_report(self, out_dir, truth=None, *, overwrite=False, model_path=None, vessel_path=None,
                     params_path=None, progress=True) -> Path:
        """report.md, report.json and the plots into ``out_dir`` (docs/formats.md); refuses a folder that
        holds files unless ``overwrite``; ``truth``: a truth.json dict or path."""
        from vascsim.calib.report import write_report

        check_writable(out_dir, overwrite, "out_dir", folder=True)
        with Progress(progress).phase("writing the report (plots, protocol proposals)"):
            return write_report(self.problem, self.result, self.model, out_dir, _truth(truth),
                                model_path=model_path, vessel_path=vessel_path, params_path=params_path)

    def plot(self, out_dir, truth=None, progress=True) -> list[Path]:
        """Write the report plots (calib/plots.py) into ``out_dir``; ``truth``: a truth.json dict or path."""
        from vascsim.calib.plots import write_plots

        with Progress(progress).phase("writing the plots"):
            return write_plots(self.problem, self.result, out_dir, _truth(truth))

    def summary(self, truth=None) -> dict:
        """The fit as one JSON-able document (finite numbers or null): convergence, each scalar parameter and
        radius with its estimate, std error and 95% interval (or why it is held), the diagnostics' flags and
        likely causes, and (with a ``truth``) the radius errors against it."""
        from vascsim.calib.report import baseline_errors

        res, pb = self.result, self.problem
        dg = res.diagnostics or {}
        rb = dg.get("robust", {})
        doc = {"format": "vascsim.calibration_summary", "converged": bool(res.converged),
               "message": str(res.message), "hint": _hint(res, "--max-evaluations") if not res.converged else "",
               "seconds": res.seconds, "samples": int(pb.data.sample_count), "files": [str(f) for f in self.files],
               "backend": res.backend, "fitted": list(pb.fit), "parameters": {}, "radii": {},
               "not_identifiable": dict(res.not_identifiable), "condition_number": res.condition_number,
               "residual_std_N": res.residual_std_N, "dof": res.dof,
               "robust": {k: rb.get(k) for k in ("method", "why", "down_weighted", "samples") if k in rb},
               "flags": list(dg.get("flags", [])), "likely_causes": list(dg.get("likely_causes", [])),
               "notes": list(self.notes)}
        for p, st in res.by_param():
            row = {"estimate": st["estimate"], "std_error": st.get("std_error"), "ci95": st.get("ci95"),
                   "identifiable": bool(st.get("identifiable")), "held_at_prior": bool(st.get("held_at_prior")),
                   "reason": st.get("reason", "")}
            if p.kind == "radius":
                doc["radii"][str(p.segment)] = row
            else:
                doc["parameters"][p.key] = row
        t = _truth(truth)
        if t is not None:
            be = baseline_errors(pb, res, t)
            if be:
                doc["truth"] = be
        return finite_json(doc)

    def table(self) -> str:
        """The estimates as a text table (one row per parameter; radii in mm), for stdout."""
        def g(x, scale=1.0):
            return f"{x * scale:.6g}" if isinstance(x, (int, float)) and math.isfinite(x) else "-"

        rows = [f"{'parameter':<22} {'estimate':>12} {'std_error':>12} {'ci95_low':>12} {'ci95_high':>12}  status"]
        for p, st in self.result.by_param():
            scale, name = (1e3, f"radius_mm[{p.segment}]") if p.kind == "radius" else (1.0, p.key)
            ci = st.get("ci95") or [None, None]
            status = ("fitted" if st.get("identifiable")
                      else f"HELD AT THE PRIOR (not fitted): {st.get('reason') or 'not identifiable'}")
            rows.append(f"{name:<22} {g(st['estimate'], scale):>12} {g(st.get('std_error'), scale):>12} "
                        f"{g(ci[0], scale):>12} {g(ci[1], scale):>12}  {status}")
        res = self.result
        rows.append(f"{'converged' if res.converged else 'NOT converged'}: {res.message}; residual sd "
                    f"{g(res.residual_std_N)} N, {res.dof} dof, {res.seconds:.1f} s")
        return "\n".join(rows)


def _truth(truth):
    if isinstance(truth, (str, Path)):
        from vascsim.core.jsonio import read_json

        return read_json(truth)
    return truth


def run_calibration(vessel, sessions, params=None, *, fit="auto", fix=(), mode="paper", backend="torch",
                    method="lm", starts=8, smoothness=0.0, robust="auto", radius_accuracy=0.05,
                    shear_uncertainty=0.0, max_evaluations=200, device="cpu", progress=True, prior=None,
                    sensor=None, force_column=None, force_gain=None) -> Calibration:
    """:func:`calibrate` with the CLI's flag names in its errors (what ``vascsim calibrate`` calls)."""
    from vascsim.calib.data import Dataset
    from vascsim.calib.problem import Problem, parse_groups

    _choice(mode, ("paper", "physical"), "--mode")
    _choice(backend, ("torch", "jax"), "--backend")
    _choice(method, ("lm", "adam"), "--method")
    _choice(robust, ("auto", "huber", "off"), "--robust")
    _positive_int(starts, "--starts")
    _positive_int(max_evaluations, "--max-evaluations")
    _finite_number(smoothness, "--smoothness", 0.0)
    _finite_number(shear_uncertainty, "--shear-uncertainty", 0.0)
    _finite_number(radius_accuracy, "--radius-accuracy")
    prog = Progress(progress)
    _init_warp()
    from vascsim.calib.fit import calibrate as _fit
    from vascsim.calib.report import calibrated_model

    if isinstance(sessions, Dataset):
        data, files = sessions, list(sessions.files)
    else:
        files = session_files(sessions)
        with prog.phase(f"reading {len(files)} session files"):
            from vascsim.calib.data import load_sessions as _load

            data = _load(files, force_column=force_column, force_gain=force_gain)
    notes = list(data.warnings)
    for w in data.warnings:
        prog.say(f"note: {w}")
    if isinstance(prior, Calibration):
        prior = prior.model
    pb = Problem(_vessel(vessel), _params(params), data, mode=mode, fit=parse_groups(fit), fix=parse_groups(fix),
                 smoothness=smoothness, device=device, prior=prior, sensor=sensor)
    for note in pb.notes:
        prog.say(f"note: {note}")
    notes += list(pb.notes)
    check_data_sufficiency(pb)
    prog.say(f"calibrating {', '.join(pb.fit)} on {data.sample_count} samples from {len(files)} files "
             f"({len(pb.names)} parameters, backend {backend}, {starts} starts"
             + (", wall contact in the data" if pb.contact["in_data"] else "") + ")")
    with prog.phase("fitting"):
        res = _fit(pb, backend=backend, method=method, starts=starts, max_iterations=max_evaluations,
                   progress=prog.sink is True, shear_uncertainty=shear_uncertainty, robust=robust,
                   radius_accuracy=radius_accuracy)
    if not res.converged and _met_tolerance(res):
        res.diagnostics["convergence_note"] = (f"an earlier stage stopped at its evaluation limit, the final polish "
                                               f"met its tolerance ({res.message})")
        res.converged = True
        res.hint = ""
    _scrub(res.diagnostics)
    try:
        model = calibrated_model(pb, res)
    except InputError as e:   # an estimate outside the plausible bounds (core/bounds.py): the fit's, not the input's
        from vascsim.calib.fit import FitError

        raise FitError(f"the fit ended outside the plausible range ({e.field}: {e.message}); fit fewer parameters "
                       "(--fit, --fix), start nearer (--params) or check the recording's units") from None
    if model.fit:
        _scrub(model.fit)
    return Calibration(pb, res, model, files, notes)


def calibrate(vessel, sessions, params=None, *, fit="auto", fix=(), mode="paper", backend="torch", method="lm",
              starts=8, smoothness=0.0, robust="auto", radius_accuracy=0.05, shear_uncertainty=0.0,
              max_evaluations=200, device="cpu", progress=True, prior=None, sensor=None,
              force_column=None, force_gain=None) -> Calibration:
    """Fit viscosity and per-segment radius corrections (and the sensor offset, contact and more) to recorded
    forces in one call, with the same defaults as `vascsim calibrate` (docs/calibration.md).

    ``vessel``: VesselModel or vessel.json; ``sessions``: session file paths or globs, or a Dataset;
    ``params``: starting and fixed values (Params, dict, params.json or None); ``fit`` / ``fix``: parameter groups
    (comma string or sequence; "auto": viscosity, radii, offset, plus contact stiffness and friction when the data
    hold contact); ``robust``: "auto" | "huber" | "off"; ``radius_accuracy``: the mesh's relative radius accuracy
    (1 sd); ``shear_uncertainty``: relative 1-sd uncertainty of the shear coefficient carried into the intervals;
    ``progress``: True (stderr), False or a callable(str). Too little data raises InputError before fitting.
    ``prior``: an earlier fit (model.json path, dict, CalibratedModel or Calibration) whose identified viscosity,
    shear coefficient, contact stiffness and friction become Gaussian priors; ``sensor``: {"lag_s", "window_s",
    "drift_order"} of the force sensor (default: the sessions' metadata, else estimated where the data call for it);
    ``force_column`` / ``force_gain``: fit another column (e.g. a console recording's ``sensor_force_N``) divided
    by the haptic gain.
    Returns a :class:`Calibration`. A fit that did not converge is returned with ``converged`` False (check it,
    and ``hint``); a fit that cannot proceed raises ``vascsim.calib.fit.FitError`` with the reason.
    """
    with _api_names():
        return run_calibration(vessel, sessions, params, fit=fit, fix=fix, mode=mode, backend=backend, method=method,
                               starts=starts, smoothness=smoothness, robust=robust, radius_accuracy=radius_accuracy,
                               shear_uncertainty=shear_uncertainty, max_evaluations=max_evaluations, device=device,
                               progress=progress, prior=prior, sensor=sensor, force_column=force_column,
                               force_gain=force_gain)


def calibrate_many(datasets, vessel, params=None, *, fit="auto", fix=(), mode="paper", backend="torch", method="lm",
                   starts=8, smoothness=0.0, robust="auto", radius_accuracy=0.05, shear_uncertainty=0.0,
                   max_evaluations=200, device="cpu", progress=False, batch=None) -> list:
    """Many independent calibrations at once, each as :func:`calibrate` would give it alone (its own starts,
    damping, convergence, holds and report); on a GPU their kernel work in one launch per round for all of them.

    ``datasets``: a list whose items are each a Dataset or session file paths/globs (one calibration each);
    ``vessel``: the one vessel they share (a batch shares the kernels' model: group datasets by vessel);
    ``params``: one starting parameter set for all, or a list with one per dataset; the other options as in
    :func:`calibrate`, for every fit; ``batch``: None batches the kernel work on a GPU and runs the fits one
    after another on a CPU (calib.batched.calibrate_many), True or False force either. Returns a list of
    :class:`Calibration` in order; a fit that cannot proceed gives its ``FitError`` (or ``InputError``) in its
    place.
    """
    from vascsim.calib.batched import calibrate_many as _many
    from vascsim.calib.data import Dataset
    from vascsim.calib.problem import Problem, parse_groups
    from vascsim.calib.report import calibrated_model

    v = _vessel(vessel)
    items = list(datasets)
    plist = list(params) if isinstance(params, (list, tuple)) else [params] * len(items)
    if len(plist) != len(items):
        from vascsim.core.errors import InputError

        raise InputError(f"{len(plist)} parameter sets for {len(items)} datasets", field="params")
    problems = []
    for ds, p in zip(items, plist):
        data = ds if isinstance(ds, Dataset) else load_sessions(ds)
        problems.append(Problem(v, _params(p), data, mode=mode, fit=parse_groups(fit), fix=parse_groups(fix),
                                smoothness=smoothness, device=device))
    results = _many(problems, backend=backend, method=method, starts=starts, max_iterations=max_evaluations,
                    progress=progress, shear_uncertainty=shear_uncertainty, robust=robust,
                    radius_accuracy=radius_accuracy, batch=batch)
    return [r if isinstance(r, BaseException) else Calibration(pb, r, calibrated_model(pb, r))
            for pb, r in zip(problems, results)]


def view(path, *, vessel=None, save=None, web=False, overwrite=False):
    """Open any vascsim file (or a .rrd) in a local rerun viewer with analytics off, or ``save`` a .rrd.
    Returns the saved path or None."""
    from vascsim.views.rerun_views import view_file

    with _api_names():
        return view_file(path, vessel_path=vessel, save=save, web=web, overwrite=overwrite)
