"""Every benchmark in turn, with the arguments the README's figures come from (``make bench``).

Long: about two hours on a 2-core machine, most of it the simulated drives and the one-hour soak
(run it alone: any other process shows in its latency). Each bench prints its own figures; this
script adds a line per bench with its exit status and wall time, and exits non-zero if any failed.
The simulated drives are cached under /tmp (each bench says where), so a second run is faster.

    .venv/bin/python bench/run_all.py [--only NAME[,NAME...]] [--skip NAME[,NAME...]]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
URBAN_1000 = "/tmp/graphloc_bench_urban_1000"  # bench_optimise_speed simulates it when missing

# (name, script and arguments); order: quick real-data benches first, the soak last
BENCHES: list[tuple[str, list[str]]] = [
    ("kitti_gps_imu", ["bench_kitti_gps_imu.py"]),
    ("carmen", ["bench_carmen.py"]),
    ("prior_ingest", ["bench_prior_ingest.py"]),
    ("lines_real", ["bench_lines_real.py"]),
    ("landmarks_victoria", ["bench_landmarks_victoria.py", "--poses", "2000", "--obs-sigma", "0.316"]),
    ("landmarks_sim", ["bench_landmarks_sim.py", "--laps", "10", "--layouts", "small_track,FSDS_Training"]),
    ("sim", ["bench_sim.py"]),
    ("urban_fusion", ["bench_urban_fusion.py", "--length", "3000"]),
    ("optimise_speed", ["bench_optimise_speed.py", URBAN_1000, "lidar,imu,odom,gnss", "2"]),
    ("prior_live", ["bench_prior_live.py", "--config", "data/configs/sim_urban.yaml", "--runs",
                    "no_prior,prior,offset_known"]),
    ("lines_urban", ["bench_lines_urban.py", "--sim", "/tmp/lines_sim", "--make-sim", "--rounds", "4"]),
    ("online_latency", ["bench_online_latency.py", "--skip-husky"]),
    ("online_soak", ["bench_online_soak.py", "--duration", "900", "--interval", "75", "--rate", "4", "--loop-s", "300"]),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated bench names")
    ap.add_argument("--skip", default="", help="comma-separated bench names")
    a = ap.parse_args()
    only = {s for s in a.only.split(",") if s}
    skip = {s for s in a.skip.split(",") if s}
    unknown = (only | skip) - {n for n, _ in BENCHES}
    if unknown:
        ap.error(f"unknown bench name(s): {', '.join(sorted(unknown))}; known: {', '.join(n for n, _ in BENCHES)}")
    results = []
    for name, cmd in BENCHES:
        if (only and name not in only) or name in skip:
            continue
        print(f"=== {name}: {' '.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, str(REPO / "bench" / cmd[0]), *cmd[1:]], cwd=REPO)
        results.append((name, rc, time.perf_counter() - t0))
        print(f"=== {name}: exit {rc} after {results[-1][2]:.0f} s", flush=True)
    print("\nbench                 exit   wall s")
    for name, rc, dt in results:
        print(f"{name:20s} {rc:5d} {dt:8.0f}")
    return 1 if any(rc for _, rc, _ in results) else 0


if __name__ == "__main__":
    sys.exit(main())
