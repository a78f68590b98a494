"""From a vessel surface mesh (CTA reconstruction) to a segmented VesselModel (trimesh, scipy)."""

from vascsim.geometry.build import build_vessel, find_openings, load_mesh
from vascsim.geometry.synth import SYNTH_KINDS, synth_vessel

__all__ = ["build_vessel", "find_openings", "load_mesh", "synth_vessel", "SYNTH_KINDS"]
