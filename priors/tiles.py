"""City-scale priors: an OSM extract cut into tiles of a fixed metric grid, ingested in parallel on Ray, and
loaded back only where a drive goes.

Why tiles: one ingest holds every outline of the extract at once; a city's worth does not fit one pass on a
small machine, and a run needs only the buildings along its drive. The tiled prior is a folder: ``index.json``
(the datum, the grid, every tile's counts and extent) and one ordinary prior file per tile
(``tile_<i>_<j>.prior``, readable by ``graphloc-prior info``).

The rules that make the tiled prior answer the same queries as the untiled one (identical lines):

- one datum for every tile (given, else the centre of the building candidates' lon/lat bbox), and the grid at
  it: tile ``(i, j)`` is ``[i*S, (i+1)*S) x [j*S, (j+1)*S)`` in that datum's ENU metres;
- a building belongs to exactly one tile, the one holding its footprint's representative point
  (``shapely.point_on_surface``), so no building is lost or doubled at a tile border;
- each tile is ingested from a cut of the extract holding every building candidate whose bbox lies within the
  margin of the tile, with all its nodes and member ways. The margin is the largest candidate's bbox diagonal,
  so every building a tile owns is ingested with all it depends on (its building:parts, the relation a way is
  the outer of, its duplicate copies): its cleaned footprint, height, edges and points are those of the untiled
  ingest, computed by the same code (:func:`priors.ingest.ingest_file`).

The cut is one streaming pass over the ways (with node locations) and one over the whole file to write the tile
files (pyosmium; C++ decoding, a Python test per object). It holds the building ways' node ids and
coordinates, never an outline; each tile's ingest holds one tile.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np
import shapely

from graphloc.core.rejections import LogReadError
from graphloc.geo import Datum

from .ingest import IngestParams, Progress, _noop, ingest_file
from .osm_read import BUILDING_KEYS, _osmium_error, checked_kind, sha256_of
from .prior_file import PriorData, read_prior, write_prior
from .query import BuildingPrior

__all__ = ["TILES_FORMAT", "TileGrid", "TiledPrior", "cut_extract", "ingest_tiled", "is_tiled_prior", "merge_priors"]

TILES_FORMAT = "graphloc-building-prior-tiles"
TILES_VERSION = 1
INDEX = "index.json"


@dataclass(frozen=True)
class TileGrid:
    """The fixed metric grid: square tiles of ``size_m`` in ENU metres at ``datum``, tile (0, 0) at its origin."""

    datum: Datum
    size_m: float

    def __post_init__(self) -> None:
        if not (self.size_m > 0 and math.isfinite(self.size_m)):
            raise ValueError(f"tile size must be a positive number of metres, got {self.size_m}")

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) integer tile indices of (N, 2) ENU points."""
        return np.floor(np.asarray(xy, dtype=np.float64).reshape(-1, 2) / self.size_m).astype(np.int64)

    def tiles_near(self, bbox: Sequence[float], margin: float) -> list[tuple[int, int]]:
        """Tiles whose square comes within ``margin`` of the ENU box ``(xmin, ymin, xmax, ymax)``."""
        s = self.size_m
        i0, j0 = math.floor((bbox[0] - margin) / s), math.floor((bbox[1] - margin) / s)
        i1, j1 = math.floor((bbox[2] + margin) / s), math.floor((bbox[3] + margin) / s)
        return [(i, j) for i in range(i0, i1 + 1) for j in range(j0, j1 + 1)]


def tile_name(ij: tuple[int, int]) -> str:
    return f"tile_{ij[0]}_{ij[1]}"


# ---------------------------------------------------------------------------------------------
# the cut: which candidates go to which tile, then the tile files


@dataclass
class Cut:
    """Tile files of one extract and the facts the index records."""

    grid: TileGrid
    margin_m: float
    files: dict[tuple[int, int], Path]
    candidates: int
    seconds: float


def _candidate_boxes(path: Path) -> tuple[dict[int, list[int]], dict[int, tuple[np.ndarray, set]], set[int]]:
    """Building relations' member ways; every building way's (or member way's) node lon/lat and node ids; the
    building-tagged ways."""
    import osmium

    rel_members: dict[int, list[int]] = {}
    for r in osmium.FileProcessor(str(path), osmium.osm.RELATION).with_filter(osmium.filter.KeyFilter(*BUILDING_KEYS)):
        rel_members.setdefault(r.id, []).extend(m.ref for m in r.members if m.type == "w")
    members = {w for ws in rel_members.values() for w in ws}
    ways: dict[int, tuple[np.ndarray, set]] = {}
    tagged: set[int] = set()
    fp = osmium.FileProcessor(str(path), osmium.osm.NODE | osmium.osm.WAY).with_locations()
    for w in fp.with_filter(osmium.filter.EntityFilter(osmium.osm.WAY)):
        is_building = any(k in w.tags for k in BUILDING_KEYS)
        if w.id not in members and not is_building:
            continue
        if is_building:
            tagged.add(w.id)
        ll = [(n.lon, n.lat) for n in w.nodes if n.location.valid()]
        refs = {n.ref for n in w.nodes}
        if w.id in ways:  # a second copy of the id: both copies go where either would
            old_ll, old_refs = ways[w.id]
            ways[w.id] = (np.vstack([old_ll, np.asarray(ll).reshape(-1, 2)]), old_refs | refs)
        else:
            ways[w.id] = (np.asarray(ll, dtype=np.float64).reshape(-1, 2), refs)
    return rel_members, ways, tagged


def cut_extract(src: Path, work: Path, tile_size_m: float, datum: Optional[Datum] = None,
                progress: Progress = _noop) -> Cut:
    """Write one OSM file per tile into ``work`` (the module's rules); the grid and the margin used."""
    import osmium

    t0 = time.perf_counter()
    src = Path(src)
    kind = checked_kind(src)
    progress(f"cutting {src.name}: candidates")
    try:
        rel_members, ways, tagged = _candidate_boxes(src)
    except RuntimeError as exc:
        raise _osmium_error(src, kind, exc) from None
    located = [ll for ll, _ in ways.values() if len(ll)]
    if not located:
        raise LogReadError(src, "no building candidates with node locations in this extract")
    if datum is None:  # the centre of the candidates' lon/lat bbox, on the ellipsoid
        allll = np.vstack(located)
        lo, hi = allll.min(axis=0), allll.max(axis=0)
        datum = Datum(lat0=float((lo[1] + hi[1]) / 2), lon0=float((lo[0] + hi[0]) / 2), h0=0.0)
    grid = TileGrid(datum, float(tile_size_m))
    box: dict[int, tuple[float, float, float, float]] = {}
    ids = [w for w, (ll, _) in ways.items() if len(ll)]
    if ids:
        sizes = [len(ways[w][0]) for w in ids]
        ll = np.vstack([ways[w][0] for w in ids])
        enu = datum.to_enu(ll[:, 1], ll[:, 0])[:, :2]
        for w, part in zip(ids, np.split(enu, np.cumsum(sizes)[:-1])):
            box[w] = (*part.min(axis=0), *part.max(axis=0))
    rel_box = {}
    for rid, ws in rel_members.items():
        bs = [box[w] for w in ws if w in box]
        if bs:
            b = np.asarray(bs)
            rel_box[rid] = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    every = list(box.values()) + list(rel_box.values())
    margin = max(math.hypot(b[2] - b[0], b[3] - b[1]) for b in every) + 1.0
    way_tiles: dict[int, set] = {}
    rel_tiles: dict[int, set] = {}
    for rid, b in rel_box.items():
        rel_tiles[rid] = set(grid.tiles_near(b, margin))
        for w in rel_members[rid]:
            way_tiles.setdefault(w, set()).update(rel_tiles[rid])
    for w, b in box.items():  # a way's own tiles; a member way also goes where its relation goes (above)
        way_tiles.setdefault(w, set()).update(grid.tiles_near(b, margin))
    acc: dict[int, set] = {}
    for w, ts in way_tiles.items():
        for n in ways[w][1] if w in ways else ():
            acc.setdefault(n, set()).update(ts)
    node_tiles = {n: tuple(ts) for n, ts in acc.items()}
    del acc
    tiles = sorted({t for ts in way_tiles.values() for t in ts})
    suffix = ".osm.pbf" if kind == "pbf" else ".osm"
    files = {t: Path(work) / f"{tile_name(t)}{suffix}" for t in tiles}
    progress(f"cutting {src.name}: writing {len(tiles)} tile files")
    writers = {t: osmium.SimpleWriter(str(p)) for t, p in files.items()}
    try:
        for o in osmium.FileProcessor(str(src)):  # file order: nodes, ways, relations, as a PBF must hold them
            if o.is_node():
                for t in node_tiles.get(o.id, ()):
                    writers[t].add_node(o)
            elif o.is_way():
                for t in way_tiles.get(o.id, ()):
                    writers[t].add_way(o)
            elif o.is_relation():
                for t in rel_tiles.get(o.id, ()):
                    writers[t].add_relation(o)
    finally:
        for wr in writers.values():
            wr.close()
    cands = len(tagged) + len(rel_members)
    return Cut(grid, margin, files, cands, time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------------
# one tile's ingest (a Ray task) and the folder of tiles


def _subset(data: PriorData, keep: np.ndarray) -> PriorData:
    """The rows ``keep`` (bool per footprint) with their edges and points, building indices renumbered."""
    new = np.cumsum(keep) - 1
    e, p = keep[data.edge_building], keep[data.point_building]
    return PriorData(datum=data.datum, polygons=data.polygons[keep], osm_id=data.osm_id[keep],
                     osm_type=data.osm_type[keep], kind=data.kind[keep], height=data.height[keep],
                     height_source=data.height_source[keep], n_parts=data.n_parts[keep], edges=data.edges[e],
                     edge_building=new[data.edge_building[e]].astype(np.int32), points=data.points[p],
                     point_building=new[data.point_building[p]].astype(np.int32), provenance=data.provenance,
                     params=data.params, rejections=data.rejections, notes=data.notes)


def ingest_tile(tile_file: str, ij: tuple[int, int], datum: dict[str, Any], size_m: float, params: dict[str, Any],
                out: str) -> dict[str, Any]:
    """Ingest one tile's cut and keep the buildings it owns; write them to ``out`` (none: no file). Its entry
    for the index."""
    grid = TileGrid(Datum.from_dict(datum), size_m)
    t0 = time.perf_counter()
    try:
        data = ingest_file(Path(tile_file), None, IngestParams(**params), grid.datum)
    except LogReadError as exc:  # candidates here, none of them a building (all rejected): an empty tile
        return {"i": ij[0], "j": ij[1], "file": None, "footprints": 0, "edges": 0, "points": 0,
                "reason": str(exc), "seconds": time.perf_counter() - t0}
    rep = shapely.get_coordinates(shapely.point_on_surface(data.polygons))
    keep = np.all(grid.tile_of(rep) == np.asarray(ij), axis=1)
    entry = {"i": ij[0], "j": ij[1], "file": None, "footprints": int(keep.sum())}
    if keep.any():
        part = _subset(data, keep)
        write_prior(part, out)
        c = part.counts()
        entry |= {"file": Path(out).name, "edges": c["edges"], "points": c["points"],
                  "extent_local_m": part.extent_local()}
    else:
        entry |= {"edges": 0, "points": 0}
    entry["rejections_in_cut"] = sum(v["count"] for v in data.rejections.values())
    entry["seconds"] = time.perf_counter() - t0
    entry["worker_peak_rss_mb"] = _peak_rss_mb()  # the worker process's peak so far (it may have run other tiles)
    return entry


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def ingest_tiled(src: Path | str, out_dir: Path | str, tile_size_m: float = 500.0,
                 params: IngestParams = IngestParams(), datum: Optional[Datum] = None, address: Optional[str] = None,
                 num_cpus: Optional[int] = None, progress: Progress = _noop) -> dict[str, Any]:
    """Cut ``src`` into tiles and ingest them in parallel on Ray (a quiet local one unless ``address``); write
    the tiled prior folder ``out_dir`` (index.json + a prior file per tile that owns a building). The index."""
    import ray

    from graphloc.fleet.runner import start_ray

    src, out_dir = Path(src), Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(p.name != INDEX and not p.name.endswith(".prior")
                                                         for p in out_dir.iterdir())):
        raise ValueError(f"{out_dir}: exists and is not a tiled prior folder")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="graphloc_tiles_") as work:
        cut = cut_extract(src, Path(work), tile_size_m, datum, progress)
        out_dir.mkdir(parents=True, exist_ok=True)
        for old in out_dir.glob("tile_*.prior"):  # nothing of an earlier tiling survives
            old.unlink()
        started, init_s = start_ray(address, num_cpus)
        try:
            progress(f"ingesting {len(cut.files)} tiles on Ray")
            task = ray.remote(ingest_tile).options(num_cpus=1, max_retries=0)
            refs = [task.remote(str(f), ij, cut.grid.datum.to_dict(), cut.grid.size_m, asdict(params),
                                str(out_dir / f"{tile_name(ij)}.prior")) for ij, f in cut.files.items()]
            entries = ray.get(refs)
        finally:
            if started:
                ray.shutdown()
    tiles = [e for e in entries if e["file"]]
    index = {"format": TILES_FORMAT, "format_version": TILES_VERSION, "datum": cut.grid.datum.to_dict(),
             "tile_size_m": cut.grid.size_m, "margin_m": cut.margin_m, "source": str(src.resolve()),
             "sha256": sha256_of(src), "params": asdict(params) | {"datum_given": datum is not None},
             "counts": {"footprints": sum(e["footprints"] for e in tiles), "edges": sum(e["edges"] for e in tiles),
                        "points": sum(e["points"] for e in tiles), "tiles": len(tiles),
                        "cut_tiles": len(cut.files), "candidates": cut.candidates},
             "timing_s": {"cut": cut.seconds, "ray_start": init_s, "total": time.perf_counter() - t0},
             "tiles": tiles, "empty_cuts": [e for e in entries if not e["file"]]}
    from graphloc.io.atomic import atomic_output

    with atomic_output(out_dir / INDEX, "w") as fh:
        json.dump(index, fh, indent=1)
    return index


# ---------------------------------------------------------------------------------------------
# loading only what a drive touches


def merge_priors(parts: Iterable[PriorData], datum: Datum, provenance: Optional[dict] = None) -> PriorData:
    """Tiles (one datum) as one prior: rows concatenated, edge and point building indices offset."""
    parts = list(parts)
    if not parts:
        empty_i = np.empty(0, dtype=np.int32)
        return PriorData(datum, np.empty(0, dtype=object), np.empty(0, np.int64), np.empty(0, "<U8"),
                         np.empty(0, "<U8"), np.empty(0), np.empty(0, "<U16"), empty_i, np.empty((0, 4)), empty_i,
                         np.empty((0, 2)), empty_i, provenance or {})
    off = np.cumsum([0] + [len(p) for p in parts[:-1]])
    cat = np.concatenate
    return PriorData(
        datum=datum, polygons=cat([p.polygons for p in parts]), osm_id=cat([p.osm_id for p in parts]),
        osm_type=cat([p.osm_type for p in parts]), kind=cat([p.kind for p in parts]),
        height=cat([p.height for p in parts]), height_source=cat([p.height_source for p in parts]),
        n_parts=cat([p.n_parts for p in parts]), edges=cat([p.edges.reshape(-1, 4) for p in parts]),
        edge_building=cat([p.edge_building + o for p, o in zip(parts, off)]).astype(np.int32),
        points=cat([p.points.reshape(-1, 2) for p in parts]),
        point_building=cat([p.point_building + o for p, o in zip(parts, off)]).astype(np.int32),
        provenance=provenance or {}, params=parts[0].params)


def is_tiled_prior(path: Path | str) -> bool:
    return (Path(path) / INDEX).is_file() or (Path(path).name == INDEX and Path(path).is_file())


class TiledPrior:
    """A tiled prior folder: which tiles exist, and loading the ones near a set of positions."""

    def __init__(self, path: Path | str) -> None:
        p = Path(path)
        self.folder = p.parent if p.name == INDEX else p
        try:
            self.index = json.loads((self.folder / INDEX).read_text())
        except (OSError, ValueError) as exc:
            raise LogReadError(self.folder / INDEX, f"not a readable tiled prior index: {exc}") from None
        if self.index.get("format") != TILES_FORMAT or self.index.get("format_version") != TILES_VERSION:
            raise LogReadError(self.folder / INDEX, f"not a graphloc tiled prior (format {self.index.get('format')!r}, "
                               f"version {self.index.get('format_version')!r})", field="format")
        self.grid = TileGrid(Datum.from_dict(self.index["datum"]), float(self.index["tile_size_m"]))
        self.tiles = {(t["i"], t["j"]): t for t in self.index["tiles"]}
        self.loaded: list[tuple[int, int]] = []

    @property
    def datum(self) -> Datum:
        return self.grid.datum

    def tiles_near(self, xy: np.ndarray, radius: float) -> list[tuple[int, int]]:
        """Tiles holding a building that can come within ``radius`` of any of (N, 2) ENU points: those whose
        square is within ``radius`` plus the tiling margin (the largest footprint) of one."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        reach, s = float(radius) + float(self.index["margin_m"]), self.grid.size_m
        out = []
        for ij in sorted(self.tiles):
            x0, y0 = ij[0] * s, ij[1] * s
            dx = np.maximum(np.maximum(x0 - pts[:, 0], pts[:, 0] - (x0 + s)), 0.0)
            dy = np.maximum(np.maximum(y0 - pts[:, 1], pts[:, 1] - (y0 + s)), 0.0)
            if len(pts) and bool(np.any(np.hypot(dx, dy) <= reach)):
                out.append(ij)
        return out

    def load(self, tiles: Optional[Iterable[tuple[int, int]]] = None) -> BuildingPrior:
        """The given tiles (default: all) as one queryable prior at the tiling's datum."""
        chosen = sorted(self.tiles) if tiles is None else sorted(set(tiles) & set(self.tiles))
        parts = [read_prior(self.folder / self.tiles[ij]["file"]) for ij in chosen]
        self.loaded = chosen
        prov = {"source": self.index["source"], "sha256": self.index["sha256"], "tiled_prior": str(self.folder),
                "tiles": [tile_name(ij) for ij in chosen]}
        return BuildingPrior(merge_priors(parts, self.datum, prov))

    def load_near(self, xy: np.ndarray, radius: float) -> BuildingPrior:
        """Only the tiles a drive through the (N, 2) ENU points ``xy`` can see within ``radius``."""
        return self.load(self.tiles_near(xy, radius))
