"""The segmented vessel model: an ordered route of cylindrical segments plus its centreline.

File format ``vascsim.vessel`` version 1 (see docs/formats.md). Every length is in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vascsim.core import bounds as B
from vascsim.core.bounds import numbers_only
from vascsim.core.errors import InputError
from vascsim.core.frames import arc_length, bishop_frames
from vascsim.core.jsonio import check_header, read_json, seal, verify_hash, write_json

FORMAT = "vascsim.vessel"
VERSION = 1
MIN_SEGMENTS = 2


@dataclass(eq=False)
class VesselModel:
    """One route through a vessel, cut into ``segment_count`` cylinders.

    Attributes:
      segment_start_m: (N,) arc length where each segment starts, from the route's start.
      segment_length_m: (N,) length of each segment.
      segment_radius_m: (N,) radius of the cylinder of equal volume over the segment.
      centreline_s_m: (M,) arc length of the centreline samples, 0 .. route length.
      centreline_m: (M, 3) centreline points in the mesh frame.
      tangent, normal, binormal: (M, 3) unit Bishop frame at each sample.
      kappa_normal_1_m, kappa_binormal_1_m: (M,) Bishop curvatures k1 = T'.N, k2 = T'.B.
      name: a label. source: provenance of the mesh (sha256, path, units). build: build settings.
      route: optional, where the route runs in the vessel tree: {"from_opening": int, "to_opening": int,
        "inlet_opening": int | None, "opening_count": int, "junctions": [{"junction": int, "depth_m": float,
        "radius_m": float, "point_m": [x, y, z]}, ...]} (junctions by increasing depth along the route).
    """

    segment_start_m: np.ndarray
    segment_length_m: np.ndarray
    segment_radius_m: np.ndarray
    centreline_s_m: np.ndarray
    centreline_m: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    binormal: np.ndarray
    kappa_normal_1_m: np.ndarray
    kappa_binormal_1_m: np.ndarray
    name: str = "vessel"
    source: dict = field(default_factory=dict)
    build: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    route: dict | None = None

    def __post_init__(self):
        for f in ("segment_start_m", "segment_length_m", "segment_radius_m", "centreline_s_m", "centreline_m",
                  "tangent", "normal", "binormal", "kappa_normal_1_m", "kappa_binormal_1_m"):
            setattr(self, f, np.asarray(getattr(self, f), dtype=np.float64))
        self.validate()

    # ---- construction -------------------------------------------------------------------------------
    @classmethod
    def from_profile(cls, centreline_m, segment_radius_m, *, segment_length_m=None, name="vessel",
                     source=None, build=None) -> "VesselModel":
        """A model from a centreline polyline (M, 3) and per-segment radii; equal segment lengths by default."""
        pts = np.asarray(centreline_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise InputError("centreline must be an (M >= 2, 3) array of points in metres", field="centreline_m")
        s = arc_length(pts)
        radius = np.asarray(segment_radius_m, dtype=np.float64)
        n = radius.shape[0]
        if segment_length_m is None:
            length = np.full(n, s[-1] / max(n, 1))
        else:
            length = np.asarray(segment_length_m, dtype=np.float64)
        start = np.concatenate([[0.0], np.cumsum(length)[:-1]])
        t, nn, b, k1, k2 = bishop_frames(pts, s)
        return cls(start, length, radius, s, pts, t, nn, b, k1, k2, name=name, source=source or {},
                   build=build or {})

    @classmethod
    def straight(cls, segment_radius_m, length_m: float, samples: int = 64, name="straight") -> "VesselModel":
        """A straight vessel along +x (for tests and examples)."""
        x = np.linspace(0.0, length_m, samples)
        pts = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
        return cls.from_profile(pts, segment_radius_m, name=name)

    # ---- derived ------------------------------------------------------------------------------------
    @property
    def segment_count(self) -> int:
        return int(self.segment_radius_m.shape[0])

    @property
    def route_length_m(self) -> float:
        return float(self.segment_start_m[-1] + self.segment_length_m[-1])

    @property
    def segment_edges_m(self) -> np.ndarray:
        """(N + 1,) arc length of the segment boundaries."""
        return np.concatenate([self.segment_start_m, [self.route_length_m]])

    @property
    def curvature_1_m(self) -> np.ndarray:
        return np.hypot(self.kappa_normal_1_m, self.kappa_binormal_1_m)

    def segment_index(self, depth_m) -> np.ndarray:
        """Segment containing each depth; -1 outside [0, route length] or NaN."""
        d = np.asarray(depth_m, dtype=np.float64)
        idx = np.searchsorted(self.segment_edges_m, d, side="right") - 1
        idx = np.clip(idx, 0, self.segment_count - 1)
        bad = ~np.isfinite(d) | (d < 0.0) | (d > self.route_length_m)
        return np.where(bad, -1, idx)

    def poiseuille_resistance(self, viscosity_Pa_s: float) -> np.ndarray:
        """(N,) hydraulic resistance 8 eta L / (pi R^4) of each segment, Pa s / m^3."""
        return 8.0 * viscosity_Pa_s * self.segment_length_m / (math.pi * self.segment_radius_m ** 4)

    def with_radii(self, segment_radius_m) -> "VesselModel":
        """A copy with other segment radii (e.g. calibrated ones): ``segment_radius_m`` (N,) in m, positive and
        finite, one per segment."""
        r_ = np.asarray(segment_radius_m, dtype=np.float64)
        if r_.shape != (self.segment_count,):
            raise InputError(f"with_radii needs {self.segment_count} radii (one per segment), got shape "
                             f"{r_.shape}", field="segment_radius_m")
        if not np.all(np.isfinite(r_) & (r_ > 0)):
            raise InputError(f"radii must be positive and finite (segment {int(np.flatnonzero(~(np.isfinite(r_) & (r_ > 0)))[0])})",
                             field="segment_radius_m")
        d = self.to_dict()
        for seg, r in zip(d["segments"], r_):
            seg["radius_m"] = float(r)
        return VesselModel.from_dict(d, verify=False)

    # ---- validation ---------------------------------------------------------------------------------
    def validate(self, file: str | None = None) -> None:
        def bad(msg, fld):
            raise InputError(msg, file=file, field=fld)

        n = self.segment_radius_m.shape[0] if self.segment_radius_m.ndim == 1 else -1
        if n < MIN_SEGMENTS:
            bad(f"a vessel needs at least {MIN_SEGMENTS} segments, got {max(n, 0)}", "segments")
        for name in ("segment_start_m", "segment_length_m"):
            if getattr(self, name).shape != (n,):
                bad(f"shape {getattr(self, name).shape} does not match {n} segments", name)
        for name, arr in (("segment_start_m", self.segment_start_m), ("segment_length_m", self.segment_length_m),
                          ("segment_radius_m", self.segment_radius_m)):
            i = _first_nonfinite(arr)
            if i is not None:
                bad(f"segment {i}: value is not finite", name.replace("segment_", "segments[].", 1))
        i = _first(self.segment_radius_m <= 0)
        if i is not None:
            bad(f"segment {i}: radius must be positive, got {self.segment_radius_m[i]!r}", "segments[].radius_m")
        i = _first(self.segment_length_m <= 0)
        if i is not None:
            bad(f"segment {i}: length must be positive, got {self.segment_length_m[i]!r}", "segments[].length_m")
        if abs(self.segment_start_m[0]) > 1e-12:
            bad(f"segment 0 must start at 0 m, starts at {self.segment_start_m[0]!r}", "segments[].start_m")
        ends = self.segment_start_m[:-1] + self.segment_length_m[:-1]
        gap = np.abs(self.segment_start_m[1:] - ends)
        i = _first(gap > 1e-9 * max(1.0, self.route_length_m) + 1e-12)
        if i is not None:
            bad(f"segment {i + 1}: start {self.segment_start_m[i + 1]!r} is not the end of segment {i} "
                f"({ends[i]!r}); arc length must be contiguous and increasing", "segments[].start_m")
        m = self.centreline_s_m.shape[0]
        if self.centreline_s_m.ndim != 1 or m < 2:
            bad("centreline needs at least 2 samples", "centreline.s_m")
        for name in ("centreline_m", "tangent", "normal", "binormal"):
            if getattr(self, name).shape != (m, 3):
                bad(f"shape {getattr(self, name).shape}, expected ({m}, 3)", name)
        for name in ("kappa_normal_1_m", "kappa_binormal_1_m"):
            if getattr(self, name).shape != (m,):
                bad(f"shape {getattr(self, name).shape}, expected ({m},)", name)
        for name in ("centreline_s_m", "centreline_m", "tangent", "normal", "binormal", "kappa_normal_1_m",
                     "kappa_binormal_1_m"):
            if _first_nonfinite(getattr(self, name).ravel()) is not None:
                bad("contains NaN or infinity", name)
        i = _first(np.diff(self.centreline_s_m) <= 0)
        if i is not None:
            bad(f"sample {i + 1}: arc length is not increasing", "centreline.s_m")
        if abs(self.centreline_s_m[-1] - self.route_length_m) > 1e-6 * self.route_length_m:
            bad(f"centreline length {self.centreline_s_m[-1]!r} m differs from the segments' total "
                f"{self.route_length_m!r} m", "centreline.s_m")

        if self.route is not None:
            _validate_route(self.route, self.route_length_m, bad)

    # ---- file format --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "name": self.name,
            "route_length_m": self.route_length_m,
            "segment_count": self.segment_count,
            "source": self.source,
            "build": self.build,
            "segments": [
                {"index": i, "start_m": float(s), "length_m": float(ln), "radius_m": float(r)}
                for i, (s, ln, r) in enumerate(zip(self.segment_start_m, self.segment_length_m,
                                                   self.segment_radius_m))
            ],
            "centreline": {
                "s_m": self.centreline_s_m.tolist(),
                "point_m": self.centreline_m.tolist(),
                "tangent": self.tangent.tolist(),
                "normal": self.normal.tolist(),
                "binormal": self.binormal.tolist(),
                "kappa_normal_1_m": self.kappa_normal_1_m.tolist(),
                "kappa_binormal_1_m": self.kappa_binormal_1_m.tolist(),
            },
        }
        if self.extra:
            doc["extra"] = self.extra
        if self.route is not None:
            doc["route"] = self.route
        return seal(doc)

    @classmethod
    def from_dict(cls, doc: Any, file: str | None = None, verify: bool = True) -> "VesselModel":
        """Validate a parsed vessel document; every problem is an InputError naming the file and field."""
        check_header(doc, FORMAT, (VERSION,), file)
        if verify:
            verify_hash(doc, file)
        try:
            return cls._from_dict(doc, file)
        except KeyError as e:
            raise InputError(f"missing key {e.args[0]!r}", file=file, field=str(e.args[0])) from None
        except InputError as e:
            if e.file is None:
                raise InputError(e.message, file=file, line=e.line, field=e.field) from None
            raise
        except RecursionError:
            raise InputError("JSON nested too deeply", file=file) from None
        except (TypeError, AttributeError, ValueError, IndexError, OverflowError) as e:
            raise InputError(f"malformed vessel document ({type(e).__name__}: {str(e)[:120]})", file=file) from None

    @classmethod
    def _from_dict(cls, doc: dict, file: str | None) -> "VesselModel":
        def bad(msg, fld):
            raise InputError(msg, file=file, field=fld)

        segs = doc["segments"]
        c = doc["centreline"]
        if not isinstance(segs, list):
            bad(f"must be a list of segment objects, got {_jtype(segs)}", "segments")
        if not isinstance(c, dict):
            bad(f"must be a JSON object, got {_jtype(c)}", "centreline")
        name = doc.get("name", "vessel")
        if not isinstance(name, str):
            bad(f"must be a string, got {_jtype(name)}", "name")
        objs = {}
        for key in ("source", "build", "extra"):
            v = doc.get(key, {})
            if not isinstance(v, dict):
                bad(f"must be a JSON object, got {_jtype(v)}", key)
            objs[key] = dict(v)
        for i, s in enumerate(segs):
            if not isinstance(s, dict):
                bad(f"must be a JSON object, got {_jtype(s)}", f"segments[{i}]")
            if "index" in s and (not _is_int(s["index"]) or s["index"] != i):
                bad(f"must be the integer {i}, got {s['index']!r}", f"segments[{i}].index")

        def col(key):
            out = []
            for i, s in enumerate(segs):
                if key not in s:
                    bad(f"segment {i}: missing key '{key}'", f"segments[{i}].{key}")
                v = s[key]
                if not _is_number(v):
                    bad(f"segment {i}: '{key}' must be a number, got {v!r}", f"segments[{i}].{key}")
                out.append(float(v))
            return np.array(out)

        def arr(key):
            if key not in c:
                bad("missing key", f"centreline.{key}")
            if not isinstance(c[key], list):
                bad(f"must be an array of numbers, got {_jtype(c[key])}", f"centreline.{key}")
            numbers_only(c[key], file=file, field=f"centreline.{key}")  # true/false is no number here
            try:
                a = np.asarray(c[key])
            except (TypeError, ValueError):
                a = None
            if a is None or a.dtype.kind not in "iuf":
                bad("must be an array of numbers", f"centreline.{key}")
            return a.astype(np.float64)

        start, length, radius = col("start_m"), col("length_m"), col("radius_m")
        model = cls(start, length, radius, arr("s_m"), arr("point_m"), arr("tangent"), arr("normal"),
                    arr("binormal"), arr("kappa_normal_1_m"), arr("kappa_binormal_1_m"), name=name,
                    source=objs["source"], build=objs["build"], extra=objs["extra"], route=doc.get("route"))
        # the derived summary fields, where present, must agree with the segments
        if "segment_count" in doc:
            v = doc["segment_count"]
            if not _is_int(v) or v != model.segment_count:
                bad(f"must be the number of segments ({model.segment_count}), got {v!r}", "segment_count")
        if "route_length_m" in doc:
            v = doc["route_length_m"]
            if not _is_number(v):
                bad(f"must be a number, got {v!r}", "route_length_m")
            if not math.isfinite(v) or abs(v - model.route_length_m) > 1e-9 * model.route_length_m:
                bad(f"{v!r} m differs from the segments' total {model.route_length_m!r} m", "route_length_m")
        model.check_plausible(file)
        return model

    def check_plausible(self, file: str | None = None) -> None:
        """Every number within its physical range (core/bounds.py); applied to what files hold (``from_dict``).
        Radii up to 5 cm, lengths and arc length up to 2 m, points within 10 m, unit frame vectors, curvature
        up to 1e4 1/m."""
        def bad(msg, fld):
            raise InputError(msg, file=file, field=fld)

        for name, arr, hi, why in (("radius_m", self.segment_radius_m, B.MAX_RADIUS_M, "is it in mm?"),
                                   ("length_m", self.segment_length_m, B.MAX_ROUTE_M, "a route is at most 2 m"),
                                   ("start_m", self.segment_start_m, B.MAX_ROUTE_M, "a route is at most 2 m")):
            i = _first(~(np.abs(arr) <= hi))
            if i is not None:
                bad(f"{arr[i]!r} m is outside the plausible range (at most {hi:g} m: {why})", f"segments[{i}].{name}")
        if not self.route_length_m <= B.MAX_ROUTE_M:
            bad(f"route of {self.route_length_m!r} m is longer than {B.MAX_ROUTE_M:g} m: is it in mm?", "segments")
        B.check_array(self.centreline_s_m, 0.0, B.MAX_ROUTE_M * (1 + 1e-9), file=file, field="centreline.s_m",
                      why="arc length within the route")
        B.check_array(self.centreline_m, -B.MAX_COORDINATE_M, B.MAX_COORDINATE_M, file=file,
                      field="centreline.point_m", why="m, in the mesh frame")
        for name in ("tangent", "normal", "binormal"):
            norm = np.linalg.norm(getattr(self, name), axis=1)
            i = _first(~(np.abs(norm - 1.0) <= B.UNIT_TOLERANCE))
            if i is not None:
                bad(f"sample {i}: length {norm[i]!r}, expected a unit vector", f"centreline.{name}[{i}]")
        for name in ("kappa_normal_1_m", "kappa_binormal_1_m"):
            B.check_array(getattr(self, name), -B.MAX_CURVATURE_1_M, B.MAX_CURVATURE_1_M, file=file,
                          field=f"centreline.{name}", why="1/m: a radius of curvature of at least 0.1 mm")

    def save(self, path: str | Path) -> dict:
        doc = self.to_dict()
        write_json(path, doc, indent=None)
        return doc

    @classmethod
    def load(cls, path: str | Path) -> "VesselModel":
        return cls.from_dict(read_json(path), file=str(path))

    def __eq__(self, other) -> bool:
        if not isinstance(other, VesselModel):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def table(self, viscosity_Pa_s: float = 3.5e-3) -> str:
        """A text table: index, start, length, radius and Poiseuille resistance per segment."""
        rh = self.poiseuille_resistance(viscosity_Pa_s)
        lines = [f"vessel '{self.name}': {self.segment_count} segments, route {self.route_length_m * 1e3:.2f} mm, "
                 f"resistance at viscosity {viscosity_Pa_s:g} Pa s",
                 f"{'index':>5} {'start_mm':>9} {'length_mm':>9} {'radius_mm':>9} {'resistance_Pa_s_m3':>19}"]
        for i in range(self.segment_count):
            lines.append(f"{i:5d} {self.segment_start_m[i] * 1e3:9.3f} {self.segment_length_m[i] * 1e3:9.3f} "
                         f"{self.segment_radius_m[i] * 1e3:9.4f} {rh[i]:19.4e}")
        lines.append(f"total resistance {rh.sum():.4e} Pa s/m^3")
        return "\n".join(lines)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _jtype(v) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(v), "a number")


def _first(mask) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _first_nonfinite(arr) -> int | None:
    return _first(~np.isfinite(np.asarray(arr, dtype=np.float64)))


def _validate_route(route, length_m: float, bad) -> None:
    """Check the optional route record (see VesselModel)."""
    if not isinstance(route, dict):
        bad("must be an object", "route")
    for key in ("from_opening", "to_opening"):
        v = route.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            bad(f"must be a non-negative integer opening index, got {v!r}", f"route.{key}")
    if route["from_opening"] == route["to_opening"]:
        bad("the route must join two different openings", "route.to_opening")
    v = route.get("inlet_opening")
    if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
        bad(f"must be a non-negative integer or null, got {v!r}", "route.inlet_opening")
    n = route.get("opening_count")
    if n is not None:
        if not _is_int(n) or n < 2:
            bad(f"must be an integer of at least 2, got {n!r}", "route.opening_count")
        for key in ("from_opening", "to_opening", "inlet_opening"):
            if route.get(key) is not None and route[key] >= n:
                bad(f"opening {route[key]} does not exist ({n} openings)", f"route.{key}")
    js = route.get("junctions", [])
    if not isinstance(js, list):
        bad("must be a list", "route.junctions")
    last = -math.inf
    for i, j in enumerate(js):
        f = f"route.junctions[{i}]"
        if not isinstance(j, dict):
            bad("must be an object", f)
        d, r = j.get("depth_m"), j.get("radius_m")
        if not isinstance(d, (int, float)) or isinstance(d, bool) or not (0.0 <= d <= length_m * (1 + 1e-9)):
            bad(f"depth must be a number within the route (0..{length_m:.6g} m), got {d!r}", f + ".depth_m")
        if d < last:
            bad("junctions must be listed by increasing depth", f + ".depth_m")
        last = d
        if not isinstance(r, (int, float)) or isinstance(r, bool) or not (0 < r <= B.MAX_RADIUS_M):
            bad(f"radius must be a positive number of at most {B.MAX_RADIUS_M:g} m, got {r!r}", f + ".radius_m")
        k = j.get("junction")
        if k is not None and (not _is_int(k) or k < 0):
            bad(f"must be a non-negative integer junction index, got {k!r}", f + ".junction")
        p = j.get("point_m")
        if p is not None and not (isinstance(p, list) and len(p) == 3
                                  and all(_is_number(x) and abs(x) <= B.MAX_COORDINATE_M for x in p)):
            bad(f"must be a list of 3 numbers (x, y, z in metres, within {B.MAX_COORDINATE_M:g} m), got {p!r}",
                f + ".point_m")
