"""The ingestion pipeline as one library call: OSM source -> :class:`PriorData` (-> file).

read (osm_read) -> clean footprints and heights (buildings) -> RDP edges and outline points
(lines) -> PriorData with provenance. The CLI is a thin wrapper over :func:`ingest_file` /
:func:`ingest_online`; every figure it prints is also available from Python.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

from graphloc.core.rejections import LogReadError
from graphloc.geo import Datum

from .buildings import BuildingParams, build_buildings
from .heights import MAX_HEIGHT_M, MAX_LEVELS
from .lines import densify_outlines, facade_edges
from .osm_read import OsmExtract, read_osm_file, read_osm_online
from .prior_file import PriorData, write_prior

__all__ = ["IngestParams", "ingest_extract", "ingest_file", "ingest_online", "graphloc_version"]

Progress = Callable[[str], None]


@dataclass(frozen=True)
class IngestParams:
    """Every tunable of ingestion; stored in the prior's manifest."""

    rdp_eps: float = 0.3  # m, Douglas-Peucker tolerance for facade edges
    spacing: float = 0.5  # m, outline point spacing
    default_height: float = 6.0  # m where OSM gives no height
    level_height: float = 3.0  # m per building:levels
    min_area: float = 1.0  # m^2, smaller polygon pieces are slivers
    max_height: float = MAX_HEIGHT_M  # m, a taller height tag is ignored as a tagging error (priors/heights.py)
    max_levels: float = MAX_LEVELS  # a building:levels tag above this is ignored as a tagging error

    def __post_init__(self) -> None:
        for name in ("spacing", "default_height", "level_height", "max_height", "max_levels"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("rdp_eps", "min_area"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def graphloc_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("graphloc")
    except PackageNotFoundError:
        return "unknown"


def _noop(_step: str) -> None:
    pass


def ingest_extract(
    ext: OsmExtract, params: IngestParams = IngestParams(), datum: Optional[Datum] = None, progress: Progress = _noop
) -> PriorData:
    """Footprints, edges and points of an already-read extract; no buildings is an error."""
    progress("cleaning footprints")
    bp = BuildingParams(level_height=params.level_height, default_height=params.default_height, min_area=params.min_area,
                        max_height=params.max_height, max_levels=params.max_levels)
    b = build_buildings(ext, bp, datum)
    if len(b) == 0:
        total = sum(ext.candidates.values())
        why = "; ".join(f"{r}: {n}" for r, n in b.rejections.counts.most_common(3))
        raise LogReadError(ext.source, f"no buildings in this area ({total} candidates{', ' + why if why else ''})")
    progress("facade edges (RDP)")
    edges, edge_b = facade_edges(b.polygons, params.rdp_eps)
    progress("outline points")
    pts, pt_b = densify_outlines(b.polygons, params.spacing)
    provenance = {
        "source": ext.source,
        "sha256": ext.sha256,
        "reader": ext.reader,
        "generator": ext.generator,
        "osm_timestamp": ext.osm_timestamp,
        "newest_element_timestamp": ext.newest_element_timestamp,
        "candidates": dict(ext.candidates),
        "graphloc_version": graphloc_version(),
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    return PriorData(
        datum=b.datum,
        polygons=b.polygons,
        osm_id=b.osm_id,
        osm_type=b.osm_type,
        kind=b.kind,
        height=b.height,
        height_source=b.height_source,
        n_parts=b.n_parts,
        edges=edges,
        edge_building=edge_b,
        points=pts,
        point_building=pt_b,
        provenance=provenance,
        params=asdict(params) | {"datum_given": datum is not None},
        rejections=b.rejections.to_dict(),
        notes=b.notes.to_dict(),
    )


def ingest_file(
    src: Path | str,
    out: Optional[Path | str] = None,
    params: IngestParams = IngestParams(),
    datum: Optional[Datum] = None,
    progress: Progress = _noop,
) -> PriorData:
    """Ingest an OSM file (.osm/.osm.bz2 via osmnx, .osm.pbf via pyosmium); write ``out`` if given."""
    src = Path(src)
    progress(f"reading {src.name}")
    ext = read_osm_file(src)
    ext.source = str(src.resolve())
    data = ingest_extract(ext, params, datum, progress)
    if out is not None:
        progress("writing prior")
        write_prior(data, out)
    return data


def ingest_online(
    *,
    bbox: Optional[Sequence[float]] = None,
    place: Optional[str] = None,
    cache_dir: Optional[Path] = None,
    out: Optional[Path | str] = None,
    params: IngestParams = IngestParams(),
    datum: Optional[Datum] = None,
    progress: Progress = _noop,
    overpass_url: Optional[str] = None,
    nominatim_url: Optional[str] = None,
) -> PriorData:
    """Ingest buildings from Overpass (bbox S,W,N,E or place name), responses cached in ``cache_dir``."""
    progress("querying Overpass (osmnx)")
    ext = read_osm_online(bbox=bbox, place=place, cache_dir=cache_dir, overpass_url=overpass_url,
                          nominatim_url=nominatim_url)
    data = ingest_extract(ext, params, datum, progress)
    if out is not None:
        progress("writing prior")
        write_prior(data, out)
    return data
