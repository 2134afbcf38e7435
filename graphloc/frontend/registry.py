"""The one place that builds the enabled frontends from the config, for the pipeline and the daemon alike.

Adding a sensor is one new frontend file and one line in ``_FACTORIES``.
"""

from __future__ import annotations

from typing import Callable, Iterable

from ..config import GraphlocConfig
from .base import Frontend, FrontendContext

__all__ = ["build_frontends", "SENSOR_NAMES"]


def _lidar(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .lidar_odometry import LidarOdometryFrontend

    return LidarOdometryFrontend(cfg.sensors.lidar, ctx)


def _wheel(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .wheel_odometry import WheelOdometryFrontend

    return WheelOdometryFrontend(cfg.sensors.odom, ctx)


def _imu(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .imu import ImuFrontend

    return ImuFrontend(cfg.sensors.imu, ctx)


def _gnss(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .gnss import GnssFrontend

    return GnssFrontend(cfg.sensors.gnss, ctx)


def _buildings(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .buildings import BuildingLinesFrontend

    return BuildingLinesFrontend(cfg.sensors.buildings, ctx)


def _landmarks(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .landmarks import LandmarkFrontend

    return LandmarkFrontend(cfg.sensors.landmarks, ctx)


def _map(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .map_matching import MapMatchingFrontend

    ex = cfg.sensors.lidar.extrinsic  # the same sweeps as the LiDAR odometry, so the same mount
    return MapMatchingFrontend(cfg.sensors.map, ctx, ex.xyz, ex.rpy)


_FACTORIES: dict[str, Callable[[GraphlocConfig, FrontendContext], Frontend]] = {
    "lidar": _lidar,
    "odom": _wheel,
    "imu": _imu,
    "gnss": _gnss,
    "buildings": _buildings,
    "landmarks": _landmarks,
    "map": _map,
}
SENSOR_NAMES = tuple(_FACTORIES)
# which message kinds each sensor's frontend reads: a log "has" a sensor when it has one of these
SENSOR_KINDS: dict[str, tuple[str, ...]] = {"lidar": ("lidar",), "odom": ("odom",), "imu": ("imu",), "gnss": ("gnss",),
                                            "buildings": ("lidar",), "landmarks": ("lidar", "landmark"),
                                            "map": ("lidar",)}
CORE_SENSORS = ("lidar", "odom", "imu", "gnss")


def build_frontends(cfg: GraphlocConfig, ctx: FrontendContext, sensors: Iterable[str]) -> dict[str, Frontend]:
    """Frontends keyed by sensor name, for the sensors asked for and enabled (several may read one kind)."""
    out: dict[str, Frontend] = {}
    for name in sensors:
        if name not in _FACTORIES:
            raise ValueError(f"unknown sensor {name!r}; known: {', '.join(SENSOR_NAMES)}")
        section = getattr(cfg.sensors, name, None)
        if section is not None and not section.enabled:
            continue
        fe = _FACTORIES[name](cfg, ctx)
        out[name] = fe
    return out
