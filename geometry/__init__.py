"""From a vessel surface mesh or a CTA label volume to a segmented VesselModel (trimesh, scipy; vtk, nibabel,
pynrrd and scikit-image for the other inputs)."""

from vascsim.geometry.build import build_vessel, find_openings, load_mesh, pick_inlet
from vascsim.geometry.synth import SYNTH_KINDS, synth_bifurcation, synth_vessel

__all__ = ["build_vessel", "find_openings", "load_mesh", "pick_inlet", "synth_vessel", "synth_bifurcation",
           "SYNTH_KINDS"]
