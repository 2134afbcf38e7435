"""Cone colour of the final SLAM map with and without the camera, on a layout the camera CNN was not trained on.

    .venv/bin/python bench/bench_cone_colour.py [--layout FSDS_Training] [--laps 2] [--out out/bench_cone_colour]

``simulate_track`` with its camera (640x360 frames at 5 Hz, CameraInfo, mount in /tf_static) and the
2D RPLidar-class scanner; the offline pipeline (odom + imu + landmarks, ICNN, the wheel calibration states:
bench_landmarks_sim's default settings)
three times: LiDAR intensity + camera CNN fused, intensity alone, camera alone. Each map cone is
matched to the nearest true cone (within 0.5 m, after the SE(3) alignment of the trajectory to the
ground truth: the ground truth is used for scoring only); its colour is the argmax of its class
evidence, orange and big orange counted as one colour (the size is the LiDAR's, scored apart). The
CNN was trained on small_track (data/models/cone_camera_cnn.json), so the default layout is
FSDS_Training. Also printed: pose and cone error, so nothing else got worse.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_landmarks_sim import LAYOUTS, REPO, run  # noqa: E402

COLOURS = ("blue", "yellow", "orange")


def simulate(layout: str, laps: int, out: Path) -> Path:
    from graphloc.config.sim import TrackSimConfig
    from graphloc.sim.track import simulate_track

    d = out / f"{layout}_{laps}laps_camera"
    if not (d / "manifest.json").exists():
        t = time.perf_counter()
        simulate_track(d, LAYOUTS / f"{layout}.csv", TrackSimConfig(laps=laps, lidar_3d=None))
        print(f"simulated {layout} x{laps} with the camera in {time.perf_counter() - t:.1f} s", flush=True)
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layout", default="FSDS_Training")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_cone_colour")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if not LAYOUTS.is_dir():
        raise SystemExit(f"{LAYOUTS} absent")
    meta = json.loads((REPO / "data" / "models" / "cone_camera_cnn.json").read_text())
    print(f"camera CNN trained on {meta['train']['layout']}; scored here on {a.layout}", flush=True)
    d = simulate(a.layout, a.laps, a.out)
    rows = []
    print(f"{'colour from':20s} {'blue':>9s} {'yellow':>9s} {'orange':>9s} {'all':>9s} {'pose mm':>8s} {'cone mm':>8s} "
          f"{'cones':>9s} {'spur':>4s} {'wall s':>7s}  camera windows", flush=True)
    for name, camera, intensity in (("camera + intensity", None, True), ("intensity alone", False, True),
                                    ("camera alone", None, False)):
        r = run(d, a.layout, "2d", "icnn", wheel_calibration=True, camera=camera, lidar_intensity=intensity)
        r["colour_from"] = name
        rows.append(r)
        acc = r["colour_accuracy"]
        cells = " ".join(f"{acc[c][0]:4d}/{acc[c][1]:<4d}" for c in (*COLOURS, "all"))
        print(f"{name:20s} {cells} {r['pose_err_mean_mm']:8.1f} {r['cone_err_mean_mm']:8.1f} "
              f"{r['cones_found']:4d}/{r['true_cones']:<4d} {r['spurious']:4d} {r['wall_s']:7.1f}  {r['camera']}", flush=True)
    print("colour accuracy: map cones matched to a true cone whose colour (argmax of the evidence) is right; the ground "
          "truth scores the map and aligns it, the estimate never sees it")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
