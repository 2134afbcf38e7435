"""The daemon's estimator replayed in process, as fast as it runs: the causal accuracy of its chain, apart from latency.

    .venv/bin/python bench/bench_prior_causal.py [--sim DIR] [--sensors lidar,odom,imu,gnss] [--no-prior]
        [--offset-known] [--no-gate] [--second-look] [--every 20] [--traj-out FILE]

The drive is bench_prior_live.py's (``graphloc simulate urban`` through the bundled Helsinki extract, 1.5 km,
canyon GNSS, a 500 m GNSS outage to the log's end), read from ``--sim`` (default /tmp/graphloc_prior_live).
The daemon's ``OnlineEstimator`` gets every message in order, with no config but the mounts from the bag's
``/tf_static`` (``serve --mounts``'s rule) and the default online settings; its deferred line work runs
after each message, as the daemon's idle time would run it on a machine that keeps up. So the figures
are what ``bench_prior_online.py`` measures when no scan is shed (on this drive: the same 4.10 m), in a
third of its time, and this bench can try what the daemon cannot be told from outside:

* ``--offset-known`` (an oracle: the simulator's true global shift): the published map with that shift
  taken out and the offset held by a tight prior (``bench_prior_live.corrected_prior``): the floor the
  causal chain reaches when the map offset is not what limits it;
* ``--no-gate``: the online chi-square gate on fixes off (``online.gate_probability: None``);
* ``--second-look``: a fix the gate refused is tested once more against the smoothed estimate half the
  lag later (``online.gate_second_look: true``; off by default).

Printed: horizontal / lateral / longitudinal / vertical errors in the outage and over the drive against the
ground truth (bench_prior_live.errors: interpolated, no alignment), the map offset the smoother holds every
``--every`` seconds of log against the simulator's true one, and the rejections.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import numpy as np  # noqa: E402
from bench_prior_live import corrected_prior, errors, true_offset  # noqa: E402

from graphloc.config.online import load_daemon_config  # noqa: E402
from graphloc.frontend.registry import with_prior_lines  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory  # noqa: E402
from graphloc.lines.evaluation import outage_window_times  # noqa: E402
from graphloc.online.cli import config_with_log_mounts  # noqa: E402
from graphloc.online.estimator import OnlineEstimator  # noqa: E402


def main() -> None:
    from priors import load_prior

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sim", type=Path, default=Path("/tmp/graphloc_prior_live"), help="simulated drive (bench_prior_live.py)")
    ap.add_argument("--sensors", default=None, help="comma list (default: online.sensors)")
    ap.add_argument("--no-prior", action="store_true")
    ap.add_argument("--offset-known", action="store_true", help="oracle: the simulator's true map offset, held tight")
    ap.add_argument("--no-gate", action="store_true", help="online.gate_probability: None")
    ap.add_argument("--second-look", action="store_true", help="online.gate_second_look: true (a refused fix is "
                    "tested again against the smoothed estimate half the lag later)")
    ap.add_argument("--every", type=float, default=20.0, help="print the map offset every S seconds of log")
    ap.add_argument("--traj-out", type=Path, default=None, help="write the causal trajectory (TUM) here")
    a = ap.parse_args()
    man = json.loads((a.sim / "manifest.json").read_text())
    cfg, online = load_daemon_config(None)
    sensors = a.sensors.split(",") if a.sensors else list(online.sensors)
    with tempfile.TemporaryDirectory() as state:
        cfg, online = load_daemon_config(config_with_log_mounts(cfg, online, a.sim / "bag", sensors, Path(state)))
    if a.no_gate:
        online.gate_probability = None
    if a.second_look:
        online.gate_second_look = True
    prior = load_prior(a.sim / "map_published.prior")
    datum = prior.datum
    if a.offset_known:
        prior = corrected_prior(prior, man)
        oc = cfg.sensors.buildings.offset
        oc.prior_sigma, oc.prior_sigma_rot_deg = 0.02, 0.01
    if not a.no_prior:
        sensors = with_prior_lines(sensors, cfg)
    est = OnlineEstimator(cfg, sensors, datum, online, prior=None if a.no_prior else prior)
    gt = read_trajectory(a.sim / "ground_truth.tum")
    window = outage_window_times(gt, man)
    print(f"sensors {', '.join(sensors)}; offset known: {a.offset_known}; gate: {not a.no_gate}; second look: "
          f"{online.gate_second_look}", flush=True)
    t0 = time.perf_counter()
    t_log0, t_next = None, None
    for m in open_source(a.sim / "bag"):
        est.push(m)
        while est.idle():
            pass
        t_log0 = m.t if t_log0 is None else t_log0
        t_next = m.t if t_next is None else t_next
        if m.t >= t_next and "buildings" in est.frontends:
            t_next = m.t + a.every
            off = est.frontends["buildings"].offsets(est.smoother.estimate(), None)
            if off:
                o = off[0]
                tr = true_offset(man, np.asarray(o["centre_enu"])) if not a.offset_known else \
                    {"offset_m": [0.0, 0.0], "rotation_deg": 0.0}  # its map has the offset taken out
                err = float(np.hypot(*(np.asarray(o["offset_m"]) - tr["offset_m"])))
                print(f"  t {m.t - t_log0:5.0f} s  map offset {o['offset_m'][0]:+.2f}, {o['offset_m'][1]:+.2f} m, "
                      f"{o['rotation_deg']:+.2f} deg (true {tr['offset_m'][0]:+.2f}, {tr['offset_m'][1]:+.2f} m, "
                      f"{tr['rotation_deg']:+.2f} deg: {err:.2f} m off)", flush=True)
    traj = est.trajectory()
    if a.traj_out is not None:
        from graphloc.io.trajectory_files import write_trajectory

        write_trajectory(traj, a.traj_out, fmt="tum")
    e = errors(traj, gt, window)
    print(f"replayed in {time.perf_counter() - t0:.0f} s")
    for k in ("outage_horizontal_rmse_m", "outage_lateral_rmse_m", "outage_longitudinal_rmse_m", "outage_vertical_rmse_m",
              "pre_outage_60s_horizontal_rmse_m", "horizontal_rmse_m", "lateral_rmse_m", "vertical_rmse_m"):
        if k in e:
            print(f"  {k:34s} {e[k]:8.2f}")
    print("rejected:", {k: v for k, v in est.rejected().items() if v})


if __name__ == "__main__":
    main()
