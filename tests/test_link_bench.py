import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_runtime_latency_bench_runs_quick(tmp_path):
    out = tmp_path / "rl.json"
    r = subprocess.run([sys.executable, str(BENCH / "runtime_latency.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    doc = json.loads(out.read_text())
    for k in ("udp_1khz_default", "udp_1khz_block", "udp_1khz_keyed", "udp_1khz_zero_flood_2000hz"):
        assert doc[k]["sent"] == 500 and doc[k]["answered"] > 0
    assert doc["udp_1khz_zero_flood_2000hz"]["flood_datagrams"] > 500
    if sys.platform.startswith("linux"):
        assert "server_share_p50_us" in doc["udp_1khz_default"]  # kernel receive time stamps reported
    assert doc["keyed_frame_path_p50_us"] > 0 and set(doc["targets"]) == {
        "default_p99_le_100us", "default_none_lost", "flood_answered_ge_99pct", "flood_p99_lt_1ms"}
