"""What OSM building lines buy on the real chain: KISS-ICP + IMU + wheels + GNSS, default settings, batch.

    .venv/bin/python bench/bench_prior_live.py [--sim DIR] [--out FILE] [--length 1500] [--outage 500]
        [--offset-known] [--config FILE] [--runs no_prior,prior] [--traj-dir DIR]

1. A simulated drive through the bundled Helsinki OSM extract (``graphloc simulate urban --osm
   data/osm/Helsinki.osm.pbf --length 1500m --gnss-outage 500m``: the simulator places the outage
   on the window of that length with the least open sky, its densest canyon), reused from ``--sim``
   when that folder already holds one (default /tmp/graphloc_prior_live).
2. The batch pipeline as ``graphloc optimise BAG [--prior DIR/map_published.prior]`` runs it with
   the default config (no ``-c``): the sensors the log has out of the defaults, building lines joining
   with ``--prior``, the prior's datum as the world. Runs:

   * ``no_prior``: ``graphloc optimise BAG``, but at the published prior's datum (the CLI would take
     the first fix's; the ground truth and the prior share the simulator's datum, so this puts every
     run and the ground truth in one frame; the datum only moves the ENU origin);
   * ``prior``: ``graphloc optimise BAG --prior DIR/map_published.prior`` (the published map: global
     shift and rotation, per-building tracing error, missing and demolished buildings);
   * ``offset_known`` (``--offset-known``): the published map with the simulator's known global
     shift and rotation taken out (``stats.world.discrepancy_pivot_enu`` and ``config.discrepancy``
     of the manifest) and the frontend's map-offset prior tightened to 2 cm / 0.01 deg around zero:
     the same as a tight prior at the true offset; the per-building error stays. It is the floor of
     what the lines give when only GNSS observes the map's global offset.

3. Per run, against the ground truth at the keyframe times (interpolated, no alignment: GNSS anchors
   the runs in the world): horizontal RMSE in the outage and over the whole drive, the outage error's
   longitudinal (along the true heading) and lateral (across it) parts, vertical RMSE in the outage
   and overall, wall time (and the pipeline's own frontends / optimise timings), the whitened
   residual RMS per factor tag (``summary.json``'s ``residual_rms_sigma``; and per measured dimension,
   ``residual_rms_per_dof``: 1 when a sensor's noise model fits its data), the rejection counts and
   the buildings frontend's map-offset estimate (``summary.json``'s ``building_offsets``) beside the
   simulator's true one at the same area centre. A table on stdout, everything as JSON in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from graphloc.cli import _log_extrinsics  # noqa: E402  (exactly the optimise command's log opening)
from graphloc.config import load_config  # noqa: E402
from graphloc.eval.report import factor_residuals, residual_rms_per_dof  # noqa: E402
from graphloc.frontend.registry import SENSOR_KINDS, with_prior_lines  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory, write_trajectory  # noqa: E402
from graphloc.lines.evaluation import outage_window_times, prior_from_polygons  # noqa: E402
from graphloc.optimise_run import kinds_in as _kinds_in  # noqa: E402
from graphloc.optimise_run import open_log as _open_log  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402

RUNS = ("no_prior", "prior", "offset_known")


# -- the simulated drive -------------------------------------------------------------------------

def ensure_sim(sim: Path, length: float, outage: float, seed: int) -> dict:
    """The manifest of the drive in ``sim``, simulating it first (as ``graphloc simulate urban``) if absent."""
    man_p = sim / "manifest.json"
    if man_p.exists() and (sim / "bag").exists():
        man = json.loads(man_p.read_text())
        have = (man["config"]["route"]["length"], man["config"]["gnss"]["outage_length"], man["seed"])
        if have != (length, outage, seed):
            print(f"note: reusing {sim} simulated with length {have[0]} m, outage {have[1]} m, seed {have[2]} "
                  f"(asked {length}, {outage}, {seed}); remove the folder to simulate again")
        else:
            print(f"reusing the simulated drive in {sim}")
        return man
    from graphloc.config.sim import UrbanSimConfig, lidar_preset
    from graphloc.sim.urban import simulate_urban

    cfg = UrbanSimConfig()  # the CLI's defaults, then its flags
    cfg.seed = seed
    cfg.route.length = length
    cfg.route.mode = "ab"
    cfg.lidar = lidar_preset("vlp16", mount=cfg.lidar.mount)
    cfg.gnss.outage_length = outage
    print(f"simulating {length:.0f} m through Helsinki with a {outage:.0f} m GNSS outage into {sim} ...", flush=True)
    t0 = time.perf_counter()
    res = simulate_urban(sim, osm=REPO / "data" / "osm" / "Helsinki.osm.pbf", config=cfg)
    print(f"  simulated in {time.perf_counter() - t0:.0f} s: topics {res.stats['topics']}")
    return json.loads(man_p.read_text())


def true_offset(man: dict, centre: np.ndarray) -> dict[str, Any]:
    """The published map's global offset in the buildings frontend's form at area centre c:
    m = c + R (w - c) + t, from the simulator's m = R (w - p) + p + g (rotation about the pivot p, then shift g)."""
    d = man["config"]["discrepancy"]
    th = np.radians(float(d["global_rotation_deg"]))
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    p = np.asarray(man["stats"]["world"]["discrepancy_pivot_enu"], dtype=float)
    g = np.asarray(d["global_shift"], dtype=float)
    t = R @ (centre - p) + p + g - centre
    return {"centre_enu": centre.tolist(), "offset_m": t.tolist(), "rotation_deg": float(d["global_rotation_deg"]),
            "global_shift_m": g.tolist(), "pivot_enu": p.tolist(), "building_shift_sigma_m": d["building_shift_sigma"],
            "missing_fraction": d["missing_fraction"], "extra_fraction": d["extra_fraction"]}


def corrected_prior(published, man: dict):
    """The published map with the simulator's global rotation and shift undone (per-building error kept)."""
    from shapely import affinity

    d = man["config"]["discrepancy"]
    p = tuple(man["stats"]["world"]["discrepancy_pivot_enu"])
    gx, gy = d["global_shift"]
    polys = [affinity.rotate(affinity.translate(g, -gx, -gy), -float(d["global_rotation_deg"]), origin=p)
             for g in published.polygons]
    return prior_from_polygons(polys, published.datum, heights=np.asarray(published.data.height, dtype=float),
                               rdp_eps=float(published.data.params.get("rdp_eps", 0.3)),
                               source="bench_prior_live (published map, known global offset removed)")


# -- one run of the optimise command --------------------------------------------------------------

def run_optimise(name: str, bag: Path, config: Optional[Path], prior, datum, offset_known: bool = False) -> dict:
    """``graphloc optimise BAG [--prior P]`` (cli.optimise_cmd's steps) at ``datum``; the result and timings."""
    cfg = load_config(config)
    frames: dict[str, str] = {}
    present = _kinds_in(bag, cfg, frames=frames)
    use = [s for s in cfg.sensors.default if set(SENSOR_KINDS[s]) & present]
    cfg, _ = _log_extrinsics(bag, cfg, use, frames)  # mounts the config leaves open, from the bag's /tf_static
    if prior is not None:
        use = with_prior_lines(use, cfg)
    if offset_known:
        oc = cfg.sensors.buildings.offset
        oc.prior_sigma, oc.prior_sigma_rot_deg = 0.02, 0.01
    pipe = OfflinePipeline(cfg, use, datum=datum)
    if prior is not None:
        pipe.ctx.prior = prior
    print(f"[{name}] fusing {', '.join(use)} from {bag} ...", flush=True)
    src = _open_log(bag, cfg)
    t0 = time.perf_counter()
    last = [t0]

    def progress(n: int) -> None:
        if time.perf_counter() - last[0] > 30:
            last[0] = time.perf_counter()
            print(f"  [{name}] {n} messages, {last[0] - t0:.0f} s", flush=True)

    result = pipe.run(src, progress=progress)
    wall = time.perf_counter() - t0
    print(f"  [{name}] done in {wall:.0f} s (frontends {result.timings['frontends_s']:.0f} s, "
          f"optimise {result.timings['optimise_s']:.0f} s), {len(result.graph)} keyframes", flush=True)
    return {"result": result, "sensors": use, "wall_s": wall, "buildings_mode": pipe.cfg.sensors.buildings.factor.mode,
            "reader": {"counts": dict(src.counts), "rejected": dict(src.rejections.counts)}}


# -- errors against the ground truth --------------------------------------------------------------

def gt_at(gt, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-truth positions at t (linear interpolation; 200 Hz truth), its horizontal heading (unit
    forward vector of the nearer sample's body x axis) and which t lie inside the truth's span."""
    ts = gt.timestamps
    ok = (t >= ts[0]) & (t <= ts[-1])
    tt = t[ok]
    P = gt.positions
    pos = np.stack([np.interp(tt, ts, P[:, k]) for k in range(3)], axis=1)
    k = np.clip(np.searchsorted(ts, tt), 1, len(ts) - 1)
    k = np.where(np.abs(ts[k - 1] - tt) < np.abs(ts[k] - tt), k - 1, k)
    fwd = gt.poses[k][:, :2, 0]
    fwd = fwd / np.linalg.norm(fwd, axis=1, keepdims=True)
    return pos, fwd, ok


def rms(x: np.ndarray) -> Optional[float]:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else None


def errors(traj, gt, window: Optional[tuple[float, float]]) -> dict[str, Any]:
    t = traj.timestamps
    pos, fwd, ok = gt_at(gt, t)
    t = t[ok]
    e = traj.positions[ok] - pos
    left = np.stack([-fwd[:, 1], fwd[:, 0]], axis=1)
    lon = np.sum(e[:, :2] * fwd, axis=1)
    lat = np.sum(e[:, :2] * left, axis=1)
    h = np.hypot(e[:, 0], e[:, 1])
    out: dict[str, Any] = {"poses": int(len(t)), "horizontal_rmse_m": rms(h), "horizontal_max_m": float(h.max()),
                           "vertical_rmse_m": rms(e[:, 2]), "vertical_mean_m": float(e[:, 2].mean()),
                           "longitudinal_rmse_m": rms(lon), "lateral_rmse_m": rms(lat)}
    if window is not None:
        s = (t >= window[0]) & (t <= window[1])
        out.update({"outage_poses": int(s.sum()), "outage_horizontal_rmse_m": rms(h[s]),
                    "outage_horizontal_max_m": float(h[s].max()) if s.any() else None,
                    "outage_longitudinal_rmse_m": rms(lon[s]), "outage_longitudinal_mean_m": float(lon[s].mean()) if s.any() else None,
                    "outage_lateral_rmse_m": rms(lat[s]), "outage_lateral_mean_m": float(lat[s].mean()) if s.any() else None,
                    "outage_vertical_rmse_m": rms(e[s, 2]), "outage_end_horizontal_m": float(h[s][-1]) if s.any() else None})
        pre = (t < window[0]) & (t >= window[0] - 60.0)
        out["pre_outage_60s_horizontal_rmse_m"] = rms(h[pre])
    return out


def figures(name: str, run: dict, gt, window, man: dict) -> dict[str, Any]:
    res = run["result"]
    out: dict[str, Any] = {"sensors": run["sensors"], "buildings_mode": run["buildings_mode"] if "buildings" in run["sensors"] else None,
                           "keyframes": len(res.graph), "wall_s": run["wall_s"],
                           "timings_s": dict(res.timings), "smoother": res.smoother,
                           "factors": res.graph.count_by_tag(), "rejected": res.rejected(), "reader": run["reader"],
                           "accepted": {k: fe.accepted for k, fe in res.frontends.items()}}
    out.update(errors(res.trajectory, gt, window))
    r = factor_residuals(res.graph, res.values)
    out["residual_rms_sigma"] = {k: float(np.sqrt(np.mean(v ** 2))) for k, v in r.items() if len(v)}
    out["residual_rms_per_dof"] = residual_rms_per_dof(res.graph, res.values, r)  # 1: the noise model fits
    fe = res.frontends.get("buildings")
    if fe is not None:
        t0 = time.perf_counter()
        offs = fe.offsets(res.values, res.graph)  # summary.json's building_offsets (final values, marginals)
        s = fe.summary()  # the frontend's own summary (its offsets are those of the last after_optimise's values)
        out["building_offsets"] = offs
        out["buildings_summary"] = {k: s[k] for k in ("keyframes_with_scan", "keyframes_with_factor", "segments",
                                                      "matches", "matched_per_keyframe_mean", "ms_per_keyframe",
                                                      "offsets")}
        if offs:
            tru = true_offset(man, np.asarray(offs[0]["centre_enu"]))
            if name == "offset_known":  # its map has the global offset taken out: the true offset is zero
                tru = {**tru, "offset_m": [0.0, 0.0], "rotation_deg": 0.0,
                       "note": "map_published with the simulator's global shift and rotation removed"}
            out["true_offset"] = tru
            out["offset_error_m"] = float(np.hypot(*(np.asarray(offs[0]["offset_m"]) - np.asarray(tru["offset_m"]))))
        out["offsets_s"] = time.perf_counter() - t0
    return out


# -- report ---------------------------------------------------------------------------------------

def _f(v, nd: int = 2) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def table(rows: dict[str, dict], config: Optional[Path] = None) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"building lines on the real chain (KISS-ICP + IMU + wheels + GNSS, batch, "
                    f"{'config ' + str(config) if config else 'default config'})",
              header_style="bold")
    t.add_column("")
    for name in rows:
        t.add_column(name, justify="right")

    def line(label: str, fn) -> None:
        t.add_row(label, *[fn(r) for r in rows.values()])

    line("outage horizontal RMSE [m]", lambda r: _f(r.get("outage_horizontal_rmse_m")))
    line("  longitudinal RMSE (mean) [m]",
         lambda r: f"{_f(r.get('outage_longitudinal_rmse_m'))} ({_f(r.get('outage_longitudinal_mean_m'))})")
    line("  lateral RMSE (mean) [m]", lambda r: f"{_f(r.get('outage_lateral_rmse_m'))} ({_f(r.get('outage_lateral_mean_m'))})")
    line("  max / at outage end [m]", lambda r: f"{_f(r.get('outage_horizontal_max_m'))} / {_f(r.get('outage_end_horizontal_m'))}")
    line("outage vertical RMSE [m]", lambda r: _f(r.get("outage_vertical_rmse_m")))
    line("60 s before outage, horiz. RMSE [m]", lambda r: _f(r.get("pre_outage_60s_horizontal_rmse_m")))
    line("whole drive horizontal RMSE [m]", lambda r: _f(r.get("horizontal_rmse_m")))
    line("whole drive vertical RMSE (mean) [m]", lambda r: f"{_f(r.get('vertical_rmse_m'))} ({_f(r.get('vertical_mean_m'))})")
    line("wall time [s]", lambda r: _f(r["wall_s"], 0))
    line("  frontends / optimise [s]", lambda r: f"{_f(r['timings_s']['frontends_s'], 0)} / {_f(r['timings_s']['optimise_s'], 0)}")
    line("  LM iterations, gating rounds",
         lambda r: f"{r['smoother'].get('iterations')}, {len(r['smoother'].get('gating_rounds_changed', []))}")
    line("keyframes", lambda r: str(r["keyframes"]))
    line("building factor mode", lambda r: r.get("buildings_mode") or "-")
    tags = sorted({k for r in rows.values() for k in r["residual_rms_sigma"]})
    for tag in tags:
        line(f"residual RMS [sigma] {tag}", lambda r, tag=tag: _f(r["residual_rms_sigma"].get(tag)))
    for tag in tags:
        line(f"  per measured dof {tag}", lambda r, tag=tag: _f(r.get("residual_rms_per_dof", {}).get(tag)))
    line("building factors / keyframes w. scan",
         lambda r: (f"{r['buildings_summary']['keyframes_with_factor']} / {r['buildings_summary']['keyframes_with_scan']}"
                    if "buildings_summary" in r else "-"))
    line("map offset est. x, y [m], rot [deg]",
         lambda r: (f"{r['building_offsets'][0]['offset_m'][0]:+.2f}, {r['building_offsets'][0]['offset_m'][1]:+.2f}, "
                    f"{r['building_offsets'][0]['rotation_deg']:+.2f}" if r.get("building_offsets") else "-"))
    line("map offset true x, y [m], rot [deg]",
         lambda r: (f"{r['true_offset']['offset_m'][0]:+.2f}, {r['true_offset']['offset_m'][1]:+.2f}, "
                    f"{r['true_offset']['rotation_deg']:+.2f}" if "true_offset" in r else "-"))
    line("  offset error [m]", lambda r: _f(r.get("offset_error_m")))
    line("rejected (gnss)", lambda r: ", ".join(f"{k} {v}" for k, v in r["rejected"].get("gnss", {}).items()) or "-")
    Console(width=200).print(t)


def code_version() -> dict[str, Any]:
    """The commit and the uncommitted library files the figures came from (the tree may move between runs)."""
    import subprocess

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dirty = [ln[3:] for ln in git("status", "--porcelain", "--", "graphloc", "priors").splitlines()]
    return {"head": git("rev-parse", "HEAD") or None, "dirty_library_files": dirty}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, default=Path("/tmp/graphloc_prior_live"), help="simulated drive (made if absent)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_prior_live.json"))
    ap.add_argument("--length", type=float, default=1500.0, help="route length when simulating, m")
    ap.add_argument("--outage", type=float, default=500.0, help="GNSS outage length when simulating, m")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", type=Path, default=None, help="graphloc config (optimise -c); default: none, the defaults")
    ap.add_argument("--runs", default="no_prior,prior", help=f"comma list of {', '.join(RUNS)}")
    ap.add_argument("--offset-known", action="store_true", help="add the offset_known run")
    ap.add_argument("--traj-dir", type=Path, default=Path("/tmp/bench_prior_live_traj"),
                    help="each run's keyframe trajectory as NAME.tum here (the ground truth's datum)")
    a = ap.parse_args()
    runs = [r.strip() for r in a.runs.split(",") if r.strip()]
    if a.offset_known and "offset_known" not in runs:
        runs.append("offset_known")
    bad = [r for r in runs if r not in RUNS]
    if bad:
        ap.error(f"unknown run(s) {bad}; known: {RUNS}")

    t_all = time.perf_counter()
    man = ensure_sim(a.sim, a.length, a.outage, a.seed)
    from priors import load_prior

    published_path = a.sim / "map_published.prior"
    gt = read_trajectory(a.sim / "ground_truth.tum")
    window = outage_window_times(gt, man)
    g = man["stats"]["gnss"]
    ow = g.get("outage_window_m")
    print(f"drive {gt.path_length():.0f} m, {gt.timestamps[-1] - gt.timestamps[0]:.0f} s; GNSS outage "
          f"{ow} m of path (mean sky-view factor {g.get('outage_window_sky_view'):.2f}, drive mean {g.get('sky_view_mean'):.2f}), "
          f"{window[1] - window[0]:.0f} s" if window else "no GNSS outage in this drive")
    report: dict[str, Any] = {"code": code_version(), "sim": str(a.sim), "config": str(a.config) if a.config else None,
                              "sim_stats": {"gnss": g, "topics": man["stats"].get("topics")},
                              "outage_window_s": list(window) if window else None, "runs": {}}
    for name in runs:
        prior = None
        if name != "no_prior":
            prior = load_prior(published_path)
            if name == "offset_known":
                prior = corrected_prior(prior, man)
        datum = load_prior(published_path).datum  # every run in the prior's (= the simulator's) datum
        run = run_optimise(name, a.sim / "bag", a.config, prior, datum, offset_known=name == "offset_known")
        report["runs"][name] = figures(name, run, gt, window, man)
        a.traj_dir.mkdir(parents=True, exist_ok=True)
        report["runs"][name]["trajectory"] = str(write_trajectory(run["result"].trajectory, a.traj_dir / f"{name}.tum"))
        del run
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2, default=float))
    report["total_s"] = time.perf_counter() - t_all
    a.out.write_text(json.dumps(report, indent=2, default=float))
    table(report["runs"], a.config)
    for name, r in report["runs"].items():
        print(f"{name}: rejected {r['rejected']}; reader rejected {r['reader']['rejected']}")
        if "buildings_summary" in r:
            b = r["buildings_summary"]
            print(f"  buildings: segments {b['segments']}; matches {b['matches']}; "
                  f"matched/keyframe {b['matched_per_keyframe_mean']:.2f}")
    base = report["runs"].get("no_prior", {}).get("outage_horizontal_rmse_m")
    for name in ("prior", "offset_known"):
        r = report["runs"].get(name)
        if base and r and r.get("outage_horizontal_rmse_m"):
            print(f"{name}: outage horizontal RMSE {r['outage_horizontal_rmse_m']:.2f} m vs {base:.2f} m without lines "
                  f"({base / r['outage_horizontal_rmse_m']:.2f}x)")
    print(f"code: {report['code']['head']}, uncommitted library files: {report['code']['dirty_library_files'] or 'none'}")
    print(f"total {report['total_s']:.0f} s; json: {a.out}")


if __name__ == "__main__":
    main()
