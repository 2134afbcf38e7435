"""Benchmark: N simulated drives through `graphloc optimise-many` on a local Ray against one after another.

The drives are the simulator's (data/sim/bavaria_small.osm, one seed each, VLP-16 at 450 columns, IMU 100 Hz,
canyon GNSS), fused with data/configs/sim_urban.yaml; the ATE column is against the simulator's ground truth
(an input taken from the simulator). One after another is `graphloc.optimise_run.optimise_log` in a loop in this
process (no start-up per run: the fairest sequential case); the fleet is `graphloc.fleet.run_fleet` with a local
Ray of ``--cpus`` CPUs, one task per drive, started and shut down inside the timed span.

    .venv/bin/python bench/bench_fleet.py [--drives 3] [--length 60] [--cpus 2]     (the 8-drive case: --drives 8)

Printed: both wall times and their ratio, the Ray start, and the per-log overhead of Ray: the fleet's wall time
less the Ray start and less the tasks' own run time packed onto the CPUs (sum / cpus), per log.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console

REPO = Path(__file__).resolve().parents[1]


def simulate(root: Path, n: int, length: float) -> list[Path]:
    from graphloc.config.sim import ImuConfig, RouteConfig, UrbanSimConfig, lidar_preset
    from graphloc.sim.urban import simulate_urban

    bags = []
    for k in range(n):
        cfg = UrbanSimConfig(route=RouteConfig(length=length), lidar=lidar_preset("vlp16", columns=450),
                             imu=ImuConfig(rate_hz=100.0), seed=k)
        bags.append(simulate_urban(root / f"drive{k}", osm=REPO / "data" / "sim" / "bavaria_small.osm", config=cfg).bag)
    return bags


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=3, help="simulated drives (the 8-drive figure: --drives 8)")
    ap.add_argument("--length", type=float, default=60.0, help="metres per drive")
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray (one per log)")
    args = ap.parse_args()
    from graphloc.fleet import run_fleet
    from graphloc.optimise_run import optimise_log

    config = REPO / "data" / "configs" / "sim_urban.yaml"
    quiet = Console(file=io.StringIO())
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        bags = simulate(root / "sim", args.drives, args.length)
        print(f"{args.drives} drives of {args.length:g} m simulated in {time.perf_counter() - t:.1f} s (not timed below)")
        seq: list[float] = []
        t0 = time.perf_counter()
        for k, bag in enumerate(bags):
            t = time.perf_counter()
            optimise_log(bag, root / "seq" / f"drive{k}", config=config, gt=bag.parent / "ground_truth.tum",
                         console=quiet, err_console=quiet)
            seq.append(time.perf_counter() - t)
        t_seq = time.perf_counter() - t0
        res = run_fleet(bags, root / "fleet", config=config, gt_beside="ground_truth.tum", num_cpus=args.cpus,
                        console=quiet)
        failed = [e for e in res.entries if e["status"] != "ok"]
        if failed:
            sys.exit(f"fleet: {len(failed)} drives did not run: {failed[0]['reason']}")
        runs = [e["run_wall_s"] for e in res.entries]
        overhead = (res.wall_s - res.ray_init_s - sum(runs) / args.cpus) / args.drives
        print(f"one after another   {t_seq:7.1f} s   ({', '.join(f'{s:.1f}' for s in seq)} s per drive)")
        print(f"optimise-many (Ray) {res.wall_s:7.1f} s   ({', '.join(f'{s:.1f}' for s in runs)} s per drive inside "
              f"its task, {args.cpus} CPUs)")
        print(f"speed-up {t_seq / res.wall_s:.2f}x; Ray start {res.ray_init_s:.1f} s; per-log Ray overhead "
              f"{overhead:.2f} s (wall - start - task time / cpus, per log)")
        print("ATE SE3-aligned RMSE per drive (vs the simulator's ground truth): "
              + ", ".join(f"{e['ate_se3_rmse_m']:.3f}" for e in res.entries) + " m")


if __name__ == "__main__":
    main()
