"""Loop closure on the Freiburg CARMEN logs: each run with and without closures (laser + wheel odometry).

Figures: ACES Kuemmerle relation error (translation and rotation); Intel: where the closed trajectory puts
its last keyframe relative to its first, against a scan match of the last keyframe's scan to the first's
(the robot ends where it started, so that match starts from the identity: the one use of a known fact
about the log, and only to seed the reference registration, never the estimate); fr-clinic (ROBOTLASER1):
end-to-start and the loop counts. Settings: the ``loops`` defaults (rules in graphloc/config/loops.py),
nothing searched against the relations.
Run: .venv/bin/python bench/bench_loop_closure.py [path/to/radish_2d_laser]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from graphloc.config import load_config  # noqa: E402
from graphloc.eval.evaluate import evaluate_relations  # noqa: E402
from graphloc.graph.pose_graph import X  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.loops import keyframe_scans  # noqa: E402
from graphloc.pipeline import OfflinePipeline  # noqa: E402

LOGS = ("aces.clf.bz2", "intel.clf.bz2", "fr-clinic_robotlaser.clf.bz2")


def _end_vs_scan_match(res) -> dict:
    """The estimate's first_T_last against small-gicp's registration of the last keyframe scan onto the first."""
    import small_gicp

    scans = keyframe_scans(res.frontends.values(), res.values)
    n = len(res.graph)
    first, last = scans.points[0], scans.points[n - 1]
    r = small_gicp.align(first, last, np.eye(4), registration_type="ICP", downsampling_resolution=0.05,
                         max_correspondence_distance=0.5, max_iterations=100)
    est = np.linalg.inv(res.values.atPose3(X(0)).matrix()) @ res.values.atPose3(X(n - 1)).matrix()
    match = np.asarray(r.T_target_source)
    return {"scan_match_end_to_start_m": float(np.linalg.norm(match[:2, 3])), "scan_match_converged": bool(r.converged),
            "estimate_vs_scan_match_m": float(np.linalg.norm(est[:2, 3] - match[:2, 3]))}


def run(folder: Path) -> dict:
    out = {}
    for log in LOGS:
        path = folder / log
        if not path.exists():
            continue
        base = load_config(REPO / "data" / "configs" / "carmen_2d.yaml")
        msgs = open_source(path, **base.input.options).read_all()
        row = {}
        for closing in (False, True):
            cfg = base.model_copy(update={"loops": base.loops.model_copy(update={"enabled": closing})})
            t0 = time.perf_counter()
            res = OfflinePipeline(cfg, ["lidar", "odom"]).run(msgs)
            dense = res.dense_trajectory()
            r = {"seconds": round(time.perf_counter() - t0, 1), "loops_s": round(res.timings["loops_s"], 1),
                 "keyframes": len(res.graph),
                 "end_to_start_m": float(np.linalg.norm(dense.positions[-1, :2] - dense.positions[0, :2]))}
            if res.loops is not None:
                r["loops"] = {k: res.loops[k] for k in ("local_maps", "candidates", "verified", "accepted", "rejected")}
            if log.startswith("aces"):
                rel = evaluate_relations(dense, folder / "aces.relations")
                r["relation_m"] = (rel["translation_abs"]["mean"], rel["translation_abs"]["std"])
                r["relation_deg"] = (rel["rotation_abs_deg"]["mean"], rel["rotation_abs_deg"]["std"])
            if log.startswith("intel"):
                r.update(_end_vs_scan_match(res))
            row["closed" if closing else "open"] = r
        out[log.split(".")[0]] = row
    return out


if __name__ == "__main__":
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO.parent / "shared" / "data" / "radish_2d_laser"
    t_all = time.perf_counter()
    res = run(folder)
    for log, row in res.items():
        for mode in ("open", "closed"):
            r = row[mode]
            line = f"{log:10s} {mode:6s} end-to-start {r['end_to_start_m']:.3f} m, {r['seconds']} s (loops {r['loops_s']} s)"
            if "relation_m" in r:
                line += (f"; relations {r['relation_m'][0]:.4f} ± {r['relation_m'][1]:.4f} m, "
                         f"{r['relation_deg'][0]:.3f} ± {r['relation_deg'][1]:.3f} deg")
            if "estimate_vs_scan_match_m" in r:
                line += (f"; last-to-first vs scan match {r['estimate_vs_scan_match_m']:.3f} m "
                         f"(scan match says {r['scan_match_end_to_start_m']:.3f} m)")
            if "loops" in r:
                lp = r["loops"]
                line += (f"; local maps {lp['local_maps']}, candidates {lp['candidates']}, verified {lp['verified']}, "
                         f"accepted {lp['accepted']}, rejected {lp['rejected']}")
            print(line)
    print(f"wall time {time.perf_counter() - t_all:.0f} s")
