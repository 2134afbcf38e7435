"""Spinning LiDAR (3D and planar 2D): one sweep is one ray cast, each column from its own pose.

A real sensor fires column after column while the car moves, so a sweep is not a snapshot: every
column here is cast from the sensor pose at its own firing time (``Drive.sensor_poses`` at the
column times) and its points are reported in the sensor frame *of that instant*, which is exactly
the motion distortion a deskewing front end must undo. Per point: range noise (constant plus
proportional), random dropouts, lost weak returns beyond half the maximum range, and an intensity
from the material's reflectivity and the incidence angle (what a calibrated channel reports).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config.sim import LidarConfig

__all__ = ["LidarSweep", "LidarModel"]


@dataclass
class LidarSweep:
    """Returns of one sweep in the sensor frame; ``t_offset`` seconds after ``stamp`` (sweep start)."""

    stamp: float
    points: np.ndarray  # (N, 3) float64, sensor frame at each point's own time
    intensity: np.ndarray  # (N,) 0..255
    t_offset: np.ndarray  # (N,) s
    ring: np.ndarray  # (N,) beam index
    column: np.ndarray  # (N,) column index
    true_range: np.ndarray  # (N,) noise-free range along the same ray (for tests and evaluation)
    material: np.ndarray  # (N,) material code of what was hit
    obj: np.ndarray  # (N,) object id of what was hit
    ranges_2d: np.ndarray | None = None  # planar sensors: range per column (inf = no return)


class LidarModel:
    """Beam pattern and range model of one sensor (a :class:`LidarConfig`)."""

    def __init__(self, cfg: LidarConfig) -> None:
        self.cfg = cfg
        self.elev = cfg.beam_elevations_rad()
        c = cfg.columns
        self.azimuth = -np.pi + 2 * np.pi * np.arange(c) / c  # counter-clockwise from behind
        ce, se = np.cos(self.elev), np.sin(self.elev)
        ca, sa = np.cos(self.azimuth), np.sin(self.azimuth)
        # directions (columns, beams, 3) in the sensor frame
        self.dirs = np.stack([ca[:, None] * ce[None, :], sa[:, None] * ce[None, :],
                              np.broadcast_to(se[None, :], (c, len(self.elev)))], axis=-1)
        self.period = 1.0 / cfg.rate_hz
        self.column_dt = self.period / c

    @property
    def rays_per_sweep(self) -> int:
        return int(self.dirs.shape[0] * self.dirs.shape[1])

    def sweep(self, world, poses_fn, t_start: float, rng: np.random.Generator, noise: bool = True) -> LidarSweep:
        """Simulate the sweep that starts at ``t_start``; ``poses_fn(times) -> (N, 4, 4)`` world_T_sensor."""
        cfg = self.cfg
        C, B = self.dirs.shape[:2]
        tc = t_start + np.arange(C) * self.column_dt
        T = poses_fn(tc)  # (C, 4, 4)
        dw = np.einsum("cij,cbj->cbi", T[:, :3, :3], self.dirs).reshape(-1, 3)
        org = np.repeat(T[:, :3, 3], B, axis=0)
        hits = world.cast(org, dw)
        r_true = hits.t
        col = np.repeat(np.arange(C), B)
        ring = np.tile(np.arange(B), C)
        refl = world.reflectivity(hits.material)
        cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, dw))
        ok = np.isfinite(r_true) & (r_true >= cfg.min_range) & (r_true <= cfg.max_range)
        r = r_true.copy()
        if noise:
            sig = cfg.range_noise_sigma + cfg.range_noise_rel * np.where(ok, r_true, 0.0)
            r = r + rng.standard_normal(len(r)) * sig
            ok &= rng.random(len(r)) >= cfg.dropout_prob
            ok &= ~((refl * cos_inc < cfg.low_reflectivity_dropout) & (r_true > 0.5 * cfg.max_range))
        inten = 255.0 * refl * np.sqrt(cos_inc)
        if noise and cfg.intensity_noise_sigma > 0:
            inten = inten + rng.standard_normal(len(inten)) * cfg.intensity_noise_sigma
        inten = np.clip(inten, 0.0, 255.0)
        d_s = self.dirs.reshape(-1, 3)
        pts = d_s[ok] * r[ok, None]
        ranges_2d = None
        if cfg.planar:
            ranges_2d = np.full(C * B, np.inf)
            ranges_2d[ok] = r[ok]
            ranges_2d = ranges_2d.reshape(C, B)[:, 0]
        return LidarSweep(
            stamp=t_start, points=pts, intensity=inten[ok], t_offset=(col[ok] * self.column_dt),
            ring=ring[ok], column=col[ok], true_range=r_true[ok], material=hits.material[ok], obj=hits.obj[ok],
            ranges_2d=ranges_2d,
        )
