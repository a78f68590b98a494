"""Sweep manifests (YAML or JSON) expanded into jobs with stable ids.

    name: study-1
    retries: 1                       # attempts after the first, per failed job
    calibrations:                    # vessel x sessions x settings
      - vessel: vessels/carotid.json
        params: params.json          # optional: fixed values and starting points
        sessions: ["rec/p01/*.csv", "rec/p02/*.csv"]   # one job per entry (a glob = one job's files)
        settings: [{backend: torch}, {backend: jax, fit: [viscosity, radius, offset]}]
    simulations:                     # vessel x parameter grid x motion profiles
      - vessel: vessels/paper.json
        grid: {viscosity_Pa_s: [3.0e-3, 3.5e-3, 4.0e-3]}
        profiles: [push, strokes]
        batch: 64
        steps: 2000
        dt_s: 0.001
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path

from vascsim.core.errors import InputError
from vascsim.core.hashing import canonical_json


@dataclass
class Job:
    """One job. ``job_id``: sha256 (16 hex digits) of the kind, the spec and the content hashes of its input
    files, so that a job whose input changed is a new job (a resumed sweep never reuses a stale result)."""

    kind: str                       # "calibration" or "simulation"
    spec: dict
    job_id: str = field(init=False)
    inputs_sha256: dict = field(init=False)

    def __post_init__(self):
        from vascsim.sweep.jobs import inputs_sha256

        self.inputs_sha256 = inputs_sha256(self.spec)
        self.job_id = hashlib.sha256(canonical_json({"kind": self.kind, **self.spec,
                                                     "inputs_sha256": self.inputs_sha256})).hexdigest()[:16]


def load_manifest(path) -> tuple[dict, list[Job]]:
    path = Path(path)
    text = path.read_text() if path.exists() else None
    if text is None:
        raise InputError("manifest not found", file=str(path))
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(text)  # safe_load: no arbitrary objects
        else:
            doc = json.loads(text)
    except Exception as e:
        raise InputError(f"cannot parse the manifest: {str(e).splitlines()[0]}", file=str(path)) from None
    if not isinstance(doc, dict):
        raise InputError("a manifest is a mapping with 'calibrations' and/or 'simulations'", file=str(path))
    unknown = set(doc) - {"name", "retries", "calibrations", "simulations"}
    if unknown:
        raise InputError(f"unknown key(s) {sorted(unknown)}", file=str(path))
    base = path.parent
    jobs: list[Job] = []

    def rel(p):
        return str((base / p).resolve()) if not Path(p).is_absolute() else p

    for k, c in enumerate(doc.get("calibrations") or []):
        if not isinstance(c, dict) or "vessel" not in c or "sessions" not in c:
            raise InputError("each calibration needs 'vessel' and 'sessions'", file=str(path),
                             field=f"calibrations[{k}]")
        settings = c.get("settings") or [{}]
        for sess, st in itertools.product(c["sessions"], settings):
            files = sorted(glob.glob(rel(sess))) or [rel(sess)]
            jobs.append(Job("calibration", {"vessel": rel(c["vessel"]), "params": rel(c["params"]) if c.get("params") else None,
                                            "sessions": files, "settings": dict(st)}))
    for k, s in enumerate(doc.get("simulations") or []):
        if not isinstance(s, dict) or "vessel" not in s:
            raise InputError("each simulation needs 'vessel'", file=str(path), field=f"simulations[{k}]")
        grid = s.get("grid") or {}
        keys = sorted(grid)
        for values in itertools.product(*(grid[k_] for k_ in keys)):
            for prof in s.get("profiles") or ["push"]:
                jobs.append(Job("simulation", {"vessel": rel(s["vessel"]), "params": dict(zip(keys, values)),
                                               "profile": prof, "batch": int(s.get("batch", 16)),
                                               "steps": int(s.get("steps", 1000)), "dt_s": float(s.get("dt_s", 1e-3)),
                                               "mode": s.get("mode", "paper")}))
    if not jobs:
        raise InputError("the manifest defines no jobs", file=str(path))
    return {"name": doc.get("name", path.stem), "retries": int(doc.get("retries", 1))}, jobs
