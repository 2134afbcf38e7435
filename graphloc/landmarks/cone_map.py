"""The cone map a SLAM lap writes and later laps localize against: CSV and GeoJSON.

CSV (local world frame, metres): ``id,x,y,z,cxx,cxy,cyy,czz,colour,p_blue,p_yellow,p_orange,p_big_orange,n_obs,size``
(size: small / big where the sightings' returns showed it, empty where not; a file without it reads as unknown);
the covariance is the landmark's marginal from the optimised graph. GeoJSON is WGS84 lon/lat
(DESIGN.md) with the local x, y, z and the covariance in each feature's properties and the datum at
the top (``graphloc_datum``, as the simulator's cones.geojson), so reading it back is exact.
A bad row or feature is a LogReadError naming the file, record and field.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..io.errors import LogReadError
from . import CLASSES

__all__ = ["ConeMap", "read_cone_map"]

_COLS = ["id", "x", "y", "z", "cxx", "cxy", "cyy", "czz", "colour", *[f"p_{c}" for c in CLASSES], "n_obs", "size"]
SIZES = ("small", "big")


@dataclass
class ConeMap:
    """Landmarks: ids (n,), positions (n, 3), covariances (n, 3, 3), colour probabilities (n, 4), sightings (n,)."""

    ids: np.ndarray
    xyz: np.ndarray
    cov: np.ndarray
    probs: np.ndarray
    n_obs: np.ndarray
    datum: Optional[object] = None
    notes: list[str] = field(default_factory=list)
    sizes: Optional[np.ndarray] = None  # (n,) "small" / "big" / "" (unknown); None: all unknown

    def size_of(self, i: int) -> str:
        return "" if self.sizes is None else str(self.sizes[i])

    def __len__(self) -> int:
        return int(len(self.ids))

    @property
    def colours(self) -> list[str]:
        return [CLASSES[int(np.argmax(p))] if np.max(p) > 0.5 else "unknown" for p in self.probs]

    def to_records(self) -> list[dict]:
        return [{"id": int(i), "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
                 "cxx": float(c[0, 0]), "cxy": float(c[0, 1]), "cyy": float(c[1, 1]), "czz": float(c[2, 2]),
                 "colour": col, **{f"p_{k}": float(v) for k, v in zip(CLASSES, pr)}, "n_obs": int(n),
                 "size": self.size_of(a)}
                for a, (i, p, c, col, pr, n) in enumerate(zip(self.ids, self.xyz, self.cov, self.colours, self.probs,
                                                               self.n_obs))]

    def write_csv(self, path: Path | str) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=_COLS)
            w.writeheader()
            for r in self.to_records():
                w.writerow(r)
        return path

    def write_geojson(self, path: Path | str, datum=None) -> Path:
        """WGS84 points; needs a datum (the run's, or the config's) to place the local frame on the Earth."""
        datum = datum or self.datum
        if datum is None:
            raise ValueError("a GeoJSON cone map needs a datum (lat, lon, h of the world origin)")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        feats = []
        recs = self.to_records()
        if recs:
            lla = datum.to_geodetic(self.xyz[:, 0], self.xyz[:, 1], self.xyz[:, 2])  # (n, 3) lat, lon, h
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
    """A cone map written by :class:`ConeMap` (CSV or GeoJSON, by suffix)."""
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
