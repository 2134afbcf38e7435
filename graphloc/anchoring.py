"""One initialisation for both drivers: put the dead-reckoned start into the world and fix the gauge.

The batch pipeline does it once after the whole stream; the daemon once, as soon as the world
anchor (GNSS) can give a heading. Both call these functions, so the two agree on what "tied to the
world" means and with which prior (the sigmas live in ``SmootherConfig``):

* anchored (absolute positions tie the world): a loose prior on the first pose, only to keep the
  system determined; its yaw is free unless a frontend constrains heading by itself, and its height
  is held when fix altitude is not used;
* not anchored: the odometry frame is the world, pinned at the first pose; an AHRS, when there is
  one, sets the attitude loosely instead.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import gtsam
import numpy as np

from .config import GraphlocConfig
from .frontend.base import WorldAnchor
from .graph import noise
from .graph.pose_graph import PoseGraph, V, X

if TYPE_CHECKING:  # pragma: no cover
    from .estimator import GraphBuilder

__all__ = ["gauge_prior_sigmas", "apply_world_transform", "add_gauge_prior", "anchor_batch", "seed_from_fixes",
           "gyro_heading_seed"]


def gauge_prior_sigmas(cfg: GraphlocConfig, anchored: bool, absolute_yaw: bool, ahrs_attitude: bool,
                       vertical: str = "full") -> list[float]:
    """Sigmas (roll, pitch, yaw, x, y, z) of the prior that fixes the gauge at the start."""
    sc = cfg.smoother
    if anchored:
        sig = list(sc.anchored_prior_sigmas)
        if absolute_yaw:
            sig[2] = sc.absolute_yaw_prior_sigma
        if vertical == "off":
            sig[5] = sc.unanchored_height_sigma  # no fix altitude: the start height (the datum's) is the only anchor
        return sig
    sig = [sc.prior_sigma_rot] * 3 + [sc.prior_sigma_trans] * 3
    if ahrs_attitude:  # the AHRS sets the attitude
        sig[:3] = [sc.attitude_prior_sigma, sc.attitude_prior_sigma,
                   sc.absolute_yaw_prior_sigma if absolute_yaw else sc.prior_sigma_rot]
    return sig


def apply_world_transform(pg: PoseGraph, T: gtsam.Pose3) -> None:
    """Move every pose (and velocity) of the graph by world_T_odom ``T``."""
    for k in range(len(pg)):
        if pg.values.exists(X(k)):
            pg.values.update(X(k), T.compose(pg.pose(k)))
        if pg.has_nav_states and pg.values.exists(V(k)):
            pg.values.update(V(k), T.rotation().rotate(pg.values.atVector(V(k))))


def add_gauge_prior(pg: PoseGraph, cfg: GraphlocConfig, i: int, pose: gtsam.Pose3, sigmas) -> None:
    """The pose prior on X(i), and with IMU states a velocity prior on V(i)."""
    pg.add(gtsam.PriorFactorPose3(X(i), pose, noise.from_sigmas(list(sigmas))), "prior")
    if pg.has_nav_states:
        pg.add(gtsam.PriorFactorVector(V(i), pg.values.atVector(V(i)),
                                       noise.from_sigmas([cfg.sensors.imu.velocity_prior_sigma] * 3)), "prior")


def _ahrs_attitude(builder: "GraphBuilder") -> bool:
    return bool(builder.pg.times) and builder._orientation(builder.pg.times[0]) is not None


def anchor_batch(builder: "GraphBuilder") -> None:
    """The batch pipeline's initialisation: align the whole dead-reckoned run, then the gauge prior on X(0)."""
    pg, cfg = builder.pg, builder.cfg
    anchor = builder.world_anchor()
    has_relative = builder.hints.motion is not None
    absolute_yaw = builder.absolute_yaw()
    anchored = anchor is not None and len(anchor.attached()) >= 2
    if anchored and has_relative:
        T = anchor.initial_alignment(pg, rotate=not absolute_yaw)
        if T is not None:
            apply_world_transform(pg, T)
    elif anchored:
        seed_from_fixes(builder, anchor)
    sig = gauge_prior_sigmas(cfg, anchored, absolute_yaw, _ahrs_attitude(builder),
                             anchor.vertical if anchor is not None else "full")
    add_gauge_prior(pg, cfg, 0, pg.pose(0), sig)


def seed_from_fixes(builder: "GraphBuilder", anchor: WorldAnchor) -> None:
    """With no odometry, seed positions, headings and velocities from the fixes themselves."""
    pg = builder.pg
    fx = anchor.attached()
    tf = np.array([f.t for f in fx])
    pf = np.stack([f.enu for f in fx])
    t = np.asarray(pg.times)
    # a smooth curve through the fixes: its velocity agrees with the IMU far better than
    # piecewise-linear interpolation, whose velocity jumps at every fix
    from scipy.interpolate import make_smoothing_spline

    if len(tf) >= 5:
        splines = [make_smoothing_spline(tf, pf[:, k]) for k in range(3)]
        tc = np.clip(t, tf[0], tf[-1])
        pos = np.column_stack([sp(tc) for sp in splines])
        vel = np.column_stack([sp.derivative()(tc) for sp in splines])
    else:
        pos = np.column_stack([np.interp(t, tf, pf[:, k]) for k in range(3)])
        vel = np.gradient(pos, t, axis=0) if len(t) > 1 else np.zeros_like(pos)
    gyro_seed = gyro_heading_seed(builder, t, vel)
    absolute_yaw = builder.absolute_yaw()
    for i in range(len(pg)):
        R_ahrs = builder._orientation(t[i])
        if R_ahrs is not None and absolute_yaw:
            R = gtsam.Rot3(R_ahrs)
        elif gyro_seed is not None:
            R = gyro_seed[i]
        else:
            v = vel[i]
            R = gtsam.Rot3.Yaw(float(np.arctan2(v[1], v[0]))) if np.linalg.norm(v[:2]) > 0.5 else (
                pg.pose(i - 1).rotation() if i else gtsam.Rot3())
        pg.values.update(X(i), gtsam.Pose3(R, gtsam.Point3(*pos[i])))
        if pg.has_nav_states:
            pg.values.update(V(i), vel[i])


def gyro_heading_seed(builder: "GraphBuilder", t: np.ndarray, vel: np.ndarray, window_s: float = 30.0,
                      min_speed: float = 2.0) -> Optional[list]:
    """world_R_body per keyframe: the gyro's chained rotation, turned onto the GNSS course.

    Headings taken from the fixes' velocity alone flip at walking pace (the velocity of a noisy
    track points anywhere), and the gyro then sees half-turns between keyframes a fifth of a
    second apart: LM starts a billion error units away and stops at its iteration cap with the
    yaw still drifting (simulated canyon drive: 60 deg at the median). The gyro's rotation is
    good over seconds and drifts slowly with its bias; the course is good only when moving.
    So: chain the gyro, and at each keyframe rotate the chain about z by the speed-weighted
    circular mean of (course - chained yaw) over the fast keyframes within ``window_s``.
    """
    rotation = builder.hints.rotation
    if rotation is None or len(t) < 2:
        return None
    chain = [gtsam.Rot3()]
    for i in range(1, len(t)):
        dR = rotation(float(t[i - 1]), float(t[i]))
        chain.append(chain[-1].compose(dR) if dR is not None else chain[-1])
    yaw_chain = np.array([R.yaw() for R in chain])
    speed = np.linalg.norm(vel[:, :2], axis=1)
    fast = speed > min_speed
    if fast.sum() < 3:
        return None
    d = np.arctan2(vel[:, 1], vel[:, 0]) - yaw_chain
    w = np.where(fast, speed, 0.0)
    c, s = w * np.cos(d), w * np.sin(d)
    # windowed sums by cumulative sums over time
    cc, cs, cw = (np.concatenate([[0.0], np.cumsum(x)]) for x in (c, s, w))
    lo = np.searchsorted(t, t - window_s, side="left")
    hi = np.searchsorted(t, t + window_s, side="right")
    out = []
    last = None
    for i in range(len(t)):
        wsum = cw[hi[i]] - cw[lo[i]]
        if wsum > 0:
            last = float(np.arctan2(cs[hi[i]] - cs[lo[i]], cc[hi[i]] - cc[lo[i]]))
        off = last if last is not None else float(np.arctan2(s[fast].sum(), c[fast].sum()))
        out.append(gtsam.Rot3.Yaw(off).compose(chain[i]))
    return out
