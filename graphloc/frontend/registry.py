"""The one place that builds the enabled frontends from the config, for the pipeline and the daemon alike.

Adding a sensor is one new frontend file and one line in ``_FACTORIES``.
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

from ..config import Extrinsic, GraphlocConfig
from .base import Frontend, FrontendContext

__all__ = ["build_frontends", "resolve_config", "with_map_matching", "with_prior_lines", "apply_log_extrinsics",
           "MOUNT_FIELDS", "reads_kind", "SENSOR_NAMES", "SENSOR_KINDS"]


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

    # one LiDAR, one mount: the lines read the odometry's unless their section names its own
    return BuildingLinesFrontend(cfg.sensors.buildings, ctx, mount=cfg.sensors.lidar.extrinsic)


def _landmarks(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .landmarks import LandmarkFrontend

    return LandmarkFrontend(cfg.sensors.landmarks, ctx)


def _map(cfg: GraphlocConfig, ctx: FrontendContext) -> Frontend:
    from .map_matching import MapMatchingFrontend

    # the same sweeps as the LiDAR odometry, so the same mount
    return MapMatchingFrontend(cfg.sensors.map, ctx, mount=cfg.sensors.lidar.extrinsic)


_FACTORIES: dict[str, Callable[[GraphlocConfig, FrontendContext], Frontend]] = {
    "lidar": _lidar,
    "odom": _wheel,
    "imu": _imu,
    "gnss": _gnss,
    "buildings": _buildings,
    "landmarks": _landmarks,
    "map": _map,
    "raw_gnss": lambda cfg, ctx: __import__("graphloc.frontend.raw_gnss", fromlist=["_"]).RawGnssFrontend(
        cfg.sensors.raw_gnss, ctx),
}
SENSOR_NAMES = tuple(_FACTORIES)
# which message kinds each sensor's frontend reads: a log "has" a sensor when it has one of these
SENSOR_KINDS: dict[str, tuple[str, ...]] = {"lidar": ("lidar",), "odom": ("odom",), "imu": ("imu",), "gnss": ("gnss",),
                                            "buildings": ("lidar",), "landmarks": ("lidar", "landmark"),
                                            "map": ("lidar",), "raw_gnss": ("raw_gnss",)}


def resolve_config(cfg: GraphlocConfig, sensors: Sequence[str]) -> GraphlocConfig:
    """A copy of ``cfg`` with the choices that depend on which sensors run together made explicit.

    * ``sensors.imu.orientation: auto``: an AHRS's yaw reference is rarely ENU north, so with GNSS
      only its roll, pitch and yaw change are used; without GNSS, all of it.
    * building lines re-match after each optimisation: at least four optimise / associate rounds.
    """
    out = cfg.model_copy(deep=True)
    imu = out.sensors.imu
    if imu.orientation == "auto":
        imu.orientation = "attitude_relative_yaw" if "gnss" in sensors and out.sensors.gnss.enabled else "full"
    if "buildings" in sensors:
        out.smoother.gating_rounds = max(out.smoother.gating_rounds, 4)
    return out


def with_prior_lines(sensors: Sequence[str], cfg: GraphlocConfig) -> list[str]:
    """A building prior given on the command line is used: the lines join wherever LiDAR sweeps are fused."""
    out = list(sensors)
    if "buildings" not in out and cfg.sensors.buildings.enabled and "lidar" in out:
        out.append("buildings")
    return out


def reads_kind(sensors: Sequence[str], kind: str) -> bool:
    """Whether any of these sensors' frontends reads messages of ``kind`` (e.g. the daemon's IMU-rate answer)."""
    return any(kind in SENSOR_KINDS.get(s, ()) for s in sensors)


# where each sensor's mount lives: (the message kind whose frame id names its sensor, the config field)
MOUNT_FIELDS: dict[str, tuple[str, str]] = {"lidar": ("lidar", "extrinsic"), "imu": ("imu", "extrinsic"),
                                            "gnss": ("gnss", "lever_arm"), "landmarks": ("lidar", "mount")}


def apply_log_extrinsics(cfg: GraphlocConfig, sensors: Sequence[str], frames: dict[str, str],
                         tf) -> tuple[GraphlocConfig, dict[str, dict]]:
    """A copy of ``cfg`` with each sensor mount the config does not set read from the log's static transforms.

    Precedence: the config file (a field it names) > the log's /tf_static (``input.base_frame`` to the
    frame id of the sensor's messages) > the section's default (identity for most, and said so).
    Returns the config and, per sensor, where its mount came from (for the console and summary.json).
    """
    out = cfg.model_copy(deep=True)
    base = cfg.input.base_frame
    report: dict[str, dict] = {}
    for name in sensors:
        if name not in MOUNT_FIELDS:
            continue
        kind, field = MOUNT_FIELDS[name]
        section = getattr(out.sensors, name)
        frame = frames.get(kind)
        if field in section.model_fields_set:
            report[name] = {"source": "config", "frame": frame}
            continue
        T = tf.lookup(base, frame) if (tf is not None and frame) else None
        if T is None:
            why = "no /tf_static in the log" if tf is None else (
                f"frame {frame!r} not in the log's /tf_static under {base!r}" if frame else "no frame id on its messages")
            report[name] = {"source": "default", "frame": frame, "why": why,
                            "value": getattr(section, field).model_dump() if field != "lever_arm" else list(section.lever_arm)}
            continue
        if field == "lever_arm":
            setattr(section, field, tuple(float(v) for v in T[:3, 3]))
        else:
            import gtsam

            rpy = gtsam.Rot3(T[:3, :3]).rpy()  # roll, pitch, yaw of R = Rz Ry Rx, as Extrinsic.pose3 reads them
            setattr(section, field, Extrinsic(xyz=tuple(float(v) for v in T[:3, 3]), rpy=tuple(float(v) for v in rpy)))
        report[name] = {"source": f"log {tf.source}", "frame": frame, "base_frame": base,
                        "xyz": [float(v) for v in T[:3, 3]]}
    return out, report


def with_map_matching(sensors: Sequence[str]) -> list[str]:
    """Localizing in a saved point map means registering each LiDAR sweep against it as well."""
    out = list(sensors)
    if "lidar" in out and "map" not in out:
        out.append("map")
    return out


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
