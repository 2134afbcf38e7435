"""Daemon latency (receipt to pose out) and causal ATE on a simulated urban drive, next to the batch ATE; then the Husky bag.

    .venv/bin/python bench/bench_online_latency.py [--length 600] [--columns 1800] [--out out/bench_online] [--no-lines]

The drive: graphloc.sim.simulate_urban on data/sim/bavaria_small.osm, VLP-16 at 10 Hz, IMU 100 Hz,
GNSS 5 Hz; fused with lidar (KISS-ICP) + IMU preintegration + GNSS, batch (OfflinePipeline) and
online (graphloc serve on 127.0.0.1, replayed at --rate by the Python client). Latencies are the
daemon's /metrics quantiles (server-side receipt to the pose handed to the socket) and the
client's round trip. A screenshot of the live page goes to bench/online_live_page.png. The daemon gets
``--prior`` (the datum and the page), so its building lines run; ``--no-lines`` turns them off
(``sensors.buildings.enabled: false``) for the baseline of what they cost.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_online_server import CHROMIUM, SIM_YAML, Daemon, simulated_drive  # noqa: E402

from graphloc.config import load_config  # noqa: E402
from graphloc.config.online import load_daemon_config  # noqa: E402
from graphloc.eval import metrics as M  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory  # noqa: E402
from graphloc.online.replay import replay_messages  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402


def _quantile_rows(metrics_text: str, metric: str):
    """(labels, p-key, milliseconds) of each quantile line of a Prometheus summary."""
    for line in metrics_text.splitlines():
        if line.startswith(metric + "{"):
            lab, v = line.split("} ")
            labels = dict(re.findall(r'(\w+)="([^"]*)"', lab))
            yield labels, f"p{int(float(labels['quantile']) * 100)}_ms", round(float(v) * 1e3, 2)


def quantiles(metrics_text: str) -> dict:
    """graphloc_pose_latency_seconds as {kind: {p50_ms, p99_ms}}."""
    out: dict = {}
    for lab, q, ms in _quantile_rows(metrics_text, "graphloc_pose_latency_seconds"):
        out.setdefault(lab["kind"], {})[q] = ms
    return out


def stage_quantiles(metrics_text: str) -> dict:
    """graphloc_stage_latency_seconds as {kind: {stage: {p50_ms, p99_ms}}}."""
    out: dict = {}
    for lab, q, ms in _quantile_rows(metrics_text, "graphloc_stage_latency_seconds"):
        out.setdefault(lab["kind"], {}).setdefault(lab["stage"], {})[q] = ms
    return out


def ate(traj, gt) -> dict:
    a = M.ate(traj, gt, align="none", max_dt=0.01)
    b = M.ate(traj, gt, align="se3", max_dt=0.01)
    return {"rmse_m": round(a.stats.rmse, 3), "rmse_se3_m": round(b.stats.rmse, 3), "n": a.stats.n}


def run_daemon(state: Path, msgs, rate: float, *args: str, screenshot: Path | None = None) -> dict:
    if state.exists():
        shutil.rmtree(state)
    d = Daemon(state, *args).start()
    try:
        t0 = time.perf_counter()
        r = asyncio.run(replay_messages(msgs, d.url, rate=rate, window=512, drain_timeout_s=900))
        wall = time.perf_counter() - t0
        m = d.get("/metrics").text
        h = d.get("/health").json()
        rej = d.get("/map", params={"step": 1000000}).json()["rejected"]
        if screenshot is not None and CHROMIUM.exists():
            tmp = state / "chrome"
            subprocess.run([str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                            "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp}",
                            "--virtual-time-budget=4000", "--window-size=1400,900", f"--screenshot={screenshot}",
                            f"http://127.0.0.1:{d.port}/"], capture_output=True, timeout=120)
    finally:
        d.stop()
    return {"result": r, "wall_s": round(wall, 1), "latency_server": quantiles(m), "stages": stage_quantiles(m),
            "latency_client_round_trip": {
        k: {"p50_ms": round(v["p50"], 2), "p99_ms": round(v["p99"], 2), "n": v["n"]} for k, v in r.round_trip_ms().items()},
        "health": h, "rejected": rej, "client_rejected": r.stats.rejected}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--length", type=float, default=600.0)
    ap.add_argument("--columns", type=int, default=1800)
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--husky-rate", type=float, default=4.0)
    ap.add_argument("--lidar-queue-max", type=int, default=1000,
                    help="scans waiting before new ones are shed (3: keep real time on a slow machine)")
    ap.add_argument("--skip-husky", action="store_true")
    ap.add_argument("--no-lines", action="store_true", help="the daemon without building lines (sensors.buildings."
                    "enabled: false; --prior still gives the datum and the page): the baseline of their cost")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_online")
    a = ap.parse_args()
    out = a.out
    sim_dir = out / f"sim_{int(a.length)}m_{a.columns}"
    if not (sim_dir / "manifest.json").exists():
        if sim_dir.exists():
            shutil.rmtree(sim_dir)
        t = time.perf_counter()
        simulated_drive(sim_dir, a.length, a.columns)
        print(f"simulated {a.length:.0f} m in {time.perf_counter() - t:.0f} s", flush=True)
    daemon_yaml = SIM_YAML.replace("lidar_queue_max: 1000", f"lidar_queue_max: {a.lidar_queue_max}")
    if a.no_lines:
        import yaml

        d = yaml.safe_load(daemon_yaml)
        d["sensors"].setdefault("buildings", {})["enabled"] = False
        daemon_yaml = yaml.safe_dump(d, sort_keys=False)
    (sim_dir / "daemon.yaml").write_text(daemon_yaml)
    from priors import load_prior

    prior = sim_dir / "map_published.prior"
    datum = load_prior(prior).datum
    gt = read_trajectory(sim_dir / "ground_truth.tum")
    msgs = open_source(sim_dir / "bag").read_all()
    cfg, _ = load_daemon_config(sim_dir / "daemon.yaml")
    t = time.perf_counter()
    batch = OfflinePipeline(cfg, ["lidar", "imu", "gnss"], datum=datum).run(msgs)
    batch_s = time.perf_counter() - t
    fig = {"drive": {"length_m": a.length, "messages": len(msgs), "duration_s": round(msgs[-1].t - msgs[0].t, 1),
                     "lidar_columns": a.columns},
           "batch": {**ate(batch.trajectory, gt), "wall_s": round(batch_s, 1), "rejected": batch.rejected()}}
    print(json.dumps({"batch": fig["batch"]}), flush=True)
    shot = REPO / "bench" / "online_live_page.png"
    on = run_daemon(out / "state_sim", msgs, a.rate, "--config", str(sim_dir / "daemon.yaml"), "--prior", str(prior),
                    screenshot=shot)
    tr = on["result"].keyframe_trajectory()
    fig["online"] = {"rate": a.rate, "lidar_queue_max": a.lidar_queue_max, **ate(tr, gt), "wall_s": on["wall_s"],
                     "latency_server": on["latency_server"],
                     "stages": on["stages"], "latency_client_round_trip": on["latency_client_round_trip"], "rejected": on["rejected"],
                     "keyframes": on["health"]["estimator"]["keyframes"], "screenshot": str(shot) if shot.exists() else None}
    print(json.dumps({"online": fig["online"]}), flush=True)
    if a.skip_husky:
        name = f"bench_online_latency_{int(a.length)}m_{a.columns}_q{a.lidar_queue_max}.json"
        (out / name).write_text(json.dumps(fig, indent=2, default=str))
        return
    husky = open_source(REPO / "data" / "bags" / "husky_test1.bag").read_all()
    hb = OfflinePipeline(load_config(REPO / "data" / "configs" / "husky.yaml"), ["odom", "imu", "gnss"]).run(husky)
    ho = run_daemon(out / "state_husky", husky, a.husky_rate, "--config", str(REPO / "data" / "configs" / "husky.yaml"),
                    "--sensors", "odom,imu,gnss")
    htr = ho["result"].keyframe_trajectory()
    # no ground truth on the Husky: the causal trajectory against the batch one
    fig["husky"] = {"rate": a.husky_rate, "messages": len(husky), "latency_server": ho["latency_server"],
                    "latency_client_round_trip": ho["latency_client_round_trip"], "wall_s": ho["wall_s"],
                    "causal_vs_batch": ate(htr, hb.trajectory), "rejected": ho["rejected"]}
    print(json.dumps({"husky": fig["husky"]}), flush=True)
    (out / "bench_online_latency.json").write_text(json.dumps(fig, indent=2, default=str))
    print(f"figures: {out / 'bench_online_latency.json'}")


if __name__ == "__main__":
    main()
