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


def _calibration(spec: dict, out: Path) -> dict:
    from vascsim.calib.data import load_sessions
    from vascsim.calib.fit import calibrate
    from vascsim.calib.problem import Problem
    from vascsim.calib.report import calibrated_model, write_report
    from vascsim.core.params import Params
    from vascsim.core.vessel import VesselModel

    st = spec.get("settings", {})
    vessel = VesselModel.load(spec["vessel"])
    params = Params.load(spec["params"]) if spec.get("params") else Params()
    if "start" in st:
        params = params.replace(**st["start"])
    data = load_sessions(spec["sessions"])
    fit = st.get("fit", ["viscosity", "radius"])
    pb = Problem(vessel, params, data, mode=st.get("mode", "paper"), fit=tuple(fit))
    res = calibrate(pb, backend=st.get("backend", "torch"), method=st.get("method", "lm"))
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
