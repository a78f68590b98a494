"""Moved to ``vascsim.link.transport`` (the link is shared by both ends); kept so that older imports still work."""

from vascsim.link.transport import *  # noqa: F401,F403
from vascsim.link import transport as _m

globals().update({k: v for k, v in vars(_m).items() if k.startswith("_") and not k.startswith("__")})
