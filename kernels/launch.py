"""One launch helper for every generic kernel of kernels/: ``launch`` resolves a kernel's float32/float64
overload from its arguments' types once and keeps it, so that a launch does not infer and normalise the types
of every argument again (Warp does that for each launch of a generic kernel: about a quarter of a fit's
per-launch Python time on a CPU)."""

from __future__ import annotations

import warp as wp

_OVERLOADS: dict = {}


def _type_key(x):
    if isinstance(x, wp.array):
        return (type(x), x.dtype, x.ndim)
    cls = getattr(x, "_cls", None)   # a struct instance: its struct
    return type(x) if cls is None else cls


def resolve(kernel, args):
    """The concrete overload of ``kernel`` for these arguments (inputs + outputs); a kernel that is not generic
    is itself."""
    if not kernel.is_generic:
        return kernel
    key = (kernel, tuple(_type_key(a) for a in args))
    ovl = _OVERLOADS.get(key)
    if ovl is None:
        ovl = kernel._add_normalized_overload(kernel.infer_argument_types(list(args)))
        _OVERLOADS[key] = ovl
    return ovl


def launch(kernel, dim, inputs, outputs=(), device=None, **kwargs):
    """wp.launch of the cached overload of ``kernel`` (see the module docstring); same arguments."""
    inputs, outputs = list(inputs), list(outputs)
    return wp.launch(resolve(kernel, inputs + outputs), dim=dim, inputs=inputs, outputs=outputs, device=device,
                     **kwargs)


_EMPTY: dict = {}


def nothing(shape, dtype, device):
    """A shared empty array (a kernel argument the launch leaves out: its shape[0] is 0); never written."""
    key = (tuple(shape) if isinstance(shape, (tuple, list)) else (shape,), dtype, str(device))
    a = _EMPTY.get(key)
    if a is None:
        a = _EMPTY[key] = wp.empty(shape, dtype=dtype, device=device)
    return a
