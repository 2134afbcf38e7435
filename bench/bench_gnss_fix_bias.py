"""How far a simulated drive's GNSS fixes are from the truth: a bias or noise? (what limits a map offset's estimate)

    .venv/bin/python bench/bench_gnss_fix_bias.py [--sim /tmp/graphloc_prior_live]

Reads the drive's bag through graphloc's own reader (every NavSatFix), takes each fix into the drive's
datum (``manifest.json``, pyproj through ``graphloc.geo.Datum``) and compares it with the ground-truth
antenna position at its time (``ground_truth.tum`` interpolated; the antenna is the manifest's GNSS mount,
turned by the true attitude). Prints the mean error (east, north, up), its horizontal and vertical RMS,
and the same for the third of the fixes with the smallest reported sigma. A mean that is a large part of
the RMS is a bias that no averaging over the drive removes: the map offset, observed only through these
fixes, inherits it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from graphloc.geo import Datum  # noqa: E402
from graphloc.io.rosbag import RosbagSource  # noqa: E402
from graphloc.io.trajectory_files import read_trajectory  # noqa: E402
from graphloc.types import GnssFix  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, default=Path("/tmp/graphloc_prior_live"))
    a = ap.parse_args()
    man = json.loads((a.sim / "manifest.json").read_text())
    datum = Datum.from_dict(man["datum"])
    lever = np.asarray(man["config"]["gnss"]["mount"]["xyz"], float)
    gt = read_trajectory(a.sim / "ground_truth.tum")
    rows = []
    for m in RosbagSource(a.sim / "bag"):
        if isinstance(m, GnssFix) and gt.timestamps[0] <= m.t <= gt.timestamps[-1]:
            c = m.covariance_enu
            rows.append((m.t, *datum.to_enu(m.lat, m.lon, m.alt), np.sqrt(c[2, 2]) if c is not None else np.nan))
    f = np.asarray(rows)
    k = np.clip(np.searchsorted(gt.timestamps, f[:, 0]), 0, len(gt.timestamps) - 1)
    pos = np.column_stack([np.interp(f[:, 0], gt.timestamps, gt.poses[:, j, 3]) for j in range(3)])
    antenna = pos + np.einsum("nij,j->ni", gt.poses[k, :3, :3], lever)
    e = f[:, 1:4] - antenna
    h = np.linalg.norm(e[:, :2], axis=1)
    print(f"{len(f)} fixes in the ground truth's span ({a.sim})")
    print(f"mean error east / north / up: {e[:, 0].mean():.2f} / {e[:, 1].mean():.2f} / {e[:, 2].mean():.2f} m "
          f"(horizontal mean {np.linalg.norm(e[:, :2].mean(0)):.2f} m)")
    print(f"RMS horizontal {np.sqrt(np.mean(h ** 2)):.2f} m, vertical {np.sqrt(np.mean(e[:, 2] ** 2)):.2f} m")
    if np.isfinite(f[:, 4]).any():
        best = f[:, 4] <= np.nanpercentile(f[:, 4], 100 / 3)
        print(f"the third with the smallest reported sigma ({best.sum()} fixes): mean error "
              f"{e[best, 0].mean():.2f} / {e[best, 1].mean():.2f} / {e[best, 2].mean():.2f} m, "
              f"RMS horizontal {np.sqrt(np.mean(h[best] ** 2)):.2f} m")


if __name__ == "__main__":
    main()
