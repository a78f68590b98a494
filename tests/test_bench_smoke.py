import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_gpu_benchmark_runs_on_cpu_at_small_sizes(tmp_path):
    out = tmp_path / "gpu.json"
    r = subprocess.run([sys.executable, str(BENCH / "gpu_rollout.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(out.read_text())
    rows = [x for x in doc["rows"] if "forward_s" in x]
    assert len(rows) == 8 and all(x["forward_steps_s"] > 0 and x["fb_over_f"] > 0 for x in rows)
    assert doc["float32_vs_float64"]["max_abs_error_over_max"] < 1e-5
