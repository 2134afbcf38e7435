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
                  f"end-to-start {closure:.2f} m; wheel odometry vs GNSS ATE (SE3-aligned: the odometry frame has no "
                  f"datum) {res['ate_m']['rmse']:.2f} m RMSE")
    return {"husky": {"reader": stats, "gnss_end_to_start_m": closure, "odom_vs_gnss": res}}


def _step_husky_fusion(out: Path, console: Console) -> dict:
    from .config import load_config
    from .io.source import open_source
    from .pipeline import OfflinePipeline
    from .run_outputs import write_run_outputs

    cfg = load_config(DATA_DIR / "configs" / "husky.yaml")
    msgs = open_source(HUSKY_BAG).read_all()
    ekf = np.array([-40.0454, -76.9988, -2.6974])
    res = OfflinePipeline(cfg, ["odom", "imu"]).run(msgs)
    s1 = write_run_outputs(res, out / "husky_odom_imu", extra={"log": str(HUSKY_BAG), "sensors": ["odom", "imu"]})
    d = float(np.linalg.norm(np.asarray(s1["final_position_enu"]) - ekf))
    console.print(f"  odom+IMU: final position {np.round(s1['final_position_enu'], 3).tolist()}, "
                  f"{d:.3f} m from robot_localization's EKF (tolerance 1.0452 m)")
    res2 = OfflinePipeline(cfg, ["odom", "imu", "gnss"]).run(msgs)
    s2 = write_run_outputs(res2, out / "husky_fused", extra={"log": str(HUSKY_BAG), "sensors": ["odom", "imu", "gnss"]})
    tr = res2.trajectory
    closure = float(np.linalg.norm(tr.positions[-1, :2] - tr.positions[0, :2]))
    console.print(f"  odom+IMU+GNSS: end-to-start {closure:.2f} m, GNSS horizontal residual "
                  f"{s2['gnss_residual_horizontal_rms_m']:.2f} m RMS, vertical range {np.ptp(tr.positions[:, 2]):.2f} m, "
                  f"rejected {s2['rejected']['gnss']}; report: {out / 'husky_fused' / 'report.html'}")
    return {"husky_fusion": {"odom_imu_to_ekf_m": d, "fused_closure_m": closure}}


def _step_prior(out: Path, console: Console) -> dict:
    from priors import ingest_file, load_prior
    from priors.export import write_geojson

    src = DATA_DIR / "osm" / "Helsinki.osm.pbf"
    prior_path = out / "helsinki.prior"
    data = ingest_file(src, prior_path)
    write_geojson(data, out / "helsinki_buildings.geojson")
    prior = load_prior(prior_path)
    c = data.counts()
    console.print(f"  OSM prior from {src.name}: {c['footprints']} footprints, {c['edges']} facade lines after RDP, "
                  f"datum {prior.datum.lat0:.5f}, {prior.datum.lon0:.5f}")
    return {"prior": {"source": src.name, "file": str(prior_path), "counts": c}}


def _step_simulated_drive(out: Path, console: Console) -> dict:
    """Odometry-only and fused runs of a simulated drive, both scored under both alignments.

    Both runs are put on the simulator's datum (what a --prior gives the CLI: the world frame the map is in);
    neither is given the ground truth. The absolute figure (no alignment) is what a world-anchored run is
    judged by: odometry alone starts at the datum's origin with no heading and cannot know where it is; the
    SE3-aligned figure shows the shape of the track alone.
    """
    import shutil

    from .config import load_config
    from .eval.evaluate import ate_figures, public
    from .geo import Datum
    from .io.source import open_source
    from .io.trajectory_files import read_trajectory
    from .pipeline import OfflinePipeline
    from .run_outputs import write_run_outputs
    from .sim import UrbanSimConfig, simulate_urban

    sim_dir = out / "sim_urban"
    if sim_dir.exists():
        shutil.rmtree(sim_dir)
    cfg = UrbanSimConfig()
    cfg.route.length = 300.0
    sim = simulate_urban(sim_dir, osm=DATA_DIR / "sim" / "bavaria_small.osm", config=cfg)
    man = json.loads(sim.manifest.read_text())
    msgs = open_source(sim.bag).read_all()
    gcfg = load_config(DATA_DIR / "configs" / "sim_urban.yaml")
    gt = read_trajectory(sim.ground_truth)
    figures: dict = {}
    for name, sensors in (("odometry", ["lidar", "imu", "odom"]), ("fused", ["lidar", "imu", "odom", "gnss"])):
        res = OfflinePipeline(gcfg, sensors, datum=Datum.from_dict(man["datum"])).run(msgs)
        s = write_run_outputs(res, out / f"sim_{name}", extra={"log": str(sim.bag), "sensors": sensors}, reference=gt)
        # the same figures from the dense trajectory write_run_outputs scored, at the demo's tighter pairing
        fig = public(ate_figures(res.dense_trajectory(), gt, max_dt=0.003))
        figures[name] = {"absolute": fig["absolute"], "se3": fig["se3"], "run_summary_ate": s["ate"]}
    g = man["stats"]["gnss"]

    def row(name: str) -> str:
        a, b = figures[name]["absolute"], figures[name]["se3"]
        return (f"{name} absolute {a['rmse']:.2f} m ({a['horizontal']['rmse']:.2f} m horizontal), "
                f"SE3-aligned {b['rmse']:.2f} m ({b['horizontal']['rmse']:.2f} m horizontal)")

    console.print(f"  simulated 300 m through {man['stats']['world']['buildings_true']} real OSM buildings "
                  f"({man['stats']['topics'].get('/points', 0)} scans; GNSS horizontal error {g['horizontal_error_rms_m']:.1f} m RMS, "
                  f"NLOS in {g['epochs_with_nlos']} of {g['epochs']} epochs): ATE {row('odometry')}; {row('fused')}; "
                  f"report: {out / 'sim_fused' / 'report.html'}")
    fo, ff = figures["odometry"], figures["fused"]
    return {"sim_urban": {
        "ate_odometry_absolute_m": fo["absolute"]["rmse"], "ate_odometry_se3_m": fo["se3"]["rmse"],
        "ate_fused_absolute_m": ff["absolute"]["rmse"], "ate_fused_se3_m": ff["se3"]["rmse"],
        "ate_odometry_absolute_horizontal_m": fo["absolute"]["horizontal"]["rmse"],
        "ate_fused_absolute_horizontal_m": ff["absolute"]["horizontal"]["rmse"],
        "ate_odometry_se3_horizontal_m": fo["se3"]["horizontal"]["rmse"],
        "ate_fused_se3_horizontal_m": ff["se3"]["horizontal"]["rmse"],
        "figures": figures, "gnss_horizontal_rms_m": g["horizontal_error_rms_m"]}}


def _step_cone_track(out: Path, console: Console) -> dict:
    import shutil

    from .sim import TrackSimConfig, simulate_track

    d = out / "sim_track"
    if d.exists():
        shutil.rmtree(d)
    res = simulate_track(d, DATA_DIR / "sim" / "small_track.csv", TrackSimConfig(laps=1))
    man = json.loads(res.manifest.read_text())
    console.print(f"  cone track small_track.csv, 1 lap: topics {man['stats']['topics']}")
    return {"sim_track": {"topics": man["stats"]["topics"]}}


STEPS: list[tuple[str, Callable[[Path, Console], dict]]] = [
    ("real log: Husky bag (wheel odometry, GNSS)", _step_husky),
    ("batch fusion of the Husky bag (GTSAM, Levenberg-Marquardt)", _step_husky_fusion),
    ("OSM building prior from the bundled extract", _step_prior),
    ("simulated urban drive through a bundled OSM extract, then fused", _step_simulated_drive),
    ("simulated Formula-Student cone track", _step_cone_track),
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
