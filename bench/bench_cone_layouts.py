"""Cone SLAM with no config file on every eufs layout: the two commands a new user types.

    .venv/bin/python bench/bench_cone_layouts.py [--laps 10] [--layouts all] [--out out/bench_cone_layouts]

Per layout (the twelve in data/real/fs_cone_tracks_eufs/csv):

    graphloc simulate track --layout L.csv --laps 10 -o D
    graphloc optimise D/bag --sensors odom,landmarks --gt D/ground_truth.tum -o D/run

No config: the LiDAR mount comes from the bag's /tf_static, every other setting is a default. The
cone defaults were tuned on small_track and FSDS_Training; the other ten layouts are held out.
Scored from the files the run wrote, against the simulator's ground truth (used only here, for
the score): pose error = mean 2D distance of keyframes.tum to the ground truth after an SE(3)
(Umeyama) alignment; cone error = mean distance of cone_map.csv's cones (same alignment) to the
nearest true cone within 0.5 m; found once / duplicates (a true cone with two or more map cones)
/ spurious (a map cone with no true cone within 0.5 m). Goals: pose <= 15 mm, cone <= 30 mm, every
cone found once, no duplicate, none spurious.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
LAYOUTS = REPO / "data" / "real" / "fs_cone_tracks_eufs" / "csv"
TUNED_ON = ("small_track", "FSDS_Training")
CLI = [sys.executable, "-m", "graphloc.cli"]


def _run(cmd: list[str]) -> tuple[int, str, float]:
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    return r.returncode, r.stdout + r.stderr, time.perf_counter() - t


def score(d: Path, layout_csv: Path) -> dict:
    from graphloc.io.trajectory_files import read_trajectory
    from graphloc.sim.cones import read_layout

    kf = read_trajectory(d / "run" / "keyframes.tum")
    gt = read_trajectory(d / "ground_truth.tum").interpolate(kf.timestamps)
    al, T, _ = kf.align_to(gt, "se3")
    e = np.linalg.norm((al.positions - gt.positions)[:, :2], axis=1)
    with open(d / "run" / "cone_map.csv") as fh:
        rows = list(csv.DictReader(fh))
    xyz = np.array([[float(r["x"]), float(r["y"]), float(r.get("z") or 0.0)] for r in rows]).reshape(-1, 3)
    lay = read_layout(layout_csv)
    w = (T[:3, :3] @ xyz.T).T + T[:3, 3]
    dist, j = cKDTree(lay.xy).query(w[:, :2]) if len(w) else (np.zeros(0), np.zeros(0, int))
    ok = dist < 0.5
    hits = np.bincount(j[ok], minlength=len(lay.xy))
    return {"keyframes": len(kf), "pose_err_mm": 1e3 * float(e.mean()), "pose_p95_mm": 1e3 * float(np.percentile(e, 95)),
            "cone_err_mm": 1e3 * float(dist[ok].mean()) if ok.any() else float("nan"),
            "true_cones": len(lay.xy), "map_cones": len(w), "found_once": int((hits == 1).sum()),
            "missed": int((hits == 0).sum()), "duplicated": int((hits > 1).sum()), "spurious": int((~ok).sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=10)
    ap.add_argument("--layouts", default="all", help="comma list of layout names, or all")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_cone_layouts")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="score a layout's earlier run in --out instead of running it again")
    a = ap.parse_args()
    names = sorted(p.stem for p in LAYOUTS.glob("*.csv")) if a.layouts == "all" else a.layouts.split(",")
    hdr = (f"{'layout':22s} {'held out':8s} {'kf':>5s} {'pose mm':>8s} {'p95':>6s} {'cone mm':>8s} {'once':>9s} "
           f"{'dup':>4s} {'miss':>4s} {'spur':>4s} {'sim s':>6s} {'opt s':>6s}")
    print(hdr, flush=True)
    rows = []
    for name in names:
        d = a.out / f"{name}_{a.laps}laps"
        lay = LAYOUTS / f"{name}.csv"
        row = {"layout": name, "held_out": name not in TUNED_ON}
        rc, log, sim_s = (0, "", 0.0) if (d / "manifest.json").exists() else \
            _run([*CLI, "simulate", "track", "--layout", str(lay), "--laps", str(a.laps), "-o", str(d)])
        if rc != 0:
            row.update(status="simulate failed", reason=log.strip().splitlines()[-1] if log.strip() else "")
            print(f"{name:22s} simulate failed: {row['reason']}", flush=True)
            rows.append(row)
            continue
        if a.reuse and (d / "run" / "summary.json").exists():
            rc, log, opt_s = 0, "", float("nan")
        else:
            rc, log, opt_s = _run([*CLI, "optimise", str(d / "bag"), "--sensors", "odom,landmarks", "--gt",
                                   str(d / "ground_truth.tum"), "-o", str(d / "run"), "--overwrite"])
        if rc != 0:
            row.update(status="optimise failed", reason=log.strip().splitlines()[-1] if log.strip() else "")
            print(f"{name:22s} optimise failed: {row['reason']}", flush=True)
            rows.append(row)
            continue
        row.update(score(d, lay), status="ok", simulate_s=sim_s, optimise_s=opt_s)
        rows.append(row)
        r = row
        print(f"{name:22s} {'yes' if r['held_out'] else 'tuned':8s} {r['keyframes']:5d} {r['pose_err_mm']:8.1f} "
              f"{r['pose_p95_mm']:6.1f} {r['cone_err_mm']:8.1f} {r['found_once']:4d}/{r['true_cones']:<4d} "
              f"{r['duplicated']:4d} {r['missed']:4d} {r['spurious']:4d} {sim_s:6.1f} {opt_s:6.1f}", flush=True)
    ok = [r for r in rows if r.get("status") == "ok" and r["held_out"]]
    if ok:
        meet = [r for r in ok if r["pose_err_mm"] <= 15 and r["cone_err_mm"] <= 30 and r["duplicated"] == 0
                and r["spurious"] == 0 and r["missed"] == 0]
        print(f"held-out layouts meeting every goal: {len(meet)} of {len(ok)}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
