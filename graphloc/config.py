"""Every tunable as data: one pydantic model per section, loaded from YAML, defaults that work.

As in KISS-ICP's config package, a user's file only names what differs from the defaults; an
unknown key or a value out of range is an error that names the field, never a silent default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

__all__ = ["GraphlocConfig", "load_config", "ConfigError"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TopicsConfig(_Section):
    """Bag topics per sensor kind; None means detect by message type."""

    lidar: Optional[str] = None
    gnss: Optional[str] = None
    imu: Optional[str] = None
    odom: Optional[str] = None

    def as_dict(self) -> dict[str, str]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class InputConfig(_Section):
    format: Optional[str] = Field(None, description="reader name (rosbag, kitti_raw, carmen, nmea); None = detect")
    topics: TopicsConfig = TopicsConfig()
    reorder_window_s: float = Field(0.05, ge=0.0, le=10.0, description="messages later than this are rejected, not reordered")


class EvalConfig(_Section):
    align: Literal["se3", "sim3", "none"] = "se3"
    max_dt_s: float = Field(0.01, gt=0.0, description="time tolerance when pairing estimate and reference poses")
    rpe_delta: float = Field(1.0, gt=0.0)
    rpe_unit: Literal["frames", "m"] = "frames"


class GraphlocConfig(_Section):
    input: InputConfig = InputConfig()
    eval: EvalConfig = EvalConfig()


class ConfigError(ValueError):
    pass


def load_config(path: Optional[str | Path] = None) -> GraphlocConfig:
    """Defaults when ``path`` is None; otherwise the YAML merged over them, validated."""
    if path is None:
        return GraphlocConfig()
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping of sections")
    try:
        return GraphlocConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise ConfigError(f"{p}: {where}: {first['msg']} ({exc.error_count()} error(s))") from None
