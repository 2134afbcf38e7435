"""A saved map for localization mode: what ``graphloc optimise`` (or the daemon's /map export) left in a folder."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.rejections import LogReadError
from ..geo import Datum
from ..types import Trajectory
from .map_files import read_point_map
from .trajectory_files import read_trajectory

__all__ = ["SavedMap", "load_saved_map"]


@dataclass
class SavedMap:
    """A map for localization mode: the trajectory and datum ``graphloc optimise`` wrote."""

    trajectory: Trajectory
    datum: Optional[Datum]
    source: str = ""
    points: Optional[np.ndarray] = None  # map.ply in the map's world frame: scan-to-map matching

    def heading_near(self, xy: np.ndarray) -> tuple[float, float]:
        """Yaw of the map trajectory's nearest pose to ``xy`` and the distance to it."""
        p = self.trajectory.positions[:, :2]
        k = int(np.argmin(np.linalg.norm(p - xy[None, :2], axis=1)))
        R = self.trajectory.rotations[k]
        return float(math.atan2(R[1, 0], R[0, 0])), float(np.linalg.norm(p[k] - xy[:2]))


def load_saved_map(folder, points: bool = True) -> SavedMap:
    """Read an optimise output folder (trajectory.tum + summary.json's datum) or a daemon /map export.

    ``points``: also read map.ply (tens of MB through open3d): the estimator's matcher needs it, the
    server, which only wants the datum, does not."""
    d = Path(folder)
    tum = d / "trajectory.tum"
    if not tum.is_file():
        raise LogReadError(d, "no trajectory.tum: not a graphloc optimise output folder", field="trajectory.tum")
    traj = read_trajectory(tum)
    if len(traj) < 2:
        raise LogReadError(tum, f"map trajectory has {len(traj)} poses; need at least 2")
    datum = None
    s = d / "summary.json"
    if s.is_file():
        try:
            dd = json.loads(s.read_text()).get("datum")
        except json.JSONDecodeError as exc:
            raise LogReadError(s, f"not valid JSON ({exc})") from None
        if dd:
            try:  # optimise's summary.json and the daemon's /map/export both write Datum.to_dict
                datum = Datum.from_dict(dd)
            except (KeyError, TypeError, ValueError) as exc:
                raise LogReadError(s, f"datum {dd!r} unreadable ({exc})") from None
    cloud = None
    if points and (d / "map.ply").is_file():
        cloud = read_point_map(d / "map.ply")
    return SavedMap(traj, datum, str(d), cloud)
