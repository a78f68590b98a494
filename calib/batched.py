"""Many independent calibrations at once: each fit runs the whole of calib.fit.calibrate (its own starts,
damping, convergence, holds, intervals and diagnostics), and their kernel work is served together.

``calibrate_many(problems, batch=True, ...)`` runs each fit in a thread of its own. A fit's residual,
Gauss-Newton and parameter-set (multi-start, profile path) requests (calib/backends.py, Problem.batch_losses)
go to a ``Batcher``, whose server thread serves the pending requests once every running fit has asked (a fit
that is done no longer counts): all residual requests in ONE walking launch, all Gauss-Newton requests in ONE
launch and all parameter sets in ONE launch, each carrying only the fits that asked (Steps.block maps each set
to its fit's data block); each fit is woken alone when its answer is in. Every fit sees exactly the numbers it
would see alone, so each result equals its fit alone. The per-sample Jacobian of the diagnostics (rare) runs
on the fit's own problem. ``batch=None`` (default) batches on a GPU only: on a CPU the fits run one after
another (a CPU launch's arithmetic is the same either way; docs/scaling.md).

The datasets must share one vessel and mode (the kernels' static model); their parameters, fitted groups,
insertion counts and lengths may differ (shorter ones are padded with samples outside the route, weight 0).
``calibrate_batched`` is the plain least-squares form (no holds or intervals: every parameter free).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vascsim.core.errors import InputError
from vascsim.kernels.jacobian import chain_normal
from vascsim.kernels.walk import default_groups


def check_batch(problems) -> None:
    """One vessel and mode for all (the kernels' static model); a clear error naming the first that differs."""
    if not problems:
        raise InputError("no problems to calibrate", field="problems")
    p0 = problems[0]
    for k, pb in enumerate(problems):
        if pb.mode != p0.mode:
            raise InputError(f"problem {k}: mode {pb.mode!r} differs from {p0.mode!r}; batch one mode", field="mode")
        same = (pb.vessel is p0.vessel or (
            np.array_equal(pb.vessel.segment_edges_m, p0.vessel.segment_edges_m)
            and np.array_equal(pb.vessel.segment_radius_m, p0.vessel.segment_radius_m)
            and np.array_equal(pb.vessel.kappa_normal_1_m, p0.vessel.kappa_normal_1_m)
            and np.array_equal(pb.vessel.kappa_binormal_1_m, p0.vessel.kappa_binormal_1_m)))
        if not same:
            raise InputError(f"problem {k}: its vessel differs from problem 0's; one batch shares one vessel "
                             "(group the datasets by vessel)", field="vessel")
        if pb.params.viscosity_model != p0.params.viscosity_model:
            raise InputError(f"problem {k}: the problems mix viscosity models; batch one", field="viscosity_model")


class Batcher:
    """Serves the requests of K fits running in K threads (see the module docstring), one launch per kind.

    The server waits until every running fit has asked: under the GIL no fit computes while another does, so
    the wait costs nothing (NumPy work that releases the GIL aside), and the launch then carries them all. A
    fit that is done no longer counts, so one that asks far more than the others (a robust refit, profile
    intervals) is carried alone, at one fit's launch cost, once they are done. The data of all K problems sit
    on the device once, padded to the longest: [T, K * B] time-major."""

    def __init__(self, problems):
        check_batch(problems)
        self.problems = problems
        self.index = {id(pb): k for k, pb in enumerate(problems)}
        self.sim = problems[0].sim
        K = len(problems)
        self.Bm = max(pb.B for pb in problems)
        self.Tm = max(pb.T for pb in problems)
        host = [np.full((self.Tm, K * self.Bm), fill) for fill in (-1.0, 0.0, 0.0, 0.0)]
        for k, pb in enumerate(problems):
            _, arrays, _ = pb._host_steps()
            for h, a in zip(host, arrays[:4]):
                h[:pb.T, k * self.Bm:k * self.Bm + pb.B] = a
        self.d, self.v, self.a, self.f = (self.sim.array(h) for h in host)
        self.weight = self.sim.array(np.zeros((self.Tm, K * self.Bm)))
        # on a CPU the device array's numpy view is its memory: weights are written in place
        self.host_weight = self.weight.numpy() if not self.sim.device.is_cuda else np.zeros(self.weight.shape)
        self.cv = threading.Condition()
        self.events = [threading.Event() for _ in problems]
        self.pending: dict[int, tuple] = {}
        self.results: dict[int, object] = {}
        self.launches = {"forces": 0, "normal": 0, "sets": 0}
        self.served = 0          # requests served (launches * their sizes: launches / served is the batching)
        self.running: set[int] = set()
        self.stopped = False
        self.server = None

    # ---- what the fits ask (backends.Backend with problem._batcher set) --------------------------------
    def forces(self, pb, theta):
        return self._ask(pb, ("forces", theta))

    def normal(self, pb, theta, weight):
        return self._ask(pb, ("normal", theta, weight))

    def forces_of_sets(self, pb, rows, corrs):
        """Forces (P, B, T) of P parameter rows on pb's data (Problem.batch_losses: starts, profile paths)."""
        return self._ask(pb, ("sets", rows, corrs))

    # ---- the server ---------------------------------------------------------------------------------
    def start_server(self):
        self.server = threading.Thread(target=self._loop, daemon=True, name="vascsim-batcher")
        self.server.start()

    def start(self, k):
        with self.cv:
            self.running.add(k)

    def finish(self, k):
        """Fit k is done: the server no longer waits for its requests."""
        with self.cv:
            self.running.discard(k)
            self.cv.notify()

    def stop_server(self):
        with self.cv:
            self.stopped = True
            self.cv.notify_all()
        if self.server is not None:
            self.server.join()

    def _ask(self, pb, request):
        k = self.index[id(pb)]
        ev = self.events[k]
        with self.cv:
            if self.stopped:
                raise RuntimeError("the batch's server has stopped")
            self.pending[k] = request
            self.cv.notify()
        ev.wait()
        ev.clear()
        out = self.results.pop(k)
        if isinstance(out, BaseException):
            raise out
        return out

    def _loop(self):
        while True:
            with self.cv:
                # serve once every running fit has asked (its next step needs the answer; under the GIL no fit
                # computes while another does, so a wait here costs nothing and the launch carries them all)
                while not self.stopped and not (self.pending and set(self.pending) >= self.running):
                    self.cv.wait()
                if not self.pending:
                    return
                todo, self.pending = self.pending, {}
            out = self._serve(todo)
            self.served += len(todo)
            for k in todo:
                self.results[k] = out.get(k, RuntimeError("request not served"))
                self.events[k].set()

    def _serve(self, todo):
        """One launch per kind of request; every asking fit gets its result or its exception."""
        results = {}
        for kind, serve in (("forces", self._forces), ("normal", self._normal), ("sets", self._sets)):
            ks = sorted(k for k, r in todo.items() if r[0] == kind)
            if not ks:
                continue
            try:
                out = serve(ks, todo)
                self.launches[kind] += any(not isinstance(v, BaseException) for v in out.values())
            except BaseException as e:   # noqa: BLE001 - given to the fits that asked
                out = {k: e for k in ks}
            results.update(out)
        return results

    def _rows(self, ks, todo):
        """(asking sets whose parameters are valid, their rows, corrections, {k: error} of the others)."""
        sel, rows, corrs, bad = [], [], [], {}
        for k in ks:
            with np.errstate(over="ignore", invalid="ignore"):
                r, c = self.problems[k].rows_np(todo[k][1])
            if not (np.isfinite(r).all() and np.isfinite(c).all() and (c > -1).all()):
                bad[k] = InputError("radius corrections must be finite and > -1 (a positive radius)",
                                    field="radius_correction")
                continue
            sel.append(k)
            rows.append(r)
            corrs.append(c)
        return sel, (np.stack(rows) if rows else None), (np.stack(corrs) if corrs else None), bad

    def _steps(self, sel, weight=None):
        """Steps of the sets ``sel`` alone, each on its own problem's data block (Steps.block): a launch
        carries only the sets that asked."""
        return self.sim.steps(self.d, self.v, self.a, self.f, weight, per_set=self.Bm,
                              block=np.asarray(sel, dtype=np.int32))

    def _block(self, x, k, pb):
        """Problem k's (B, T) block of a [T, K * B] array."""
        return x[:pb.T, k * self.Bm:k * self.Bm + pb.B].T

    def _forces(self, ks, todo):
        sel, rows, corrs, bad = self._rows(ks, todo)
        out = dict(bad)
        if sel:
            f = self.sim.force_of(self.sim.records(rows, corrs), self._steps(sel)).numpy()
            for a, k in enumerate(sel):
                out[k] = np.ascontiguousarray(self._block(f, a, self.problems[k]))
        return out

    def _sets(self, ks, todo):
        """Every asked parameter set over its own problem's data block (Steps.block): one launch."""
        rows = np.concatenate([todo[k][1] for k in ks])
        corrs = np.concatenate([todo[k][2] for k in ks])
        block = np.concatenate([np.full(todo[k][1].shape[0], k) for k in ks])
        st = self.sim.steps(self.d, self.v, self.a, self.f, per_set=self.Bm, block=block)
        f = self.sim.force_of(self.sim.records(rows, corrs), st).numpy()
        out, at = {}, 0
        for k in ks:
            pb, P = self.problems[k], todo[k][1].shape[0]
            out[k] = np.stack([self._block(f, at + j, pb) for j in range(P)])
            at += P
        return out

    def _normal(self, ks, todo):
        sel, rows, corrs, bad = self._rows(ks, todo)
        out = dict(bad)
        if not sel:
            return out
        w = self.host_weight
        for k in sel:   # the weights of the sets in this launch (the others' do not matter)
            pb = self.problems[k]
            w[:pb.T, k * self.Bm:k * self.Bm + pb.B] = pb.weight_tb(todo[k][2])
        if self.sim.device.is_cuda:
            self.weight.assign(w)
        groups = default_groups(self.Bm, self.sim.device)
        loss, A, h, D = self.sim.normal_of(rows, corrs, self._steps(sel, self.weight), groups)
        jtj, jtr = chain_normal(D, A, h)
        for a, k in enumerate(sel):
            M = self.problems[k].rows_jacobian(todo[k][1])
            out[k] = (float(loss[a]), M.T @ jtj[a] @ M, M.T @ jtr[a])
        return out


def run_all(problems, fn, threads=True):
    """fn(k, problem) for every problem, in threads sharing one Batcher (and its server thread); returns the
    results (an exception raised by fn is returned in its place) and the Batcher."""
    batcher = Batcher(problems)
    _warm_up(problems[0])
    results: list = [None] * len(problems)

    def work(k):
        try:
            results[k] = fn(k, problems[k])
        except BaseException as e:   # noqa: BLE001 - one fit's failure is its result, not the batch's
            results[k] = e
        finally:
            batcher.finish(k)

    for k, pb in enumerate(problems):
        pb._batcher = batcher
        batcher.start(k)
    batcher.start_server()
    try:
        ts = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(len(problems))]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    finally:
        batcher.stop_server()
        for pb in problems:
            pb._batcher = None
    return results, batcher


def _warm_up(pb):
    """Load every kernel module a fit launches (float64) before the threads start."""
    th = pb.theta0()
    row, corr = pb.rows_np(th)
    pb.forces_np(row[None, :], corr[None, :])
    pb.sim.normal_of(row[None, :], corr[None, :], pb.fit_steps(1))
    pb.sim.jacobian_of(row[None, :], corr[None, :], pb.fit_steps(1))
    pb.sim.rollout(pb.data.depth_m[:1, :2], np.zeros((1, 2)))


def calibrate_many(problems, batch: bool | None = None, **kwargs) -> list:
    """calib.fit.calibrate(problem, **kwargs) of every problem (see the module docstring).
    Returns the FitResults in order; a fit that failed gives its exception (FitError, InputError) in its place.

    ``batch``: True serves the fits' kernel work together (a Batcher: one launch per round for all of them),
    False runs the fits one after another; None (default) batches on a GPU and not on a CPU, where Warp runs a
    launch on one thread: there the kernels' arithmetic of K fits is K times one fit's either way, and the
    per-launch overhead a batch saves is less than what its threads cost (bench/calib_speed.py --sequential,
    docs/scaling.md). Either way each result equals its fit alone."""
    from vascsim.calib.backends import single_threaded_blas
    from vascsim.calib.fit import calibrate

    check_batch(problems)
    if batch is None:
        batch = bool(problems[0].sim.device.is_cuda) and len(problems) > 1
    if batch:
        return single_threaded_blas(lambda: run_all(problems, lambda k, pb: calibrate(pb, **kwargs))[0])()

    def one_by_one():
        out = []
        for pb in problems:
            try:
                out.append(calibrate(pb, **kwargs))
            except Exception as e:   # noqa: BLE001 - one fit's failure is its result, not the batch's
                out.append(e)
        return out
    return single_threaded_blas(one_by_one)()


# ---- the plain least-squares form --------------------------------------------------------------------------
@dataclass
class BatchedResult:
    theta: list[np.ndarray]            # per problem, in its names' order
    estimates: list[dict[str, float]]  # per problem: Problem.physical(theta)
    loss: np.ndarray                   # (K,) final objective
    iterations: np.ndarray             # (K,) residual evaluations of each fit
    converged: np.ndarray              # (K,) bool
    evaluations: int                   # batched launches (residuals and Gauss-Newton)
    wall_s: float
    notes: list[str] = field(default_factory=list)


def calibrate_batched(problems, device=None, max_iterations: int = 500, dtype=np.float64,
                      rtol: float = 1e-12) -> BatchedResult:
    """Least squares of every problem with all its parameters free (the objective of calib.fit: squared
    residuals plus smoothness rows), by the Levenberg-Marquardt of calib.fit, all at once. ``device``: the
    problems' own; ``dtype`` float64 (the problems' simulators)."""
    from vascsim.calib.backends import make_backend, single_threaded_blas
    from vascsim.calib.fit import levenberg_marquardt

    t0 = time.perf_counter()

    def one(k, pb):
        be = make_backend("torch", pb)
        S = pb.smooth_jac()
        pb.weight = pb.data.mask.astype(np.float64)

        def normal(x):
            _, A, g = be.normal(x)
            return A + S.T @ S, g + S.T @ pb.smooth_rows(x)

        x, conv, msg, nit = levenberg_marquardt(be.residuals, normal, pb.theta0(), max_iterations, rtol)
        r = be.residuals(x)
        return x, bool(conv), nit, float(r @ r)

    out, batcher = single_threaded_blas(lambda: run_all(problems, one))()
    for o in out:
        if isinstance(o, BaseException):
            raise o
    thetas = [o[0] for o in out]
    conv = np.array([o[1] for o in out])
    notes = [] if conv.all() else [f"{int((~conv).sum())} of {len(problems)} fits did not converge in "
                                   f"{max_iterations} evaluations"]
    return BatchedResult(thetas, [pb.physical(th) for pb, th in zip(problems, thetas)], np.array([o[3] for o in out]),
                         np.array([o[2] for o in out]), conv, sum(batcher.launches.values()),
                         time.perf_counter() - t0, notes)


# ---- `vascsim calibrate --batch manifest.yaml` ---------------------------------------------------------------
@dataclass
class BatchEntry:
    name: str
    files: list[str]
    params: str | None


def load_batch_manifest(path) -> list[BatchEntry]:
    """Calibrations of a batch manifest (YAML or JSON; paths relative to it)::

        calibrations:
          - name: p01                 # output folder name (default: the entry's index)
            data: ["rec/p01/*.csv"]   # session files or globs
            params: p01.json          # optional: this fit's starting parameters (default: --params)
    """
    import glob
    import json
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise InputError("batch manifest not found", file=str(path))
    text = path.read_text()
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(text)
        else:
            doc = json.loads(text)
    except Exception as e:  # noqa: BLE001 - any parse error is the user's file
        raise InputError(f"cannot parse the batch manifest: {str(e).splitlines()[0]}", file=str(path)) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("calibrations"), list) or not doc["calibrations"]:
        raise InputError("a batch manifest is a mapping with a non-empty list 'calibrations'", file=str(path),
                         field="calibrations")
    unknown = set(doc) - {"calibrations"}
    if unknown:
        raise InputError(f"unknown key(s) {sorted(unknown)}", file=str(path))
    base = path.parent
    out, names = [], set()
    for k, c in enumerate(doc["calibrations"]):
        where = f"calibrations[{k}]"
        if not isinstance(c, dict) or "data" not in c:
            raise InputError("each calibration needs 'data' (session files or globs)", file=str(path), field=where)
        bad = set(c) - {"name", "data", "params"}
        if bad:
            raise InputError(f"unknown key(s) {sorted(bad)}", file=str(path), field=where)
        pats = [c["data"]] if isinstance(c["data"], str) else list(c["data"])
        files = []
        for p in pats:
            p = str(p) if Path(str(p)).is_absolute() else str(base / str(p))
            files += sorted(glob.glob(p)) or [p]
        name = str(c.get("name", k))
        if not name or "/" in name or "\\" in name or name in (".", "..") or name in names:
            raise InputError(f"name {name!r} must be unique and a plain folder name", file=str(path), field=where)
        names.add(name)
        prm = c.get("params")
        out.append(BatchEntry(name, files, None if prm is None else str(base / str(prm))))
    return out
