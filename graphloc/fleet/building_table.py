"""The per-building correction table: many runs' building shifts over one area pooled into one map product.

Each run's ``building_shifts.json`` (:mod:`graphloc.lines.building_shifts`) says how far each outline it
saw is off. A mapper reviewing the map wants one answer per building with how sure it is: the pooled
shift along each axis the runs observed, the spread between runs along it, and how many runs saw it.

Pooling weights each run once, by the share of its observations along each axis (a run that saw only the
street-facing wall says nothing about the shift along the street): ``s = (sum N_r)^-1 sum N_r s_r`` within
the observed axes, with ``N_r`` the run's direction-share matrix (trace 1). The observation count is not
used as a weight because consecutive keyframes' pose errors are correlated: a run that lingered by a
building is not more right about it. Buildings are keyed by OSM id, so runs against different prior
files of one area (tiles, a later ingest) pool together.

``building_corrections.geojson`` holds one Feature per building: its published outline (WGS84) with the
shift, axes, spread and counts as properties; ``building_corrections.csv`` the same as rows. An axis is
``consistent`` when two runs or more agree on it within 0.5 m (the line factor's default building sigma):
on five simulated Helsinki drives those axes are the ones to trust (bench/bench_building_table.py).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import numpy as np

from ..lines.building_shifts import FORMAT, observed_axes

__all__ = ["BuildingTableError", "load_run_shifts", "pool_shifts", "correction_table_geojson",
           "write_correction_table", "run_dirs_with_shifts", "prior_for_table", "CSV_COLUMNS"]

FRAMES = ("world", "relative")
CSV_COLUMNS = ("osm_id", "runs", "keyframes", "world_dx_m", "world_dy_m", "relative_dx_m", "relative_dy_m",
               "axis1_deg", "axis1_shift_m", "axis1_spread_m", "axis1_runs", "axis1_consistent",
               "axis2_deg", "axis2_shift_m", "axis2_spread_m", "axis2_runs", "axis2_consistent")


class BuildingTableError(RuntimeError):
    """No usable run, or a file that is not a run's building shifts."""


def load_run_shifts(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """Each run's building shifts, from run folders or ``building_shifts.json`` files; a folder without one
    is refused with its path (a run without ``--prior`` has none)."""
    runs = []
    for p in paths:
        p = Path(p)
        f = p / "building_shifts.json" if p.is_dir() else p
        if not f.is_file():
            raise BuildingTableError(f"{p}: no building_shifts.json (was the run made with --prior?)")
        try:
            d = json.loads(f.read_text())
        except (OSError, ValueError) as exc:
            raise BuildingTableError(f"{f}: not readable as JSON: {exc}") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise BuildingTableError(f"{f}: not a {FORMAT} file")
        d["_path"] = str(f)
        runs.append(d)
    if not runs:
        raise BuildingTableError("no runs given")
    return runs


CONSISTENT_SPREAD_M = 0.5  # the line factor's default building_sigma: how far one outline is typically off


def _pool_frame(fits: Sequence[dict[str, Any]], min_share: float,
                max_spread: float = CONSISTENT_SPREAD_M) -> dict[str, Any]:
    N = [np.asarray(f["direction_share"], float) for f in fits]
    s = [np.asarray(f["shift_m"], float) for f in fits]
    D = sum(N) / len(N)
    axes = observed_axes(D, min_share)
    B = axes.T
    H = B.T @ sum(N) @ B
    g = B.T @ sum(Nr @ sr for Nr, sr in zip(N, s))
    shift = B @ np.linalg.solve(H, g)
    out_axes = []
    for u in axes:
        comp = [float(u @ sr) for Nr, sr in zip(N, s) if float(u @ Nr @ u) >= min_share]
        spread = float(np.std(comp, ddof=1)) if len(comp) >= 2 else None
        if u[0] < 0 or (u[0] == 0 and u[1] < 0):
            u = -u  # one sign per axis, east-ish, so the direction reads the same in every table
        out_axes.append({"direction_deg": float(np.degrees(np.arctan2(u[1], u[0]))), "shift_m": float(u @ shift),
                         "spread_m": spread, "runs": len(comp),
                         "consistent": spread is not None and spread <= max_spread})
    return {"shift_m": [float(v) for v in shift], "axes": out_axes}


def pool_shifts(runs: Sequence[dict[str, Any]], min_share: float = 0.1,
                max_spread: float = CONSISTENT_SPREAD_M) -> list[dict[str, Any]]:
    """One entry per building any run saw, sorted by the number of runs (most first), then OSM id. An axis is
    ``consistent`` when at least two runs observed it and their spread is at most ``max_spread``: a spread
    larger than the error being measured says the runs do not agree on it (a wall matched to the wrong
    outline in one run, a building seen from too few poses)."""
    by_id: dict[str, list[dict[str, Any]]] = {}
    for r in runs:
        for b in r.get("buildings", []):
            by_id.setdefault(b["osm_id"], []).append(b)
    out = []
    for osm_id, rows in by_id.items():
        e = {"osm_id": osm_id, "runs": len(rows), "keyframes": int(sum(b["keyframes"] for b in rows))}
        for fr in FRAMES:
            e[fr] = _pool_frame([b[fr] for b in rows], min_share, max_spread)
        out.append(e)
    out.sort(key=lambda e: (-e["runs"], e["osm_id"]))
    return out


def correction_table_geojson(entries: Sequence[dict[str, Any]], prior, n_runs: int) -> dict[str, Any]:
    """FeatureCollection (WGS84): each building's published outline from ``prior`` with its pooled shift.
    A building the prior does not hold (another area's run) keeps its row with no geometry."""
    import shapely

    from priors.export import to_wgs84

    data = prior.data
    row_of = {f"{t}/{int(i)}": k for k, (t, i) in enumerate(zip(data.osm_type, data.osm_id))}
    rows = [row_of.get(e["osm_id"]) for e in entries]
    shown = [k for k in rows if k is not None]
    geo = dict(zip(shown, shapely.to_geojson(to_wgs84(data, unwrap_single=False)[shown]))) if shown else {}
    feats = []
    for e, k in zip(entries, rows):
        geom = json.loads(geo[k]) if k is not None else None
        props = {"osm_id": e["osm_id"], "runs": e["runs"], "keyframes": e["keyframes"],
                 "shift_m": e["world"]["shift_m"], "shift_axes": e["world"]["axes"],
                 "relative_shift_m": e["relative"]["shift_m"], "relative_axes": e["relative"]["axes"],
                 "meaning": "published minus true (move the outline by minus this); relative: against the "
                            "area's estimated map offset"}
        feats.append({"type": "Feature", "geometry": geom, "properties": props})
    return {"type": "FeatureCollection", "name": "building_corrections", "runs": n_runs,
            "graphloc_datum": data.datum.to_dict(), "features": feats}


def _csv_row(e: dict[str, Any]) -> list[Any]:
    row = [e["osm_id"], e["runs"], e["keyframes"], *e["world"]["shift_m"], *e["relative"]["shift_m"]]
    axes = e["relative"]["axes"]
    for j in range(2):
        if j < len(axes):
            a = axes[j]
            row += [round(a["direction_deg"], 2), round(a["shift_m"], 4),
                    "" if a["spread_m"] is None else round(a["spread_m"], 4), a["runs"], int(a["consistent"])]
        else:
            row += ["", "", "", "", ""]
    return [round(v, 4) if isinstance(v, float) else v for v in row]


def write_correction_table(out_dir: Path, run_paths: Iterable[Path], prior, min_share: float = 0.1,
                           max_spread: float = CONSISTENT_SPREAD_M) -> dict[str, Any]:
    """Pool the runs and write ``building_corrections.geojson`` and ``.csv`` into ``out_dir``; returns the
    file paths, the entries and the run count."""
    from ..io.atomic import atomic_output

    runs = load_run_shifts(run_paths)
    entries = pool_shifts(runs, min_share, max_spread)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gj = out_dir / "building_corrections.geojson"
    with atomic_output(gj, "w") as fh:
        json.dump(correction_table_geojson(entries, prior, len(runs)), fh)
    cv = out_dir / "building_corrections.csv"
    with atomic_output(cv, "w") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        for e in entries:
            w.writerow(_csv_row(e))
    return {"geojson": str(gj), "csv": str(cv), "entries": entries, "runs": len(runs)}


def run_dirs_with_shifts(dirs: Iterable[Path]) -> list[Path]:
    """The run folders among ``dirs`` that hold a ``building_shifts.json``."""
    return [Path(d) for d in dirs if (Path(d) / "building_shifts.json").is_file()]


def prior_for_table(path: Optional[Path]):
    """The prior whose outlines the table draws (``priors.BuildingPrior``)."""
    from priors import load_prior

    if path is None:
        raise BuildingTableError("a prior file is needed for the outlines (--prior)")
    return load_prior(path)
