"""GTSAM's KITTI GPS + IMU example data (``KittiEquivBiasedImu.txt`` + ``KittiGps_converted.txt``).

A real KITTI drive's OXTS IMU at 100 Hz and its GPS already converted to a local metric frame;
shipped inside the gtsam wheel (``gtsam/Data``). The GPS is position-only in a local frame, so it
becomes ``LocalPositionFix`` messages; the metadata file gives the IMU noise model.
"""

from __future__ import annotations

import heapq
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.rejections import LogReadError
from ..types import ImuSample, LocalPositionFix, Stamped
from .source import LogSource, register_source

__all__ = ["GtsamKittiSource", "read_imu_metadata"]

IMU_NAME = "KittiEquivBiasedImu.txt"
GPS_NAME = "KittiGps_converted.txt"
META_NAME = "KittiEquivBiasedImu_metadata.txt"


def read_imu_metadata(path: Path) -> dict[str, float]:
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) < 2 or len(lines[0]) != len(lines[1]):
        raise LogReadError(path, "expected a header row and one value row of equal length")
    try:
        return {k: float(v) for k, v in zip(lines[0], lines[1])}
    except ValueError as exc:
        raise LogReadError(path, f"not a number ({exc})", record="line 2") from exc


@register_source("gtsam_kitti")
class GtsamKittiSource(LogSource):
    """``path`` is the folder holding the files (or the IMU file itself)."""

    clock = "kitti_gps_seconds"

    def __init__(self, path: str | Path, gps_sigma_m: float = 0.26) -> None:
        super().__init__(path)
        folder = self.path if self.path.is_dir() else self.path.parent
        self.imu_path, self.gps_path, self.meta_path = folder / IMU_NAME, folder / GPS_NAME, folder / META_NAME
        for p in (self.imu_path, self.gps_path):
            if not p.exists():
                raise LogReadError(p, "missing: the GTSAM KITTI example needs both the IMU and the GPS file")
        self.metadata = read_imu_metadata(self.meta_path) if self.meta_path.exists() else {}
        self.gps_sigma_m = float(gps_sigma_m)

    @classmethod
    def can_open(cls, path: Path) -> bool:
        folder = path if path.is_dir() else path.parent
        return (folder / IMU_NAME).exists() and (folder / GPS_NAME).exists() and (path.is_dir() or path.name == IMU_NAME)

    def _rows(self, path: Path, ncols: int, delim=None) -> Iterator[tuple[int, list[float]]]:
        with path.open() as fh:
            next(fh, None)  # header
            for lineno, line in enumerate(fh, 2):
                parts = line.strip().split(delim) if line.strip() else []
                if not parts:
                    continue
                if len(parts) != ncols:
                    self.rejections.add("wrong_field_count", f"{path.name}:{lineno}")
                    continue
                try:
                    vals = [float(x) for x in parts]
                except ValueError:
                    self.rejections.add("non_numeric", f"{path.name}:{lineno}")
                    continue
                if not np.all(np.isfinite(vals)):
                    self.rejections.add("non_finite", f"{path.name}:{lineno}")
                    continue
                yield lineno, vals

    def _imu(self) -> Iterator[Stamped]:
        for lineno, v in self._rows(self.imu_path, 8):
            yield ImuSample(t=v[0], frame_id="imu", origin=f"{self.imu_path.name}:{lineno}",
                            accel=np.array(v[2:5]), gyro=np.array(v[5:8]))

    def _gps(self) -> Iterator[Stamped]:
        cov = np.eye(3) * self.gps_sigma_m**2
        for lineno, v in self._rows(self.gps_path, 4, ","):
            yield LocalPositionFix(t=v[0], frame_id="world", origin=f"{self.gps_path.name}:{lineno}",
                                   position=np.array(v[1:4]), covariance=cov)

    def _messages(self) -> Iterator[Stamped]:
        # GPS before IMU at equal stamps, so a keyframe made on the IMU sample sees the fix
        yield from heapq.merge(self._gps(), self._imu(), key=lambda m: (m.t, 0 if m.kind == "gnss" else 1))
