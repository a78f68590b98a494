"""Fitting: multi-start (the starts in one batched launch), Levenberg-Marquardt polish on the kernels' exact
Jacobian (or Adam), then honest uncertainty: Laplace (Gauss-Newton) intervals checked against the true loss
along each parameter's profile path, parameters the data cannot constrain held at their prior with the
reason, and misfit diagnostics (calib/diagnostics.py).

One fit (``_calibrate``) is a sequence of steps over one explicit ``FitState``: ``_fit_begin`` (backend,
prior, weights), ``_fit_start`` (starting point, noise level), ``_fit_screen`` (holds before any step),
``_fit_global`` (multi-start, polish; ``_fit_reweight``: IRLS), ``_fit_identify`` (holds and refits),
``_fit_uncertainty`` (covariance, intervals), ``_fit_result`` (FitResult, diagnostics). ``calibrate`` runs it,
then the sensor checks and the local refit around it. Parameters are typed (calib/params.py:
``Problem.spec``); their names are only the strings written out.

Every failure inside a fit raises ``FitError`` (the CLI prints one line and exits 3); bad starting
parameters raise ``InputError`` (exit 2).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2 as chi2_dist

from vascsim.calib import params as P
from vascsim.calib.backends import make_backend, single_threaded_blas
from vascsim.calib.diagnostics import s2_floor
from vascsim.calib.problem import Problem
from vascsim.core.errors import InputError

Z95 = 1.959963984540054
# a parameter is called identifiable only if the relative standard error of its physical value is at most
# this (its 95% interval then spans at most a factor exp(2 * 1.96 * 0.25) = 2.7; never a factor 10)
REL_SE_MAX = 0.25
# a radius is fitted only where the data know it better than the mesh does (5%, 1 sd): otherwise the nominal
# radius is the better estimate and is kept
RADIUS_REL_SE_MAX = 0.05


def _limit(p, problem=None) -> float:
    """The largest relative standard error at which parameter ``p`` (a calib.params.Param or its name) is fitted."""
    if P.as_param(p).kind == "radius":
        return getattr(problem, "radius_accuracy", RADIUS_REL_SE_MAX)
    return REL_SE_MAX
# a direction of the column-scaled Jacobian with a singular value below this fraction of the largest is null
NULL_SV = 1e-6
# |correlation| above this with another weak parameter: "confounded with" it
CONFOUND_CORR = 0.9
MAX_ROUNDS = 6
_DEBUG = bool(__import__("os").environ.get("VASCSIM_FIT_DEBUG"))
CHECK_PROFILE = True
MAX_PROFILES = 2      # parameters given a true profile-likelihood interval (refits) per fit
# robust fit (--robust huber): Huber weights min(1, c sigma / |r|) on the residuals standardised by the noise
# level sigma; c = 1.345 keeps 95% of least squares' efficiency under Gaussian noise
HUBER_C = 1.345
# a depth bin whose standardised mean residual exceeds this is left out of a robust fit (the diagnostics' z level)
BIN_REJECT_Z = 5.0
# a robust fit holds a radius when more than this fraction of its segment's samples are below half weight
ROBUST_SEGMENT_LOW = 0.5
IRLS_ROUNDS = 6       # reweighting rounds at most (each a warm-started LM polish)
IRLS_TOL = 0.02       # a weight "changed" when it moved by more than this
IRLS_SETTLED = 0.005  # stop reweighting when at most this fraction of the weights changed
ROBUST_MODES = ("auto", "huber", "off")
SENSOR_ROUNDS = 4     # refits for the sensor's drift order and delay at most
LOCAL_ROUNDS = 3      # local refits at most (each may leave out more depth bins)
# a per-session drift order is added when its chi^2 gain exceeds this many times ln(samples) per coefficient
# (the Bayesian information criterion's penalty)
DRIFT_BIC = 1.0
# a delay of the recorded force against the model (lag, sample averaging) is estimated when the residuals'
# score along the model force's time derivative exceeds this many standard errors
DELAY_Z = 5.0
# an estimated delay at most this fraction of the sample interval is sample averaging (an integrating ADC
# averages over at most its own sample period: delay = window / 2); a longer one a first-order lag
ADC_DELAY_FRACTION = 0.6
ADC_MAX_WINDOW = 1.05   # sample averaging is searched up to this many sample intervals


class FitError(RuntimeError):
    """The fit itself failed (not the input): the CLI prints the message on one line and exits 3."""


@dataclass
class FitResult:
    names: list[str]
    theta: np.ndarray
    std_error: np.ndarray            # in theta units; NaN where not identifiable
    covariance: np.ndarray
    correlation: np.ndarray
    estimates: dict                  # name (SI) -> {estimate, std_error, ci95, identifiable, ...}
    not_identifiable: dict
    loss: float
    residual_std_N: float
    dof: int
    iterations: int
    evaluations: int
    jacobians: int
    converged: bool
    message: str
    seconds: float
    backend: str
    method: str
    condition_number: float
    eigenvalues: list = field(default_factory=list)
    weakest_direction: dict = field(default_factory=dict)
    residuals: np.ndarray | None = None
    starts: int = 1
    trace: list = field(default_factory=list)          # one {"evaluation", "cost"} per residual evaluation
    start_spread: dict = field(default_factory=dict)   # the best starts before and after the polish
    interval_method: dict = field(default_factory=dict)  # parameter -> "laplace" / "profile path"
    diagnostics: dict = field(default_factory=dict)    # goodness of fit, runs, depth structure, causes
    prior: dict = field(default_factory=dict)          # name (SI) -> the prior (starting) value
    held: list = field(default_factory=list)           # theta names held at the prior
    hint: str = ""                                     # what to change when the fit did not converge
    covariance_data: np.ndarray | None = None          # from the data alone (no prior propagation)
    weights: np.ndarray | None = None                  # (samples,) robust weights of the residuals (None: all 1)
    spec: tuple = ()                                   # calib.params.Param of each name (theta's order)

    def by_param(self) -> list:
        """(Param, its entry of ``estimates``) for every fitted parameter, in theta's order."""
        if [p.name for p in self.spec] != list(self.names):
            raise ValueError("FitResult.spec does not describe its names (a FitResult built without its spec)")
        return [(p, self.estimates[p.key]) for p in self.spec]


def _progress(enabled):
    t0 = time.perf_counter()

    def show(k, loss):
        if enabled and (k <= 3 or k % 10 == 0):
            end = "\r" if sys.stderr.isatty() else "\n"
            sys.stderr.write(f"  fit: evaluation {k:4d}  loss {loss:.6e} N^2  {time.perf_counter() - t0:6.1f} s{end}")
            sys.stderr.flush()
    return show


@single_threaded_blas
def calibrate(problem: Problem, backend: str = "torch", method: str = "lm", starts: int = 8, seed: int = 0,
              max_iterations: int = 200, progress: bool = False, shear_uncertainty: float = 0.0,
              robust: str = "auto", huber_c: float = HUBER_C,
              radius_accuracy: float = RADIUS_REL_SE_MAX) -> FitResult:
    """Fit ``problem``; see the module docstring. ``starts``: starting points evaluated in one launch
    (1: the prior only); ``max_iterations``: residual evaluations of each local polish;
    ``shear_uncertainty``: relative 1-sd uncertainty of the (not fitted) shear coefficient to propagate into
    the intervals (0: the intervals are conditional on params.json's value, as a well-specified model's);
    ``robust``: "off" least squares; "huber" Huber M-estimate (IRLS, weights min(1, huber_c sigma / |r|),
    sandwich covariance); "auto" least squares, refitted with Huber when the diagnostics find force spikes
    beyond the noise's tail (unmodelled contact, outliers); ``radius_accuracy``: the mesh's radius accuracy
    (relative, 1 sd): a radius is fitted only where the data know it at least this well, else the nominal
    radius (the better estimate) is kept."""
    if not (isinstance(radius_accuracy, (int, float)) and 0 < radius_accuracy < 1):
        raise InputError(f"must be a fraction between 0 and 1 (the mesh's relative radius accuracy, 1 sd), not "
                         f"{radius_accuracy!r}", field="--radius-accuracy")
    problem.radius_accuracy = float(radius_accuracy)
    if robust not in ROBUST_MODES:
        raise InputError(f"unknown robust mode {robust!r}; choose {', '.join(ROBUST_MODES)}", field="--robust")
    if not huber_c > 0:
        raise InputError(f"the Huber threshold must be positive, got {huber_c!r}", field="--robust")
    problem._nuisance = {"shear_coefficient": float(shear_uncertainty)} if shear_uncertainty > 0 else {}
    pr = getattr(problem, "prior_info", None)
    if pr is not None and "log_shear_coefficient" in pr.names and P.find(problem.spec, "shear") is None:
        # a shear coefficient an earlier fit identified, not fitted here: its uncertainty is carried
        problem._nuisance["shear_coefficient"] = max(problem._nuisance.get("shear_coefficient", 0.0),
                                                     pr.sd("log_shear_coefficient"))
    if backend == "jax" and not getattr(problem, "sensor_is_identity", True):
        backend = "torch"   # jax's Jacobian copies the parameters per sample: wrong through a filter over samples
        problem.notes.append("the sensor model filters over samples: the torch backend is used (jax's per-sample "
                             "Jacobian assumes each sample depends on its own step only)")
    try:
        if robust == "huber":
            res = _calibrate(problem, backend, method, starts, seed, max_iterations, progress, huber_c)
            res.diagnostics["robust"]["why"] = "requested (--robust huber)"
            return _finish(problem, res, [])
        res = _calibrate(problem, backend, method, starts, seed, max_iterations, progress, None)
        if res.diagnostics.get("round_off_fit"):
            # the data are a model's own output (`serve --record`): structure at round-off is arithmetic, not a
            # sensor or force the model lacks; neither the sensor checks nor the local refit apply
            res.diagnostics["robust"] = {"method": "off (the fit is at round-off: the data are a model's output)",
                                         "down_weighted": 0}
            return _finish(problem, res, [])
        state = {"drop": None, "plain": None, "why": None, "t_plain": 0.0}

        def local_refit(res):
            """Robust refit: least squares without the depth bins whose structure is local (the rest within the
            noise); more bins while they come out. Returns the fit (the given one where nothing is local)."""
            from vascsim.calib.diagnostics import local_structure

            if robust != "auto":
                return res
            keep = None if state["drop"] is None else ~state["drop"]
            loc = local_structure(problem, res.residuals, keep=keep)
            if loc is None or (state["drop"] is not None and not (loc["drop"] & ~state["drop"]).any()):
                return res
            if state["plain"] is None:
                state["plain"] = {"loss_N2": res.loss, "converged": res.converged,
                                  "estimates": {k: st["estimate"] for k, st in res.estimates.items()}}
                state["t_plain"] = res.seconds
                state["why"] = loc["why"]
            drop = loc["drop"] if state["drop"] is None else state["drop"] | loc["drop"]
            for _k in range(LOCAL_ROUNDS):
                rres = _calibrate(problem, backend, method, starts, seed, max_iterations, progress, None, drop=drop)
                more = local_structure(problem, rres.residuals, keep=~drop)
                state["drop"] = drop
                if more is None or not (more["drop"] & ~drop).any():
                    break
                drop = drop | more["drop"]
            rres.seconds += res.seconds
            return rres

        found: list = []

        def sensor_rounds(res, ignore, drift=True):
            for _round in range(SENSOR_ROUNDS):
                change = _sensor_checks(problem, res, keep=None if ignore is None else ~ignore, drift=drift)
                if not change:
                    break
                t_prev = res.seconds
                before = problem.sensor.to_dict()
                problem.set_sensor(**change["set"], source="estimated from the data")
                try:
                    rres = _calibrate(problem, backend, method, starts, seed, max_iterations, progress, None,
                                      drop=state["drop"])
                    why = None if rres.loss < res.loss else (
                        f"the refit with it did not lower the misfit ({rres.loss:.4g} N^2 against {res.loss:.4g})")
                except FitError as e:
                    why = str(e)
                if why is not None:       # keep the fit without it, and say why
                    problem.set_sensor(lag_s=before["lag_s"], window_s=before["window_s"],
                                       drift_order=before["drift_order"], fit=before["fitted"], source="")
                    problem.sensor.source = before["source"]
                    res.diagnostics.setdefault("sensor_refit_failed", []).append(f"{change['kind']}: {why}")
                    break
                found.append(change)
                res = rres
                res.seconds += t_prev
            return res

        # ---- a sensor delay first (structure along the force's time derivative, everywhere: not local) --
        res = sensor_rounds(res, None, drift=False)
        # ---- robust refit: force the model does not produce, localised in depth, is left out -------------
        try:
            res = local_refit(res)
        except FitError as e:   # keep the least-squares fit, and say why
            problem.weight = problem.data.mask.astype(np.float64)
            state.update(drop=None, why=f"{state['why']}; the local refit failed ({e}): least squares kept",
                         plain=None)
            res.diagnostics["robust_failed"] = state["why"]
        # ---- the sensor: drift order and a delay (lag / sample averaging) the residuals call for ----------
        # (tested away from structure local in depth, which is neither: without the local refit, those bins
        # are only left out of the tests)
        ignore = state["drop"]
        if ignore is None and robust != "auto":
            from vascsim.calib.diagnostics import local_structure

            loc0 = local_structure(problem, res.residuals)
            ignore = None if loc0 is None else loc0["drop"]
        n_found = len(found)
        res = sensor_rounds(res, ignore)
        if len(found) > n_found:   # the sensor model may uncover local structure it hid
            try:
                res = local_refit(res)
            except FitError:
                pass
        if state["drop"] is not None:
            res.diagnostics["robust"].update(why=f"auto: {state['why']}", least_squares_fit=state["plain"])
        else:
            res.diagnostics["robust"] = {"method": "off" if robust == "off" else "off (auto: the residuals show no "
                                         "structure localised in depth beyond the noise)", "down_weighted": 0}
        return _finish(problem, res, found)
    except FitError as e:
        r = getattr(problem, "force_scale_ratio", 1.0)
        ro = getattr(problem, "other_mode_scale_ratio", None)
        if ro is not None and 1 / 2 < ro < 2 and not 1 / 2 < r < 2:
            raise FitError(f"{e} (note: the recorded force spans {r:.3g} times the nominal {problem.mode}-mode model's "
                           f"but {ro:.3g} times the {problem.other_mode}-mode model's: wrong --mode? fit with --mode "
                           f"{problem.other_mode})") from None
        if r > 10 or r < 0.1:
            raise FitError(f"{e} (note: the recorded force spans {r:.3g} times the nominal model's: is force_N "
                           "the physical force?)") from None
        raise
    except InputError as e:
        if e.field in ("--method", "--fit", "--backend", "params"):
            raise                      # the user's input
        raise FitError(f"the fit ran into invalid parameters ({e.message}); fit fewer parameters (--fit, --fix) "
                       "or start nearer (--params)") from None
    except (np.linalg.LinAlgError, OverflowError, FloatingPointError, ZeroDivisionError) as e:
        raise FitError(f"the fit failed numerically ({type(e).__name__}: {e}); the recorded forces may not "
                       "match the model's scale (is force_N the physical force, in N?), or the start is far "
                       "off: try --starts 32, or fewer parameters (--fit, --fix)") from None
    except ValueError as e:  # scipy: residuals not finite, x0 infeasible ...
        raise FitError(f"the fit failed ({e}); try other starting parameters (--params) or fewer parameters "
                       "(--fit, --fix)") from None


@dataclass
class FitState:
    """What the steps of one fit (``_calibrate``) share, explicitly: the problem, its backend and the options;
    the robust weights ``sw`` (sqrt, (samples,); the smoothness rows keep weight 1) and the noise level ``sig``
    (N); what is held so far (``free`` (n,) bool, ``held`` names, ``not_id`` name -> reason) and the current
    fit (``theta``, ``converged``, ``msg``, ``nit``). The uncertainty step adds its results (``r`` .. ``how``).
    The (weighted) residual and Jacobian functions are its methods, the last point of each memoised."""

    problem: Problem
    be: object
    method: str
    starts: int
    seed: int
    max_iterations: int
    progress: bool
    huber_c: float | None
    drop: np.ndarray | None
    t0: float
    prior: np.ndarray                        # theta at the problem's params (the prior)
    show: object = None
    trace: list = field(default_factory=list)    # one {"evaluation", "cost"} per residual evaluation
    sw: np.ndarray | None = None
    sig: float = math.nan
    bin_key: np.ndarray | None = None        # depth bins of the samples (robust fits)
    x0: np.ndarray | None = None             # the start (the prior, the offset at the median misfit)
    r0: np.ndarray | None = None
    free: np.ndarray | None = None
    held: list = field(default_factory=list)
    not_id: dict = field(default_factory=dict)
    spread: dict = field(default_factory=dict)
    theta: np.ndarray | None = None
    converged: bool = False
    msg: str = ""
    nit: int = 0
    irls_total: int = 0                      # reweighting rounds (robust fits)
    exempt: set = field(default_factory=set)  # held once, but the data reject the prior: profiled instead
    floor2: float = 0.0                      # the round-off residual variance (s2_floor), N^2
    # ---- the uncertainty step's results
    r: np.ndarray | None = None
    kept: np.ndarray | None = None
    dof: int = 0
    loss: float = math.nan
    s2: float = math.nan
    cov: np.ndarray | None = None
    cov_data: np.ndarray | None = None
    se: np.ndarray | None = None
    corr: np.ndarray | None = None
    cond: float = math.inf
    eig: list = field(default_factory=list)
    wk: dict = field(default_factory=dict)
    intervals: list = field(default_factory=list)
    how: list = field(default_factory=list)
    cov_lap_hac: dict | None = None

    def __post_init__(self):
        self.m = self.problem.data.sample_count
        self.n = len(self.prior)
        self.sw = np.ones(self.m)
        self.raw_res = _last_point(self._raw_res)
        self.full_normal = _last_point(self._full_normal)
        self.raw_jac = _last_point(self._raw_jac)

    @property
    def robust(self) -> bool:
        """The Huber M-estimate (IRLS)."""
        return self.huber_c is not None

    @property
    def local(self) -> bool:
        """Least squares without the samples ``drop`` (the local refit)."""
        return self.drop is not None and not self.robust

    @property
    def weighted(self) -> bool:
        return self.robust or self.local

    def guarded(self, fn, th):
        if not np.all(np.isfinite(th)):
            raise FitError("the solver produced non-finite parameters (the loss is too flat or too steep to "
                           "follow); check that force_N is the physical force in N, or fit fewer parameters "
                           "(--fit, --fix)")
        try:
            return fn(th)
        except InputError as e:
            raise FitError(f"the fit ran into invalid parameters ({e.message}); fit fewer parameters "
                           "(--fit, --fix) or start nearer (--params)") from None

    def _raw_res(self, th):
        r = self.guarded(self.be.residuals, th)
        if not np.all(np.isfinite(r)):
            raise FitError("the model gave non-finite forces during the fit (a radius or parameter ran "
                           "out of range); try --fix for the contact parameters or fewer parameters")
        rw = r.copy()
        rw[:self.m] *= self.sw
        cost = float(rw @ rw)
        self.trace.append({"evaluation": len(self.trace) + 1, "cost": cost})
        self.show(self.be.evaluations, cost)
        return r

    def full_res(self, th):
        return _data_rows_scaled(self.raw_res(th), self.sw) if self.weighted else self.raw_res(th)

    def full_jac(self, th):
        return _data_rows_scaled(self.raw_jac(th), self.sw) if self.weighted else self.raw_jac(th)

    def _full_normal(self, th):
        """Gauss-Newton pieces of the (robust-)weighted residuals, smoothness rows included, from one fused
        pass: (J^T W J (n, n), J^T W r (n,), the data rows' J^T W J (n, n))."""
        r = self.raw_res(th)
        _, A, g = self.guarded(lambda t: self.be.normal(t, self.sw ** 2), th)
        _finite_jacobian(self.problem, th, np.concatenate([A, g[None, :]]))
        S = self.problem.smooth_jac()
        return A + S.T @ S, g + S.T @ r[self.m:], A

    def sqrt_jac(self, th):
        """R (n, n) with R^T R = J^T W J (smoothness rows included): in place of the weighted Jacobian wherever
        only products of its columns are used (column norms, singular values, J_a^T J_b)."""
        return gram_root(self.full_normal(th)[0])

    def data_norms(self, th):
        """Column norms of the weighted Jacobian's data rows."""
        return np.sqrt(np.maximum(np.diag(self.full_normal(th)[2]), 0.0))

    def set_weights(self, r_raw, bins=True):
        """Huber weights at the raw residuals: per sample min(1, c sigma / |r|), times per depth bin (quarter
        segment x direction, >= 10 samples) min(1, c / |z_b|), z_b = sum r / (sigma sqrt(n_b)) the bin's
        standardised mean (a coherent bump of a few sd, e.g. soft contact, is not a per-sample outlier), and 0
        beyond |z_b| > BIN_REJECT_Z (such a bin still pulls by c standard errors each under Huber; many of them
        in a row bias the parameters that reach them). Returns the fraction of weights that changed."""
        m, sig, huber_c, bin_key = self.m, self.sig, self.huber_c, self.bin_key
        w_old = self.sw ** 2
        w = np.minimum(1.0, huber_c * sig / np.maximum(np.abs(r_raw[:m]), 1e-300))
        if bins:
            cnt = np.bincount(bin_key)
            zb = np.bincount(bin_key, weights=r_raw[:m]) / (sig * np.sqrt(np.maximum(cnt, 1)))
            wb = np.where(cnt >= 10, np.minimum(1.0, huber_c / np.maximum(np.abs(zb), 1e-300)), 1.0)
            wb[(cnt >= 10) & (np.abs(zb) > BIN_REJECT_Z)] = 0.0
            w = w * wb[bin_key]
        self.sw[:] = np.sqrt(w)
        self.full_normal.forget()
        self.problem.weight[self.problem.data.mask] = w
        return float(np.mean(np.abs(w - w_old) > IRLS_TOL)) if m else 0.0

    def s2_of(self, r_w, p, truncated=False, raw=False):
        """Residual variance: least squares s^2 = sum r^2 / (m - p); robust: the inliers' (weight 1) mean square
        over the dof, divided by the Gaussian truncation factor tau(c) (a consistent noise variance) unless
        ``truncated`` (the sandwich's B wants the inliers' own mean square); ``raw``: without the round-off
        floor (s2_floor; the residual sd reported)."""
        m = self.m
        if self.local:
            v = float(r_w[:m] @ r_w[:m]) / max(1, int(np.count_nonzero(self.sw > 0)) - p)
        elif not self.robust:
            v = float(r_w[:m] @ r_w[:m]) / max(1, m - p)
        else:
            inl = self.sw >= 1.0
            rr = r_w[:m][inl]
            s2i = float(rr @ rr) / max(1, int(inl.sum()) - p)
            v = s2i if truncated else s2i / huber_tau(self.huber_c)
        return v if raw else max(v, self.floor2)

    def _raw_jac(self, th):
        J = self.guarded(self.be.jacobian, th)
        _finite_jacobian(self.problem, th, J)
        return J

    def polish(self, x, free, iters=None, tol=1e-10):
        """The local fit (_local) from x over the ``free`` parameters: (theta, converged, msg, nit, loss)."""
        return _local(self.full_res, self.full_normal, x, free, self.method,
                      self.max_iterations if iters is None else iters, self.be, self.show, tol=tol)

    def hold(self, j, reason):
        """Hold parameter j at the prior from now on, with the reason."""
        self.free[j] = False
        self.not_id[self.problem.names[j]] = reason
        self.held.append(self.problem.names[j])


def _calibrate(problem, backend, method, starts, seed, max_iterations, progress, huber_c=None, drop=None):
    """One fit; ``huber_c`` not None: the Huber M-estimate (IRLS with weights min(1, c sigma / |r|));
    ``drop`` (samples,) bool: least squares without those samples (the local refit). The steps below share
    one FitState."""
    st = _fit_begin(problem, backend, method, starts, seed, max_iterations, progress, huber_c, drop)
    _fit_start(st)
    _fit_screen(st)
    _fit_global(st)
    _fit_identify(st)
    _fit_uncertainty(st)
    return _fit_result(st)


def _fit_begin(problem, backend, method, starts, seed, max_iterations, progress, huber_c, drop) -> FitState:
    """The state of a new fit: the backend, the prior, the weights (the local refit's dropped samples at 0)."""
    t0 = time.perf_counter()
    problem.weight = problem.data.mask.astype(np.float64)   # batch_losses' per-sample weights
    if method not in ("lm", "adam"):
        raise InputError(f"unknown method {method!r}; choose lm or adam", field="--method")
    be = make_backend(backend, problem)
    prior = problem.theta0()
    if len(prior) == 0:
        raise InputError("nothing to fit", field="--fit")
    st = FitState(problem, be, method, starts, seed, max_iterations, progress, huber_c, drop, t0, prior,
                  show=_progress(progress), floor2=s2_floor(problem))
    if st.local:
        st.sw[np.asarray(drop, dtype=bool)] = 0.0
        problem.weight[problem.data.mask] = st.sw ** 2
    return st


def _fit_start(st: FitState) -> None:
    """The starting point: the prior, with the offset started at the median misfit of the prior; the noise
    level; a robust fit's first weights."""
    problem, prior, m = st.problem, st.prior, st.m
    st.r0 = r0 = st.be.residuals(prior)
    if not np.all(np.isfinite(r0)):
        raise InputError("the model gives non-finite forces at the starting parameters; check params.json",
                         field="params")
    k = P.find(problem.spec, "offset")
    if k is not None:
        prior_off = prior.copy()
        # median misfit where the nominal model has no wall contact (contact misfits are not an offset)
        free_of_contact = ~problem.nominal_contact[problem.data.mask]
        rr = r0[:m][free_of_contact] if free_of_contact.sum() >= 10 else r0[:m]
        prior_off[k] = prior[k] - float(np.median(rr))
        st.x0 = prior_off
    else:
        st.x0 = prior.copy()
    from vascsim.calib.diagnostics import noise_estimate

    st.sig = _noise_level(problem, noise_estimate(problem))
    if st.robust:    # the first weights from the start: the samples the model cannot produce stand out there
        from vascsim.calib.diagnostics import depth_bins

        st.bin_key = depth_bins(problem)
        st.set_weights(st.raw_res(st.x0), bins=False)   # (at the start every bin is off by the radii's own errors)
        st.r0 = st.full_res(st.x0)


def _fit_screen(st: FitState) -> None:
    """Parameters the data cannot see even alone are held at the prior before any step (a step along a
    direction the data hardly see is huge and lands anywhere, e.g. a radius shrunk until the model's own wall
    contact switches on); so are those confounded at the start."""
    problem, x0, sig = st.problem, st.x0, st.sig
    st.not_id = dict(problem.not_identifiable)
    st.held = []
    st.free = free = np.ones(st.n, dtype=bool)
    J0 = st.sqrt_jac(x0)
    cn0 = _information_norm(problem, st.data_norms(x0))
    if st.local:   # a radius whose segment's samples the local refit mostly left out has no data left to fit it
        from vascsim.calib.diagnostics import depth_bins

        seg_s = depth_bins(problem) // 8
        gone = np.bincount(seg_s, weights=(st.sw == 0).astype(float)) / np.maximum(np.bincount(seg_s), 1)
        for j, p in enumerate(problem.spec):
            i_seg = p.segment if p.kind == "radius" else -1
            if 0 <= i_seg < gone.size and gone[i_seg] > ROBUST_SEGMENT_LOW:
                st.hold(j, f"the local refit left out {gone[i_seg]:.0%} of its segment's samples (force the "
                           "model does not produce there, beyond the noise): what is left does not fix the "
                           "radius; held at the nominal radius")
    for j, p in enumerate(problem.spec):
        if not free[j]:
            continue
        rel_c = _rel_se(problem, p, x0[j], sig / cn0[j] if cn0[j] > 0 else math.inf)
        if not rel_c <= _limit(p, problem):
            st.hold(j, _below_noise_reason(problem, p, rel_c))
    # ... and those confounded at the start (joint standard errors from the Jacobian at the start and the
    # noise level), the weakest of a group first: the local fit then has no near-flat direction to crawl along
    for _ in range(st.n):
        if not free.any():
            break
        weak = _weak_parameters(problem, x0, st.r0, J0, free, st.m, s2=sig ** 2)
        if not weak:
            break
        for j, reason in weak.items():
            st.hold(j, reason)
    if not free.any():
        raise FitError("the data constrain none of the fitted parameters (each one's force is below the noise "
                       f"of {sig:.3g} N); record with less noise or fit other parameters (--fit)")


def _fit_global(st: FitState) -> None:
    """Multi-start in one launch, the local polish of the best start; a robust fit's reweighting."""
    problem, x0, free = st.problem, st.x0, st.free
    st.spread = spread = {}
    candidates = [x0]
    if st.starts > 1:
        cands, losses = _starts(problem, x0, st.starts, st.seed, free)
        order = np.argsort(losses)
        candidates = [cands[i] for i in order[:1]]
        spread["start_losses_N2"] = [float(losses[i]) for i in order[:min(5, len(order))]]
        spread["starts"] = st.starts
        best = [cands[i] for i in order[:min(3, len(order))]]
        spread["best_starts_theta_range"] = {problem.names[j]: [float(min(b[j] for b in best)),
                                                                 float(max(b[j] for b in best))]
                                             for j in np.flatnonzero(free)[:8]}
    polish = []
    for c in candidates:
        polish.append(st.polish(c, free))
    polish.sort(key=lambda p: p[4])
    st.theta, st.converged, st.msg, st.nit, _best_loss = polish[0]
    st.irls_total = 0
    if st.robust:
        _fit_reweight(st)


def _fit_reweight(st: FitState) -> None:
    """IRLS: new weights at the fit, polish again, until the weights settle (robust fits; after every hold
    too: a held parameter moves the residuals, and the old weights would let its data pull the rest)."""
    problem, prior, sig, free = st.problem, st.prior, st.sig, st.free
    for _k in range(IRLS_ROUNDS):
        if st.set_weights(st.raw_res(st.theta)) <= IRLS_SETTLED:
            break
        st.irls_total += 1
        # a parameter whose data the weights took away (e.g. a segment whose every bin is left out) is held;
        # so is a radius most of whose segment's samples are below half weight (what is left of it is a
        # subset the fit can match by moving the radius far: the contact samples it turns into "inliers")
        cn_w = st.data_norms(st.theta)
        seg_s = st.bin_key // 8
        low = np.bincount(seg_s, weights=(st.sw ** 2 < 0.5).astype(float)) / np.maximum(np.bincount(seg_s), 1)
        for j in np.flatnonzero(free):
            p = problem.spec[j]
            rel_c = _rel_se(problem, p, prior[j], sig / cn_w[j] if cn_w[j] > 0 else math.inf)
            i_seg = p.segment if p.kind == "radius" else -1
            if 0 <= i_seg < low.size and low[i_seg] > ROBUST_SEGMENT_LOW and rel_c <= _limit(p, problem):
                st.theta = st.theta.copy()
                st.theta[j] = prior[j]
                st.hold(j, f"the robust fit down-weighted {low[i_seg]:.0%} of its segment's samples below "
                           "half weight (force the model does not produce there): what is left does not "
                           "fix the radius; held at the nominal radius")
            elif not rel_c <= _limit(p, problem):
                st.theta = st.theta.copy()
                st.theta[j] = prior[j]
                st.hold(j, f"the robust fit down-weighted its data (force the model does not produce): "
                           f"relative standard error {rel_c:.3g} > {_limit(p, problem):g} even with every other "
                           "parameter known; held at the prior")
        if not free.any():
            raise FitError("the robust fit down-weighted the data of every parameter: the model does not "
                           "describe these recordings; check the tip geometry and the mode, or use --robust off")
        st.theta, c2, _msg, nit2, _ = st.polish(st.theta, free, tol=1e-8)
        st.converged, st.nit = st.converged and c2, st.nit + nit2


def _fit_identify(st: FitState) -> None:
    """Identifiability: hold what the data cannot constrain at the prior (radii pinned at the edge of wall
    contact, weak or confounded parameters, open profile paths), refit the rest; rounds until none is left."""
    problem, prior, n, m = st.problem, st.prior, st.n, st.m
    st.exempt = exempt = set()     # held once, but the data reject the prior: profiled instead
    for _ in range(MAX_ROUNDS):
        theta, free = st.theta, st.free
        r = st.full_res(theta)
        J = st.sqrt_jac(theta)
        nonlinear = True
        weak = _edge_pinned(problem, theta, prior, free & ~_mask(n, exempt))
        if not weak:
            weak = _weak_parameters(problem, theta, r, J, free, m,
                                    s2=st.s2_of(r, int(free.sum())) if st.weighted else None)
            nonlinear = False
        if not weak and CHECK_PROFILE:
            weak = _open_intervals(problem, theta, r, J, free, m, exempt)
            nonlinear = True
        if not weak:
            break
        loss_before, s2_before = float(r @ r), st.s2_of(r, int(free.sum()))
        trial_free = free.copy()
        trial = theta.copy()
        for j in weak:
            trial_free[j] = False
            trial[j] = prior[j]
        if not trial_free.any():
            break
        # a short trial refit decides a hold for non-linearity; an accepted hold is then polished in full
        t2, c2, msg2, nit2, loss2 = st.polish(trial, trial_free, min(25, st.max_iterations) if nonlinear else None,
                                              tol=1e-8)
        st.nit += nit2
        # a hold for non-linearity stands only if the data do not reject the prior value
        if nonlinear and (loss2 - loss_before) / s2_before > chi2_dist.ppf(0.99, len(weak)):
            exempt |= set(weak)
            continue
        if nonlinear and not c2:
            t2, c2, msg2, nit3, loss2 = st.polish(t2, trial_free, tol=1e-8)
            st.nit += nit3
        st.free, st.theta = trial_free, t2
        st.converged, st.msg = st.converged and c2, msg2
        if st.robust:
            _fit_reweight(st)
        for j, reason in weak.items():
            st.not_id[problem.names[j]] = reason
            st.held.append(problem.names[j])
    if st.progress:
        sys.stderr.write("\n")


def _fit_uncertainty(st: FitState) -> None:
    """Uncertainty of what is kept: Laplace (robust: sandwich; residuals correlated in time: Newey-West) with
    the held parameters' prior uncertainty propagated, checked along each parameter's profile path; a final
    interval wider than the identifiability limit holds its parameter and refits (three passes at most)."""
    problem, prior, n, m, robust = st.problem, st.prior, st.n, st.m, st.robust
    st.cov_lap_hac = None
    for _pass in range(3):
        theta, free = st.theta, st.free
        # ---- uncertainty of what is kept -----------------------------------------------------------------
        r = st.full_res(theta)
        J = st.sqrt_jac(theta)
        kept = np.flatnonzero(free)
        st.r, st.kept = r, kept
        st.dof = max(1, m - len(kept))
        st.loss = float(r @ r)
        st.s2 = s2 = st.s2_of(r, len(kept))
        cov = np.full((n, n), np.nan)
        cov_chk = None
        cov_data = np.full((n, n), np.nan)
        se = np.full(n, np.nan)
        cond, eig, wk = math.inf, [], {}
        hac_used = False
        if kept.size:
            Jk = J[:, kept]
            scale = np.linalg.norm(Jk, axis=0)
            scale[scale == 0] = 1.0
            Js = Jk / scale
            sv = np.linalg.svd(Js, compute_uv=False)
            cond = float((sv[0] / sv[-1]) ** 2) if sv[-1] > 0 else math.inf   # of the scaled J^T J
            eig = [float(e) for e in np.sort(sv ** 2)]
            JtJs = Js.T @ Js
            Pinv = np.linalg.pinv(JtJs) / np.outer(scale, scale)    # (J^T W J)^-1 of the kept parameters
            if robust:
                cov_k = sandwich_covariance(st.raw_jac(theta)[:, kept], st.sw ** 2,
                                            st.s2_of(r, len(kept), truncated=True), st.huber_c * st.sig, m,
                                            psi2=(st.sw * r[:m]) ** 2)
                cov_wls = s2 * Pinv     # the fixed-weight least squares' own: for the profile-path checks
            else:
                cov_k = s2 * Pinv
                # residuals correlated in time (a misfit below the flags: sub-sample sensor effects, encoder
                # velocity) carry less information than white ones: the autocorrelation-consistent sandwich
                hac = (None if st.s2_of(r, len(kept), raw=True) < st.floor2 else   # round-off: no time
                       _hac_covariance(problem, lambda: st.full_jac(theta)[:, kept] / scale, r, m, s2, scale))
                if hac is not None:
                    cov_wls = cov_k     # the least squares' own: for the profile-path checks
                    cov_k, st.cov_lap_hac = hac
                    hac_used = True
            cov_k_lap = cov_k.copy()
            cov_data[np.ix_(kept, kept)] = cov_k_lap
            # the parameters held at their prior are not known exactly: propagate their prior uncertainty into
            # the kept ones (A = d theta_kept / d theta_held at the optimum)
            hi_ = np.flatnonzero(~free)
            extra = np.zeros_like(cov_k)
            if hi_.size:
                A = -Pinv @ (Jk.T @ J[:, hi_])
                sp = np.array([_prior_sd(problem, problem.spec[h], prior[h]) for h in hi_])
                extra += (A * sp ** 2) @ A.T
            # model constants the fit does not free, with a stated uncertainty (--shear-uncertainty): propagated
            # the same way
            for col, rel_sd in _nuisance_columns(problem, theta, m):
                a_ = -Pinv @ (st.full_jac(theta)[:m][:, kept].T @ (col * st.sw))
                extra += rel_sd ** 2 * np.outer(a_, a_)
            cov_k = cov_k + extra
            cov[np.ix_(kept, kept)] = cov_k
            if robust or hac_used:
                cov_chk = np.full((n, n), np.nan)
                cov_chk[np.ix_(kept, kept)] = cov_wls + extra
            se[kept] = np.sqrt(np.maximum(np.diag(cov_k), 0.0))
            w, V = np.linalg.eigh(JtJs)
            vk = V[:, 0]
            wk = {problem.names[kept[j]]: float(vk[j]) for j in np.argsort(-np.abs(vk))[:5]}
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(se, se)
        st.cov, st.cov_data, st.se, st.corr, st.cond, st.eig, st.wk = cov, cov_data, se, corr, cond, eig, wk
        # ---- Laplace checked along each parameter's profile path (one batched launch) --------------------
        if robust or hac_used:
            # the paths and profiles run on the fixed-weight least-squares objective with its own covariance;
            # every interval is then widened to the sandwich (Huber / Newey-West) bounds where narrower (below)
            se_chk = np.sqrt(np.maximum(np.diag(np.nan_to_num(cov_chk)), 0.0))
            intervals, how = _intervals(problem, theta, cov_chk, se_chk, kept, s2)
        else:
            se_chk = se
            intervals, how = _intervals(problem, theta, cov, se, kept, s2)
        st.intervals, st.how = intervals, how
        profiled = [j for j in kept if j in st.exempt or how[j] != "laplace"]
        # the worst first: the largest path/Laplace disagreement gets the refit profile
        for k, j in enumerate(profiled):
            if k < MAX_PROFILES:
                (plo, phi), _ = _profile(st.full_res, st.full_jac, theta, free, j, cov if cov_chk is None else cov_chk,
                                         se_chk[j], s2, st.method, st.be, st.show)
                label = "profile likelihood (widened to Laplace where narrower)"
            else:
                (plo, phi) = intervals[j]
                label = "profile path (widened to Laplace where narrower)"
            # the chord-step profile can miss a re-optimisation the contact pattern needs: keep the wider of the
            # profile and the Laplace bounds on each side
            lo_l, hi_l = theta[j] - Z95 * se[j], theta[j] + Z95 * se[j]
            intervals[j] = (lo_l if not plo < lo_l else plo, hi_l if not phi > hi_l else phi)
            how[j] = label
        if robust or hac_used:
            sw_label = "sandwich (Huber)" if robust else "Newey-West sandwich (residuals correlated in time)"
            for j in kept:
                lo_l, hi_l = theta[j] - Z95 * se[j], theta[j] + Z95 * se[j]
                lo, hi = intervals[j]
                intervals[j] = (min(lo, lo_l), max(hi, hi_l))
                how[j] = sw_label if how[j] == "laplace" else how[j] + ", at least the " + sw_label
        # the final intervals obey the same rule as the Laplace ones: wider than REL_SE_MAX -> held, refit once
        wide = {}
        for j in kept:
            p = problem.spec[j]
            lo, hi = intervals[j]
            if p.is_offset_like or _pass == 2:
                continue
            plo, phi = _to_phys(problem, p, lo), _to_phys(problem, p, hi)
            span = phi / plo if plo > 0 and math.isfinite(phi) else math.inf
            rel = math.log(span) / (2 * Z95)
            if rel > _limit(p, problem):
                wide[j] = (f"its 95% interval ({how[j]}) {plo:.4g} .. {phi:.4g} spans a factor {span:.3g} "
                           f"(relative standard error {rel:.3g} > {_limit(p, problem):g}); held at the prior")
        if not wide:
            break
        for j, reason in wide.items():
            st.theta = st.theta.copy()
            st.theta[j] = prior[j]
            st.hold(j, reason)
        if not st.free.any():
            break
        st.theta, c2, msg2, nit2, _ = st.polish(st.theta, st.free, tol=1e-8)
        st.converged, st.msg, st.nit = st.converged and c2, msg2, st.nit + nit2
        if robust:
            _fit_reweight(st)


def _fit_result(st: FitState) -> FitResult:
    """The FitResult: estimates in SI with their intervals (or why each is held), the hint, the diagnostics."""
    problem, prior, n, m, theta, free = st.problem, st.prior, st.n, st.m, st.theta, st.free
    se, intervals, how, kept = st.se, st.intervals, st.how, st.kept
    phys = problem.physical(theta)
    phys_prior = problem.physical(prior)
    keys = list(phys)
    estimates = {}
    for j, p in enumerate(problem.spec):
        key = keys[j]
        val = phys[key]
        if not free[j]:
            estimates[key] = {"estimate": val, "std_error": None, "ci95": None, "identifiable": False,
                              "held_at_prior": p.name in st.held, "reason": st.not_id.get(p.name, "")}
            continue
        lo, hi = intervals[j]
        ci = [_to_phys(problem, p, lo), _to_phys(problem, p, hi)]
        sd = _phys_se(problem, p, val, theta[j], se[j])
        estimates[key] = {"estimate": val, "std_error": float(sd), "ci95": [float(ci[0]), float(ci[1])],
                          "identifiable": True, "interval": how[j]}
    pr = getattr(problem, "prior_info", None)
    for j, name in enumerate(problem.names):
        if pr is not None and name in pr.names:
            est = estimates[keys[j]]
            est["prior"] = pr.physical()[keys[j]]
            if est["identifiable"]:
                est["interval"] = est["interval"] + ", with the prior from " + pr.source
    if not st.converged:
        hint = (f"the local fit stopped after {st.nit} evaluations ({st.msg}): raise the limit "
                f"(max_iterations, now {st.max_iterations}), use more starts (--starts), or fit fewer parameters "
                "(--fix contact / --fit viscosity,radius,offset)")
    else:
        hint = ""
    res = FitResult(
        names=problem.names, spec=tuple(problem.spec), theta=theta, std_error=se, covariance=st.cov,
        correlation=st.corr, estimates=estimates, not_identifiable=st.not_id, loss=st.loss,
        residual_std_N=math.sqrt(st.s2_of(st.r, len(kept), raw=True)), dof=st.dof, iterations=st.nit, evaluations=st.be.evaluations,
        jacobians=st.be.jacobians, converged=bool(st.converged), message=str(st.msg), seconds=0.0,
        backend=st.be.name, method=st.method, condition_number=st.cond, eigenvalues=st.eig,
        weakest_direction=st.wk, residuals=st.r[:m], starts=st.starts, trace=st.trace, start_spread=st.spread,
        interval_method={keys[j]: how[j] for j in kept}, prior={keys[j]: phys_prior[keys[j]] for j in range(n)},
        held=st.held, hint=hint, covariance_data=st.cov_data)
    if st.weighted:
        r_raw = st.raw_res(theta)
        res.residuals = r_raw[:m]
        res.weights = st.sw ** 2
    from vascsim.calib.diagnostics import diagnose, robust_summary

    for j, p in enumerate(problem.spec):     # the fitted lag / window: the sensor's values now
        if p.sensor_key:
            setattr(problem.sensor, p.sensor_key, float(math.exp(theta[j])))
    res.diagnostics = diagnose(problem, res, st.full_jac(theta))
    res.diagnostics["radius_accuracy"] = getattr(problem, "radius_accuracy", RADIUS_REL_SE_MAX)
    res.diagnostics["covariance"] = ({"method": "Newey-West (residuals correlated in time)", **st.cov_lap_hac}
                                     if st.cov_lap_hac is not None else {"method": "sandwich (Huber)" if st.robust
                                                                         else "Laplace s^2 (J^T J)^-1"})
    if st.robust:
        res.diagnostics["robust"] = robust_summary(problem, res.weights, st.huber_c, st.sig, st.irls_total)
    elif st.local:
        res.diagnostics["robust"] = robust_summary(problem, res.weights, math.inf, st.sig, 0)
        res.diagnostics["robust"].update(method="local", threshold_sd=None, threshold_N=None,
                                         covariance="least squares on the samples kept",
                                         left_out=int(np.count_nonzero(st.sw == 0)))
    res.seconds = time.perf_counter() - st.t0
    return res


def _last_point(fn):
    """fn(theta), kept for the last theta asked (the solver and the checks ask for one point several times);
    ``.forget()`` drops it (the weights changed)."""
    memo = {}

    def get(th):
        key = th.tobytes()
        if key not in memo:
            memo.clear()
            memo[key] = fn(th)
        return memo[key]

    get.forget = memo.clear
    return get


def _data_rows_scaled(x, sw):
    """A copy of residuals (rows,) or a Jacobian (rows, n) with its first len(sw) (data) rows times sw."""
    y = x.copy()
    y[:sw.size] *= sw.reshape((-1,) + (1,) * (x.ndim - 1))
    return y


def _finite_jacobian(problem, th, J):
    if not np.all(np.isfinite(J)):
        bad = np.flatnonzero(~np.isfinite(J).all(axis=0))
        raise FitError("the Jacobian is not finite at the current parameters (" +
                       ", ".join(f"{problem.names[j]}={th[j]:.4g}" for j in bad[:4]) + "); try --fix for "
                       "the contact parameters or fewer parameters")


# residuals whose lag-1 autocorrelation has z = rho sqrt(samples) above this get the autocorrelation-consistent
# (Newey-West) covariance
HAC_Z = 5.0


def _hac_covariance(problem, js_of, r, m, s2, scale):
    """(covariance (p, p), info) of least squares with residuals correlated in time within each insertion:
    A^-1 B A^-1, A = Js^T Js (Js = js_of(): the column-scaled per-sample Jacobian, all rows), B = the data rows' score covariance with Bartlett
    weights up to lag L (Newey-West; L from the residuals' autocorrelation) plus s2 times the extra rows' (prior,
    smoothness) A; None when the residuals' lag-1 autocorrelation is not significant (then s2 A^-1 stands)."""
    d = problem.data
    rr = np.asarray(r[:m], dtype=np.float64)
    ins = np.broadcast_to(np.arange(d.mask.shape[0])[:, None], d.mask.shape)[d.mask]
    same1 = ins[1:] == ins[:-1]
    if m < 50 or not np.any(same1):
        return None
    den = float(rr @ rr)
    rho1 = float(rr[1:][same1] @ rr[:-1][same1]) / den if den > 0 else 0.0
    if not rho1 * math.sqrt(m) > HAC_Z:
        return None
    L = int(math.ceil(4 * (m / 100.0) ** (2.0 / 9.0)))
    for k in range(1, 101):
        same = ins[k:] == ins[:-k]
        rk = float(rr[k:][same] @ rr[:-k][same]) / den if same.any() else 0.0
        if rk < 0.05:
            L = max(L, k)
            break
    else:
        L = 100
    Js = js_of()          # the per-sample (column-scaled) Jacobian: only where the residuals are correlated
    G = Js[:m] * rr[:, None]
    B = G.T @ G
    for k in range(1, L + 1):
        same = ins[k:] == ins[:-k]
        S = G[:-k][same].T @ G[k:][same]
        B += (1.0 - k / (L + 1.0)) * (S + S.T)
    Je = Js[m:]
    if Je.shape[0]:
        B += s2 * (Je.T @ Je)
    Ai = np.linalg.pinv(Js.T @ Js)
    cov_s = Ai @ B @ Ai
    cov = cov_s / np.outer(scale, scale)
    ratio = float(np.median(np.diag(cov_s) / np.maximum(s2 * np.diag(Ai), 1e-300)))
    return cov, {"lag1_autocorrelation": rho1, "bandwidth_samples": L, "median_variance_ratio": ratio}


def _information_norm(problem, data_norms) -> np.ndarray:
    """(n,) column norms of the (weighted) Jacobian's data rows together with the prior rows (an earlier fit's
    information)."""
    cn = np.asarray(data_norms, dtype=np.float64) ** 2
    pj = problem.prior_jac() if hasattr(problem, "prior_jac") else np.zeros((0, cn.size))
    if pj.shape[0]:
        cn = cn + np.linalg.norm(pj, axis=0) ** 2
    return np.sqrt(cn)


def _model_force_derivative(problem, model_force) -> np.ndarray:
    """(samples,) time derivative (N/s) of the model force (mask order), per insertion."""
    d = problem.data
    F = np.zeros(d.mask.shape)
    F[d.mask] = model_force
    out = np.zeros_like(F)
    for b in range(F.shape[0]):
        n = int(d.mask[b].sum())
        if n > 2:
            out[b, :n] = np.gradient(F[b, :n], d.time_s[b, :n])
    return out[d.mask]


def _unfiltered_model(problem, theta):
    """(model force (B, T SUBSTEPS) before the sensor, drift coefficients or None) at theta."""
    row, corr, drift = problem._rows3(theta)
    return problem.raw_force(row, corr, U=problem.SUBSTEPS), (drift if drift.size else None)


def _sensor_checks(problem, res, keep=None, drift=True) -> dict | None:
    """What the least-squares residuals say about the sensor, from score tests against the kept parameters'
    Jacobian: a higher drift order (per-session Legendre term, Bayesian information criterion) or a delay
    (residuals along the model force's time derivative: a lag tau or averaging window W delays it by tau + W/2).
    Returns {"set": {sensor changes}, "why": text, ...} or None."""
    from vascsim.calib import sensor as _sensor
    from vascsim.calib.backends import make_backend

    sen = getattr(problem, "sensor", None)
    if sen is None or res.residuals is None:
        return None
    r_all = np.asarray(res.residuals)
    m = r_all.size
    keep = np.ones(m, dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    r = r_all * keep           # samples a local refit left out count nowhere
    s = float(res.residual_std_N)
    if not (m > 20 and s > 0):
        return None
    kept = [j for j, nm in enumerate(res.names) if nm not in res.held]
    J = make_backend("torch", problem).jacobian(res.theta)[:m] * keep[:, None]
    Q, _ = np.linalg.qr(J[:, kept]) if kept else (np.zeros((m, 0)), None)

    def project(C):
        C = C * (keep if C.ndim == 1 else keep[:, None])
        return C - Q @ (Q.T @ C)

    # 1. a delay: the model changes by c d(delay), c = d(recorded model force)/d(delay) (-F'(t) at no delay)
    lag_fixed = "lag_s" in sen.source and not str(sen.source["lag_s"]).startswith("estimated")
    win_fixed = "window_s" in sen.source and not str(sen.source["window_s"]).startswith("estimated")
    out = None
    nc = 0.0
    # (a fitted lag / window: the fit itself moves the delay; both declared: nothing to estimate)
    if not sen.fitted and not (lag_fixed and win_fixed):
        raw, drift_c = _unfiltered_model(problem, res.theta)
        meas = problem.measured

        def recorded(lag, win):
            f = problem._filter_rows_with(raw, lag, win)
            return problem._add_drift(f, drift_c)[problem.data.mask]

        base = recorded(sen.lag_s, sen.window_s)
        if sen.lag_s > 0:
            eps = 0.01 * sen.lag_s
            c = (recorded(sen.lag_s + eps, sen.window_s) - recorded(sen.lag_s - eps, sen.window_s)) / (2 * eps)
        else:
            c = -_model_force_derivative(problem, base)
        cp = project(c)
        nc = float(cp @ cp)
    if nc > 0:
        d_hat = -float(cp @ r) / nc
        se_d = s / math.sqrt(nc)
        z = d_hat / se_d
        if z > DELAY_Z:
            dt = float(np.median(problem.sample_dt[problem.sample_dt > 0])) if np.any(problem.sample_dt > 0) else 0.0
            # the delay that fits the recording best with the rest of the fit held (the score's linear step
            # under-shoots a lag comparable to the force's own time scale): a bounded 1-D search for each kind
            from scipy.optimize import minimize_scalar

            def loss(lag, win):
                e = (recorded(lag, win) - meas)[keep]
                e = e - e.mean()            # the offset follows
                return float(e @ e)

            opts = {}
            if not lag_fixed:
                w0 = sen.window_s
                o = minimize_scalar(lambda x: loss(x, w0), bounds=(0.0, 0.25), method="bounded",
                                    options={"xatol": 1e-5})
                opts["sensor lag"] = (float(o.fun), {"lag_s": float(o.x), "window_s": w0})
            if not win_fixed and dt > 0:
                l0 = sen.lag_s if lag_fixed else 0.0
                # an integrating ADC averages over at most its own sample period
                o = minimize_scalar(lambda x: loss(l0, x), bounds=(0.0, ADC_MAX_WINDOW * dt), method="bounded",
                                    options={"xatol": 1e-6})
                opts["sample averaging"] = (float(o.fun), {"lag_s": l0, "window_s": float(o.x)})
            kinds = sorted(opts, key=lambda k: opts[k][0])
            kind = kinds[0]
            if len(kinds) == 2:
                gap = (opts[kinds[1]][0] - opts[kinds[0]][0]) / s ** 2
                if gap < 10.0:     # the data cannot tell them apart: an ADC averages over at most its period
                    delay = opts["sensor lag"][1]["lag_s"]
                    kind = "sample averaging" if delay <= ADC_DELAY_FRACTION * dt else "sensor lag"
            change = dict(opts[kind][1])
            change["fit"] = ("lag_s",) if kind == "sensor lag" else ("window_s",)
            total = change["lag_s"] + change["window_s"] / 2
            out = {"set": change, "kind": kind, "z": z, "delay_s": total, "delay_se_s": se_d,
                   "why": f"the residuals follow the model force's time derivative (score z = {z:.1f}): the recording "
                          f"lags the model by about {total * 1e3:.3g} ms"}
    # 2. a higher drift order
    p = sen.drift_order
    if drift and p < _sensor.MAX_DRIFT_ORDER and out is None and \
            not str(sen.source.get("drift_order", "")).startswith("given"):
        B = _sensor.drift_basis(problem.data.time_s, problem.data.mask, problem.session_of, p + 1)
        C = B[problem.data.mask][:, p::p + 1]                      # the order p + 1 column of each session
        Cp = project(C)
        coef, *_ = np.linalg.lstsq(Cp, r, rcond=None)
        gain = float(r @ (Cp @ coef)) / s ** 2
        pen = DRIFT_BIC * C.shape[1] * math.log(int(keep.sum()))
        if gain > pen:
            out = {"set": {"drift_order": p + 1}, "kind": "offset drift", "chi2_gain": gain, "penalty": pen,
                   "why": f"a per-session offset drift of order {p + 1} explains chi^2 {gain:.0f} of the residuals "
                          f"(information criterion: more than {pen:.0f} for its {C.shape[1]} coefficients)"}
    return out


def _finish(problem, res, found) -> FitResult:
    """Record the sensor model and what the data said about it; name the causes found."""
    sen = getattr(problem, "sensor", None)
    if sen is None:
        return res
    info = sen.to_dict()
    info["found"] = [{k: v for k, v in f.items() if k != "set"} | {"set": {a: b for a, b in f["set"].items()
                                                                            if a != "fit"}} for f in found]
    res.diagnostics["sensor"] = info
    causes = []
    kinds = {f["kind"] for f in found}

    def fitted(key):
        st = res.estimates.get("sensor_" + key)
        if not st:
            return f"{getattr(sen, key) * 1e3:.3g} ms"
        if st.get("ci95"):
            return f"{st['estimate'] * 1e3:.3g} ms (95% interval {st['ci95'][0] * 1e3:.3g} .. {st['ci95'][1] * 1e3:.3g})"
        return f"{st['estimate'] * 1e3:.3g} ms (held: {st.get('reason', '')})"
    if "offset drift" in kinds:
        causes.append(f"offset drift: the sensor offset drifts within each session; a per-session polynomial of "
                      f"order {sen.drift_order} in time is fitted ({[f['why'] for f in found if f['kind'] == 'offset drift'][-1]}); "
                      "re-zero the sensor or let it warm up before recording, or keep --drift-order")
    if "sensor lag" in kinds:
        causes.append(f"sensor lag: {[f['why'] for f in found if f['kind'] == 'sensor lag'][0]}; a first-order "
                      f"sensor lag is fitted: {fitted('lag_s')}; declare sensor_lag_s in the session metadata (or "
                      "--sensor-lag-s) if the sensor's is known")
    if "sample averaging" in kinds:
        causes.append(f"sample averaging: {[f['why'] for f in found if f['kind'] == 'sample averaging'][0]}, as an "
                      f"integrating ADC's (each sample the mean over its last window); the window is fitted: "
                      f"{fitted('window_s')}; declare sensor_window_s in the session metadata (or --sensor-window-s)")
    if causes:
        rest = [c for c in res.diagnostics.get("likely_causes", []) if not c.startswith("unknown")]
        # a force scale from the other --mode explains structured residuals first (a drift or lag fitted on
        # top of the wrong model only soaks some of them up)
        mode = [c for c in rest if c.startswith("wrong --mode")]
        res.diagnostics["likely_causes"] = mode + causes + [c for c in rest if c not in mode]
    pr = getattr(problem, "prior_info", None)
    if pr is not None:
        res.diagnostics["prior"] = {"source": pr.source, "parameters": pr.physical(), "skipped": pr.skipped}
    return res


def huber_tau(c: float) -> float:
    """E[u^2 | |u| < c] for a standard normal u: the inliers' mean square of Gaussian noise clipped at c sd."""
    from scipy.stats import norm

    if not math.isfinite(c):
        return 1.0
    return 1.0 - 2.0 * c * norm.pdf(c) / (2.0 * norm.cdf(c) - 1.0)


def sandwich_covariance(J, w, s2, clip, m=None, psi2=None) -> np.ndarray:
    """Covariance (p, p) of a Huber M-estimate from its sandwich A^-1 B A^-1: A = sum of J_i J_i^T over the
    inliers (weight 1, psi' = 1; a down-weighted sample's psi' is 0), B = s2 A + sum over the down-weighted
    samples of psi_i^2 J_i J_i^T, psi_i^2 = clip^2 (a per-sample clip: psi is exactly +-clip, whatever the
    residual) unless ``psi2`` (m,) gives each one's (w r)^2 (bin weights; 0 for a left-out sample). J (rows, p):
    the unweighted Jacobian (rows beyond m, e.g. smoothness rows, count as inliers); w (m,) the weights; s2 the
    inliers' residual variance; clip = c sigma (N). With every weight 1 it is the least-squares Laplace
    s2 (J^T J)^-1."""
    m = len(w) if m is None else m
    inl = np.ones(J.shape[0], dtype=bool)
    inl[:m] = np.asarray(w) >= 1.0
    Ji, Jc = J[inl], J[~inl]
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    A = (Ji / scale).T @ (Ji / scale)
    Ai = np.linalg.pinv(A)
    p2 = np.full(int((~inl).sum()), clip ** 2) if psi2 is None else np.asarray(psi2)[~inl[:m]]
    C = (Jc / scale).T @ ((Jc / scale) * p2[:, None])
    cov_s = s2 * Ai + (Ai @ C @ Ai if Jc.shape[0] else 0.0)
    return cov_s / np.outer(scale, scale)


def _local(full_res, full_normal, x0, free, method, max_iterations, be, show, tol=1e-10):
    """Polish the free parameters from x0; returns (theta, converged, message, evaluations, loss)."""
    if _DEBUG:
        import traceback
        _t = time.perf_counter()
        _e, _j = be.evaluations, be.jacobians
        out = _local_(full_res, full_normal, x0, free, method, max_iterations, be, show, tol)
        sys.stderr.write(f"[local from line {traceback.extract_stack()[-2].lineno}: {be.evaluations - _e} evals "
                         f"{be.jacobians - _j} jacs {time.perf_counter() - _t:.2f} s free {int(free.sum())}]\n")
        return out
    return _local_(full_res, full_normal, x0, free, method, max_iterations, be, show, tol)


def _local_(full_res, full_normal, x0, free, method, max_iterations, be, show, tol):
    x0 = np.asarray(x0, dtype=np.float64)
    idx = np.flatnonzero(free)

    def expand(x):
        th = x0.copy()
        th[idx] = x
        return th

    fun = lambda x: full_res(expand(x))  # noqa: E731

    def normal(x):
        A, g, _ = full_normal(expand(x))
        return A[np.ix_(idx, idx)], g[idx]

    if method == "lm":
        x, conv, msg, nit = levenberg_marquardt(fun, normal, x0[idx], max_iterations, tol)
    else:
        x, conv, msg, nit = _adam(lambda x: (fun(x), normal(x)[1]), x0[idx], max_iterations * 20, show)
    th = expand(x)
    r = full_res(th)
    return th, bool(conv), str(msg), nit, float(r @ r)


def levenberg_marquardt(fun, normal, x, max_nfev, tol):
    """Minimise |fun(x)|^2 by Levenberg-Marquardt on the Gauss-Newton pieces ``normal(x)`` -> (J^T J, J^T r)
    (from the fused kernels: no Jacobian is formed). Each parameter is scaled by its Jacobian column norm at
    the start (floored at 1e-9 of the largest), as MINPACK with x_scale="jac"; the damping follows Nielsen
    (1999). Stops when the actual and predicted relative reductions of the cost are both below ``tol``, the
    scaled step is below ``tol`` of the scaled parameters, or the scaled gradient is below ``tol``; each
    residual evaluation counts towards ``max_nfev``. Returns (x, converged, message, evaluations)."""
    r = fun(x)
    cost = float(r @ r)
    nfev = 1
    A, g = normal(x)
    d = np.sqrt(np.maximum(np.diag(A), 0.0))
    d = np.maximum(d, 1e-9 * max(float(d.max()) if d.size else 0.0, 1e-300))
    lam, nu = 1e-3, 2.0
    while True:
        cn = np.sqrt(np.maximum(np.diag(A), 0.0))
        if cost == 0.0 or np.max(np.abs(g) / np.maximum(cn * math.sqrt(cost), 1e-300), initial=0.0) <= tol:
            return x, True, "the gradient is orthogonal to the residuals (gtol)", nfev
        if nfev >= max_nfev:
            return x, False, f"the maximum number of residual evaluations ({max_nfev}) is exceeded", nfev
        try:
            dx = -np.linalg.solve(A + lam * np.diag(d * d), g)
        except np.linalg.LinAlgError:
            lam, nu = lam * nu, nu * 2.0
            continue
        xt = x + dx
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                rt = fun(xt)
            ct = float(rt @ rt)
        except FitError:          # the step left the valid region: a shorter one
            ct = math.inf
        nfev += 1
        pred = -(2.0 * float(g @ dx) + float(dx @ (A @ dx)))
        actual = cost - ct
        small_step = np.linalg.norm(d * dx) <= tol * (np.linalg.norm(d * x) + tol)
        if pred > 0 and actual > 1e-4 * pred:
            rho = actual / pred
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            converged_f = actual <= tol * cost and pred <= tol * cost
            x, cost = xt, ct
            A, g = normal(x)
            if converged_f:
                return x, True, "both actual and predicted relative reductions in the cost are below tol (ftol)", nfev
            if small_step:
                return x, True, "the relative step is below tol (xtol)", nfev
        else:
            if small_step or (pred <= 0 and np.isfinite(ct)):
                return x, True, "no step reduces the cost further (at round-off)", nfev
            lam, nu = lam * nu, nu * 2.0


def gram_root(G: np.ndarray) -> np.ndarray:
    """R (n, n) with R^T R = G (symmetric positive semi-definite), accurate per column however differently the
    columns are scaled (the eigenvectors of the unit-diagonal scaled G)."""
    s = np.sqrt(np.maximum(np.diag(G), 0.0))
    s1 = np.where(s > 0, s, 1.0)
    w, V = np.linalg.eigh(G / np.outer(s1, s1))
    return (np.sqrt(np.maximum(w, 0.0))[:, None] * V.T) * s[None, :]


def _noise_level(problem, estimated) -> float:
    d = problem.data
    decl = d.noise_N[np.isfinite(d.noise_N)] if getattr(d, "noise_N", None) is not None else np.zeros(0)
    sig = float(np.median(decl)) if decl.size else float(estimated)
    # a floor: a noise-free recording (e.g. `serve --record`, whose force_N is the model's own output) would
    # otherwise scale every test and step by zero; 1e-7 of the RMS force is below any sensor and above round-off
    meas = problem.measured
    floor = max(1e-7 * float(np.sqrt(np.mean(meas ** 2))) if meas.size else 0.0, 1e-15)
    return sig if np.isfinite(sig) and sig > floor else floor


def _starts(problem: Problem, x0, starts, seed, free):
    """``starts`` starting points around x0 (x0 itself first), scattered by parameter kind, and their losses
    from ONE kernel launch."""
    rng = np.random.default_rng(seed)
    n = len(x0)
    sd = np.zeros(n)
    meas = problem.measured
    for k, p in enumerate(problem.spec):
        if p.kind == "radius":
            sd[k] = 0.1
        elif p.is_offset_like:
            sd[k] = 0.1 * float(np.std(meas)) if meas.size else 0.0
        else:
            sd[k] = 0.5     # log parameters: a factor ~1.6
    th = x0[None, :] + rng.normal(0.0, 1.0, (starts, n)) * sd * free
    th[0] = x0
    return list(th), problem.batch_losses(th)


def _weak_parameters(problem, theta, r, J, free, m, s2=None) -> dict[int, str]:
    """Free parameters the data cannot constrain at theta, with the reason: a (near-)null direction of the
    column-scaled Jacobian, or a relative standard error above REL_SE_MAX. Of a confounded group only the
    weakest goes per round (the others may become identifiable once it is held)."""
    kept = np.flatnonzero(free)
    n_k = kept.size
    if s2 is None:
        s2 = float(r[:m] @ r[:m]) / max(1, m - n_k)
    s2 = max(s2, s2_floor(problem))
    Jk = J[:, kept]
    scale = np.linalg.norm(Jk, axis=0)
    zero = scale == 0
    scale[zero] = 1.0
    Js = Jk / scale
    G = Js.T @ Js
    w, V = np.linalg.eigh(G)                       # G = V diag(w) V^T; singular values of Js = sqrt(w)
    w = np.maximum(w, 0.0)
    sv, Vt = np.sqrt(w[::-1]), V[:, ::-1].T
    cov = s2 * np.linalg.pinv(G) / np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    cond_se = np.sqrt(s2) / scale           # the standard error if every other parameter were known
    cond_se[zero] = np.inf
    rel = np.array([_rel_se(problem, problem.names[kept[j]], theta[kept[j]], se[j]) for j in range(n_k)])
    rel_c = np.array([_rel_se(problem, problem.names[kept[j]], theta[kept[j]], cond_se[j]) for j in range(n_k)])
    null = set()
    for k in np.flatnonzero(sv < NULL_SV * sv[0]):
        for j in np.flatnonzero(np.abs(Vt[k]) > 0.3):
            null.add(int(j))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    out: dict[int, str] = {}
    lim = np.array([_limit(problem.names[kept[j]], problem) for j in range(n_k)])
    bad = [j for j in range(n_k) if j in null or not rel[j] <= lim[j]]
    # 1. weak on its own: even with everything else known the data hardly see it
    for j in bad:
        if not rel_c[j] <= lim[j]:
            out[kept[j]] = _below_noise_reason(problem, problem.names[kept[j]], rel_c[j])
    if out:
        return out
    # 2. confounded: hold the weakest of the group, name its partner
    j = max(bad, key=lambda j: rel[j] if np.isfinite(rel[j]) else np.inf, default=None)
    if j is None:
        return out
    c = np.nan_to_num(np.abs(corr[j]), nan=0.0)
    c[j] = 0.0
    partner = int(np.argmax(c))
    pname = problem.names[kept[partner]]
    if j in null:
        why = f"a null direction of the data: confounded with {_label(pname)} (they change the force the same way)"
    else:
        if abs(corr[j, partner]) >= CONFOUND_CORR:
            why = (f"relative standard error {rel[j]:.3g} > {lim[j]:g}: confounded with {_label(pname)} "
                   f"(correlation {corr[j, partner]:+.3f})")
        else:
            why = (f"relative standard error {rel[j]:.3g} > {lim[j]:g} once the other parameters are fitted too "
                   f"(its force overlaps several of theirs; most with {_label(pname)}, correlation "
                   f"{corr[j, partner]:+.3f})")
    if problem.names[kept[j]] == "log_viscosity" and problem.mode == "paper":
        why += "; in paper mode viscosity and the shear coefficient act as one product k*eta where shear dominates"
    out[kept[j]] = why
    return out


def _laplace(problem, theta, r, J, free, m):
    kept = np.flatnonzero(free)
    s2 = max(float(r[:m] @ r[:m]) / max(1, m - kept.size), s2_floor(problem))
    Jk = J[:, kept]
    scale = np.linalg.norm(Jk, axis=0)
    scale[scale == 0] = 1.0
    cov_k = s2 * np.linalg.pinv((Jk / scale).T @ (Jk / scale)) / np.outer(scale, scale)
    cov = np.full((len(theta), len(theta)), np.nan)
    cov[np.ix_(kept, kept)] = cov_k
    se = np.full(len(theta), np.nan)
    se[kept] = np.sqrt(np.maximum(np.diag(cov_k), 0.0))
    return cov, se, kept, s2


def _segment_contact(problem, theta) -> np.ndarray:
    """(N,) fraction of each segment's samples with the tip touching the wall at theta."""
    row, corr = problem.rows_np(theta)
    d = problem.data
    f = problem.sim.rollout(d.depth_m, d.velocity_m_s, d.angle_rad, params=row[None, :], radius_correction=corr[None, :])
    m = d.mask & (f.segment >= 0)
    seg = f.segment[m]
    touch = ((f.flags & 2) > 0)[m]
    n = problem.vessel.segment_count
    cnt = np.bincount(seg, minlength=n)
    return np.bincount(seg, weights=touch.astype(float), minlength=n) / np.maximum(cnt, 1)


def _edge_pinned(problem, theta, prior, free) -> dict[int, str]:
    """Radii the fit moved onto the edge of wall contact: no contact in their segment at the prior, some at
    the fit (the data would push them further, the wall stops them: the Laplace interval would be one-sided
    and false), or the reverse (contact at the prior, the radius grown until it is gone)."""
    idx = [j for j, p in enumerate(problem.spec) if p.kind == "radius" and free[j]]
    if not idx:
        return {}
    c_fit = _segment_contact(problem, theta)
    c_pri = _segment_contact(problem, prior)
    out = {}
    for j in idx:
        i = problem.spec[j].segment
        if c_pri[i] == 0 and c_fit[i] > 0:
            out[j] = ("the fit shrank it onto the edge of wall contact (no contact at the nominal radius, "
                      f"{c_fit[i]:.1%} of the segment's samples touching at the fit): the blood-flow data push it "
                      "further and the wall stops it, so no interval holds; held at the nominal radius")
        elif c_pri[i] > 0 and c_fit[i] == 0:
            out[j] = ("the fit widened it until the wall contact in its segment vanished: no interval holds; "
                      "held at the nominal radius")
    return out


# prior uncertainty of a parameter held at its prior value (1 sd, relative; by calib.params kind), propagated
# into the others
PRIOR_REL_SD = {"radius": 0.05, "viscosity": 0.2, "contact_stiffness": 0.5, "friction": 0.5, "shear": 0.2,
                "pressure_drop": 0.3, "flow": 0.3}




def _nuisance_columns(problem, theta, m):
    """(d F / d log c, relative sd) of the model constants given an uncertainty (``calibrate(...,
    shear_uncertainty=)``) that are not fitted."""
    from vascsim.core.forcemodel import COL

    out = []
    row, corr = problem.rows_np(theta)
    f0 = None
    for key, sd in getattr(problem, "_nuisance", {}).items():
        if key == "shear_coefficient" and P.find(problem.spec, "shear") is not None:
            continue
        if row[COL[key]] == 0:
            continue
        if f0 is None:
            f0 = problem.forces_np(row[None, :], corr[None, :])[problem.data.mask]
        r1 = row.copy()
        r1[COL[key]] *= math.exp(1e-4)
        f1 = problem.forces_np(r1[None, :], corr[None, :])[problem.data.mask]
        out.append(((f1 - f0) / 1e-4, sd))
    return out


def _prior_sd(problem, p, th) -> float:
    """1-sd prior uncertainty in theta units of parameter ``p`` (a calib.params.Param or its name; radius: 5%
    of the radius; offset and drift: 10% of the force spread; a parameter with a prior from an earlier fit:
    that prior's)."""
    p = P.as_param(p)
    pr = getattr(problem, "prior_info", None)
    if pr is not None and p.name in pr.names:
        return pr.sd(p.name)
    if p.kind == "radius":
        R = problem.a + (problem.R0[p.segment] - problem.a) * math.exp(th)
        return PRIOR_REL_SD["radius"] * R / (R - problem.a)
    if p.is_offset_like:
        return 0.1 * float(np.std(problem.measured))
    return PRIOR_REL_SD.get(p.kind, 0.3)


def _mask(n, idx) -> np.ndarray:
    out = np.zeros(n, dtype=bool)
    out[list(idx)] = True
    return out


def _profile(full_res, full_jac, theta, free, j, cov, se_j, s2, method, be, show):
    """Profile-likelihood 95% interval of parameter j (theta units): theta_j fixed at trial values, every
    other free parameter refitted (warm-started on the regression path), until the loss rises by 3.84 s^2."""
    base = float(full_res(theta) @ full_res(theta))
    others = free.copy()
    others[j] = False
    step = np.nan_to_num(cov[:, j]) / max(se_j, 1e-300)
    oi = np.flatnonzero(others)
    Jo = np.ascontiguousarray(full_jac(theta)[:, oi].T)
    if oi.size:   # the chord steps' normal equations, factored once (as a QR of Jo, at a fraction of its cost)
        from scipy.linalg import cho_factor, cho_solve

        Gf = cho_factor(Jo @ Jo.T)

    def dchi(sign, t):
        """chi^2 rise at theta_j = theta_j + sign t se_j, the others re-optimised by three Gauss-Newton chord
        steps (the Jacobian of the optimum, factored once) from the regression path."""
        x = theta + sign * t * step
        x[j] = theta[j] + sign * t * se_j
        try:
            r = full_res(x)
        except FitError:      # the trial point left the valid region (e.g. a radius below the catheter's):
            return math.inf   # beyond any 95% level
        loss = float(r @ r)
        for _ in range(3 if oi.size else 0):
            y = x.copy()
            y[oi] -= cho_solve(Gf, Jo @ r)
            try:
                ry = full_res(y)
            except FitError:  # a chord step out of the valid region: keep the last valid point
                break
            ly = float(ry @ ry)
            if not ly < loss:
                break
            x, r, loss = y, ry, ly
        return (loss - base) / s2

    q = Z95 ** 2
    ends = []
    for sign in (-1.0, 1.0):
        t_in, d_in, t_out, d_out, t = 0.0, 0.0, None, None, 1.96
        for _ in range(4):
            d = dchi(sign, t)
            if d >= q:
                t_out, d_out = t, d
            else:
                t_in, d_in = t, d
            if t_out is None:
                if t >= 60.0:
                    break
                t = min(t * max(1.5, math.sqrt(q / max(d, 0.05))), 60.0)
            else:
                if t_out - t_in < 0.1 * t_out or not math.isfinite(d_out):
                    break
                t = t_in + (q - d_in) / max(d_out - d_in, 1e-12) * (t_out - t_in)
        if t_out is None:
            end = math.inf
        elif not math.isfinite(d_out):
            end = t_out   # the valid region ends between t_in and t_out: the conservative bound
        else:
            end = t_in + (q - d_in) / max(d_out - d_in, 1e-12) * (t_out - t_in)
        ends.append(theta[j] + sign * end * se_j)
    return (min(ends), max(ends)), "profile likelihood"



def _open_intervals(problem, theta, r, J, free, m, exempt=()) -> dict[int, str]:
    """Parameters whose loss along the profile path does not reach the 95% level within 3 standard errors
    on a side (the data do not bound them there: typically a radius pinned at the edge of wall contact), or
    whose profile-path interval spans more than a factor 10."""
    cov, se, kept, s2 = _laplace(problem, theta, r, J, free, m)
    se_x = se.copy()
    iv, how = _intervals(problem, theta, cov, se_x, kept, s2, worst_only=True, skip=exempt)
    out = {}
    for j in kept:
        name = problem.names[j]
        if how[j].startswith("profile path (open"):
            out[j] = ("the data do not bound it: the loss along its profile path stays below the 95% level "
                      "beyond 3 standard errors on one side (the Laplace interval would be false); held at the prior")
        elif how[j] == "profile path":
            lo, hi = _to_phys(problem, name, iv[j][0]), _to_phys(problem, name, iv[j][1])
            why = ": wall contact switches along it" if problem.contact["in_data"] else ""
            out[j] = (f"the Laplace approximation fails here (the loss is far from quadratic{why}); the interval "
                      f"along its profile path, {lo:.4g} .. {hi:.4g}, is only a lower bound on the true one; held at "
                      "the prior")
    return out


def _below_noise_reason(problem, p, rel_c):
    p = P.as_param(p)
    if p.kind == "viscosity":
        return (f"blood-flow force below the noise: even with every other parameter known its relative standard "
                f"error would be {rel_c:.3g} (> {REL_SE_MAX:g}); held at the prior")
    if p.kind == "radius":
        return (f"its force (blood flow only, no wall contact in this segment) is too small against the noise: "
                f"relative standard error {rel_c:.3g} even with every other parameter known, more than the mesh's "
                f"own {getattr(problem, 'radius_accuracy', RADIUS_REL_SE_MAX):.3g} (--radius-accuracy); held at "
                f"the nominal radius")
    if p.kind in ("contact_stiffness", "friction"):
        return (f"too little wall contact in the data: relative standard error {rel_c:.3g} even with every other "
                "parameter known; held at the prior")
    return f"the data hardly see it: relative standard error {rel_c:.3g} even with every other parameter known"


def _label(p):
    """Parameter ``p`` (a calib.params.Param or its name) for messages: "viscosity", "the radius of segment 3"."""
    return P.as_param(p).label


def _rel_se(problem, p, th, se_th) -> float:
    """Relative standard error of the physical value of ``p`` (a calib.params.Param or its name; offset and
    drift: relative to the recorded force's spread)."""
    if not np.isfinite(se_th):
        return math.inf
    p = P.as_param(p)
    if p.kind == "radius":
        a, R0 = problem.a, problem.R0[p.segment]
        R = a + (R0 - a) * math.exp(min(th, 50.0))
        return (R - a) * se_th / R
    if p.is_offset_like:
        ref = max(float(np.std(problem.measured)), 1e-300)
        return se_th / ref
    return float(se_th)   # log parameters: the relative error


def _phys_se(problem, p, val, th, se_th):
    """Standard error of the physical value ``val`` from theta's ``se_th`` (``p``: a Param or its name)."""
    p = P.as_param(p)
    if p.transform == "log":
        return val * se_th
    if p.transform == "radius":
        return (val - problem.a) * se_th
    return se_th


def _to_phys(problem, p, t):
    """Theta value ``t`` of ``p`` (a calib.params.Param or its name) -> its physical value (SI)."""
    p = P.as_param(p)
    if p.transform == "log":
        return math.exp(min(t, 700.0))
    if p.transform == "radius":
        return problem.a + (problem.R0[p.segment] - problem.a) * math.exp(min(t, 700.0))
    return t


# Laplace is called poor for a parameter when the true loss at its +-1.96 SE points along the profile path
# differs from the quadratic model's 3.84 by more than this fraction
LAPLACE_TOL = 0.4
PATH_T = (-3.0, -2.5, -1.96, -1.5, -1.0, 1.0, 1.5, 1.96, 2.5, 3.0)


def _intervals(problem, theta, cov, se, kept, s2, worst_only=False, skip=()):
    """95% intervals in theta units. Laplace, checked along each parameter's profile path (the others moved
    by their regression on it, theta + t Sigma[:, j] / sigma_j): all paths' points in ONE batched launch.
    Where the true chi^2 increase at t = +-1.96 is off 3.84 by more than LAPLACE_TOL, the interval is where
    the path's chi^2 increase crosses 3.84 (labelled "profile path")."""
    n = len(theta)
    out = [(math.nan, math.nan)] * n
    how = ["laplace"] * n
    for j in kept:
        out[j] = (theta[j] - Z95 * se[j], theta[j] + Z95 * se[j])
    if not len(kept) or not s2 > 0:
        return out, how
    base = problem.batch_losses(theta[None, :])[0]
    steps = {j: np.nan_to_num(cov[:, j]) / max(se[j], 1e-300) for j in kept}
    if problem.B * 2 * len(kept) > 40000:   # keep the launch bounded
        return out, how
    # stage 1: the +-1.96 points of every path in one launch
    P = np.array([theta + t * steps[j] for j in kept for t in (-Z95, Z95)])
    d1 = (problem.batch_losses(P).reshape(len(kept), 2) - base) / s2
    off = np.max(np.abs(d1 - Z95 ** 2), axis=1)
    off[[a for a, j in enumerate(kept) if j in skip]] = -1.0
    bad = [a for a in range(len(kept)) if off[a] > LAPLACE_TOL * Z95 ** 2]
    if worst_only and bad:
        bad = [int(np.argmax(off))]
    if not bad:
        return out, how
    # stage 2: the whole path of the failing ones, to find where it crosses 3.84
    P = np.array([theta + t * steps[kept[a]] for a in bad for t in PATH_T])
    d2 = (problem.batch_losses(P).reshape(len(bad), len(PATH_T)) - base) / s2
    t = np.array(PATH_T)
    for row, a in enumerate(bad):
        j = kept[a]
        d = d2[row]
        lo_t = _cross(t[:5][::-1], d[:5][::-1])     # from -1 outwards
        hi_t = _cross(t[5:], d[5:])
        lo = theta[j] + lo_t * se[j] if lo_t is not None else -math.inf
        hi = theta[j] + hi_t * se[j] if hi_t is not None else math.inf
        out[j] = (lo, hi)
        how[j] = "profile path" + ("" if lo_t is not None and hi_t is not None else " (open: beyond 3 SE)")
    return out, how


def _cross(t, d):
    """First t (moving outwards) where d crosses 3.84, linearly interpolated; None if it never does."""
    prev_t, prev_d = 0.0, 0.0
    for ti, di in zip(t, d):
        if di >= Z95 ** 2:
            if not np.isfinite(di):
                return ti
            f = (Z95 ** 2 - prev_d) / max(di - prev_d, 1e-300)
            return prev_t + f * (ti - prev_t)
        prev_t, prev_d = ti, di
    return None


def _adam(fun_grad, theta, iters, show, lr=0.01):
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    prev = math.inf
    for k in range(1, iters + 1):
        r, jtr = fun_grad(theta)
        g = 2 * jtr
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        theta = theta - lr * (m / (1 - 0.9 ** k)) / (np.sqrt(v / (1 - 0.999 ** k)) + 1e-12)
        loss = float(r @ r)
        show(k, loss)
        if abs(prev - loss) < 1e-10 * max(loss, 1e-30):
            return theta, True, "loss stopped changing", k
        prev = loss
    return theta, False, f"Adam did not converge in {iters} iterations", iters
