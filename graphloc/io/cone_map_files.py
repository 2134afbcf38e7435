"""Cone map files: the map a SLAM lap writes and later laps localize against, as CSV and GeoJSON.

CSV (local world frame, metres): ``id,x,y,z,cxx,cxy,cyy,czz,colour,p_blue,p_yellow,p_orange,p_big_orange,n_obs,size``
(size: small / big where the sightings' returns showed it, empty where not; a file without it reads as unknown);
the covariance is the landmark's marginal from the optimised graph. GeoJSON is WGS84 lon/lat
(docs/architecture.md) with the local x, y, z and the covariance in each feature's properties and the datum at
the top (``graphloc_datum``, as the simulator's cones.geojson), so reading it back is exact.
A bad row or feature is a LogReadError naming the file, record and field.

The data itself is :class:`graphloc.landmarks.cone_map.ConeMap`; this module only reads and writes it.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..core.rejections import LogReadError
from ..landmarks import CLASSES
from ..landmarks.cone_map import SIZES, ConeMap

__all__ = ["COLUMNS", "read_cone_map", "write_cone_map_csv", "write_cone_map_geojson"]

COLUMNS = ["id", "x", "y", "z", "cxx", "cxy", "cyy", "czz", "colour", *[f"p_{c}" for c in CLASSES], "n_obs", "size"]


def write_cone_map_csv(cmap: ConeMap, path: Path | str) -> Path:
    """The map as CSV in the local world frame (columns: :data:`COLUMNS`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in cmap.to_records():
            w.writerow(r)
    return path


def write_cone_map_geojson(cmap: ConeMap, path: Path | str, datum=None) -> Path:
    """WGS84 points; needs a datum (``datum``, else the map's) to place the local frame on the Earth."""
    datum = datum or cmap.datum
    if datum is None:
        raise ValueError("a GeoJSON cone map needs a datum (lat, lon, h of the world origin)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    feats = []
    recs = cmap.to_records()
    if recs:
        lla = datum.to_geodetic(cmap.xyz[:, 0], cmap.xyz[:, 1], cmap.xyz[:, 2])  # (n, 3) lat, lon, h
        lat, lon = lla[:, 0], lla[:, 1]
        for r, la, lo in zip(recs, lat, lon):
            feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lo), float(la)]},
                          "properties": r})
    path.write_text(json.dumps({"type": "FeatureCollection", "name": "cone_map", "graphloc_datum": datum.to_dict(),
                                "features": feats}, indent=1))
    return path


def _num(path: Path, rec: str, row: dict, key: str) -> float:
    try:
        v = float(row[key])
    except (KeyError, TypeError, ValueError):
        raise LogReadError(path, f"missing or not a number: {row.get(key)!r}", record=rec, field=key) from None
    if not np.isfinite(v):
        raise LogReadError(path, f"not finite: {v}", record=rec, field=key)
    return v


def _build(path: Path, rows: list[tuple[str, dict]], datum=None) -> ConeMap:
    ids, xyz, cov, probs, nobs, sizes = [], [], [], [], [], []
    for rec, row in rows:
        ids.append(int(_num(path, rec, row, "id")))
        xyz.append([_num(path, rec, row, k) for k in ("x", "y", "z")])
        cxx, cxy, cyy, czz = (_num(path, rec, row, k) for k in ("cxx", "cxy", "cyy", "czz"))
        c = np.array([[cxx, cxy, 0.0], [cxy, cyy, 0.0], [0.0, 0.0, czz]])
        if cxx <= 0 or cyy <= 0 or czz <= 0 or cxx * cyy - cxy * cxy <= 0:
            raise LogReadError(path, "covariance is not positive definite", record=rec, field="cxx,cxy,cyy,czz")
        cov.append(c)
        probs.append([_num(path, rec, row, f"p_{k}") if f"p_{k}" in row else 0.0 for k in CLASSES])
        nobs.append(int(_num(path, rec, row, "n_obs")) if "n_obs" in row else 0)
        size = str(row.get("size") or "").strip()
        if size and size not in SIZES:
            raise LogReadError(path, f"size {size!r} is none of {SIZES} (or empty)", record=rec, field="size")
        sizes.append(size)
    if len(set(ids)) != len(ids):
        raise LogReadError(path, "duplicate landmark ids", field="id")
    return ConeMap(np.array(ids, dtype=int), np.array(xyz).reshape(-1, 3), np.array(cov).reshape(-1, 3, 3),
                   np.array(probs).reshape(-1, len(CLASSES)), np.array(nobs, dtype=int), datum,
                   sizes=np.array(sizes, dtype=object))


def read_cone_map(path: Path | str) -> ConeMap:
    """A cone map written by :func:`write_cone_map_csv` or :func:`write_cone_map_geojson` (by suffix)."""
    path = Path(path)
    if not path.is_file():
        raise LogReadError(path, "no such cone map file")
    if path.suffix.lower() in (".geojson", ".json"):
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise LogReadError(path, f"not valid JSON: {exc}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("features"), list):
            raise LogReadError(path, "not a GeoJSON FeatureCollection", field="features")
        datum = None
        if isinstance(doc.get("graphloc_datum"), dict):
            from ..geo import Datum

            try:
                datum = Datum.from_dict(doc["graphloc_datum"])
            except (KeyError, TypeError, ValueError) as exc:
                raise LogReadError(path, f"bad datum: {exc}", field="graphloc_datum") from None
        rows = [(f"feature {i}", f.get("properties") or {}) for i, f in enumerate(doc["features"])]
        return _build(path, rows, datum)
    with path.open(newline="") as fh:
        rd = csv.DictReader(fh)
        missing = [c for c in ("id", "x", "y", "z", "cxx", "cxy", "cyy", "czz") if c not in (rd.fieldnames or [])]
        if missing:
            raise LogReadError(path, f"header lacks {missing}", record="line 1", field=",".join(missing))
        rows = [(f"line {n}", r) for n, r in enumerate(rd, start=2)]
    return _build(path, rows)
