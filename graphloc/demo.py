"""`graphloc demo`: the most complete chain that exists, on the bundled samples, with no network.

Each step is a function that reads only ``data/`` and writes into the output folder, so the
demo doubles as an end-to-end smoke test (tests/test_demo.py runs it).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from rich.console import Console

from .types import GnssFix, Trajectory

__all__ = ["run_demo", "DATA_DIR", "husky_tracks"]

DATA_DIR = Path(__file__).resolve().parents[1] / "data"
HUSKY_BAG = DATA_DIR / "bags" / "husky_test1.bag"


def husky_tracks(bag: Path = HUSKY_BAG) -> tuple[Trajectory, Trajectory, dict]:
    """Wheel-odometry track and GNSS track (ENU at the first fix) of the Husky bag, with reader stats."""
    from .geo import Datum
    from .io.odometry_track import odometry_trajectory
    from .io.source import open_source

    src = open_source(bag)
    fixes: list[GnssFix] = []
    ts, poses = [], []
    for msg in src:
        if isinstance(msg, GnssFix):
            fixes.append(msg)
        elif msg.kind == "odom" and getattr(msg, "pose", None) is not None:
            if not ts or msg.t > ts[-1]:
                ts.append(msg.t)
                poses.append(msg.pose)
    if not fixes:
        raise ValueError(f"{bag}: no GNSS fixes")
    datum = Datum(fixes[0].lat, fixes[0].lon, fixes[0].alt)
    enu = datum.to_enu([f.lat for f in fixes], [f.lon for f in fixes], [f.alt for f in fixes])
    gnss = Trajectory.from_positions(np.array([f.t for f in fixes]), enu, datum=datum)
    odom = Trajectory(np.asarray(ts), np.asarray(poses), frame="odom")
    stats = {"counts": dict(src.counts), "rejected": src.rejections.to_dict()}
    return odom, gnss, stats


def _step_husky(out: Path, console: Console) -> dict:
    from .eval.evaluate import evaluate
    from .eval.plots import plot_tracks
    from .io.trajectory_files import write_trajectory

    odom, gnss, stats = husky_tracks()
    write_trajectory(odom, out / "husky_wheel_odometry.tum")
    write_trajectory(gnss, out / "husky_gnss_enu.tum")
    write_trajectory(gnss, out / "husky_gnss.geojson")
    # The odometry frame has an unknown heading: align it to the GNSS track (planar figures).
    res = evaluate(odom, gnss, align="se3", max_dt=0.06)
    aligned = odom.transformed(np.asarray(res["alignment"]["transform"]))
    plot_tracks([("GNSS fixes (ENU)", gnss.positions), ("wheel odometry, aligned", aligned.positions)],
                out / "husky_tracks.png", title="Husky test1.bag: wheel odometry against GNSS")
    closure = float(np.linalg.norm(gnss.positions[-1, :2] - gnss.positions[0, :2]))
    console.print(f"  Husky bag: {stats['counts']} messages; GNSS path {gnss.path_length():.1f} m, "
                  f"end-to-start {closure:.2f} m; wheel odometry vs GNSS ATE {res['ate_m']['rmse']:.2f} m RMSE")
    return {"husky": {"reader": stats, "gnss_end_to_start_m": closure, "odom_vs_gnss": res}}


def _step_prior(out: Path, console: Console) -> dict:
    osm_dir = DATA_DIR / "osm"
    candidates = sorted(osm_dir.glob("*.osm")) + sorted(osm_dir.glob("*.osm.bz2"))
    if not candidates:
        raise FileNotFoundError(f"no bundled OSM extract in {osm_dir}")
    from priors.api import export_geojson, ingest, load_prior  # noqa: WPS433 (lazy: priors is optional at import)

    src = candidates[0]
    prior_path = ingest(src, out / f"{src.name.split('.')[0]}.prior")
    export_geojson(prior_path, out / "prior_buildings.geojson")
    prior = load_prior(prior_path)
    console.print(f"  OSM prior from {src.name}: {prior.summary()}")
    return {"prior": {"source": src.name, "file": str(prior_path)}}


STEPS: list[tuple[str, Callable[[Path, Console], dict]]] = [
    ("real log: Husky bag (wheel odometry, GNSS)", _step_husky),
    ("OSM building prior from the bundled extract", _step_prior),
]


def run_demo(out: Path, console: Optional[Console] = None) -> dict:
    console = console or Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"steps": {}}
    for name, step in STEPS:
        console.print(f"[bold]{name}[/]")
        t0 = time.perf_counter()
        summary.update(step(out, console))
        summary["steps"][name] = round(time.perf_counter() - t0, 3)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    console.print(f"[green]outputs in {out.resolve()}[/]")
    return summary
