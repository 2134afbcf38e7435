"""OSM building lines in the daemon on the real chain: causal errors and latency at real time, with and without --prior.

    .venv/bin/python bench/bench_prior_online.py [--sim DIR] [--config FILE] [--runs prior,no_prior] [--rate 1.0]
        [--sensors LIST] [--max-seconds S] [--out FILE] [--work DIR] [--keep-journal]

The drive is bench_prior_live.py's (``graphloc simulate urban`` through the bundled Helsinki extract, 1.5 km,
canyon GNSS, a 500 m GNSS outage), read from ``--sim`` (default /tmp/graphloc_prior_live; simulate it with
bench_prior_live.py first). Per run, a fresh daemon, as bench_online_latency.py starts it (tests'
``Daemon`` helper, ``graphloc serve`` in a subprocess on 127.0.0.1, a fresh ``--state`` folder):

* ``prior``: ``graphloc serve [--config FILE] --mounts DIR/bag --prior DIR/map_published.prior`` (no
  config by default; ``--mounts``: the sensor mounts from the bag's ``/tf_static``, as ``optimise`` takes
  them; the building-lines frontend joins the LiDAR whenever a prior is given);
* ``no_prior``: the same without ``--prior`` (the world is then ENU at the first GNSS fix, which the
  daemon does not publish; the causal trajectory is taken to the prior's datum, the ground truth's,
  through geodetic coordinates, from the first fix the GNSS frontend would take as its datum).

The bag is read into memory once, then replayed by the replay client (``replay_messages``) at ``--rate`` x
real time; after the client has every acknowledgement, the bench waits for the estimator queue to empty
and reads the causal trajectory (``GET /map?format=tum``: each keyframe's pose as published when it was
made), ``/metrics`` and ``/health``. Reported: horizontal RMSE in the outage and over the whole drive,
the outage's lateral / longitudinal parts, vertical RMSE (bench_prior_live.errors: interpolated ground
truth, no alignment), LiDAR scans shed (``lidar_backlog_shed``), receipt-to-pose latency (the sliding
``graphloc_pose_latency_seconds`` quantiles, the last ``online.latency_window`` samples per kind, and the
cumulative histogram's quantiles over the whole run), the estimator's keyframe p50, and the buildings
frontend's and the smoother's mean ms per call (``/health``'s ``estimator.stage_ms``, else ``/metrics``'
``graphloc_stage_mean_milliseconds``; "not exposed" where neither has them). Also the machine's load,
the busy processes before each run and the steal time over it: other work on the machine moves every
latency figure, and with it the scans shed. Without ``--sensors`` the daemon fuses its config's
``online.sensors`` (default lidar, odom, imu, gnss: bench_prior_live's chain, the batch defaults but
raw GNSS).
A table on stdout, everything as JSON in ``--out``.

``--max-seconds S`` replays only the bag's first S seconds (a smoke run; it ends before the outage).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO / "tests"))

from bench_online_latency import quantiles, stage_quantiles  # noqa: E402
from bench_online_soak import cpu_ticks  # noqa: E402
from bench_prior_live import _f, code_version, errors  # noqa: E402
from test_online_server import Daemon  # noqa: E402

from graphloc.geo import Datum  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory, write_trajectory  # noqa: E402
from graphloc.lines.evaluation import outage_window_times  # noqa: E402
from graphloc.online.metrics import LATENCY_BUCKETS, histogram_quantile, parse_histogram  # noqa: E402
from graphloc.online.replay import replay_messages  # noqa: E402
from graphloc.types import GnssFix, GnssStatus, LidarScan, Trajectory  # noqa: E402

RUNS = ("prior", "no_prior")


# -- input ----------------------------------------------------------------------------------------

def read_bag(bag: Path, max_seconds: Optional[float]) -> list:
    """The bag's messages in time order, the first ``max_seconds`` of them only when given."""
    out: list = []
    t0 = None
    for m in open_source(bag):
        if t0 is None:
            t0 = m.t
        if max_seconds is not None and m.t - t0 > max_seconds:
            break
        out.append(m)
    return out


def first_fix_datum(msgs) -> Optional[Datum]:
    """The datum the GNSS frontend takes when none is given (frontend/gnss.py, push): the first fix with a
    finite position off null island and a status other than no fix / dead reckoning."""
    for m in msgs:
        if not isinstance(m, GnssFix):
            continue
        if not (np.isfinite(m.lat) and np.isfinite(m.lon)) or (abs(m.lat) < 1e-7 and abs(m.lon) < 1e-7):
            continue
        if m.status in (GnssStatus.NO_FIX, GnssStatus.DEAD_RECKONING):
            continue
        return Datum(m.lat, m.lon, m.alt if np.isfinite(m.alt) else 0.0)
    return None


def to_datum(traj: Trajectory, src: Datum, dst: Datum) -> Trajectory:
    """Positions from ENU at ``src`` to ENU at ``dst`` (through WGS84). Orientations are left as they are: the
    two frames' axes differ by the datums' separation on the ellipsoid, ~0.01 deg a km, and the errors read
    positions only."""
    T = traj.poses.copy()
    if len(T):
        llh = src.to_geodetic(T[:, 0, 3], T[:, 1, 3], T[:, 2, 3])
        T[:, :3, 3] = dst.to_enu(llh[:, 0], llh[:, 1], llh[:, 2])
    return Trajectory(traj.timestamps, T, datum=dst)


# -- the machine ----------------------------------------------------------------------------------

def dirty_files() -> list[str]:
    """Uncommitted library files (bench_prior_live.code_version's list strips the first line's status column)."""
    import subprocess

    try:
        txt = subprocess.run(["git", "status", "--porcelain", "--", "graphloc", "priors"], cwd=REPO,
                             capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [ln[3:] for ln in txt.splitlines() if ln.strip()]


def library_diff_sha1() -> Optional[str]:
    """A hash of the uncommitted library changes (``git diff HEAD -- graphloc priors``): the tree may move between
    runs, and two runs compare only on the same code."""
    import hashlib
    import subprocess

    try:
        txt = subprocess.run(["git", "diff", "HEAD", "--", "graphloc", "priors"], cwd=REPO, capture_output=True,
                             timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return hashlib.sha1(txt).hexdigest()[:12]


def busy_processes(exclude: set[int]) -> list[dict[str, Any]]:
    """Processes (other than ours) using more than 5 % of a core over one second: who else is on the machine."""
    import psutil

    procs = [p for p in psutil.process_iter(["pid", "cmdline"]) if p.pid not in exclude]
    for p in procs:
        try:
            p.cpu_percent(None)
        except psutil.Error:
            pass
    time.sleep(1.0)
    out = []
    for p in procs:
        try:
            c = p.cpu_percent(None)
        except psutil.Error:
            continue
        if c > 5.0:
            out.append({"pid": p.pid, "cpu_pct": round(c, 1), "cmd": " ".join(p.info["cmdline"] or [])[:160]})
    return sorted(out, key=lambda r: -r["cpu_pct"])


def machine_share(before: dict, after: dict) -> dict[str, Any]:
    if not before or not after:
        return {}
    d = {k: after[k] - before[k] for k in before}
    tot = max(1, sum(d.values()))
    return {"busy_pct": round(100.0 * d["busy"] / tot, 1), "steal_pct": round(100.0 * d["steal"] / tot, 2)}


# -- one daemon run -------------------------------------------------------------------------------

def _drain_stderr(proc, path: Path) -> threading.Thread:
    """Copy the daemon's stderr (a pipe in the Daemon helper) to a file, so a chatty run cannot fill the pipe
    and stall the daemon."""
    def run() -> None:
        with open(path, "wb") as f:
            for line in iter(proc.stderr.readline, b""):
                f.write(line)
                f.flush()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def _gauge(metrics_text: str, name: str, **labels: str) -> Optional[float]:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in metrics_text.splitlines():
        if line.startswith(f"{name}{{{want}}} ") or (not labels and line.startswith(name + " ")):
            return float(line.split()[-1])
    return None


def stage_means(metrics_text: str) -> dict[str, dict[str, float]]:
    """``graphloc_stage_mean_milliseconds{part,stage}`` as {part: {stage: ms}} (empty where the daemon has none)."""
    import re

    out: dict[str, dict[str, float]] = {}
    for line in metrics_text.splitlines():
        if line.startswith("graphloc_stage_mean_milliseconds{"):
            lab, v = line.split("} ")
            d = dict(re.findall(r'(\w+)="([^"]*)"', lab))
            out.setdefault(d["part"], {})[d["stage"]] = float(v)
    return out


def _find_keys(obj: Any, words: tuple[str, ...], path: str = "") -> list[str]:
    """Where in a JSON document a key containing one of ``words`` appears (the trajectory arrays skipped)."""
    hits = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in ("trajectory", "buildings") and isinstance(v, list):
                continue
            if any(w in str(k) for w in words):
                hits.append(f"{path}/{k}")
            hits += _find_keys(v, words, f"{path}/{k}")
    elif isinstance(obj, list) and obj and isinstance(obj[0], dict):
        for i, v in enumerate(obj[:50]):
            hits += _find_keys(v, words, f"{path}[{i}]")
    return hits


def run_daemon(name: str, msgs, rate: float, window: int, work: Path, args: list[str], keep_journal: bool) -> dict:
    state = work / f"state_{name}"
    if state.exists():
        shutil.rmtree(state)
    print(f"[{name}] graphloc serve --state {state} {' '.join(args)}", flush=True)
    load0 = os.getloadavg()
    code = library_diff_sha1()
    others = busy_processes({os.getpid()})
    d = Daemon(state, *args).start()
    log = work / f"{name}.daemon_stderr.log"
    _drain_stderr(d.proc, log)
    try:
        ticks0 = cpu_ticks()
        t0 = time.perf_counter()
        r = asyncio.run(replay_messages(msgs, d.url, rate=rate, window=window, drain_timeout_s=900))
        wall = time.perf_counter() - t0
        ticks1 = cpu_ticks()
        # every message acknowledged (journaled); wait until the estimator has processed them too
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            if not _gauge(d.get("/metrics").text, "graphloc_queue_depth", queue="estimator"):
                break
            time.sleep(0.5)
        settle = time.perf_counter() - t0 - wall
        m = d.get("/metrics").text
        h = d.get("/health").json()
        mp = d.get("/map", params={"step": 1000000}).json()
        tum = d.get("/map", params={"format": "tum"}).text
    finally:
        d.stop()
    load1 = os.getloadavg()
    (work / f"{name}.causal_daemon_frame.tum").write_text(tum)
    traj = read_trajectory(work / f"{name}.causal_daemon_frame.tum")
    if not keep_journal:
        for p in state.glob("journal*"):
            p.unlink()
    hist = parse_histogram(m)
    hist_q = {k: {"p50_ms": round(histogram_quantile(0.5, LATENCY_BUCKETS, c) * 1e3, 2),
                  "p99_ms": round(histogram_quantile(0.99, LATENCY_BUCKETS, c) * 1e3, 2), "n": int(c.sum())}
              for k, c in hist.items() if c.sum() > 0}
    if hist and "all" not in hist:  # the daemon writes kind="all" itself; summed here only where it does not
        c_all = np.sum(list(hist.values()), axis=0)
        hist_q["all"] = {"p50_ms": round(histogram_quantile(0.5, LATENCY_BUCKETS, c_all) * 1e3, 2),
                         "p99_ms": round(histogram_quantile(0.99, LATENCY_BUCKETS, c_all) * 1e3, 2), "n": int(c_all.sum())}
    words = ("virtual_scan", "ms_per_keyframe", "segments", "association", "buildings", "frontend")
    return {"args": args, "library_diff_sha1": code, "state": str(state), "daemon_stderr": str(log), "traj": traj, "datum": mp.get("datum"),
            "result": r, "wall_s": round(wall, 1), "settle_s": round(settle, 1),
            "latency_server": quantiles(m), "latency_hist_whole_run": hist_q, "stages": stage_quantiles(m),
            "health": h, "rejected": mp["rejected"], "client_rejected": dict(r.stats.rejected),
            "frontend_summary_keys": {"health": _find_keys(h, words), "map": _find_keys(mp, words)},
            "stage_ms": (h.get("estimator") or {}).get("stage_ms") or stage_means(m),
            "machine": {"loadavg_before": [round(x, 2) for x in load0], "loadavg_after": [round(x, 2) for x in load1],
                        **machine_share(ticks0, ticks1), "busy_processes_before": others}}


def figures(name: str, run: dict, gt, window, prior_datum: Datum, msgs, work: Path) -> dict[str, Any]:
    r = run["result"]
    traj = run["traj"]
    note = None
    same_h0 = None
    if run["datum"] is None:  # no --prior: ENU at the first fix (the daemon does not say which)
        src = first_fix_datum(msgs)
        # its z = 0 is the first fix's (canyon) altitude: the vertical error also again with the prior's datum
        # height in its place, which is how the prior run's frame starts
        same_h0 = errors(to_datum(traj, Datum(src.lat0, src.lon0, prior_datum.h0), prior_datum), gt, window)
        traj = to_datum(traj, src, prior_datum)
        note = (f"daemon world = ENU at the first fix {src.lat0:.7f}, {src.lon0:.7f}, {src.h0:.2f} m; "
                "taken to the prior's datum for the errors")
    else:
        src = Datum.from_dict(run["datum"])
        if (src.lat0, src.lon0, src.h0) != (prior_datum.lat0, prior_datum.lon0, prior_datum.h0):
            traj = to_datum(traj, src, prior_datum)
            note = f"daemon datum {run['datum']} taken to the prior's"
    tum = write_trajectory(traj, work / f"{name}.causal.tum")
    est = run["health"].get("estimator") or {}
    srv_rej = run["rejected"].get("server", {})
    n_lidar = sum(1 for m in msgs if isinstance(m, LidarScan))
    out: dict[str, Any] = {
        "daemon_args": run["args"], "library_diff_sha1": run["library_diff_sha1"], "datum_note": note, "causal_trajectory": str(tum),
        "messages": r.messages, "lidar_scans_sent": n_lidar, "acked": r.stats.acked, "drained": r.drained,
        "wall_s": run["wall_s"], "settle_s": run["settle_s"], "causal_poses": len(run["traj"]),
        "keyframes": est.get("keyframes"), "keyframe_ms_p50": est.get("keyframe_ms_p50"), "estimator": est,
        "health_status": run["health"].get("status"), "health_errors": run["health"].get("errors"),
        "lidar_backlog_shed": int(srv_rej.get("lidar_backlog_shed", 0)),
        "client_rejected": run["client_rejected"], "rejected": run["rejected"],
        "latency_server": run["latency_server"], "latency_hist_whole_run": run["latency_hist_whole_run"],
        "stages": run["stages"],
        "latency_client_round_trip": {k: {"p50_ms": round(v["p50"], 2), "p99_ms": round(v["p99"], 2), "n": v["n"]}
                                      for k, v in r.round_trip_ms().items()},
        "frontend_summary_keys": run["frontend_summary_keys"],
        "stage_ms": run["stage_ms"], "buildings_stage_ms": (run["stage_ms"] or {}).get("buildings"),
        "machine": run["machine"], "daemon_stderr": run["daemon_stderr"],
    }
    out.update(errors(traj, gt, window))
    if same_h0 is not None:
        out["datum_h0_as_prior"] = {k: same_h0.get(k) for k in ("vertical_rmse_m", "vertical_mean_m", "outage_vertical_rmse_m",
                                                               "horizontal_rmse_m", "outage_horizontal_rmse_m")}
    return out


# -- report ---------------------------------------------------------------------------------------

def table(rows: dict[str, dict], title: str) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=escape(title), header_style="bold")
    t.add_column("")
    for name in rows:
        t.add_column(name, justify="right")

    def line(label: str, fn) -> None:
        t.add_row(escape(label), *[escape(fn(r)) for r in rows.values()])

    def lat(kind: str, src: str, q: str):
        return lambda r: _f(r[src].get(kind, {}).get(q))

    line("outage horizontal RMSE [m]", lambda r: _f(r.get("outage_horizontal_rmse_m")))
    line("  lateral RMSE (mean) [m]", lambda r: f"{_f(r.get('outage_lateral_rmse_m'))} ({_f(r.get('outage_lateral_mean_m'))})")
    line("  longitudinal RMSE (mean) [m]",
         lambda r: f"{_f(r.get('outage_longitudinal_rmse_m'))} ({_f(r.get('outage_longitudinal_mean_m'))})")
    line("  max / at outage end [m]", lambda r: f"{_f(r.get('outage_horizontal_max_m'))} / {_f(r.get('outage_end_horizontal_m'))}")
    line("outage vertical RMSE [m]", lambda r: _f(r.get("outage_vertical_rmse_m")))
    line("whole drive horizontal RMSE [m]", lambda r: _f(r.get("horizontal_rmse_m")))
    line("whole drive vertical RMSE (mean) [m]", lambda r: f"{_f(r.get('vertical_rmse_m'))} ({_f(r.get('vertical_mean_m'))})")
    line("  vertical, datum height as the prior's (no_prior)",
         lambda r: (f"{_f(r['datum_h0_as_prior']['vertical_rmse_m'])} ({_f(r['datum_h0_as_prior']['vertical_mean_m'])}), "
                    f"outage {_f(r['datum_h0_as_prior']['outage_vertical_rmse_m'])}") if "datum_h0_as_prior" in r else "-")
    line("causal poses (in outage)", lambda r: f"{r.get('poses')} ({r.get('outage_poses', '-')})")
    line("LiDAR scans shed / sent", lambda r: f"{r['lidar_backlog_shed']} / {r['lidar_scans_sent']}")
    line("latency all p50 / p99 [ms] (summary)",
         lambda r: f"{lat('all', 'latency_server', 'p50_ms')(r)} / {lat('all', 'latency_server', 'p99_ms')(r)}")
    line("latency lidar p50 / p99 [ms] (summary)",
         lambda r: f"{lat('lidar', 'latency_server', 'p50_ms')(r)} / {lat('lidar', 'latency_server', 'p99_ms')(r)}")
    line("latency imu p50 / p99 [ms] (summary)",
         lambda r: f"{lat('imu', 'latency_server', 'p50_ms')(r)} / {lat('imu', 'latency_server', 'p99_ms')(r)}")
    line("latency all p99 [ms] (hist., whole run)", lat("all", "latency_hist_whole_run", "p99_ms"))
    line("latency lidar p99 [ms] (hist., whole run)", lat("lidar", "latency_hist_whole_run", "p99_ms"))
    line("keyframe p50 [ms] (estimator)", lambda r: _f(r.get("keyframe_ms_p50")))
    line("lidar estimator stage p50 / p99 [ms]",
         lambda r: f"{_f(r['stages'].get('lidar', {}).get('estimator', {}).get('p50_ms'))} / "
                   f"{_f(r['stages'].get('lidar', {}).get('estimator', {}).get('p99_ms'))}")
    line("keyframes", lambda r: str(r.get("keyframes")))
    line("library diff (sha1 of git diff HEAD)", lambda r: str(r.get("library_diff_sha1")))
    line("buildings stage mean ms (/health)", lambda r: "not exposed" if not r["buildings_stage_ms"] else
         ", ".join(f"{k} {v:.1f}" for k, v in r["buildings_stage_ms"].items()))
    line("smoother update mean ms (/health)", lambda r: _f((r["stage_ms"] or {}).get("smoother", {}).get("update")))
    line("wall s (replay) + settle s", lambda r: f"{_f(r['wall_s'], 0)} + {_f(r['settle_s'], 0)}")
    line("machine busy / steal % (run)",
         lambda r: f"{_f(r['machine'].get('busy_pct'), 0)} / {_f(r['machine'].get('steal_pct'), 1)}")
    line("load avg 1 min before / after", lambda r: f"{r['machine']['loadavg_before'][0]:.2f} / {r['machine']['loadavg_after'][0]:.2f}")
    line("rejected (gnss)", lambda r: ", ".join(f"{k} {v}" for k, v in r["rejected"].get("gnss", {}).items()) or "-")
    Console(width=200).print(t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, default=Path("/tmp/graphloc_prior_live"), help="simulated drive (bench_prior_live.py)")
    ap.add_argument("--config", type=Path, default=None, help="serve --config (default: none, the defaults; "
                    "data/configs/sim_urban.yaml holds the simulator's mounts and IMU noise)")
    ap.add_argument("--runs", default="prior,no_prior", help=f"comma list of {', '.join(RUNS)}")
    ap.add_argument("--rate", type=float, default=1.0, help="x real time")
    ap.add_argument("--window", type=int, default=256, help="client send window (the replay CLI's 256)")
    ap.add_argument("--no-mounts", action="store_true", help="do not pass serve --mounts BAG (the bag's /tf_static "
                    "for the mounts the config leaves open)")
    ap.add_argument("--sensors", default=None, help="serve --sensors (default: none given, the config's online.sensors)")
    ap.add_argument("--max-seconds", type=float, default=None, help="replay only the bag's first S seconds (smoke run)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_prior_online.json"))
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_prior_online"), help="state folders, trajectories, logs")
    ap.add_argument("--keep-journal", action="store_true", help="keep each state folder's journal (~1.5 GB a run)")
    a = ap.parse_args()
    runs = [r.strip() for r in a.runs.split(",") if r.strip()]
    bad = [r for r in runs if r not in RUNS]
    if bad:
        ap.error(f"unknown run(s) {bad}; known: {RUNS}")
    if not (a.sim / "manifest.json").exists():
        ap.error(f"{a.sim}: no simulated drive (run bench/bench_prior_live.py first)")

    from priors import load_prior

    t_all = time.perf_counter()
    a.work.mkdir(parents=True, exist_ok=True)
    man = json.loads((a.sim / "manifest.json").read_text())
    prior_path = a.sim / "map_published.prior"
    prior_datum = load_prior(prior_path).datum
    gt = read_trajectory(a.sim / "ground_truth.tum")
    window = outage_window_times(gt, man)
    t = time.perf_counter()
    msgs = read_bag(a.sim / "bag", a.max_seconds)
    span = msgs[-1].t - msgs[0].t
    print(f"read {len(msgs)} messages ({span:.0f} s of log) in {time.perf_counter() - t:.0f} s; GNSS outage "
          f"{window[0] - msgs[0].t:.0f}-{window[1] - msgs[0].t:.0f} s into the log" if window else "no outage", flush=True)
    if a.max_seconds is not None and window and msgs[-1].t < window[0]:
        print("  (--max-seconds: the replay ends before the outage)")
    report: dict[str, Any] = {
        "code": {**code_version(), "dirty_library_files": dirty_files()}, "sim": str(a.sim), "config": str(a.config),
        "rate": a.rate, "window": a.window,
        "sensors": a.sensors, "max_seconds": a.max_seconds, "messages": len(msgs), "log_span_s": span,
        "outage_window_s": list(window) if window else None, "cpus": os.cpu_count(), "runs": {}}
    for name in runs:
        args = ["--config", str(a.config)] if a.config is not None else []
        if not a.no_mounts:
            args += ["--mounts", str(a.sim / "bag")]
        if a.sensors:
            args += ["--sensors", a.sensors]
        if name == "prior":
            args += ["--prior", str(prior_path)]
        run = run_daemon(name, msgs, a.rate, a.window, a.work, args, a.keep_journal)
        fig = figures(name, run, gt, window, prior_datum, msgs, a.work)
        report["runs"][name] = fig
        print(f"  [{name}] {fig['messages']} messages in {fig['wall_s']:.0f} s (+{fig['settle_s']:.0f} s to settle), "
              f"{fig['keyframes']} keyframes, {fig['lidar_backlog_shed']} scans shed; outage horizontal "
              f"{_f(fig.get('outage_horizontal_rmse_m'))} m, whole {_f(fig.get('horizontal_rmse_m'))} m", flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2, default=str))
        del run
    report["total_s"] = time.perf_counter() - t_all
    a.out.write_text(json.dumps(report, indent=2, default=str))
    table(report["runs"], f"building lines in the daemon (graphloc serve "
                          f"{'-c ' + a.config.name if a.config is not None else 'with defaults'}, replay at {a.rate:g}x, "
                          f"{os.cpu_count()} CPUs{', first %g s' % a.max_seconds if a.max_seconds else ''})")
    for name, r in report["runs"].items():
        keys = r["frontend_summary_keys"]
        print(f"{name}: rejected {r['rejected']}; client-side rejected {r['client_rejected']}")
        print(f"  frontend summary in /health: {keys['health'] or 'none'}; in /map: {keys['map'] or 'none'}")
        if r.get("datum_note"):
            print(f"  {r['datum_note']}")
        if r.get("health_errors"):
            print(f"  daemon errors: {r['health_errors']}")
        print(f"  busy processes before the run: {r['machine']['busy_processes_before'] or 'none'}")
    base = report["runs"].get("no_prior", {}).get("outage_horizontal_rmse_m")
    pr = report["runs"].get("prior", {}).get("outage_horizontal_rmse_m")
    if base and pr:
        print(f"prior: outage horizontal RMSE {pr:.2f} m vs {base:.2f} m without lines ({base / pr:.2f}x)")
    print(f"code: {report['code']['head']}, uncommitted library files: {report['code']['dirty_library_files'] or 'none'}")
    print(f"total {report['total_s']:.0f} s; json: {a.out}")


if __name__ == "__main__":
    main()
