"""Benchmark: the per-building correction table from N simulated drives over one published map.

    .venv/bin/python bench/bench_building_table.py [--drives 5] [--length 800] [--root DIR] [--out FILE]

1. N drives through the bundled Helsinki extract (``data/osm/Helsinki.osm.pbf``), simulated as ``graphloc
   simulate urban`` does with its defaults except the route length, one seed per drive (route, sensors'
   noise) and one published map for all (``discrepancy.seed: 0``: the same global shift and rotation and the
   same per-building tracing error, 0.7 m sigma per axis). Reused from ``--root`` when already there.
2. ``graphloc optimise-many BAGS --prior DRIVE0/map_published.prior`` with the default config (no ``-c``),
   on a local Ray: each run writes ``building_shifts.json``, and the fleet pools them into
   ``building_corrections.geojson`` / ``.csv``.
3. Against the simulator's known shifts (an input from the simulator, read only here): each published
   building's own tracing shift (``map_shift_m`` of ``map_published.geojson`` less what the global rotation and
   shift move its centroid by, from ``config.discrepancy`` and ``stats.world.discrepancy_pivot_enu``) and its
   total shift (``map_shift_m``). For every building of the table, along each axis the runs observed: the
   recovered component against the true one. Printed: how many buildings and axes, Pearson correlation and
   RMS error for the ``relative`` frame (against the area offset: the own shift) and the ``world`` frame
   (the total shift), beside the RMS of the true components (the error of reporting no correction);
   the same for buildings seen by two runs or more, and for the axes the table marks consistent (two runs or
   more within 0.5 m of each other). Everything as JSON in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def simulate(root: Path, n: int, length: float) -> list[Path]:
    from graphloc.config.sim import UrbanSimConfig
    from graphloc.sim.urban import simulate_urban

    bags = []
    for k in range(n):
        d = root / f"drive{k}"
        if (d / "bag").exists() and (d / "manifest.json").exists():
            print(f"reusing {d}")
            bags.append(d / "bag")
            continue
        cfg = UrbanSimConfig(seed=k)
        cfg.route.length = length
        cfg.discrepancy.seed = 0
        t = time.perf_counter()
        res = simulate_urban(d, osm=REPO / "data" / "osm" / "Helsinki.osm.pbf", config=cfg)
        print(f"drive {k}: {res.stats['world']['route']['length_m']:.0f} m simulated in {time.perf_counter() - t:.0f} s",
              flush=True)
        bags.append(res.bag)
    return bags


def true_shifts(drive: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per OSM id: the simulator's own (tracing) and total shift of each published building, ENU m."""
    import shapely.geometry

    from graphloc.geo import Datum

    man = json.loads((drive / "manifest.json").read_text())
    gj = json.loads((drive / "map_published.geojson").read_text())
    datum = Datum.from_dict(gj["graphloc_datum"])
    d = man["config"]["discrepancy"]
    th = np.radians(float(d["global_rotation_deg"]))
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    p = np.asarray(man["stats"]["world"]["discrepancy_pivot_enu"], float)
    g = np.asarray(d["global_shift"], float)
    out = {}
    for f in gj["features"]:
        geom = shapely.geometry.shape(f["geometry"])
        lon, lat = np.asarray(geom.centroid.coords[0])
        e = datum.to_enu(np.array([lat]), np.array([lon]), np.array([0.0]))[0, :2]
        total = np.asarray(f["properties"]["map_shift_m"], float)
        c_true = e - total
        own = e - (R @ (c_true - p) + p + g)
        out[f["properties"]["osm_id"]] = {"own": own, "total": total}
    return out


def compare(entries: list[dict[str, Any]], truth: dict, frame: str, key: str, min_runs: int = 1,
            consistent: bool = False) -> dict[str, Any]:
    est, tru = [], []
    n_b = 0
    for e in entries:
        if e["runs"] < min_runs or e["osm_id"] not in truth:
            continue
        t = truth[e["osm_id"]][key]
        axes = [a for a in e[frame]["axes"] if a.get("consistent") or not consistent]
        n_b += bool(axes)
        for a in axes:
            u = np.array([np.cos(np.radians(a["direction_deg"])), np.sin(np.radians(a["direction_deg"]))])
            est.append(a["shift_m"])
            tru.append(float(u @ t))
    est, tru = np.array(est), np.array(tru)
    if len(est) < 3:
        return {"buildings": n_b, "axes": len(est)}
    return {"buildings": n_b, "axes": int(len(est)), "correlation": float(np.corrcoef(est, tru)[0, 1]),
            "rmse_m": float(np.sqrt(np.mean((est - tru) ** 2))), "true_rms_m": float(np.sqrt(np.mean(tru ** 2))),
            "median_abs_error_m": float(np.median(np.abs(est - tru)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=5)
    ap.add_argument("--length", type=float, default=800.0, help="metres per drive")
    ap.add_argument("--root", type=Path, default=Path("/tmp/graphloc_building_table"))
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_building_table.json")
    args = ap.parse_args()

    from rich.console import Console

    from graphloc.fleet import run_fleet

    bags = simulate(args.root / "sim", args.drives, args.length)
    prior = args.root / "sim" / "drive0" / "map_published.prior"
    fleet = args.root / "fleet"
    t = time.perf_counter()
    res = run_fleet(bags, fleet, prior=prior, num_cpus=args.cpus, console=Console(stderr=True))
    wall = time.perf_counter() - t
    bad = [e for e in res.entries if e["status"] == "failed"]
    for e in bad:
        print(f"failed: {e['name']}: {e['reason']}")
    table = json.loads(Path(res.files["building_corrections_geojson"]).read_text())
    entries = [{"osm_id": f["properties"]["osm_id"], "runs": f["properties"]["runs"],  # the table as written
                "relative": {"axes": f["properties"]["relative_axes"]}, "world": {"axes": f["properties"]["shift_axes"]}}
               for f in table["features"]]
    truth = true_shifts(args.root / "sim" / "drive0")
    result: dict[str, Any] = {"drives": args.drives, "length_m": args.length, "fleet_wall_s": wall,
                              "buildings_in_table": len(entries),
                              "buildings_by_runs": {str(k): sum(1 for e in entries if e["runs"] == k)
                                                    for k in range(1, args.drives + 1)},
                              "files": {k: v for k, v in res.files.items()}}
    print(f"{len(entries)} buildings in the table from {args.drives} drives ({wall:.0f} s on Ray); by runs: "
          f"{result['buildings_by_runs']}")
    print(f"{'frame':<9} {'runs':>10} {'bldg':>5} {'axes':>5} {'corr':>6} {'rmse m':>7} {'median m':>8} {'no-corr m':>9}")
    for frame, key in (("relative", "own"), ("world", "total")):
        for mr, cons in ((1, False), (2, False), (2, True)):
            c = compare(entries, truth, frame, key, mr, cons)
            label = f">={mr}" + (" cons." if cons else "")
            result[f"{frame}_min_runs_{mr}" + ("_consistent" if cons else "")] = c
            if "rmse_m" in c:
                print(f"{frame:<9} {label:>10} {c['buildings']:>5} {c['axes']:>5} {c['correlation']:>6.3f} "
                      f"{c['rmse_m']:>7.3f} {c['median_abs_error_m']:>8.3f} {c['true_rms_m']:>9.3f}")
            else:
                print(f"{frame:<9} {label:>10} {c['buildings']:>5} {c['axes']:>5}   (too few)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
