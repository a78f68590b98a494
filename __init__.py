"""vascsim: a simulator for vascular interventional surgery training.

Stages (one direction of imports): ``core`` (numpy only) <- ``geometry`` / ``kernels`` <- ``calib``;
``core`` <- ``runtime``; ``core`` <- ``hardware``. Every quantity is in SI units.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]
