"""Soak: the Husky bag replayed back to back (time-shifted) faster than real time; RSS and latency p99 per interval.

    .venv/bin/python bench/bench_online_soak.py [--duration 3600] [--interval 60] [--rate 0]

Bounded by --duration (wall seconds) and --max-loops; loopback only. Prints one row per interval:
wall time, messages acknowledged, server and estimator resident memory, IMU and odometry
receipt-to-pose p99 from /metrics (sliding window); at the end, the spread of each after the
first interval (warm-up) as a percentage of its mean: the daemon is flat if both stay within 10 %.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import shutil
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_online_server import Daemon  # noqa: E402

from graphloc.io.source import open_source  # noqa: E402
from graphloc.online.replay import replay_messages  # noqa: E402


def looped(msgs, loops: int, stop: threading.Event):
    span = msgs[-1].t - msgs[0].t + 1.0
    for k in range(loops):
        for m in msgs:
            if stop.is_set():
                return
            yield dataclasses.replace(m, t=m.t + k * span, origin=f"loop{k}:{m.origin}")


def scrape(d: Daemon) -> dict:
    txt = d.get("/metrics").text
    row = {}
    for line in txt.splitlines():
        if line.startswith("graphloc_resident_memory_bytes{"):
            row["rss_" + line.split('process="')[1].split('"')[0] + "_mb"] = float(line.split()[-1]) / 2**20
        elif line.startswith("graphloc_pose_latency_seconds{") and 'quantile="0.99"' in line:
            row["p99_" + line.split('kind="')[1].split('"')[0] + "_ms"] = float(line.split()[-1]) * 1e3
        elif line.startswith("graphloc_journal_records_total"):
            row["acked"] = int(float(line.split()[-1]))
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--interval", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=0.0, help="x real time; 0 = as fast as acknowledged")
    ap.add_argument("--max-loops", type=int, default=200)
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_online" / "soak")
    a = ap.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    msgs = open_source(REPO / "data" / "bags" / "husky_test1.bag").read_all()
    d = Daemon(a.out / "state", "--config", str(REPO / "data" / "configs" / "husky.yaml"), "--sensors", "odom,imu,gnss").start()
    stop = threading.Event()
    res = {}

    def run():
        res["r"] = asyncio.run(replay_messages(looped(msgs, a.max_loops, stop), d.url, rate=a.rate, window=512,
                                               drain_timeout_s=120))

    th = threading.Thread(target=run, daemon=True)
    rows = []
    t0 = time.monotonic()
    th.start()
    try:
        while time.monotonic() - t0 < a.duration and th.is_alive():
            time.sleep(min(a.interval, max(0.1, a.duration - (time.monotonic() - t0))))
            row = {"wall_s": round(time.monotonic() - t0, 1), **scrape(d)}
            rows.append(row)
            print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
        stop.set()
        th.join(timeout=180)
    finally:
        d.stop()
    steady = rows[1:] if len(rows) > 2 else rows
    summary = {}
    for key in sorted({k for r in steady for k in r if k.startswith(("rss_", "p99_"))}):
        vals = [r[key] for r in steady if key in r]
        mean = sum(vals) / len(vals)
        summary[key] = {"first": round(vals[0], 2), "last": round(vals[-1], 2), "mean": round(mean, 2),
                        "spread_pct": round(100 * (max(vals) - min(vals)) / mean, 1) if mean else 0.0}
    out = {"rows": rows, "summary": summary, "messages_acked": rows[-1].get("acked") if rows else 0}
    (a.out / "soak.json").write_text(json.dumps(out, indent=2))
    print(json.dumps({"summary": summary}, indent=1))


if __name__ == "__main__":
    main()
