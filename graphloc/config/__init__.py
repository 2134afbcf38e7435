"""Every tunable as data: one pydantic model per section, one module per section, loaded from YAML.

As in KISS-ICP's config package, a user's file only names what differs from the defaults; an
unknown key or a value out of range is an error that names the field, never a silent default.
The daemon's own section lives in ``online``, the simulator's in ``sim`` (its sensor models share
names with the fusion sections, so they are imported from there, not from here).
"""

from .base import RobustName, Section, Vec3
from .buildings import BuildingLinesConfig
from .evaluation import EvalConfig
from .extrinsic import Extrinsic
from .gnss import GnssConfig
from .graphloc import DEFAULT_SENSORS, GraphlocConfig, SensorName, SensorsConfig
from .imu import ImuConfig
from .input import InputConfig, TopicsConfig
from .keyframes import KeyframeConfig
from .landmarks import LandmarkConfig
from .lidar import LidarConfig
from .loading import ConfigError, load_config, read_yaml_mapping, validate_section
from .map_matching import MapMatchingConfig
from .smoother import SmootherConfig
from .wheel import WheelOdometryConfig

__all__ = ["BuildingLinesConfig", "ConfigError", "DEFAULT_SENSORS", "EvalConfig", "Extrinsic", "GnssConfig",
           "GraphlocConfig", "ImuConfig", "InputConfig", "KeyframeConfig", "LandmarkConfig", "LidarConfig",
           "MapMatchingConfig", "RobustName", "Section", "SensorName", "SensorsConfig", "SmootherConfig",
           "TopicsConfig", "Vec3", "WheelOdometryConfig", "load_config", "read_yaml_mapping", "validate_section"]
