"""What one job does (runs inside a Ray worker): a calibration or a batch of simulations."""

from __future__ import annotations

import time
import traceback
from pathlib import Path

import numpy as np

from vascsim.core.hashing import file_sha256


def inputs_sha256(spec: dict) -> dict:
    """sha256 of every input file of a job spec, keyed by its path (a missing file: None)."""
    out = {}
    files = [spec[k] for k in ("vessel", "params") if isinstance(spec.get(k), str)]
    files += list(spec.get("sessions", []) or [])
    for f in files:
        out[str(f)] = file_sha256(f) if Path(f).is_file() else None
    return out


def run_job(kind: str, spec: dict, out_dir: str) -> dict:
    """Returns a result row; never raises (the error is recorded in the row)."""
    t0 = time.perf_counter()
    row = {"kind": kind, "status": "ok", "error": None}
    try:
        row["inputs_sha256"] = inputs_sha256(spec)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if kind == "calibration":
            row.update(_calibration(spec, out))
            if not row.get("converged"):
                row["status"] = "not_converged"
                row["error"] = f"the fit did not converge: {row.get('message')}"
        else:
            row.update(_simulation(spec, out))
    except BaseException as e:  # noqa: BLE001 - a job's failure is data, not a crash of the sweep
        row["status"] = "failed"
        row["error"] = f"{type(e).__name__}: {e}"
        row["traceback"] = traceback.format_exc(limit=5)
    row["seconds"] = time.perf_counter() - t0
    return row


def batch_key(spec: dict) -> tuple:
    """Calibration jobs with the same key run in one calibrate_many batch (one vessel, mode and fit options)."""
    st = spec.get("settings", {})
    return (spec["vessel"], st.get("mode", "paper"), st.get("backend", "torch"), st.get("method", "lm"))


def _problem(spec: dict):
    from vascsim.calib.data import load_sessions
    from vascsim.calib.problem import Problem
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel

    st = spec.get("settings", {})
    vessel = VesselModel.load(spec["vessel"])
    params = Params.load(spec["params"]) if spec.get("params") else Params()
    if "start" in st:
        params = params.replace(**st["start"])
    data = load_sessions(spec["sessions"])
    fit = st.get("fit", ["viscosity", "radius"])
    return Problem(vessel, params, data, mode=st.get("mode", "paper"), fit=tuple(fit))


def _calibration_row(spec: dict, out: Path, pb, res) -> dict:
    from vascsim.calib.report import calibrated_model, write_report

    st = spec.get("settings", {})
    model = calibrated_model(pb, res)
    model.save(out / "model.json")
    if st.get("report", True):
        write_report(pb, res, model, out / "report", model_path=out / "model.json", vessel_path=spec["vessel"],
                     params_path=spec.get("params"))
    row = {"loss_N2": res.loss, "converged": res.converged, "message": res.message, "iterations": res.iterations,
           "model": str(out / "model.json"), "estimates": res.estimates}
    vis = res.estimates.get("viscosity_Pa_s")
    if vis:
        row["viscosity_Pa_s"] = vis["estimate"]
        row["viscosity_ci95_lo"], row["viscosity_ci95_hi"] = (vis["ci95"] or [None, None])
    return row


def _calibration(spec: dict, out: Path) -> dict:
    from vascsim.calib.fit import calibrate

    st = spec.get("settings", {})
    pb = _problem(spec)
    res = calibrate(pb, backend=st.get("backend", "torch"), method=st.get("method", "lm"))
    return _calibration_row(spec, out, pb, res)


def run_calibrations(specs: list[dict], out_dirs: list[str]) -> list[dict]:
    """Result rows of calibration jobs sharing one batch_key, fitted at once (calib.batched.calibrate_many:
    each fit equals its fit alone); never raises (a job's error is recorded in its row)."""
    from vascsim.calib.batched import calibrate_many

    t0 = time.perf_counter()
    rows, problems, where = [], [], []
    for k, spec in enumerate(specs):
        row = {"kind": "calibration", "status": "ok", "error": None}
        try:
            row["inputs_sha256"] = inputs_sha256(spec)
            Path(out_dirs[k]).mkdir(parents=True, exist_ok=True)
            problems.append(_problem(spec))
            where.append(k)
        except BaseException as e:  # noqa: BLE001 - a job's failure is data
            row.update(status="failed", error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc(limit=5))
        rows.append(row)
    if problems:
        st = specs[where[0]].get("settings", {})
        try:
            results = calibrate_many(problems, backend=st.get("backend", "torch"), method=st.get("method", "lm"))
        except BaseException as e:  # noqa: BLE001 - the whole batch failed (e.g. a kernel error): each job says so
            results = [e] * len(problems)
        for k, pb, res in zip(where, problems, results):
            row = rows[k]
            try:
                if isinstance(res, BaseException):
                    raise res
                row.update(_calibration_row(specs[k], Path(out_dirs[k]), pb, res))
                if not row.get("converged"):
                    row["status"] = "not_converged"
                    row["error"] = f"the fit did not converge: {row.get('message')}"
            except BaseException as e:  # noqa: BLE001
                row.update(status="failed", error=f"{type(e).__name__}: {e}")
    for row in rows:
        row["seconds"] = (time.perf_counter() - t0) / len(rows)   # the batch's time, shared
        row["batch_size"] = len(rows)
    return rows


def _simulation(spec: dict, out: Path) -> dict:
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel
    from vascsim.kernels.simulator import Simulator, motion_batch

    vessel = VesselModel.load(spec["vessel"])
    params = Params.from_dict(spec.get("params") or {})
    d, ang = motion_batch(spec["profile"], spec["batch"], spec["steps"], spec["dt_s"], vessel)
    f = Simulator(vessel, params, spec.get("mode", "paper")).rollout(d, None, ang, dt_s=spec["dt_s"])
    from vascsim.cli import forces_npz

    np.savez_compressed(out / "forces.npz", **forces_npz(np.arange(d.shape[1]) * spec["dt_s"], d, f))
    return {"peak_force_N": float(np.abs(f.force_N).max()), "mean_force_N": float(f.force_N.mean()),
            "peak_contact_N": float(np.abs(f.contact_N).max()), "output": str(out / "forces.npz")}
