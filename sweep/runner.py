"""``vascsim sweep manifest.yaml --out results/``: run every job on Ray, record, retry, resume."""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path

from vascsim.core.errors import InputError
from vascsim.sweep.jobs import batch_key, run_calibrations, run_job
from vascsim.sweep.manifest import load_manifest

from vascsim._env import apply_telemetry_env  # noqa: E402

apply_telemetry_env()  # Ray reports usage statistics unless RAY_USAGE_STATS_ENABLED=0


FINISHED = ("ok", "not_converged")  # a fit that did not converge is a result (rerunning gives the same)


def _done(job_dir: Path) -> dict | None:
    p = job_dir / "result.json"
    if p.exists():
        try:
            row = json.loads(p.read_text())
            return row if row.get("status") in FINISHED else None
        except json.JSONDecodeError:
            return None
    return None


def _natural(key: str):
    """Sort key that puts radius_m[2] before radius_m[10]."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", key)]


FIRST = ("job_id", "kind", "status", "error", "attempts", "seconds", "converged", "loss_N2")


def write_table(rows: list[dict], out: Path) -> None:
    """results.parquet (and results.csv): one row per job, estimates flattened into columns."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    flat = []
    for r in rows:
        f = {k: v for k, v in r.items() if k not in ("estimates", "inputs_sha256", "spec", "traceback")}
        f["inputs_sha256"] = json.dumps(r.get("inputs_sha256", {}), sort_keys=True)
        f["spec"] = json.dumps(r.get("spec", {}), sort_keys=True)
        for k, st in (r.get("estimates") or {}).items():
            f[f"{k}"] = st["estimate"]
            f[f"{k}_std_error"] = st["std_error"]
        flat.append(f)
    allk = {k for f in flat for k in f}
    keys = [k for k in FIRST if k in allk] + sorted(allk - set(FIRST), key=_natural)
    cols = {}
    for k in keys:
        vals = [f.get(k) for f in flat]
        if all(v is None or isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            cols[k] = pa.array([None if v is None else float(v) for v in vals], type=pa.float64())
        elif all(v is None or isinstance(v, bool) for v in vals):
            cols[k] = pa.array(vals, type=pa.bool_())
        else:
            cols[k] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    table = pa.table(cols)
    pq.write_table(table, out / "results.parquet", compression="zstd")
    # the CSV: plain, so numpy, pyarrow and csv read it with default options: no JSON columns (they stay in the
    # Parquet table and jobs/<id>/result.json), text on one line without commas or quotes, nothing quoted
    keep = [k for k in table.column_names if k not in ("spec", "inputs_sha256")]
    plain = {}
    for k in keep:
        col = table.column(k)
        if pa.types.is_string(col.type):
            col = pa.array([None if v is None else _plain_text(v) for v in col.to_pylist()], type=pa.string())
        plain[k] = col
    pacsv.write_csv(pa.table(plain), out / "results.csv", write_options=pacsv.WriteOptions(quoting_style="none"))


def _plain_text(v: str) -> str:
    return " ".join(str(v).split()).replace(",", ";").replace('"', "'")


def _run_group(kinds, specs, out_dirs):
    """One Ray task: a simulation job, or calibration jobs of one batch_key fitted at once (calibrate_many)."""
    if kinds[0] == "simulation":
        return [run_job(kinds[0], specs[0], out_dirs[0])]
    return run_calibrations(specs, out_dirs)


def _groups(jobs, workers: int, batch: int):
    """Simulations one per task; calibrations of one batch_key together, in at most ``batch`` per task and
    spread over the workers (each task is one calibrate_many)."""
    groups, by_key = [], {}
    for j in jobs:
        if j.kind == "calibration":
            by_key.setdefault(batch_key(j.spec), []).append(j)
        else:
            groups.append([j])
    for js in by_key.values():
        size = max(1, min(batch, -(-len(js) // max(workers, 1))))
        groups += [js[i:i + size] for i in range(0, len(js), size)]
    return groups


def run_sweep(manifest, out_dir, address=None, num_cpus=None, max_jobs=None, progress=True,
              batch: int = 64) -> list[dict]:
    import ray

    meta, jobs = load_manifest(manifest)
    out = Path(out_dir)
    (out / "jobs").mkdir(parents=True, exist_ok=True)
    rows, todo = [], []
    for j in jobs:
        prev = _done(out / "jobs" / j.job_id)
        if prev is not None:
            rows.append(prev)
        else:
            todo.append(j)
    if progress:
        print(f"sweep {meta['name']}: {len(jobs)} jobs, {len(jobs) - len(todo)} already done", file=sys.stderr)
    if not todo:
        write_table(rows, out)
        return rows
    env = {"env_vars": {"RAY_USAGE_STATS_ENABLED": "0",
                        "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "warp"))}}
    if address:
        ray.init(address=address, runtime_env=env, logging_level="ERROR", log_to_driver=False)
    else:
        ray.init(num_cpus=num_cpus, runtime_env=env, logging_level="ERROR", log_to_driver=False,
                 include_dashboard=False)
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_gpus=1 if gpus else 0, num_cpus=0 if gpus else 1)(_run_group)
        workers = int(gpus or ray.cluster_resources().get("CPU", 1))
        attempts = {j.job_id: 0 for j in todo}
        by_ref = {}

        def submit(group):
            for j in group:
                attempts[j.job_id] += 1
            by_ref[task.remote([j.kind for j in group], [j.spec for j in group],
                               [str(out / "jobs" / j.job_id) for j in group])] = group

        for group in _groups(todo, workers, batch):
            submit(group)
        finished = 0
        t0 = time.perf_counter()
        stop = False
        while by_ref and not stop:
            ready, _ = ray.wait(list(by_ref), num_returns=1)
            group = by_ref.pop(ready[0])
            try:
                got = ray.get(ready[0])
            except Exception as e:  # the worker itself died
                got = [{"kind": j.kind, "status": "failed", "error": f"worker lost: {e}"} for j in group]
            for j, row in zip(group, got):
                row.update({"job_id": j.job_id, "spec": j.spec, "attempts": attempts[j.job_id]})
                if row["status"] not in FINISHED and attempts[j.job_id] <= meta["retries"]:
                    submit([j])     # a retry runs alone
                    continue
                (out / "jobs" / j.job_id).mkdir(parents=True, exist_ok=True)
                (out / "jobs" / j.job_id / "result.json").write_text(json.dumps(row, indent=1, default=str))
                rows.append(row)
                finished += 1
                if progress:
                    print(f"  [{finished}/{len(todo)}] {j.job_id} {j.kind:11s} {row['status']:6s} "
                          f"{row.get('seconds', 0):6.1f} s  {row.get('error') or ''}  ({time.perf_counter() - t0:.0f} s)",
                          file=sys.stderr)
                if max_jobs is not None and finished >= max_jobs:
                    stop = True     # an interruption on purpose (tests): the rest runs on resume
                    break
    except KeyboardInterrupt:
        print("sweep interrupted: finished jobs are kept; run the same command again to resume", file=sys.stderr)
        raise
    finally:
        write_table(rows, out)
        ray.shutdown()
    return rows


def sweep_main(a) -> int:
    if not Path(a.manifest).exists():
        raise InputError("manifest not found", file=a.manifest)
    rows = run_sweep(a.manifest, a.out, address=a.address, num_cpus=a.num_cpus)
    failed = [r for r in rows if r.get("status") not in FINISHED]
    unconv = [r for r in rows if r.get("status") == "not_converged"]
    print(f"sweep: {len(rows) - len(failed) - len(unconv)} ok, {len(unconv)} not converged, {len(failed)} failed; "
          f"table in {Path(a.out) / 'results.parquet'} (and .csv)", file=sys.stderr)
    return 0 if not failed and not unconv else 4
