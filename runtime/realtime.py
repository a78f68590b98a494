"""Real-time scheduling for the serve loop (Linux SCHED_FIFO), where the process is allowed it.

A loop thread at a real-time priority is not preempted by ordinary processes (a compile, a browser, a fit
running beside the server), which is what keeps the 1 kHz loop's tail latency down on a busy machine. Linux's
real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95% by default) still leaves the rest of the
machine a share of every second, and the loop blocks when no frame comes, so an idle server costs nothing.
Permission: root, CAP_SYS_NICE, or an ``rtprio`` limit (``/etc/security/limits.conf``) at least the priority.
Standard library only.
"""

from __future__ import annotations

import os

from vascsim.core.errors import InputError

DEFAULT_PRIORITY = 40   # below the interrupt threads of a PREEMPT_RT kernel (50), above every ordinary process


def enter(mode: str = "auto", priority: int = DEFAULT_PRIORITY):
    """Put the calling thread under SCHED_FIFO ``priority``. ``mode``: 'auto' (try; fall back quietly), 'on' (an
    InputError if not permitted), 'off'. Returns (restore, description): call ``restore()`` to put the thread back."""
    if mode == "off" or not hasattr(os, "sched_setscheduler"):
        return (lambda: None), "off" if mode == "off" else "not available on this system"
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        why = "not permitted" if isinstance(e, PermissionError) else (getattr(e, "strerror", None) or str(e))
        if mode == "on":
            raise InputError(f"real-time priority {priority} {why}: run as a user with an rtprio limit >= {priority} "
                             "(limits.conf) or CAP_SYS_NICE, or use --realtime auto", field="--realtime") from None
        return (lambda: None), f"{why} (ordinary priority; see docs/runtime.md: rtprio / CAP_SYS_NICE)"

    def restore():
        try:
            os.sched_setscheduler(0, old_policy, old_param)
        except OSError:
            pass
    return restore, f"SCHED_FIFO {priority}"


def active() -> bool:
    """The calling thread runs under SCHED_FIFO."""
    try:
        return hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) == os.SCHED_FIFO
    except OSError:
        return False


def leave() -> None:
    """Put the calling thread (a helper thread started by the real-time loop, which inherits its policy) back at
    the ordinary policy, so that work off the loop (loading a model) never competes with the loop or the console."""
    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
