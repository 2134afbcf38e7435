"""The daemon's own tunables (smoother lag, queues, limits, journal), loaded next to the fusion config.

A serve config is a normal graphloc YAML (sensors, keyframes, ...) plus an optional ``online:``
section; the rest goes through GraphlocConfig unchanged so the daemon fuses exactly as
``graphloc optimise`` does with the same file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

from .graphloc import GraphlocConfig, SensorName
from .lidar_profiles import LidarProfileName
from .loading import read_yaml_mapping, validate_section

__all__ = ["OnlineConfig", "load_daemon_config"]


class OnlineConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)

    sensors: list[SensorName] = Field(
        default_factory=lambda: ["lidar", "odom", "imu", "gnss"],
        description="sensors the daemon fuses when `serve --sensors` names none (the batch defaults' but raw GNSS; "
        "a sensor whose messages never come adds nothing; the simulated Helsinki drive with the prior, replayed "
        "in process as fast as it runs: causal outage error 21.3 m without the wheels, 4.1 m with them); with "
        "`--prior` the building "
        "lines join the LiDAR (sensors.buildings.enabled: false keeps them out), their work deferred to the "
        "estimator's idle time (defer_keyframe_work)")
    lag_s: float = Field(10.0, gt=0.0, description="fixed-lag window: variables older than this are marginalised")
    relinearize_threshold: float = Field(0.05, gt=0.0)
    relinearize_skip: int = Field(1, ge=1)
    factorization: Literal["auto", "QR", "CHOLESKY"] = Field(
        "auto", description="iSAM2 factorization; auto: Cholesky for a cone map without IMU bias states (3x "
        "faster with its dense landmark marginals), QR otherwise: IMU bias random walks, and a world alignment "
        "whose yaw two canyon fixes barely fix, make the information span many decades, where Cholesky meets "
        "negative pivots (IndeterminateLinearSystem) on a well-posed problem")
    keep_map_variables: bool = Field(True, description="landmarks and map offsets never leave the window (a cone seen a "
                                     "lap later closes the loop); they are a map's worth of variables, not a trajectory's")
    lidar_profile: LidarProfileName = Field(
        "realtime", description="the KISS-ICP settings the daemon registers with (graphloc.config.lidar_profiles): "
        "realtime bounds the cost of a sweep so the daemon keeps sensor rate; batch keeps sensors.lidar's as they are")
    defer_keyframe_work: bool = Field(
        True, description="frontends' heavy per-keyframe work (building lines: virtual scan, segments, matching) "
        "runs after the keyframe's pose is sent, in the estimator's idle time, and its factors join the next "
        "keyframe's update; false: before the pose, as in batch")
    covariance_every: int = Field(1, ge=1, description="marginal covariance of the newest pose every N keyframes")
    align_timeout_s: float = Field(30.0, gt=0.0, description="start unrotated if no GNSS course by then")
    gate_probability: Optional[float] = Field(0.999, gt=0.5, lt=1.0, description="online chi-square gate on fixes; None: off")
    gate_release_s: Optional[float] = Field(
        10.0, gt=0.0, description="when the online gate has refused every fix for this long (and at least 5), the "
        "estimate, not the fixes, is the likely outlier (a bad start, a smoother restart): the next fixes enter "
        "ungated (their robust kernel still applies) and the release is counted; None: never")
    gate_second_look: bool = Field(
        False, description="a fix the online gate refused is tested once more when half the lag has passed, against "
        "the smoothed estimate (as the batch gates), and re-enters if it passes. Off: on the simulated Helsinki "
        "drive it moved the causal outage error only from 4.10 to 4.01 m, and with the map offset known it let "
        "biased canyon fixes back in and the track diverged (0.80 -> 31.4 m; bench/bench_prior_causal.py)")
    silent_after_s: float = Field(
        1.0, gt=0.0, description="/health: a sensor is silent (degraded) once its newest message is older than this "
        "or 10 of its median intervals, whichever is longer, while the other sensors still arrive")
    behind_after_s: float = Field(
        1.0, gt=0.0, description="/health: the estimator is behind (degraded) when the oldest message waiting for it "
        "was received longer ago than this, or LiDAR scans were shed in the last 10 s")
    shutdown_drain_s: float = Field(
        10.0, ge=0.0, description="on SIGTERM/SIGINT: wait up to this long for the estimator to answer what it was "
        "sent, then write STATE/trajectory.tum and close the journal")
    prune_every: int = Field(50, ge=1, description="drop frontend history older than the window every N keyframes")
    estimator_nice: int = Field(
        5, ge=0, le=19, description="the estimator process runs this much nicer than the server: the server's "
        "receive, journal and IMU-rate answers then preempt its keyframe work when the two share a core "
        "(0: same priority)")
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
    foxglove_rate_hz: float = Field(
        10.0, gt=0.0, le=100.0, description="`serve --foxglove-port`: how often the view publishes the newest poses "
        "(a bounded rate read from the state the HTTP side reads, never a hook on the pose path)")
    foxglove_scene_every_s: float = Field(
        1.0, gt=0.0, description="`serve --foxglove-port`: the period of the slower layers (keyframe trajectory, "
        "rejections, fixes, local map, matched lines, cones); the estimator builds its snapshot in its idle time")
    foxglove_map_points: int = Field(40_000, ge=100, description="points in the view's local map, at most")
    foxglove_map_keyframes: int = Field(20, ge=1, description="newest keyframe clouds the view's local map is made of")
    foxglove_trajectory_poses: int = Field(
        500, ge=2, description="newest keyframe poses in the view's trajectory, sent every scene period (built on "
        "the server's event loop, so bounded; the whole run's are in /map and the MCAP export)")


def load_daemon_config(path: Optional[str | Path]) -> tuple[GraphlocConfig, OnlineConfig]:
    """GraphlocConfig and OnlineConfig from one YAML (the ``online:`` section is optional)."""
    if path is None:
        return GraphlocConfig(), OnlineConfig()
    p = Path(path)
    data = read_yaml_mapping(p)
    online = data.pop("online", None) or {}
    cfg = validate_section(GraphlocConfig, data, p)
    return cfg, validate_section(OnlineConfig, online, p, prefix="online.")

