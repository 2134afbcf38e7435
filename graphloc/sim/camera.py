"""Pinhole camera patches of visible cones, for a colour classifier.

Rendered simply but honestly: for each cone in view, the square image window around it (1.4 cone
heights tall, so the patch shows ground and sky around it) is resampled to ``patch_size`` pixels and
every pixel is one ray through that window's pixel grid into the same scene the LiDAR sees. A ray
takes the colour of the material it hits (the cone's body and stripe bands, the ground) shaded by a
sun direction, or the sky; a cone behind another shows the occluder, as a real crop would. Patches
of one frame are tiled left to right into one RGB image; the labels (cone id, tag, pixel box,
distance) go beside the bag in JSON.
"""

from __future__ import annotations

import numpy as np

from ..config.sim import CameraConfig

__all__ = ["ConeCamera"]

# optical frame (z forward, x right, y down) from the camera body frame (x forward, y left, z up)
_BODY_T_OPT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class ConeCamera:
    def __init__(self, cfg: CameraConfig, world, cone_xyz: np.ndarray, cone_tags: np.ndarray, cone_heights: np.ndarray,
                 rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.world = world
        self.xyz = cone_xyz
        self.tags = cone_tags
        self.h = cone_heights
        self.rng = rng
        s = np.asarray(cfg.sun_direction, dtype=np.float64)
        self.sun = s / np.linalg.norm(s)
        self.skipped_small = 0

    def __call__(self, t: float, world_T_cam: np.ndarray):
        cfg = self.cfg
        R = world_T_cam[:3, :3] @ _BODY_T_OPT  # world_R_optical
        p = world_T_cam[:3, 3]
        centre = self.xyz + np.column_stack([np.zeros((len(self.xyz), 2)), 0.5 * self.h])
        c_opt = (centre - p) @ R  # optical coordinates
        z = c_opt[:, 2]
        ok = (z > 0.5) & (z < cfg.max_range)
        u = cfg.fx * c_opt[:, 0] / np.where(ok, z, 1) + cfg.width / 2
        v = cfg.fy * c_opt[:, 1] / np.where(ok, z, 1) + cfg.height / 2
        side = 1.4 * self.h * cfg.fy / np.where(ok, z, 1)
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
        D = np.vstack(rays_d)
        hits = self.world.cast(np.broadcast_to(p, D.shape), D)
        col = self.world.colour(hits.material)
        nrm = hits.normal * np.sign(-np.einsum("ij,ij->i", hits.normal, D))[:, None]
        shade = 0.35 + 0.65 * np.clip(nrm @ self.sun, 0.0, 1.0)
        sky = np.array([150.0, 185.0, 230.0])
        rgb = np.where(hits.hit[:, None], col * shade[:, None], sky)
        if cfg.pixel_noise_sigma > 0:
            rgb = rgb + self.rng.standard_normal(rgb.shape) * cfg.pixel_noise_sigma
        rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8).reshape(len(idx), n, n, 3)
        tiled = np.concatenate(list(rgb), axis=1)  # (n, n * k, 3)
        labels = [{"cone": int(i), "tag": str(self.tags[i]), "column": k * n,
                   "bbox_px": [float(u[i] - side[i] / 2), float(v[i] - side[i] / 2), float(side[i]), float(side[i])],
                   "distance_m": float(z[i])} for k, i in enumerate(idx)]
        return tiled, labels
