"""Shared helpers of the benchmark scripts: machine description and JSON output."""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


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
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {path}", file=sys.stderr)
    return path
