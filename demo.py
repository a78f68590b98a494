"""``vascsim demo``: every stage on bundled data, into one folder, with a summary at the end."""

from __future__ import annotations

import glob
import sys
import time
from pathlib import Path

import numpy as np


def _step(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def write_recording(out, vessel, forces, depth, dt, session_csv, model=None, truth=None, result=None, data=None):
    """One .rrd with the operator layout: the vessel, insertion 0 of the simulation (time in s), the served
    session (its rendered force in the "Rendered force" panel, every column of the console's recording under
    /console) and the calibration (radii with 95% intervals against the nominal and true radii, viscosity, residuals)."""
    import rerun as rr

    from vascsim.core.session import read_session
    from vascsim.views import rerun_views as rv

    path = out / "demo.rrd"
    if path.exists():
        path.unlink()  # the demo owns its output folder
    rv._LOGGED.clear()
    rr.init("vascsim_demo", spawn=False)
    rr.save(str(path))
    rv.log_vessel(vessel)
    t = np.arange(depth.shape[1]) * dt
    rv.log_trace(vessel, t, depth[0], {k: getattr(forces, k)[0] for k in ("drag_N", "shear_N", "contact_N", "force_N")})
    s = read_session(session_csv)
    rr.send_columns("forces/rendered/force_N", indexes=[rr.TimeColumn("time", duration=s.time_s)],
                    columns=rr.Scalars.columns(scalars=s.extra["rendered_force_N"]))
    rv._mark("/forces/rendered")
    rv.log_session(s)
    if model is not None:
        rv.log_calibration(model, truth=truth, nominal_radius_m=vessel.segment_radius_m,
                           residuals=None if result is None else result.residuals, data=data)
    rv.send_blueprint()
    rr.disconnect()
    return path


def _wait_for_server(proc, timeout_s):
    """Until ``vascsim serve`` (``proc``, stderr piped) says it listens; then its stderr drains in a thread."""
    import threading

    ready = threading.Event()
    lines = []

    def drain():
        for line in proc.stderr:
            lines.append(line)
            if line.startswith("serve: model"):
                ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    if not ready.wait(timeout_s) or proc.poll() is not None:
        raise RuntimeError(f"vascsim serve did not start: {''.join(lines[-3:]).strip() or 'no output'}")


def serve_to_console(model_path, record_path, seconds):
    """``vascsim serve`` in its own process, the virtual console here; returns the measured figures."""
    import socket
    import subprocess

    from vascsim.core.session import read_session
    from vascsim.hardware.console import Motion, VirtualConsole
    from vascsim.link.profile import ConsoleProfile
    from vascsim.link.transport import UdpTransport

    for p in (Path(record_path), Path(str(record_path) + ".json")):
        if p.exists():
            p.unlink()  # the demo owns its output folder: a second run replaces the recording
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "serve", "--model", str(model_path), "--udp",
                             f"127.0.0.1:{port}", "--status-interval-s", "0"], stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_server(proc, 120.0)  # its "serve: model ... on HOST:PORT" line: listening (a busy machine is slow)
        from vascsim.link.keys import link_key_for_cli
        from vascsim.link.protocol import LinkKey

        secret, _ = link_key_for_cli(None, False)   # serve is keyed by default: the same (user's) link key
        tr = UdpTransport(("127.0.0.1", 0), ("127.0.0.1", port), key=LinkKey(secret, b"C"))
        con = VirtualConsole(tr, ConsoleProfile(), Motion("strokes", seconds, speed_m_s=0.02), record=str(record_path),
                             sensor_noise_N=0.002)
        log = con.run(seconds)
        tr.close()
    finally:
        proc.terminate()
        proc.wait()
    rtt = np.array(log.rtt_s) * 1e6
    rec = read_session(record_path)
    return {"sent": log.sent, "received": log.received, "rtt_p50_us": float(np.percentile(rtt, 50)),
            "rtt_p99_us": float(np.percentile(rtt, 99)), "rtt_max_us": float(rtt.max()),
            "peak_rendered_N": float(np.abs(rec.extra["rendered_force_N"]).max()), "session": str(record_path)}


def run_demo(out_dir="out/demo", quick=False) -> int:
    from vascsim.calib.data import load_sessions
    from vascsim.calib.fit import calibrate
    from vascsim.calib.problem import Problem
    from vascsim.calib.report import calibrated_model, write_report
    from vascsim.calib.synth import synth_sessions
    from vascsim.core.params import Params
    from vascsim.data import MESH_DIR
    from vascsim.geometry.build import build_vessel
    from vascsim.geometry.synth import synth_vessel
    from vascsim import api

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    _step("1/5 building the paper-like 30-segment vessel from its synthetic mesh")
    sv = synth_vessel("paper")
    sv.trimesh().export(out / "paper.stl")
    vessel = build_vessel(out / "paper.stl", units="m", segment_count=30)
    vessel.save(out / "vessel.json")
    geo_err = float(np.max(np.abs(vessel.segment_radius_m / sv.segment_radius_m(30) - 1)))
    (out / "vessel_table.txt").write_text(vessel.table())
    print(vessel.table())
    _step("2/5 building the bundled carotid mesh (LGPL, SOFA BeamAdapter)")
    car = build_vessel(MESH_DIR / "carotids_beamadapter.stl", units="mm", segment_count=30)
    car.save(out / "carotids_vessel.json")
    _step("3/5 simulating a batch of insertions with the Warp kernels")
    B, T = (16, 500) if quick else (256, 2000)
    t1 = time.perf_counter()
    t_s, d, f = api.run_simulation(vessel, Params(), profile="push", batch=B, steps=T, dt_s=2e-3, mode="paper",
                                   seed=1)
    sim_s = time.perf_counter() - t1
    api.save_forces(out / "forces.npz", t_s, d, f, overwrite=True, vessel=vessel, params=Params(), mode="paper",
                    dt_s=2e-3, profile="push", seed=1, source="vascsim demo")
    _step("4/5 the lab protocol, in two stages: (a) contact-free sessions on a straight phantom (the tip clear "
          "of the wall) identify the viscosity; (b) the patient-vessel sessions (vascsim synth defaults: tip contact "
          "on, 5% noise, a 3 mN sensor offset) are calibrated with that viscosity carried as a prior")
    truth_params = Params()  # the defaults a new user gets: the tip meets the wall
    import shutil
    from vascsim.core.vessel import VesselModel

    clear = dict(tip_bend_rad=0.0, tip_radius_m=0.5e-3)
    phantom = VesselModel.straight(np.full(8, 2.5e-3), 0.04)         # a straight phantom tube, 8 segments
    shutil.rmtree(out / "phantom_sessions", ignore_errors=True)      # the demo owns its output folder
    synth_sessions(phantom, truth_params.replace(**clear), out / "phantom_sessions", insertions=4 if quick else 10,
                   sample_rate_hz=200.0, noise_fraction=0.05, offset_N=3e-3, seed=11,
                   radius_scale=np.ones(8))
    pdata = load_sessions(sorted(glob.glob(str(out / "phantom_sessions" / "session_*.csv"))))
    ppb = Problem(phantom, Params(**clear), pdata, mode="paper")
    pres = calibrate(ppb, backend="torch", progress=True)
    stage1 = calibrated_model(ppb, pres)
    stage1.save(out / "phantom_model.json")
    vis1 = pres.estimates["viscosity_Pa_s"]
    shutil.rmtree(out / "sessions", ignore_errors=True)
    truth = synth_sessions(vessel, truth_params, out / "sessions", insertions=4 if quick else 10,
                           sample_rate_hz=200.0, noise_fraction=0.05, offset_N=3e-3, seed=3)
    data = load_sessions(sorted(glob.glob(str(out / "sessions" / "session_*.csv"))))
    # default fit: auto (offset, and contact when present); the phantom's viscosity as a Gaussian prior
    prior = out / "phantom_model.json" if vis1.get("identifiable") else None
    pb = Problem(vessel, Params(), data, mode="paper", prior=prior)
    res = calibrate(pb, backend="torch", progress=True)
    model = calibrated_model(pb, res)
    model.save(out / "model.json")
    write_report(pb, res, model, out / "report", truth, model_path=out / "model.json", vessel_path=out / "vessel.json")
    from vascsim.calib.report import baseline_errors

    base = baseline_errors(pb, res, truth)
    vis = res.estimates["viscosity_Pa_s"]
    held = res.not_identifiable  # theta name -> reason
    _step("5/5 serving the calibrated model to the virtual console over UDP loopback")
    served = serve_to_console(out / "model.json", out / "served_session.csv", 2.0 if quick else 5.0)
    _step("writing the rerun recording (vessel, the simulated insertion, the served session, the calibration)")
    rrd = write_recording(out, vessel, f, d, 2e-3, out / "served_session.csv", model=model, truth=truth, result=res,
                          data=data)
    summary = {
        "geometry_max_radius_error": geo_err,
        "carotid_route_length_m": car.route_length_m,
        "simulated_insertion_steps": B * T,
        "simulation_steps_per_s": B * T / sim_s,
        "peak_force_N": float(np.abs(f.force_N).max()),
        "phantom_fit": {"viscosity_Pa_s": vis1["estimate"], "viscosity_ci95_Pa_s": vis1["ci95"],
                        "viscosity_identifiable": bool(vis1.get("identifiable")), "seconds": pres.seconds,
                        "model": str(out / "phantom_model.json")},
        "fit": {"viscosity_true_Pa_s": truth_params.viscosity_Pa_s, "viscosity_fit_Pa_s": vis["estimate"],
                "viscosity_ci95_Pa_s": vis["ci95"], "viscosity_identifiable": bool(vis.get("identifiable")),
                "viscosity_prior": vis.get("prior"),
                "radius_rms_rel_error_calibrated": base["calibrated_rms"],
                "radius_rms_rel_error_uncalibrated": base["nominal_rms"],
                "intervals_covering_truth": base["covered"], "intervals": base["intervals"],
                "held_at_prior": len(held), "converged": res.converged, "seconds": res.seconds},
        "served": served,
        "recording": str(rrd),
        "total_seconds": time.perf_counter() - t0,
    }
    from vascsim.core.jsonio import write_json

    write_json(out / "summary.json", summary)
    print("\nvascsim demo summary")
    print(f"  geometry: paper-like vessel rebuilt from its mesh, max radius error {geo_err:.3%}; carotid route "
          f"{car.route_length_m * 1e3:.1f} mm")
    print(f"  kernels: {B} x {T} insertion steps at {B * T / sim_s:.3g} steps/s on Warp's default device (with set-up and transfers); "
          f"peak force {summary['peak_force_N']:.3g} N")
    if vis1.get("ci95"):
        print(f"  phantom stage (contact-free, straight tube): viscosity {vis1['estimate'] * 1e3:.4f} mPa s, 95% CI "
              f"{vis1['ci95'][0] * 1e3:.4f}..{vis1['ci95'][1] * 1e3:.4f} (truth {truth_params.viscosity_Pa_s * 1e3:.2f}); "
              "carried into the patient-vessel fit as a prior")
    else:
        print(f"  phantom stage: viscosity not identified ({pres.not_identifiable.get('log_viscosity', '')}); "
              "the patient-vessel fit has no prior")
    if vis.get("ci95"):
        vtxt = (f"viscosity {vis['estimate'] * 1e3:.4f} mPa s (truth {truth_params.viscosity_Pa_s * 1e3:.2f}, "
                f"95% CI {vis['ci95'][0] * 1e3:.4f}..{vis['ci95'][1] * 1e3:.4f}"
                + (", the phantom's prior with the patient data" if vis.get("prior") else "") + ")")
    else:
        vtxt = (f"viscosity held at the prior {vis['estimate'] * 1e3:.2f} mPa s "
                f"({held.get('log_viscosity', 'not identifiable')})")
    print(f"  calibration: {vtxt}; radii RMS error {base['calibrated_rms']:.2%} calibrated vs "
          f"{base['nominal_rms']:.2%} uncalibrated; 95% intervals cover the truth in {base['covered']} of "
          f"{base['intervals']}; {len(held)} parameters held at the prior (report/report.md says why); "
          f"{'converged' if res.converged else 'NOT converged'}, {res.seconds:.1f} s")
    print(f"  runtime: served {served['received']} of {served['sent']} frames at 1 kHz, round trip p50 "
          f"{served['rtt_p50_us']:.0f} us, p99 {served['rtt_p99_us']:.0f} us, max {served['rtt_max_us']:.0f} us; "
          f"peak rendered force {served['peak_rendered_N']:.3f} N")
    print(f"  outputs in {out}/ (vessel.json, forces.npz, model.json, report/, demo.rrd, summary.json); "
          f"{summary['total_seconds']:.0f} s in all")
    print(f"  open the recording with: vascsim view {rrd}")
    return 0
