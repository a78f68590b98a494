"""Build -> simulate -> calibrate -> plot with the Python API (docs/api.md). Run: python examples/quickstart.py [OUT]

OUT (default out/quickstart) is this example's own folder: a second run replaces what the first wrote
(overwrite=True); the API refuses to replace files otherwise. Progress of the longer steps goes to stderr."""

import sys
from pathlib import Path

import vascsim

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/quickstart")
out.mkdir(parents=True, exist_ok=True)
vascsim.synth_vessel("paper").trimesh().export(out / "paper.stl")            # a synthetic mesh with known radii
vessel = vascsim.build_vessel(out / "paper.stl", units="m", segment_count=10)  # mesh -> 10 segments
t, depth, f = vascsim.simulate(vessel, profile="strokes", batch=4, steps=1000)  # 4 insertions x 1 s, Warp
print(f"simulated peak force {abs(f.force_N).max():.3g} N over {t[-1]:.2f} s")
params = vascsim.Params(tip_bend_rad=0.0, tip_radius_m=0.5e-3)             # tip clear of the wall: flow forces
truth = vascsim.synth_sessions(vessel, params, out / "sessions", insertions=4, seed=1,  # sensor model, 5% noise
                               overwrite=True)
cal = vascsim.calibrate(vessel, str(out / "sessions" / "session_*.csv"), params.replace(viscosity_Pa_s=4.5e-3))
vis = cal.estimates["viscosity_Pa_s"]
print(f"viscosity {vis['estimate']:.4g} Pa s (truth 0.0035), 95% interval {vis['ci95']}, converged {cal.converged}")
cal.save(out / "model.json", overwrite=True)
print("plots:", ", ".join(p.name for p in cal.plot(out / "report", truth)))
