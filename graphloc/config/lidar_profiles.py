"""Named KISS-ICP settings for who registers: the batch pipeline takes its time, the daemon must keep sensor rate.

A profile overrides fields of ``sensors.lidar``. Why ``realtime`` is what it is (measured figures in
docs/online.md, "the daemon's KISS-ICP settings"):

* ``max_points_per_voxel`` 5 instead of 20: KISS-ICP's nearest-neighbour search visits 27 voxels times
  this many points per source point, so a sweep registers about 1.5x faster; a 1 m voxel of a 16-beam
  sweep holds only a few returns anyway.
* ``max_iterations`` 10 instead of 500 (KISS-ICP's "until converged"): the scans that iterate longest
  are the latency tail, and with the gyro and wheel motion prior most converge in fewer.
"""

from __future__ import annotations

from typing import Any, Literal

__all__ = ["LidarProfileName", "LIDAR_PROFILES", "apply_lidar_profile"]

LidarProfileName = Literal["realtime", "batch"]

LIDAR_PROFILES: dict[str, dict[str, Any]] = {
    "batch": {},
    "realtime": {"max_points_per_voxel": 5, "max_iterations": 10},
}


def apply_lidar_profile(cfg, name: str):
    """A copy of the GraphlocConfig ``cfg`` with the profile's KISS-ICP fields set in ``sensors.lidar``."""
    fields = LIDAR_PROFILES[name]
    if not fields:
        return cfg
    out = cfg.model_copy(deep=True)
    for k, v in fields.items():
        setattr(out.sensors.lidar, k, v)
    return out
