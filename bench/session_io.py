"""Session files at scale: write and read a large session (CSV version 2 and Parquet); the streaming reader's
peak memory (tracemalloc, and the process's peak RSS growth) against the file size. Target: peak within 3x.

    python bench/session_io.py [--rows 2000000] [--out bench/results/session_io.json]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

from vascsim.core.session import read_session, write_session  # noqa: E402


def columns(n: int) -> dict:
    """A served-session-like table of n rows (8 columns, like the 155 MB file of issue 16)."""
    rng = np.random.default_rng(0)
    t = np.arange(n) * 1e-3
    return {"insertion_id": np.repeat(np.arange(max(1, n // 100_000) + 1), 100_000)[:n], "time_s": t % 100.0,
            "depth_m": rng.uniform(0, 0.1, n), "angle_rad": rng.uniform(-1, 1, n),
            "velocity_m_s": rng.normal(0, 0.01, n), "force_N": rng.normal(0, 0.05, n),
            "rendered_force_N": rng.normal(0, 0.5, n), "coil_current_A": rng.normal(0, 0.2, n)}


def measure(path: Path) -> dict:
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    tracemalloc.start()
    s = read_session(path)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    seconds_traced = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    del s
    t0 = time.perf_counter()
    s = read_session(path)
    seconds = time.perf_counter() - t0
    size = path.stat().st_size
    return {"file_bytes": size, "rows": len(s), "read_seconds": seconds, "read_seconds_under_tracemalloc": seconds_traced,
            "tracemalloc_peak_bytes": peak, "peak_over_file_size": peak / size,
            "rss_peak_growth_bytes": max(0, rss1 - rss0), "rss_growth_over_file_size": max(0, rss1 - rss0) / size}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=2_000_000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cols = columns(a.rows)
    res = {"rows": a.rows}
    with tempfile.TemporaryDirectory() as d:
        for fmt in ("csv", "parquet"):
            p = Path(d) / f"big.{fmt}"
            t0 = time.perf_counter()
            write_session(p, cols, {"source": "bench/session_io.py"})
            res[fmt] = {"write_seconds": time.perf_counter() - t0, **measure(p)}
            print(f"{fmt}: {res[fmt]['file_bytes'] / 1e6:.0f} MB, read {res[fmt]['read_seconds']:.1f} s, peak "
                  f"{res[fmt]['peak_over_file_size']:.2f} x the file size", file=sys.stderr)
    res["target"] = "peak memory of read_session within 3x the file size"
    res["met"] = bool(res["csv"]["peak_over_file_size"] < 3.0)
    write("session_io", res, a.out)


if __name__ == "__main__":
    main()
