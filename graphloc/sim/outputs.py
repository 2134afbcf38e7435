"""Files a simulation leaves besides the bag: ground truth (TUM), maps (GeoJSON), manifest (JSON).

The manifest holds every parameter and seed and nothing from the wall clock, so two runs with the
same seed write identical manifests; run times go to the caller's result object instead.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..geo import Datum
from ..io.file_hash import file_sha256
from ..io.trajectory_files import write_trajectory
from ..types import Trajectory

__all__ = ["write_ground_truth", "buildings_geojson", "write_json", "sha256_file", "bag_sha256"]


def write_ground_truth(path: Path, t: np.ndarray, poses: np.ndarray, datum: Datum) -> Path:
    return write_trajectory(Trajectory(t, poses, datum=datum), path, fmt="tum")


def _ring_lonlat(coords: np.ndarray, datum: Datum) -> list[list[float]]:
    c = np.asarray(coords)[:, :2]
    lla = datum.to_geodetic(c[:, 0], c[:, 1], np.zeros(len(c)))
    return [[round(float(lo), 9), round(float(la), 9)] for la, lo in zip(lla[:, 0], lla[:, 1])]


def _polygon_lonlat(poly, datum: Datum) -> dict:
    polys = list(poly.geoms) if poly.geom_type == "MultiPolygon" else [poly]
    rings = [[_ring_lonlat(p.exterior.coords, datum)] + [_ring_lonlat(r.coords, datum) for r in p.interiors] for p in polys]
    if len(rings) == 1:
        return {"type": "Polygon", "coordinates": rings[0]}
    return {"type": "MultiPolygon", "coordinates": rings}


def buildings_geojson(buildings: Iterable, datum: Datum, role: str, extra: dict[str, str] | None = None) -> dict:
    """A FeatureCollection in WGS84 lon/lat (docs/architecture.md: GeoJSON is always WGS84) with the datum."""
    feats = []
    for b in buildings:
        props = {"osm_id": b.osm_id, "height": round(float(b.height), 3), "height_source": b.height_source,
                 "map_shift_m": [round(float(v), 4) for v in b.shift]}
        if extra and b.osm_id in extra:
            props["status"] = extra[b.osm_id]
        feats.append({"type": "Feature", "geometry": _polygon_lonlat(b.polygon, datum), "properties": props})
    return {"type": "FeatureCollection", "name": role, "graphloc_datum": datum.to_dict(), "features": feats}


def write_json(path: Path, obj: Any) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_default) + "\n")
    return path


def _default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


sha256_file = file_sha256  # kept under the simulator's name: its manifests record bag digests


def bag_sha256(bag_dir: Path) -> str:
    """One digest over every file of a bag directory (name and bytes, sorted by name)."""
    h = hashlib.sha256()
    for p in sorted(Path(bag_dir).iterdir()):
        h.update(p.name.encode())
        h.update(sha256_file(p).encode())
    return h.hexdigest()
