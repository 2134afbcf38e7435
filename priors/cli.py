"""``graphloc-prior``: ingest OSM buildings into a prior file, inspect it, export it as GeoJSON.

A thin typer layer over :mod:`priors.ingest`, :mod:`priors.prior_file` and :mod:`priors.export`.
Every failure the user can cause (bad file, no buildings, unknown type, unwritable output) ends
with one line ``error: <path>: <problem>`` on stderr and exit status 1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from graphloc.core.rejections import LogReadError
from graphloc.geo import Datum

from .prior_file import PriorWriteError

app = typer.Typer(help="OpenStreetMap building-line priors for graphloc.", no_args_is_help=True, add_completion=False)
_err = Console(stderr=True)


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(1)


def _parse_floats(text: str, n: int, what: str) -> list[float]:
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise ValueError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


@app.command()
def ingest(
    src: Optional[Path] = typer.Argument(None, help="OSM file: .osm, .osm.bz2 (osmnx) or .osm.pbf (pyosmium)"),
    output: Path = typer.Option(..., "-o", "--output", help="prior file to write"),
    datum: Optional[str] = typer.Option(
        None, "--datum", help="LAT,LON[,ALT] of the local ENU origin (default: centre of the data's bbox, h=0)"),
    rdp_eps: float = typer.Option(0.3, "--rdp-eps", help="Douglas-Peucker tolerance for facade edges, m"),
    spacing: float = typer.Option(0.5, "--spacing", help="outline point spacing, m"),
    default_height: float = typer.Option(6.0, "--default-height", help="height where OSM has none, m"),
    level_height: float = typer.Option(3.0, "--level-height", help="metres per building:levels"),
    bbox: Optional[str] = typer.Option(None, "--bbox", help="online: S,W,N,E degrees (Overpass via osmnx)"),
    place: Optional[str] = typer.Option(None, "--place", help="online: place name (Overpass via osmnx)"),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="osmnx response cache for --bbox/--place"),
    overpass_url: Optional[str] = typer.Option(
        None, "--overpass-url", help="Overpass API base URL for --bbox/--place (default: osmnx's, overpass-api.de)"),
    nominatim_url: Optional[str] = typer.Option(
        None, "--nominatim-url", help="Nominatim base URL for --place (default: osmnx's)"),
    tile_size: Optional[float] = typer.Option(
        None, "--tile-size", help="cut SRC into square tiles of this many metres (one grid at the datum), ingested "
        "in parallel on Ray; -o is then a folder (index.json + one prior per tile) and a run loads the tiles it needs"),
    address: Optional[str] = typer.Option(None, "--address", help="with --tile-size: an existing Ray cluster"),
    local_cpus: Optional[int] = typer.Option(None, "--local-cpus", help="with --tile-size: CPUs of the local Ray"),
) -> None:
    """Build a prior file from an OSM file or an online query."""
    from .ingest import IngestParams, ingest_file, ingest_online

    try:
        if sum(x is not None for x in (src, bbox, place)) != 1:
            raise ValueError("give exactly one of SRC, --bbox or --place")
        params = IngestParams(rdp_eps=rdp_eps, spacing=spacing, default_height=default_height, level_height=level_height)
        dat = Datum.parse(datum) if datum else None
        if tile_size is not None:
            if src is None:
                raise ValueError("--tile-size cuts a file: give SRC, not --bbox or --place")
            from .tiles import ingest_tiled

            with _err.status("ingesting tiles") as status:
                idx = ingest_tiled(src, output, tile_size, params, dat, address, local_cpus, status.update)
            c = idx["counts"]
            typer.echo(f"wrote {output}/: {c['tiles']} tiles of {idx['tile_size_m']:g} m ({c['footprints']} footprints, "
                       f"{c['edges']} edges, {c['points']} points; margin {idx['margin_m']:.0f} m) in "
                       f"{idx['timing_s']['total']:.1f} s")
            return
        with _err.status("ingesting") as status:
            progress = lambda step: status.update(step)  # noqa: E731
            if src is not None:
                data = ingest_file(src, output, params, dat, progress)
            else:
                bb = _parse_floats(bbox, 4, "--bbox") if bbox else None
                data = ingest_online(bbox=bb, place=place, cache_dir=cache_dir, out=output, params=params, datum=dat,
                                     progress=progress, overpass_url=overpass_url, nominatim_url=nominatim_url)
    except (LogReadError, PriorWriteError, ValueError) as exc:
        _fail(str(exc))
    c = data.counts()
    dropped = sum(v["count"] for v in data.rejections.values())
    typer.echo(
        f"wrote {output}: {c['footprints']} footprints ({c['buildings']} buildings, {c['parts']} parts, "
        f"{c['polygons_with_holes']} with courtyards), {c['edges']} edges, {c['points']} points; "
        f"{dropped} candidates not kept (see `graphloc-prior info`)"
    )


@app.command()
def info(
    prior: Path = typer.Argument(..., help="prior file"),
    as_json: bool = typer.Option(False, "--json", help="print the manifest as JSON"),
) -> None:
    """Counts, extent, datum, provenance and rejection reasons of a prior file."""
    from .prior_file import read_prior

    try:
        data = read_prior(prior)
    except LogReadError as exc:
        _fail(str(exc))
    m = data.manifest()
    if as_json:
        typer.echo(json.dumps(m, indent=1))
        return
    d, c, p = m["datum"], m["counts"], m["provenance"]
    x0, y0, x1, y1 = m["extent_local_m"]
    w, s, e, n = m["extent_wgs84_deg"]
    lines = [
        f"prior       {prior}  (format {m['format']} v{m['format_version']})",
        f"datum       lat {d['lat0']:.7f}  lon {d['lon0']:.7f}  h {d['h0']:.2f} m  (local ENU, WGS84)",
        f"footprints  {c['footprints']}  ({c['buildings']} buildings, {c['parts']} parts, {c['polygons_with_holes']} polygons with holes)",
        f"edges       {c['edges']}   points {c['points']}",
        f"extent      x {x0:.1f}..{x1:.1f} m, y {y0:.1f}..{y1:.1f} m  ({x1 - x0:.0f} x {y1 - y0:.0f} m)",
        f"            lon {w:.6f}..{e:.6f}, lat {s:.6f}..{n:.6f}",
        f"source      {p.get('source')}",
        f"sha256      {p.get('sha256')}",
        f"osm time    header {p.get('osm_timestamp')}, newest element {p.get('newest_element_timestamp')}",
        f"tool        graphloc {p.get('graphloc_version')}, {p.get('reader')}, created {p.get('created_utc')}",
        "params      " + ", ".join(f"{k}={v}" for k, v in m["params"].items()),
    ]
    for title, table in (("not kept", m["rejections"]), ("notes", m["notes"])):
        if table:
            lines.append(f"{title}:")
            lines.extend(f"  {v['count']:6d}  {r}" for r, v in table.items())
    typer.echo("\n".join(lines))


@app.command()
def export(
    prior: Path = typer.Argument(..., help="prior file"),
    geojson: Path = typer.Option(..., "--geojson", help="GeoJSON file to write (WGS84 lon/lat)"),
) -> None:
    """Export footprints (with holes and attributes) as WGS84 GeoJSON for QGIS."""
    from .export import write_geojson
    from .prior_file import read_prior

    try:
        data = read_prior(prior)
        write_geojson(data, geojson)
    except (LogReadError, PriorWriteError) as exc:
        _fail(str(exc))
    typer.echo(f"wrote {geojson}: {len(data)} features")


if __name__ == "__main__":
    app()
