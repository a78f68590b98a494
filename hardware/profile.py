"""Moved to ``vascsim.link.profile`` (the link is shared by both ends); kept so that older imports still work."""

from vascsim.link.profile import *  # noqa: F401,F403
from vascsim.link import profile as _m

globals().update({k: v for k, v in vars(_m).items() if k.startswith("_") and not k.startswith("__")})
