import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_runtime_latency_bench_runs_quick(tmp_path):
    out = tmp_path / "rl.json"
    r = subprocess.run([sys.executable, str(BENCH / "runtime_latency.py"), "--quick", "--out", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    doc = json.loads(out.read_text())
    for k in ("bare_pingpong", "udp_1khz_default", "bare_pingpong_ordinary_priority", "bare_pingpong_busy_machine", "udp_1khz_default_busy_machine",
              "udp_1khz_wrong_tag_flood_40khz", "udp_1khz_wrong_tag_flood_40khz_spoofed_source",
              "udp_1khz_zero_flood_2000hz", "udp_1khz_insecure"):
        assert doc[k]["sent"] == 500 and doc[k]["answered"] > 0, k
    assert doc["udp_1khz_default"]["server_flags"] == "(default: keyed)"
    assert doc["udp_1khz_wrong_tag_flood_40khz"]["flood_datagrams"] > 5000
    assert doc["udp_1khz_zero_flood_2000hz"]["flood_datagrams"] > 500
    if sys.platform.startswith("linux"):
        assert "server_share_p50_us" in doc["udp_1khz_default"]  # kernel receive time stamps reported
    assert doc["gate_other_source_us"] < doc["tag_checked_bound_source_us"]   # the gate is cheaper than a tag check
    assert doc["keyed_frame_path_p50_us"] > 0 and doc["p99_over_bare_p99"] > 0 and set(doc["targets"]) == {
        "default_answered_ge_99_9pct", "default_busy_answered_ge_99_9pct", "default_p99_le_3x_bare",
        "default_busy_p99_le_3x_bare", "tag_flood_40khz_answered_ge_99pct"}
