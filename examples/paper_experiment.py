"""Reproduce the seed paper's experiment on the paper-like 30-segment vessel (Figs. 7 and 8).

Writes into OUT (default out/paper_experiment): resistance_per_segment.csv/.png (Fig. 7: the resistance
computed from the reconstruction vs the one the simulated tip reads while it passes each segment) and
force_trace.csv/.png (Fig. 8: viscous drag plus collision peaks along one insertion), and prints the physical
magnitudes and the haptic gain that would reproduce the paper's "about 0.005 N" of viscous drag.

    python examples/paper_experiment.py [OUT]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from vascsim.core.motion import motion_profile
from vascsim.core.params import Params
from vascsim.core.session import write_csv_table, write_session
from vascsim.geometry.build import build_vessel
from vascsim.geometry.synth import synth_vessel
from vascsim.kernels.simulator import Simulator


def main(out="out/paper_experiment"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sv = synth_vessel("paper")
    sv.trimesh().export(out / "paper_vessel.stl")
    vessel = build_vessel(out / "paper_vessel.stl", units="m", segment_count=30)   # "3D reconstruction"
    params = Params()
    dt = 1e-3
    depth, angle = motion_profile("push", 4600, dt, vessel.route_length_m, speed_m_s=0.01)
    sim = Simulator(vessel, params, "paper", dtype=np.float64)
    f = sim.rollout(depth, None, angle, dt_s=dt)
    seg = f.segment[0]
    # "computed": from the exact radius profile of the synthetic vessel; "read": what the simulated tip reads in
    # the vessel rebuilt from its mesh (centreline, cross-sections, equal-volume cylinders)
    computed = vessel.with_radii(sv.segment_radius_m(30)).poiseuille_resistance(params.viscosity_Pa_s)
    measured = np.array([f.resistance_Pa_s_m3[0][seg == i].mean() if np.any(seg == i) else np.nan for i in range(30)])
    idx = np.arange(30)  # segments are numbered from 0 everywhere in vascsim
    write_csv_table(out / "resistance_per_segment.csv", {"segment": idx, "start_m": vessel.segment_start_m,
                                                         "radius_m": vessel.segment_radius_m,
                                                         "computed_resistance_Pa_s_m3": computed,
                                                         "simulated_resistance_Pa_s_m3": measured}, overwrite=True)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(idx, computed, "o-", label="computed from the exact radius profile")
    ax.plot(idx, measured, "x--", label="read by the simulated tip (vessel rebuilt from its mesh)")
    ax.set(xlabel="segment (0-based)", ylabel="blood-flow resistance (Pa s / m^3)",
           title="Resistance per segment (cf. seed paper Fig. 7)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "resistance_per_segment.png", dpi=120)
    plt.close(fig)
    t = np.arange(depth.size) * dt
    inside = seg >= 0
    write_session(out / "force_trace.csv", {"time_s": t, "depth_m": depth, "segment": seg, "drag_N": f.drag_N[0],
                                            "shear_N": f.shear_N[0], "contact_N": f.contact_N[0],
                                            "force_N": f.force_N[0]}, {"source": "examples/paper_experiment.py"},
                  overwrite=True)
    drag_mean = float(np.mean(np.abs(f.drag_N[0][inside])))
    gain = 0.005 / drag_mean
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    pos = depth / vessel.segment_length_m[0]   # tip position in segments (segment k spans k .. k+1, 0-based)
    axs[0].plot(pos, f.force_N[0], label="total physical force")
    axs[0].plot(pos, f.contact_N[0], lw=0.8, label="contact (axial)")
    axs[0].set(ylabel="force (N)", title="Force along the insertion (cf. seed paper Fig. 8), physical values")
    axs[0].legend()
    axs[1].plot(pos, f.drag_N[0] * 1e6, label="tip drag")
    axs[1].plot(pos, f.shear_N[0] * 1e6, label="shear drag")
    axs[1].set(xlabel="segment (tip position, 0-based)", ylabel="viscous force (uN)",
               title=f"Viscous drag: about {drag_mean * 1e6:.0f} uN; a haptic gain of {gain:.0f} renders the paper's 0.005 N")
    axs[1].legend()
    fig.tight_layout()
    fig.savefig(out / "force_trace.png", dpi=120)
    plt.close(fig)
    jump = computed[14] / computed[13]
    print(f"resistance jumps x{jump:.2f} at segment 14 (the paper's 15th); coefficient of variation from segment 20: "
          f"{np.std(computed[20:]) / np.mean(computed[20:]):.2f} (before 14: {np.std(computed[:14]) / np.mean(computed[:14]):.2f})")
    peaks = np.flatnonzero(f.contact_N[0] > 0.5 * f.contact_N[0].max())
    print(f"contact peaks in segments {sorted(set(seg[peaks].tolist()))} (0-based), maximum {f.contact_N[0].max():.3f} N "
          f"(paper: 0.1065 N)")
    print(f"viscous tip drag about {drag_mean:.2e} N (paper: 0.005 N): a haptic drag gain of {gain:.0f} reproduces it")
    print(f"wrote {out}/resistance_per_segment.csv/.png and force_trace.csv/.png")


if __name__ == "__main__":
    main(*sys.argv[1:])
