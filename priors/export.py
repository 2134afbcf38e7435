"""GeoJSON export of a prior: WGS84 lon/lat footprints (holes kept) with their attributes.

RFC 7946 FeatureCollection; single-part footprints are written as Polygon, others as
MultiPolygon. Opens in QGIS and geopandas. Written atomically like the prior itself.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import shapely

from graphloc.io.atomic import atomic_output

from .prior_file import PriorData, PriorWriteError

__all__ = ["to_wgs84", "prior_geojson", "write_geojson"]


def to_wgs84(data: PriorData, unwrap_single: bool = True) -> np.ndarray:
    """Footprints as shapely geometries in (lon, lat) degrees, single parts unwrapped to Polygon (unless
    ``unwrap_single`` is False: every footprint stays the MultiPolygon the prior stores)."""
    dat = data.datum

    def enu_to_lonlat(xy: np.ndarray) -> np.ndarray:
        llh = dat.to_geodetic(xy[:, 0], xy[:, 1], 0.0)
        return np.stack([llh[:, 1], llh[:, 0]], axis=1)

    geoms = shapely.transform(data.polygons, enu_to_lonlat)
    if not unwrap_single:
        return geoms
    single = shapely.get_num_geometries(geoms) == 1
    geoms = geoms.copy()
    geoms[single] = shapely.get_geometry(geoms[single], 0)
    return geoms


def prior_geojson(data: PriorData) -> dict:
    geoms = to_wgs84(data)
    geo_json = shapely.to_geojson(geoms)
    features = []
    for i in range(len(data)):
        features.append(
            {
                "type": "Feature",
                "id": f"{data.osm_type[i]}/{int(data.osm_id[i])}",
                "geometry": json.loads(geo_json[i]),
                "properties": {
                    "osm_type": str(data.osm_type[i]),
                    "osm_id": int(data.osm_id[i]),
                    "kind": str(data.kind[i]),
                    "height": float(data.height[i]),
                    "height_source": str(data.height_source[i]),
                    "n_parts": int(data.n_parts[i]),
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "features": features,
        "graphloc_prior": {"datum": data.datum.to_dict(), "provenance": data.provenance},
    }


def write_geojson(data: PriorData, path: Path | str) -> Path:
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise PriorWriteError(path, f"output folder {folder} does not exist")
    text = json.dumps(prior_geojson(data))
    try:
        with atomic_output(path) as f:
            f.write(text)
    except OSError as exc:
        raise PriorWriteError(path, f"cannot write GeoJSON: {exc.strerror or exc}") from None
    return path
