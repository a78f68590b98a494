"""numpy-only core: units, vessel model, parameters, file formats and validation."""

from vascsim.core.errors import InputError
from vascsim.core.params import Params
from vascsim.core.vessel import VesselModel

__all__ = ["InputError", "Params", "VesselModel"]
