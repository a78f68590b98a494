"""Shared helpers of the benchmark scripts: machine description and JSON output.

Where results go (``write``): ``--out PATH`` (a .json file, or a folder: ``PATH/<name>.json``); else the folder
``$VASCSIM_BENCH_OUT``; else ``~/.cache/vascsim/bench/`` (outside the repository). The committed figures in
``bench/results/`` change only on purpose: pass ``--results`` to the script (or ``vascsim bench NAME --results``,
or set ``VASCSIM_BENCH_RESULTS=1``)."""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"   # the committed figures (bench/RESULTS.md)
RESULTS_FLAG = "--results"

# ``--results`` is taken off the command line here, before a script's own argument parser sees it.
if RESULTS_FLAG in sys.argv[1:]:
    sys.argv = [sys.argv[0]] + [x for x in sys.argv[1:] if x != RESULTS_FLAG]
    os.environ["VASCSIM_BENCH_RESULTS"] = "1"


def default_folder() -> Path:
    """Where a result goes without --out: bench/results/ with --results, else $VASCSIM_BENCH_OUT, else
    ~/.cache/vascsim/bench (``$XDG_CACHE_HOME/vascsim/bench`` where that is set)."""
    if os.environ.get("VASCSIM_BENCH_RESULTS", "") not in ("", "0"):
        return RESULTS
    if os.environ.get("VASCSIM_BENCH_OUT"):
        return Path(os.environ["VASCSIM_BENCH_OUT"]).expanduser()
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "vascsim" / "bench"


def output_path(name: str, out: str | None = None) -> Path:
    """The file ``write`` writes: ``out`` (a .json file, or a folder), else ``default_folder()/<name>.json``."""
    if out:
        p = Path(out).expanduser()
        if p.is_dir() or str(out).endswith(("/", os.sep)) or p.suffix.lower() != ".json":
            return p / f"{name}.json"
        return p
    return default_folder() / f"{name}.json"


def timed(fn, repeats: int = 5, sync=None) -> float:
    """Median wall time of ``fn`` after one warm-up call; ``sync`` (e.g. wp.synchronize) runs before each clock read."""
    import statistics
    import time

    fn()
    if sync:
        sync()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if sync:
            sync()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def machine() -> dict:
    info = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    for mod in ("numpy", "warp", "torch", "jax", "scipy", "trimesh"):
        m = sys.modules.get(mod)
        if m is not None:
            info[mod] = getattr(m, "__version__", getattr(m, "config", None) and getattr(m.config, "version", "?"))
    return info


def write(name: str, result: dict, out: str | None = None) -> Path:
    result = {"benchmark": name, "machine": machine(), **result}
    path = output_path(name, out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {path}", file=sys.stderr)
    return path
