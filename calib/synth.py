"""Synthetic sessions from known parameters with a force-sensor model: the ground truth for tests and demos."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vascsim.core.forcemodel import forces
from vascsim.core.jsonio import write_json
from vascsim.core.motion import motion_profile
from vascsim.core.params import Params
from vascsim.core.session import write_session
from vascsim.core.vessel import VesselModel


def synth_sessions(vessel: VesselModel, params: Params, out_dir, *, mode="paper", insertions=10,
                   sample_rate_hz=200.0, noise_fraction=0.05, offset_N=0.0, quantum_N=0.0, seed=0,
                   radius_scale=None, profile="strokes", speed_m_s=0.01, overwrite=False) -> dict:
    """Write ``insertions`` session CSVs (one insertion each) and ``truth.json`` into out_dir.

    The true vessel is ``vessel`` with radii times ``radius_scale`` (N,) (default: random +-3%); the sensor
    adds Gaussian noise of ``noise_fraction`` times the RMS of the true force, an offset and quantisation.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    n = vessel.segment_count
    scale = rng.uniform(0.97, 1.03, n) if radius_scale is None else np.asarray(radius_scale, dtype=np.float64)
    true_vessel = vessel.with_radii(vessel.segment_radius_m * scale)
    dt = 1.0 / sample_rate_hz
    files = []
    traces = []
    for k in range(insertions):
        speed = speed_m_s * rng.uniform(1.0, 3.0)
        steps = int(1.05 * vessel.route_length_m / (speed / 4 if profile == "strokes" else speed) / dt)
        depth, angle = motion_profile(profile, steps, dt, vessel.route_length_m, speed_m_s=speed, seed=seed * 7919 + k,
                                      stroke_m=min(0.02, vessel.route_length_m / 4))
        t = np.arange(steps) * dt
        vel = np.gradient(depth, dt)
        f = forces(true_vessel, params, depth, vel, angle, mode=mode)["force_N"]
        traces.append((t, depth, angle, vel, f))
    rms = float(np.sqrt(np.mean(np.concatenate([tr[4] for tr in traces]) ** 2)))
    sigma = noise_fraction * rms
    if not overwrite:  # refuse before writing anything: a half-replaced set of sessions is worse than none
        for k in range(len(traces)):
            p = out / f"session_{k:03d}.csv"
            if p.exists():
                from vascsim.core.errors import InputError

                raise InputError(f"{p} exists; pass --overwrite (overwrite=True) to replace it", file=str(p))
    for k, (t, depth, angle, vel, f) in enumerate(traces):
        meas = f + offset_N + rng.normal(0.0, sigma, f.shape)
        if quantum_N > 0:
            meas = np.round(meas / quantum_N) * quantum_N
        p = out / f"session_{k:03d}.csv"
        write_session(p, {"time_s": t, "depth_m": depth, "force_N": meas, "angle_rad": angle,
                          "velocity_m_s": vel},
                      metadata={"source": "vascsim synth", "sample_rate_hz": f"{sample_rate_hz:g}",
                                "sensor_noise_N": f"{sigma:.6g}", "mode": mode}, overwrite=overwrite)
        files.append(str(p))
    truth = {"mode": mode, "parameters": params.to_dict(), "radius_m": true_vessel.segment_radius_m.tolist(),
             "nominal_radius_m": vessel.segment_radius_m.tolist(), "sensor": {
                 "noise_std_N": sigma, "noise_fraction_of_rms": noise_fraction, "offset_N": offset_N,
                 "quantum_N": quantum_N, "sample_rate_hz": sample_rate_hz}, "files": files, "seed": seed}
    write_json(out / "truth.json", truth)
    return truth
