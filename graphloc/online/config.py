"""The daemon's own tunables (smoother lag, queues, limits, journal), loaded next to the fusion config.

A serve config is a normal graphloc YAML (sensors, keyframes, ...) plus an optional ``online:``
section; the rest goes through GraphlocConfig unchanged so the daemon fuses exactly as
``graphloc optimise`` does with the same file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..config import ConfigError, GraphlocConfig

__all__ = ["OnlineConfig", "load_daemon_config"]


class OnlineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    lag_s: float = Field(10.0, gt=0.0, description="fixed-lag window: variables older than this are marginalised")
    relinearize_threshold: float = Field(0.05, gt=0.0)
    relinearize_skip: int = Field(1, ge=1)
    covariance_every: int = Field(1, ge=1, description="marginal covariance of the newest pose every N keyframes")
    align_timeout_s: float = Field(30.0, gt=0.0, description="start unrotated if no GNSS course by then")
    gate_probability: Optional[float] = Field(0.999, gt=0.5, lt=1.0, description="online chi-square gate on fixes; None: off")
    prune_every: int = Field(50, ge=1, description="drop frontend history older than the window every N keyframes")
    max_message_bytes: int = Field(16 * 1024 * 1024, ge=1024, description="bigger frames are rejected unread")
    max_points: int = Field(400_000, ge=10)
    queue_max: int = Field(2000, ge=10, description="messages in flight to the estimator before the server stops reading")
    lidar_queue_max: int = Field(3, ge=1, description="scans waiting for the estimator before new scans are shed")
    send_window: int = Field(256, ge=1, description="replay client: unacknowledged messages in flight")
    fsync: Literal["none", "batch", "every"] = Field(
        "batch", description="journal durability: every record reaches the OS before its ack (survives kill -9); "
        "fsync to disk before each ack (every), every 0.2 s in the background (batch), or never (none)")
    latency_window: int = Field(20000, ge=100, description="latency samples kept for the quantiles")
    trajectory_keep: int = Field(200_000, ge=100, description="published keyframe poses kept for /map and the page")


def load_daemon_config(path: Optional[str | Path]) -> tuple[GraphlocConfig, OnlineConfig]:
    """GraphlocConfig and OnlineConfig from one YAML (the ``online:`` section is optional)."""
    if path is None:
        return GraphlocConfig(), OnlineConfig()
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping of sections")
    online = data.pop("online", None) or {}
    for model, section, prefix in ((GraphlocConfig, data, ""), (OnlineConfig, online, "online.")):
        try:
            model.model_validate(section)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = prefix + ".".join(str(x) for x in first["loc"])
            raise ConfigError(f"{p}: {where}: {first['msg']} ({exc.error_count()} error(s))") from None
    return GraphlocConfig.model_validate(data), OnlineConfig.model_validate(online)
