"""The cone track's camera: full pinhole frames (:class:`TrackCamera`) and patches of visible cones.

Rendered simply but honestly: for each cone in view, the square image window around it (1.4 cone
heights tall, so the patch shows ground and sky around it) is resampled to ``patch_size`` pixels and
every pixel is one ray through that window's pixel grid into the same scene the LiDAR sees. A ray
takes the colour of the material it hits (the cone's body and stripe bands, the ground) shaded by a
sun direction, or the sky; a cone behind another shows the occluder, as a real crop would. Patches
of one frame are tiled left to right into one RGB image; the labels (cone id, tag, pixel box,
distance) go beside the bag in JSON. Those patches are centred on the true cones, so they are for
training and scoring only; an estimator reads the full frames and cuts its own windows around what
its LiDAR found (graphloc.landmarks.camera_colour).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config.sim import CameraConfig

__all__ = ["ConeCamera", "TrackCamera", "CameraShot", "intrinsics", "optical_mount"]

# optical frame (z forward, x right, y down) from the camera body frame (x forward, y left, z up)
_BODY_T_OPT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_SKY = np.array([150.0, 185.0, 230.0])


def optical_mount(body_T_camera: np.ndarray) -> np.ndarray:
    """body_T_optical of a camera mounted at ``body_T_camera`` (camera body frame: x forward)."""
    out = np.array(body_T_camera, dtype=np.float64)
    out[:3, :3] = out[:3, :3] @ _BODY_T_OPT
    return out


class _CameraScene:
    """What both cameras share: the scene, the cones, the sun, and where each cone centre falls in the image."""

    def __init__(self, cfg: CameraConfig, world, cone_xyz: np.ndarray, cone_heights: np.ndarray,
                 rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.world = world
        self.xyz = cone_xyz
        self.h = cone_heights
        self.rng = rng
        s = np.asarray(cfg.sun_direction, dtype=np.float64)
        self.sun = s / np.linalg.norm(s)

    def _view(self, world_T_cam: np.ndarray):
        """world_R_optical, the camera position, and each cone centre's pixel (u, v), depth z and window side
        (px, 1.4 cone heights); ``ok``: in front of the camera and within max_range (u, v, side only valid there)."""
        cfg = self.cfg
        R = world_T_cam[:3, :3] @ _BODY_T_OPT  # world_R_optical
        p = world_T_cam[:3, 3]
        centre = self.xyz + np.column_stack([np.zeros((len(self.xyz), 2)), 0.5 * self.h])
        c_opt = (centre - p) @ R  # optical coordinates
        z = c_opt[:, 2]
        ok = (z > 0.5) & (z < cfg.max_range)
        zs = np.where(ok, z, 1.0)
        u = cfg.fx * c_opt[:, 0] / zs + cfg.width / 2
        v = cfg.fy * c_opt[:, 1] / zs + cfg.height / 2
        side = 1.4 * self.h * cfg.fy / zs
        return R, p, u, v, z, side, ok

    def _cast(self, p: np.ndarray, D: np.ndarray) -> np.ndarray:
        """(n, 3) float RGB of rays ``D`` from ``p``: the material hit, shaded by the sun, or the sky."""
        hits = self.world.cast(np.broadcast_to(p, D.shape), D)
        col = self.world.colour(hits.material)
        nrm = hits.normal * np.sign(-np.einsum("ij,ij->i", hits.normal, D))[:, None]
        shade = 0.35 + 0.65 * np.clip(nrm @ self.sun, 0.0, 1.0)
        return np.where(hits.hit[:, None], col * shade[:, None], _SKY)


class ConeCamera(_CameraScene):
    def __init__(self, cfg: CameraConfig, world, cone_xyz: np.ndarray, cone_tags: np.ndarray, cone_heights: np.ndarray,
                 rng: np.random.Generator) -> None:
        super().__init__(cfg, world, cone_xyz, cone_heights, rng)
        self.tags = cone_tags
        self.skipped_small = 0

    def __call__(self, t: float, world_T_cam: np.ndarray):
        cfg = self.cfg
        R, p, u, v, z, side, ok = self._view(world_T_cam)
        ok &= (u - side / 2 >= 0) & (u + side / 2 < cfg.width) & (v - side / 2 >= 0) & (v + side / 2 < cfg.height)
        small = ok & (side < 8)
        self.skipped_small += int(small.sum())
        idx = np.where(ok & ~small)[0]
        if not len(idx):
            return None, []
        n = cfg.patch_size
        g = (np.arange(n) + 0.5) / n - 0.5  # patch pixel centres in window units
        GU, GV = np.meshgrid(g, g, indexing="xy")
        rays_d = []
        for i in idx:
            pu = u[i] + GU.ravel() * side[i]
            pv = v[i] + GV.ravel() * side[i]
            d_opt = np.column_stack([(pu - cfg.width / 2) / cfg.fx, (pv - cfg.height / 2) / cfg.fy, np.ones(n * n)])
            d = d_opt @ R.T
            rays_d.append(d / np.linalg.norm(d, axis=1, keepdims=True))
        rgb = self._cast(p, np.vstack(rays_d))
        if cfg.pixel_noise_sigma > 0:
            rgb = rgb + self.rng.standard_normal(rgb.shape) * cfg.pixel_noise_sigma
        rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8).reshape(len(idx), n, n, 3)
        tiled = np.concatenate(list(rgb), axis=1)  # (n, n * k, 3)
        labels = [{"cone": int(i), "tag": str(self.tags[i]), "column": k * n,
                   "bbox_px": [float(u[i] - side[i] / 2), float(v[i] - side[i] / 2), float(side[i]), float(side[i])],
                   "distance_m": float(z[i])} for k, i in enumerate(idx)]
        return tiled, labels


@dataclass
class CameraShot:
    """What one camera trigger produces: the full pinhole frame (what an estimator may read), the
    strip of true-cone patches and their labels (training and scoring only: centred on the truth)."""

    frame: np.ndarray
    strip: Optional[np.ndarray]
    labels: list


def intrinsics(cfg: CameraConfig) -> np.ndarray:
    """K of the simulated pinhole: principal point at the image centre, no skew, no distortion."""
    return np.array([[cfg.fx, 0.0, cfg.width / 2], [0.0, cfg.fy, cfg.height / 2], [0.0, 0.0, 1.0]])


class TrackCamera(_CameraScene):
    """Full frames of the cone track at CameraConfig's size, plus the patch strip of :class:`ConeCamera`.

    Why not ray-cast every pixel: a 640x360 frame is 230k rays, 30 ms of Embree a frame, and almost
    all of them hit flat tarmac or nothing. The background is the ground plane under the camera
    (the terrain's height there) shaded like the cast ground, and the sky above the horizon, both per
    pixel in numpy; only the window around each cone in view (the same 1.4-cone-height square) is
    ray-cast at full resolution and pasted at its pixels, so cones, their stripes, their shadowless
    shading and any occlusion between cones come from the same scene the LiDAR sees.
    """

    def __init__(self, cfg: CameraConfig, world, cone_xyz: np.ndarray, cone_tags: np.ndarray, cone_heights: np.ndarray,
                 ground_height, rng: np.random.Generator, strip: bool = True) -> None:
        super().__init__(cfg, world, cone_xyz, cone_heights, rng)
        self.ground_height = ground_height
        self.patches = ConeCamera(cfg, world, cone_xyz, cone_tags, cone_heights, rng) if strip else None
        from .meshes import material

        # the background's ground colour: the cast ground's shading with its normal straight up
        self._ground_rgb = world.colour(np.array([material("asphalt")]))[0] * (0.35 + 0.65 * max(self.sun[2], 0.0))
        u, v = np.meshgrid(np.arange(cfg.width) + 0.5, np.arange(cfg.height) + 0.5, indexing="xy")
        d = np.stack([(u - cfg.width / 2) / cfg.fx, (v - cfg.height / 2) / cfg.fy, np.ones_like(u)], axis=-1)
        self._rays_opt = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        self.K = intrinsics(cfg)
        self.cone_windows = 0

    @property
    def skipped_small(self) -> int:
        return self.patches.skipped_small if self.patches is not None else 0

    def __call__(self, t: float, world_T_cam: np.ndarray) -> CameraShot:
        strip, labels = self.patches(t, world_T_cam) if self.patches is not None else (None, [])
        return CameraShot(self.frame(world_T_cam), strip, labels)

    def frame(self, world_T_cam: np.ndarray) -> np.ndarray:
        """The (height, width, 3) uint8 RGB image seen from ``world_T_cam`` (camera body frame: x forward)."""
        cfg = self.cfg
        R, p, u, v, _, side, ok = self._view(world_T_cam)
        D = self._rays_opt @ R.T
        zg = float(np.asarray(self.ground_height(p[None, :2])).reshape(-1)[0])
        down = D[:, 2] < -1e-6
        s = np.where(down, (zg - p[2]) / np.where(down, D[:, 2], -1.0), np.inf)
        ground = down & (s < 500.0)
        rgb = np.where(ground[:, None], self._ground_rgb, _SKY).reshape(cfg.height, cfg.width, 3)
        # windows around the cones in view, ray-cast at full resolution
        half = side / 2
        ok &= (u + half > 0) & (u - half < cfg.width) & (v + half > 0) & (v - half < cfg.height)
        mask = np.zeros((cfg.height, cfg.width), dtype=bool)
        for i in np.where(ok)[0]:
            c0, c1 = int(max(0, np.floor(u[i] - half[i]))), int(min(cfg.width, np.ceil(u[i] + half[i])))
            r0, r1 = int(max(0, np.floor(v[i] - half[i]))), int(min(cfg.height, np.ceil(v[i] + half[i])))
            mask[r0:r1, c0:c1] = True
        self.cone_windows += int(ok.sum())
        flat = mask.ravel()
        if flat.any():
            rgb.reshape(-1, 3)[flat] = self._cast(p, D[flat])
        if cfg.pixel_noise_sigma > 0:
            rgb = rgb + self.rng.standard_normal(rgb.shape, dtype=np.float32) * cfg.pixel_noise_sigma
        return np.clip(np.round(rgb), 0, 255).astype(np.uint8)
