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


def _common_in_subprocess(code, env_extra, argv=()):
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("VASCSIM_BENCH")}
    env.update(env_extra)
    prog = f"import sys; sys.path.insert(0, {str(BENCH)!r}); sys.argv = ['x', *{list(argv)!r}]; " + code
    return subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, env=env)


def test_bench_results_go_outside_the_repository_unless_asked(tmp_path):
    """bench/_common.write: default ~/.cache/vascsim/bench (here a scratch HOME), --out DIR or FILE, and the
    committed bench/results/ only with --results (taken off argv before the script's parser)."""
    code = ("from _common import write, output_path; import sys; p = write('smoke', {'x': 1}, "
            "sys.argv[1] if len(sys.argv) > 1 else None); print(p); print(sys.argv[1:])")
    home = tmp_path / "home"
    r = _common_in_subprocess(code, {"HOME": str(home), "XDG_CACHE_HOME": ""})
    assert r.returncode == 0, r.stderr
    p = Path(r.stdout.splitlines()[0])
    assert p == home / ".cache" / "vascsim" / "bench" / "smoke.json" and json.loads(p.read_text())["x"] == 1
    r = _common_in_subprocess(code, {"HOME": str(home)}, [str(tmp_path / "dir") + "/"])
    assert Path(r.stdout.splitlines()[0]) == tmp_path / "dir" / "smoke.json"
    r = _common_in_subprocess(code, {"HOME": str(home)}, [str(tmp_path / "one.json")])
    assert Path(r.stdout.splitlines()[0]) == tmp_path / "one.json"
    r = _common_in_subprocess(code, {"HOME": str(home), "VASCSIM_BENCH_OUT": str(tmp_path / "env")})
    assert Path(r.stdout.splitlines()[0]) == tmp_path / "env" / "smoke.json"
    # --results: bench/results/ (checked without writing there: output_path only)
    code2 = "import _common, sys; print(_common.output_path('smoke')); print(sys.argv[1:])"
    r = _common_in_subprocess(code2, {"HOME": str(home)}, ["--results", "--seeds", "2"])
    lines = r.stdout.splitlines()
    assert Path(lines[0]) == BENCH / "results" / "smoke.json" and lines[1] == "['--seeds', '2']"
    assert not (BENCH / "results" / "smoke.json").exists()
