"""The whole fusion config: one section per sensor, plus input, keyframes, smoother and evaluation."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import Section
from .buildings import BuildingLinesConfig
from .evaluation import EvalConfig
from .gnss import GnssConfig
from .imu import ImuConfig
from .input import InputConfig
from .keyframes import KeyframeConfig
from .landmarks import LandmarkConfig
from .lidar import LidarConfig
from .loops import LoopsConfig
from .map_matching import MapMatchingConfig
from .raw_gnss import RawGnssConfig
from .smoother import SmootherConfig
from .wheel import WheelOdometryConfig

__all__ = ["SensorsConfig", "GraphlocConfig", "SensorName", "DEFAULT_SENSORS"]

SensorName = Literal["lidar", "odom", "imu", "gnss", "buildings", "landmarks", "map", "raw_gnss"]
# what a run fuses when nobody says: the sensors most logs carry (a log lacking one simply has no messages for it)
DEFAULT_SENSORS: tuple[str, ...] = ("lidar", "odom", "imu", "gnss", "raw_gnss")


class SensorsConfig(Section):
    default: list[SensorName] = Field(
        default_factory=lambda: list(DEFAULT_SENSORS),
        description="sensors fused when the command line names none (the batch pipeline and the daemon alike)")
    lidar: LidarConfig = LidarConfig()
    odom: WheelOdometryConfig = WheelOdometryConfig()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    buildings: BuildingLinesConfig = BuildingLinesConfig()
    landmarks: LandmarkConfig = LandmarkConfig()
    map: MapMatchingConfig = MapMatchingConfig()
    raw_gnss: RawGnssConfig = RawGnssConfig()


class GraphlocConfig(Section):
    input: InputConfig = InputConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    sensors: SensorsConfig = SensorsConfig()
    smoother: SmootherConfig = SmootherConfig()
    loops: LoopsConfig = LoopsConfig()
    eval: EvalConfig = EvalConfig()
