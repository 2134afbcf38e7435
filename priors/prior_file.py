"""The prior file: one zip archive holding a JSON manifest and plain ``.npy`` arrays.

Why this format: it is one file, versioned, readable with nothing but numpy and the standard
library, and loads in milliseconds (no GDAL, no SQL; arrays come back as contiguous numpy).
GeoJSON export (``graphloc-prior export``) is the interchange format for GIS tools.

Layout (format ``graphloc-building-prior``, ``format_version`` 1), every array indexed per
building ``i`` (N rows), edge ``j`` (M rows) or point ``k`` (K rows):

=====================  ============  =======================================================
member                 dtype/shape   meaning
=====================  ============  =======================================================
manifest.json          JSON          format, version, datum (local ENU origin, WGS84), counts,
                                     local and WGS84 extents, code tables, provenance (source,
                                     sha256, OSM timestamps, reader, graphloc version, UTC time
                                     of ingest), parameters, rejections and notes with reasons
poly_coords.npy        f8 (P, 2)     footprint vertices, ENU metres (x east, y north)
poly_ring_offsets.npy  i8            shapely ragged-array offsets: ring -> coords,
poly_part_offsets.npy  i8            polygon -> rings, building -> polygons
poly_geom_offsets.npy  i8            (``shapely.from_ragged_array`` MultiPolygon)
osm_id.npy             i8 (N,)       OSM id of the way or relation
osm_type.npy           u1 (N,)       code into manifest ``codes.osm_type`` (way, relation)
kind.npy               u1 (N,)       code into ``codes.kind`` (building, part)
height.npy             f8 (N,)       metres
height_source.npy      u1 (N,)       code into ``codes.height_source``
n_parts.npy            i4 (N,)       building:part outlines merged into the building
edges.npy              f8 (M, 4)     x0, y0, x1, y1 after RDP; building material on the left
edge_building.npy      i4 (M,)       building row of each edge
points.npy             f8 (K, 2)     densified outline points (ENU metres)
point_building.npy     i4 (K,)       building row of each point
=====================  ============  =======================================================

Rings are oriented exterior counter-clockwise, holes clockwise. Writing goes to a temporary file
in the destination folder that is renamed over the target only when complete, so a failure
never leaves a half-written prior.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from graphloc.core.rejections import LogReadError
from graphloc.geo import Datum
from graphloc.io.atomic import atomic_output

from .heights import HEIGHT_SOURCES

__all__ = ["FORMAT", "FORMAT_VERSION", "PriorData", "PriorWriteError", "write_prior", "read_prior"]

FORMAT = "graphloc-building-prior"
FORMAT_VERSION = 1
CODES: dict[str, tuple[str, ...]] = {
    "osm_type": ("way", "relation"),
    "kind": ("building", "part"),
    "height_source": HEIGHT_SOURCES,
}
_ARRAYS = {
    "poly_coords": np.float64,
    "poly_ring_offsets": np.int64,
    "poly_part_offsets": np.int64,
    "poly_geom_offsets": np.int64,
    "osm_id": np.int64,
    "osm_type": np.uint8,
    "kind": np.uint8,
    "height": np.float64,
    "height_source": np.uint8,
    "n_parts": np.int32,
    "edges": np.float64,
    "edge_building": np.int32,
    "points": np.float64,
    "point_building": np.int32,
}


class PriorWriteError(OSError):
    """The prior (or an export of it) cannot be written; the message names the path."""

    def __init__(self, path: Path | str, message: str):
        self.path = str(path)
        super().__init__(f"{self.path}: {message}")


@dataclass
class PriorData:
    """Everything in a prior file, as arrays in the local ENU frame of ``datum``."""

    datum: Datum
    polygons: np.ndarray  # shapely MultiPolygon (N,)
    osm_id: np.ndarray
    osm_type: np.ndarray  # str
    kind: np.ndarray  # str
    height: np.ndarray
    height_source: np.ndarray  # str
    n_parts: np.ndarray
    edges: np.ndarray  # (M, 4)
    edge_building: np.ndarray
    points: np.ndarray  # (K, 2)
    point_building: np.ndarray
    provenance: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    rejections: dict[str, Any] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.polygons))

    def counts(self) -> dict[str, int]:
        return {
            "buildings": int((self.kind == "building").sum()),
            "parts": int((self.kind == "part").sum()),
            "footprints": len(self),
            "polygons_with_holes": int((shapely.get_num_interior_rings(shapely.get_parts(self.polygons)) > 0).sum()),
            "edges": int(len(self.edges)),
            "points": int(len(self.points)),
        }

    def extent_local(self) -> list[float]:
        """[xmin, ymin, xmax, ymax] in ENU metres."""
        return [float(v) for v in shapely.total_bounds(self.polygons)]

    def extent_wgs84(self) -> list[float]:
        """[west, south, east, north] degrees of the footprints' vertices."""
        xy = shapely.get_coordinates(self.polygons)
        if len(xy) == 0:
            return [float("nan")] * 4
        llh = self.datum.to_geodetic(xy[:, 0], xy[:, 1], 0.0)
        return [float(llh[:, 1].min()), float(llh[:, 0].min()), float(llh[:, 1].max()), float(llh[:, 0].max())]

    def manifest(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "datum": self.datum.to_dict(),
            "counts": self.counts(),
            "extent_local_m": self.extent_local(),
            "extent_wgs84_deg": self.extent_wgs84(),
            "codes": {k: list(v) for k, v in CODES.items()},
            "provenance": self.provenance,
            "params": self.params,
            "rejections": self.rejections,
            "notes": self.notes,
        }


def _encode(name: str, values: np.ndarray) -> np.ndarray:
    table = {v: i for i, v in enumerate(CODES[name])}
    try:
        return np.fromiter((table[str(v)] for v in values), dtype=np.uint8, count=len(values))
    except KeyError as exc:
        raise ValueError(f"{name}: unknown value {exc.args[0]!r} (known: {CODES[name]})") from None


def _decode(name: str, codes: np.ndarray, path: Path) -> np.ndarray:
    names = np.asarray(CODES[name])
    if len(codes) and int(codes.max()) >= len(names):
        raise LogReadError(path, f"code {int(codes.max())} out of range", record=f"{name}.npy", field=name)
    return names[codes.astype(np.intp)]


def _arrays_of(data: PriorData) -> dict[str, np.ndarray]:
    polys = np.asarray(data.polygons, dtype=object).copy()
    single = shapely.get_type_id(polys) == 3  # Polygon rows are stored as one-part MultiPolygons
    if single.any():
        polys[single] = shapely.multipolygons(polys[single], indices=np.arange(int(single.sum())))
    if len(data):
        _t, coords, (ring_o, part_o, geom_o) = shapely.to_ragged_array(polys)
    else:
        coords, ring_o, part_o, geom_o = np.empty((0, 2)), np.zeros(1), np.zeros(1), np.zeros(1)
    arrays = {
        "poly_coords": coords,
        "poly_ring_offsets": ring_o,
        "poly_part_offsets": part_o,
        "poly_geom_offsets": geom_o,
        "osm_id": data.osm_id,
        "osm_type": _encode("osm_type", data.osm_type),
        "kind": _encode("kind", data.kind),
        "height": data.height,
        "height_source": _encode("height_source", data.height_source),
        "n_parts": data.n_parts,
        "edges": np.asarray(data.edges).reshape(-1, 4),
        "edge_building": data.edge_building,
        "points": np.asarray(data.points).reshape(-1, 2),
        "point_building": data.point_building,
    }
    return {k: np.ascontiguousarray(v, dtype=_ARRAYS[k]) for k, v in arrays.items()}


def write_prior(data: PriorData, path: Path | str) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    arrays = _arrays_of(data)
    manifest = data.manifest()
    manifest["arrays"] = {k: {"dtype": v.dtype.str, "shape": list(v.shape)} for k, v in arrays.items()}
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise PriorWriteError(path, f"output folder {folder} does not exist")
    try:
        with atomic_output(path, "wb", fsync=True) as raw:
            # arrays stored uncompressed: coordinates barely compress and stored members read fastest
            with zipfile.ZipFile(raw, "w", compression=zipfile.ZIP_STORED) as zf:
                zf.writestr("manifest.json", json.dumps(manifest, indent=1, allow_nan=True), zipfile.ZIP_DEFLATED)
                for name, arr in arrays.items():
                    buf = io.BytesIO()
                    np.lib.format.write_array(buf, arr, allow_pickle=False)
                    zf.writestr(f"{name}.npy", buf.getvalue())
    except OSError as exc:
        raise PriorWriteError(path, f"cannot write prior: {exc.strerror or exc}") from None
    return path


def read_prior(path: Path | str) -> PriorData:
    """Read a prior file; anything wrong is a LogReadError naming the file and member."""
    path = Path(path)
    if not path.is_file():
        raise LogReadError(path, "no such prior file")
    try:
        with zipfile.ZipFile(path) as zf:
            try:
                manifest = json.loads(zf.read("manifest.json"))
            except KeyError:
                raise LogReadError(path, "not a graphloc prior (no manifest.json)") from None
            if manifest.get("format") != FORMAT:
                raise LogReadError(path, f"not a graphloc prior (format {manifest.get('format')!r})", field="format")
            if manifest.get("format_version") != FORMAT_VERSION:
                raise LogReadError(
                    path,
                    f"prior format version {manifest.get('format_version')!r}, this graphloc reads {FORMAT_VERSION}",
                    field="format_version",
                )
            arrays = {}
            for name in _ARRAYS:
                try:
                    with zf.open(f"{name}.npy") as f:
                        arrays[name] = np.lib.format.read_array(f, allow_pickle=False)
                except KeyError:
                    raise LogReadError(path, "member missing", record=f"{name}.npy") from None
    except (zipfile.BadZipFile, json.JSONDecodeError, ValueError) as exc:
        if isinstance(exc, LogReadError):
            raise
        raise LogReadError(path, f"not a readable prior archive: {exc}") from None
    n = len(arrays["osm_id"])
    if n:
        polys = shapely.from_ragged_array(
            shapely.GeometryType.MULTIPOLYGON,
            arrays["poly_coords"],
            (arrays["poly_ring_offsets"], arrays["poly_part_offsets"], arrays["poly_geom_offsets"]),
        )
    else:
        polys = np.empty(0, dtype=object)
    if len(polys) != n:
        raise LogReadError(path, f"{len(polys)} footprints but {n} osm ids", record="poly_geom_offsets.npy")
    return PriorData(
        datum=Datum.from_dict(manifest["datum"]),
        polygons=np.asarray(polys, dtype=object),
        osm_id=arrays["osm_id"],
        osm_type=_decode("osm_type", arrays["osm_type"], path),
        kind=_decode("kind", arrays["kind"], path),
        height=arrays["height"],
        height_source=_decode("height_source", arrays["height_source"], path),
        n_parts=arrays["n_parts"],
        edges=arrays["edges"],
        edge_building=arrays["edge_building"],
        points=arrays["points"],
        point_building=arrays["point_building"],
        provenance=manifest.get("provenance", {}),
        params=manifest.get("params", {}),
        rejections=manifest.get("rejections", {}),
        notes=manifest.get("notes", {}),
    )
