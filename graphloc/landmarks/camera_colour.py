"""Cone colour from the camera: LiDAR candidates projected into the nearest frame, cut, classified, fused.

The KTH Formula Student pipeline: the LiDAR finds the cones, the camera only tells their colour. A
detection (body frame, at its own time) is carried by the odometry to the time of the nearest
camera frame (a sweep is stamped apart from the frame: at 11 m/s, 0.1 s is a metre), its cone
centre (half a cone height above the ground plane of the body frame, big or small by its size
verdict) projected through the frame's pinhole K and its mount, and the square window 1.4 cone
heights tall around it (the window the CNN was trained on, ``graphloc.sim.camera``) resampled to
the CNN's input size. All windows of one frame go through the network in one batched call.

Fusion: the camera's (blue, yellow, orange, none) becomes a distribution over the landmark classes
(orange split evenly between small and big: the camera tells colour, the LiDAR size; "none" spread
evenly: no colour evidence) and is multiplied with the intensity classifier's, as two independent
sensors' likelihoods (``colour.combine`` sums the same log-probabilities over sightings).

Candidates that cannot be cut are counted by reason: behind the camera, window not wholly inside
the image, window under ``min_window_px``, no frame within ``max_frame_dt_s``, no motion to carry
them to the frame, no intrinsics or mount.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from . import CLASSES
from .observation import Obs, log_probs

__all__ = ["project", "window_boxes", "cut_patches", "camera_to_classes", "fuse", "CameraColour", "WINDOW_HEIGHTS"]

WINDOW_HEIGHTS = 1.4  # window side in cone heights (graphloc.sim.camera.ConeCamera)


def project(K: np.ndarray, body_T_camera: np.ndarray, p_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (n, 2) and depth (n,) of body-frame points in a pinhole camera whose optical
    frame (z forward, x right, y down) sits at ``body_T_camera``. Pixel centres are at k + 0.5 (the
    CameraInfo convention of the simulator: principal point at width / 2)."""
    P = np.atleast_2d(np.asarray(p_body, dtype=np.float64))
    R, t = body_T_camera[:3, :3], body_T_camera[:3, 3]
    c = (P - t) @ R  # camera coordinates: R^T (p - t), row-wise
    z = c[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = K[0, 0] * c[:, 0] / zs + K[0, 1] * c[:, 1] / zs + K[0, 2]
    v = K[1, 1] * c[:, 1] / zs + K[1, 2]
    return np.column_stack([u, v]), z


def window_boxes(uv: np.ndarray, z: np.ndarray, heights: np.ndarray, fy: float) -> np.ndarray:
    """Square windows (n, 3): centre u, centre v, side in pixels, ``WINDOW_HEIGHTS`` cone heights tall."""
    side = WINDOW_HEIGHTS * np.asarray(heights, dtype=np.float64) * fy / np.where(z > 0, z, np.inf)
    return np.column_stack([uv, side])


def cut_patches(image: np.ndarray, boxes: np.ndarray, size: int) -> np.ndarray:
    """(n, 3, size, size) float32 torch tensor, RGB in [0, 1]: each window sampled bilinearly at ``size`` x ``size``
    pixel centres, one torch ``grid_sample`` call for all of them (the rays of ConeCamera's patches
    go through the same points of the window)."""
    import torch
    import torch.nn.functional as F

    n = len(boxes)
    # only the rows and columns the windows cover go to float (a whole 640x360 frame is 2.8 MB of float32)
    half = boxes[:, 2] / 2
    c0 = int(max(0, np.floor((boxes[:, 0] - half).min()) - 1))
    c1 = int(min(image.shape[1], np.ceil((boxes[:, 0] + half).max()) + 1))
    r0 = int(max(0, np.floor((boxes[:, 1] - half).min()) - 1))
    r1 = int(min(image.shape[0], np.ceil((boxes[:, 1] + half).max()) + 1))
    image = image[r0:r1, c0:c1]
    H, W = image.shape[:2]
    g = (np.arange(size) + 0.5) / size - 0.5
    u = boxes[:, 0, None] - c0 + g[None, :] * boxes[:, 2, None]  # (n, size) pixel coordinates in the cut
    v = boxes[:, 1, None] - r0 + g[None, :] * boxes[:, 2, None]
    gx = (2.0 * u / W - 1.0)[:, None, :].repeat(size, axis=1)  # align_corners=False: -1 is the left edge
    gy = (2.0 * v / H - 1.0)[:, :, None].repeat(size, axis=2)
    grid = torch.as_tensor(np.stack([gx, gy], axis=-1), dtype=torch.float32)
    img = torch.from_numpy(np.array(image, dtype=np.float32)).permute(2, 0, 1)[None] / 255.0
    out = F.grid_sample(img.expand(n, -1, -1, -1), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out


def camera_to_classes(p_cam: np.ndarray, camera_classes: Sequence[str]) -> np.ndarray:
    """(n, 4) camera probabilities -> (n, len(CLASSES)): orange split evenly over orange and big_orange,
    'none' spread evenly over all (it says nothing about which colour)."""
    p = np.atleast_2d(p_cam)
    ci = {c: a for a, c in enumerate(camera_classes)}
    out = np.zeros((len(p), len(CLASSES)))
    for a, c in enumerate(CLASSES):
        if c in ci:
            out[:, a] += p[:, ci[c]]
    if "orange" in ci and "big_orange" not in ci:
        out[:, CLASSES.index("orange")] = 0.5 * p[:, ci["orange"]]
        out[:, CLASSES.index("big_orange")] = 0.5 * p[:, ci["orange"]]
    if "none" in ci:
        out += p[:, ci["none"], None] / len(CLASSES)
    return out / out.sum(axis=1, keepdims=True)


def fuse(p_lidar: Optional[np.ndarray], p_camera: np.ndarray) -> np.ndarray:
    """Product of the two sensors' distributions, renormalised; the camera's alone when the LiDAR has none."""
    if p_lidar is None:
        return p_camera
    p = np.asarray(p_lidar, dtype=np.float64) * p_camera
    s = p.sum()
    return p / s if s > 0 else p_camera


@dataclass
class _Frame:
    t: float
    image: np.ndarray
    K: np.ndarray
    body_T_camera: np.ndarray


MotionMany = Callable[[float, Sequence[float]], list]


class CameraColour:
    """Buffers camera frames and colours LiDAR detections with the CNN, fused with what they carry."""

    def __init__(self, classifier, cone_height: float, big_cone_height: Optional[float], mount: Optional[np.ndarray],
                 max_frame_dt_s: float, min_window_px: float, min_confidence: float, keep_s: float = 2.0) -> None:
        self.clf = classifier
        self.classes = tuple(classifier.meta.get("classes", ("blue", "yellow", "orange", "none")))
        self.size = classifier.size
        self.h_small = cone_height
        self.h_big = big_cone_height if big_cone_height is not None else cone_height
        self.mount = mount
        self.max_dt = max_frame_dt_s
        self.min_px = min_window_px
        self.min_confidence = min_confidence
        self.keep_s = keep_s
        self.frames: deque[_Frame] = deque()
        self.counts: Counter = Counter()

    def push(self, msg) -> bool:
        """Keep a frame (CameraFrame); False (counted) when it cannot be projected into."""
        img = np.asarray(msg.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
            self.counts["frame_bad_image"] += 1
            return False
        if msg.K is None:
            self.counts["frame_no_intrinsics"] += 1
            return False
        M = self.mount if self.mount is not None else msg.body_T_camera
        if M is None:
            self.counts["frame_no_mount"] += 1
            return False
        if self.frames and msg.t <= self.frames[-1].t:
            self.counts["frame_out_of_order"] += 1
            return False
        self.frames.append(_Frame(float(msg.t), img, np.asarray(msg.K, dtype=np.float64), np.asarray(M, dtype=np.float64)))
        self.counts["frames"] += 1
        self.forget_before(float(msg.t))  # bounded even when no detection ever asks (keep_s of frames)
        return True

    def forget_before(self, t: float) -> None:
        """Drop frames more than ``keep_s`` before ``t``: detections wait at most a keyframe step or two."""
        while self.frames and self.frames[0].t < t - self.keep_s:
            self.frames.popleft()

    def _nearest(self, t: float) -> Optional[int]:
        ts = [f.t for f in self.frames]
        k = bisect.bisect_left(ts, t)
        best = min((c for c in (k - 1, k) if 0 <= c < len(ts)), key=lambda c: abs(ts[c] - t), default=None)
        return best if best is not None and abs(ts[best] - t) <= self.max_dt else None

    def colour(self, obs: Sequence[Obs], motion_many: Optional[MotionMany]) -> None:
        """Fuse the camera's colour into each detection of ``obs`` (in place: probs and logp) that a frame
        near its time shows; the others keep their LiDAR colour and are counted by reason."""
        by_frame: dict[int, list[Obs]] = {}
        for o in obs:
            f = self._nearest(o.t)
            if f is None:
                self.counts["no_frame_near"] += 1
                continue
            by_frame.setdefault(f, []).append(o)
        for f, group in by_frame.items():
            self._colour_frame(self.frames[f], group, motion_many)

    def _colour_frame(self, fr: _Frame, group: list[Obs], motion_many: Optional[MotionMany]) -> None:
        if motion_many is None:
            self.counts["no_motion_to_frame"] += len(group)
            return
        ts = sorted({o.t for o in group} | {fr.t})
        T = motion_many(ts[0], ts)
        at = dict(zip(ts, T))
        if at.get(fr.t) is None:
            self.counts["no_motion_to_frame"] += len(group)
            return
        frame_T_ref = at[fr.t].inverse()
        keep, P, H = [], [], []
        for o in group:
            Ti = at.get(o.t)
            if Ti is None:
                self.counts["no_motion_to_frame"] += 1
                continue
            h = self.h_big if o.size == "big" else self.h_small
            c = np.array([o.p[0], o.p[1], 0.5 * h])  # the cone's centre: on the body frame's ground plane
            P.append(np.asarray(frame_T_ref.compose(Ti).transformFrom(c), dtype=np.float64))
            H.append(h)
            keep.append(o)
        if not keep:
            return
        uv, z = project(fr.K, fr.body_T_camera, np.array(P))
        boxes = window_boxes(uv, z, np.array(H), fr.K[1, 1])
        Hh, Ww = fr.image.shape[:2]
        half = boxes[:, 2] / 2
        behind = z <= 0.3
        inside = (~behind & (boxes[:, 0] - half >= 0) & (boxes[:, 0] + half <= Ww)
                  & (boxes[:, 1] - half >= 0) & (boxes[:, 1] + half <= Hh))
        small = inside & (boxes[:, 2] < self.min_px)
        self.counts["behind_camera"] += int(behind.sum())
        self.counts["outside_image"] += int((~behind & ~inside).sum())
        self.counts["too_small"] += int(small.sum())
        use = np.where(inside & ~small)[0]
        if not len(use):
            return
        x = cut_patches(fr.image, boxes[use], self.size)
        pc = self.clf.predict_tensor(x)
        q = camera_to_classes(pc, self.classes)
        colours = [a for a, c in enumerate(self.classes) if c != "none"]
        sure = pc[:, colours].max(axis=1) >= self.min_confidence  # a colour, not "none" or a toss-up
        for a, row, ok in zip(use, q, sure):
            o = keep[a]
            if not ok:
                self.counts["unsure"] += 1
                continue
            o.probs = fuse(o.probs, row)
            o.logp = log_probs([o.probs])[0]
            self.counts["coloured"] += 1
