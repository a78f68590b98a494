"""Peak memory of reading a JSON input holding one long string (issue 21: 11.6 GB for 100 MB before): the
process's peak RSS growth (VmHWM) while ``read_json`` parses a vessel-like document with a string of
N MB, in a fresh process each, for the current reader and the one before issue 21 (its regex depth check;
taken from git, run only up to --before-max-mb since it needs about 116x the input).

    python bench/json_memory.py [--mb 10 100] [--before-max-mb 10] [--out bench/results/json_memory.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write  # noqa: E402

BEFORE_COMMIT = "a06541b"   # core/jsonio.py before issue 21

CHILD = r"""
import sys, time
sys.path.insert(0, sys.argv[3])
path, which = sys.argv[1], sys.argv[2]
if which == "before":
    import jsonio_before as j
else:
    import vascsim.core.jsonio as j

def hwm():  # this process's peak RSS (VmHWM: reset by exec, unlike ru_maxrss, which a child inherits)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024

base = hwm()
t0 = time.perf_counter()
doc = j.read_json(path)
dt = time.perf_counter() - t0
print(hwm() - base, dt, len(doc["name"]))
"""


def make(path: Path, mb: int) -> int:
    # 70 small arrays (more brackets than the depth check's fast path allows) and one long string
    doc = {"segments": [[0.0, 1.0, 2.0]] * 70, "name": "x" * (mb << 20)}
    path.write_text(json.dumps(doc))
    return path.stat().st_size


def run(path: Path, which: str, lib: str) -> dict:
    r = subprocess.run([sys.executable, "-c", CHILD, str(path), which, lib], capture_output=True, text=True)
    if r.returncode:
        return {"error": r.stderr.strip().splitlines()[-1]}
    grow, dt, n = r.stdout.split()
    return {"peak_rss_growth_bytes": int(grow), "seconds": float(dt)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--mb", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--before-max-mb", type=int, default=10)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    repo = Path(__file__).resolve().parent.parent
    rows = []
    with tempfile.TemporaryDirectory() as d:
        lib = Path(d)
        src = subprocess.run(["git", "-C", str(repo), "show", f"{BEFORE_COMMIT}:core/jsonio.py"], capture_output=True,
                             text=True, check=True).stdout
        (lib / "jsonio_before.py").write_text(src)
        for mb in a.mb:
            p = lib / f"s{mb}.json"
            size = make(p, mb)
            row = {"string_mb": mb, "file_bytes": size, "after": run(p, "after", str(lib))}
            if mb <= a.before_max_mb:
                row["before"] = run(p, "before", str(lib))
            for k in ("after", "before"):
                if k in row and "peak_rss_growth_bytes" in row[k]:
                    row[k]["over_file_size"] = row[k]["peak_rss_growth_bytes"] / size
            print(row, file=sys.stderr)
            rows.append(row)
    write("json_memory", {"before_commit": BEFORE_COMMIT, "cases": rows}, a.out)


if __name__ == "__main__":
    main()
