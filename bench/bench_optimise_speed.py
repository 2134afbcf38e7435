"""Speed of `graphloc optimise` against KISS-ICP alone on the same scans, in one run; peak memory.

Run: .venv/bin/python bench/bench_optimise_speed.py SIM_DIR [sensors] [rounds]
SIM_DIR is the output of `graphloc simulate urban` (bag/, manifest.json); a missing one is simulated first
(1 km Helsinki, bench_urban_fusion's drive, as the README figure). Goal: ratio 0.9 or more.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
from graphloc.config import load_config  # noqa: E402
from graphloc.geo import Datum  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402
from graphloc.types import LidarScan  # noqa: E402


def kiss_alone(scans: list[LidarScan], cfg) -> float:
    from kiss_icp.config import load_config as kiss_load_config
    from kiss_icp.kiss_icp import KissICP

    kc = kiss_load_config(None)
    kc.data.max_range = cfg.sensors.lidar.max_range
    kc.data.deskew = cfg.sensors.lidar.deskew
    kc.mapping.voxel_size = cfg.sensors.lidar.voxel_size or cfg.sensors.lidar.max_range / 100.0
    odom = KissICP(kc)
    t0 = time.perf_counter()
    for s in scans:
        pt = s.point_times
        ts = (pt - pt.min()) / max(pt.max() - pt.min(), 1e-9) if pt is not None else np.zeros(0)
        odom.register_frame(s.points, ts)
    return len(scans) / (time.perf_counter() - t0)


def main(sim_dir: Path, sensors: list[str], rounds: int = 2) -> dict:
    """KISS-ICP alone and the whole optimise run, alternated ``rounds`` times; the best of each.

    Alternating and taking each side's best keeps a burst of load from another process (or the
    first run's cold caches) from landing on one side only.
    """
    if not (sim_dir / "manifest.json").exists():
        from bench_urban_fusion import simulate

        simulate(sim_dir, 1000.0, 0.0)
    man = json.loads((sim_dir / "manifest.json").read_text())
    msgs = open_source(sim_dir / "bag").read_all()
    cfg = load_config(REPO / "data" / "configs" / "sim_urban.yaml")
    scans = [m for m in msgs if isinstance(m, LidarScan)]
    kiss_runs, opt_runs = [], []
    for _ in range(rounds):
        kiss_runs.append(kiss_alone(scans, cfg))
        res = None  # the previous run's graph and maps are not part of this run's peak memory
        t0 = time.perf_counter()
        res = OfflinePipeline(cfg, sensors, datum=Datum.from_dict(man["datum"])).run(msgs)
        opt_runs.append(len(scans) / (time.perf_counter() - t0))
    kiss_sps, sps = max(kiss_runs), max(opt_runs)
    dt = len(scans) / sps
    out = {"scans": len(scans), "kiss_icp_scans_per_s": kiss_sps, "optimise_scans_per_s": sps,
           "kiss_icp_runs": kiss_runs, "optimise_runs": opt_runs,
           "ratio": sps / kiss_sps, "optimise_s": dt, "timings": res.timings,
           "lidar": {k: v for k, v in res.frontends["lidar"].summary().items() if k.endswith("_s")},
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "sensors": sensors}
    return out


if __name__ == "__main__":
    d = Path(sys.argv[1])
    sensors = sys.argv[2].split(",") if len(sys.argv) > 2 else ["lidar", "imu", "gnss"]
    r = main(d, sensors, int(sys.argv[3]) if len(sys.argv) > 3 else 2)
    print(json.dumps(r, indent=2, default=float))
    print(f"optimise {r['optimise_scans_per_s']:.1f} scans/s vs KISS-ICP alone {r['kiss_icp_scans_per_s']:.1f} scans/s "
          f"(best of {len(r['optimise_runs'])} alternated runs each) on the same {r['scans']} scans: "
          f"ratio {r['ratio']:.2f} (goal >= 0.9); peak RSS {r['peak_rss_mb']:.0f} MB")
