"""Process environment: dependencies kept quiet and offline (no heavy imports here).

- Telemetry: only switches the installed versions actually read (checked in their sources; docs/api.md):
  Ray 2.61 reads ``RAY_USAGE_STATS_ENABLED`` (``"0"`` disables, ``ray/_common/usage/usage_lib.py``). The rerun
  0.41 viewer reads no environment variable for its analytics, only the file ``analytics.json`` in its
  config directory (``$XDG_CONFIG_HOME/rerun``): :func:`viewer_env` points one viewer process at a private
  config/data folder whose ``analytics.json`` says ``analytics_enabled: false``; the user's own rerun setting is
  never read or changed. The rerun SDK (logging, saving .rrd) collects nothing.
- Noise: Warp's banner and module-load lines are INFO messages (``wp.config.log_level``); the "CUDA driver
  not found" warning is printed by Warp's native library on file descriptor 2 during ``wp.init()``, so
  :func:`init_warp` captures that descriptor while Warp initialises and passes on anything else it printed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

# What the installed dependencies read (see the module docstring); set with setdefault: a user's own
# value wins.
TELEMETRY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}

# Lines of Warp's native stderr output that are expected on a machine without a GPU.
_WARP_EXPECTED = ("Could not find or load the NVIDIA CUDA driver",)

_verbose = False


def set_verbose(flag: bool) -> None:
    """Let dependencies print their INFO messages (``vascsim --verbose``)."""
    global _verbose
    _verbose = bool(flag)


def is_verbose() -> bool:
    return _verbose or os.environ.get("VASCSIM_VERBOSE", "") not in ("", "0")


def apply_telemetry_env() -> None:
    for k, v in TELEMETRY_ENV.items():
        os.environ.setdefault(k, v)


def quiet_libraries() -> None:
    """Python-logging libraries (JAX, absl, Ray, matplotlib) at WARNING unless verbose, and dependencies'
    deprecation notices (meant for vascsim's developers, not its users) off."""
    if is_verbose():
        return
    import warnings

    for cat in (DeprecationWarning, FutureWarning):
        warnings.filterwarnings("ignore", category=cat, module=r"(?!vascsim)")
    for name in ("jax", "jax._src.xla_bridge", "absl", "ray", "matplotlib", "trimesh", "PIL"):
        logging.getLogger(name).setLevel(logging.ERROR if name.startswith(("jax", "absl")) else logging.WARNING)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


@contextlib.contextmanager
def _captured_fd2():
    """Capture what native code writes on file descriptor 2; yields a list filled with its lines at exit."""
    lines: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield lines
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield lines
        finally:
            try:
                sys.stderr.flush()
            except ValueError:
                pass
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines += tmp.read().decode("utf-8", "replace").splitlines()


def init_warp():
    """Import and initialise Warp quietly (banner, module-load lines and the no-GPU warning off unless
    verbose); returns the ``warp`` module. Anything unexpected Warp prints is passed on to stderr."""
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if is_verbose() else wp.LOG_WARNING
    if is_verbose():
        wp.init()
        return wp
    with _captured_fd2() as lines:
        wp.init()
    for line in lines:
        if line.strip() and not any(s in line for s in _WARP_EXPECTED):
            print(line, file=sys.stderr)
    return wp


def warp_devices() -> list[str]:
    """Warp devices present (``["cpu", "cuda:0", ...]``), initialising Warp quietly."""
    wp = init_warp()
    return [str(d) for d in wp.get_devices()]


# ---- rerun viewer ---------------------------------------------------------------------------------------
def viewer_env(private_dir: str | Path) -> dict[str, str]:
    """Environment for one rerun viewer process with analytics off for that viewer only.

    ``private_dir`` becomes the viewer's XDG config, data and cache home; its ``rerun/analytics.json`` says
    ``analytics_enabled: false``, which rerun 0.41 reads before it queues anything (re_analytics: the
    pipeline is not created, no session file is written). The viewer's UI state lives there too, so it is not
    kept between views. Rust log lines are cut to warnings unless verbose.
    """
    d = Path(private_dir)
    if sys.platform == "darwin":  # rerun's ProjectDirs: ~/Library/Application Support/rerun, from HOME
        cfg = data = cache = d / "Library" / "Application Support"
    else:
        cfg, data, cache = d / "config", d / "data", d / "cache"
    (cfg / "rerun").mkdir(parents=True, exist_ok=True)
    data.mkdir(parents=True, exist_ok=True)
    doc = {"analytics_enabled": False, "analytics_id": "vascsim-disabled", "metadata": {},
           "config_file_path": str(cfg / "rerun" / "analytics.json"),
           "data_dir_path": str(data / "rerun" / "analytics")}
    (cfg / "rerun" / "analytics.json").write_text(json.dumps(doc))
    env = dict(os.environ)
    env.update({"XDG_CONFIG_HOME": str(cfg), "XDG_DATA_HOME": str(data), "XDG_CACHE_HOME": str(cache)})
    if sys.platform == "darwin":
        env["HOME"] = str(d)
    elif os.name == "nt":  # Windows: rerun's config folder comes from the Known Folder API, not the environment
        print("note: on Windows vascsim cannot give the viewer a private config: it uses your rerun analytics "
              "setting (`rerun analytics disable` turns it off for good)", file=sys.stderr)
    env.pop("FORCE_RERUN_ANALYTICS", None)  # the one variable that would switch analytics back on
    if not is_verbose():
        env.setdefault("RUST_LOG", "warn")
    return env


def rerun_executable() -> str:
    """Path of the rerun viewer binary that ships with the installed rerun-sdk."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    import shutil

    found = shutil.which("rerun")
    if found is None:
        from vascsim.core.errors import InputError

        raise InputError("the rerun viewer is not installed (pip install 'vascsim[views]')", field="view")
    return found


def has_display() -> bool:
    """Whether a native window can open (Linux: an X11 or Wayland display; macOS and Windows: yes)."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True
