"""Planar cone centre depth: the correction expected given a cluster's own returns, not the fixed pi/4.

A 533-column scanner (RPLidar A2) sees an 11 cm cone at 5-9 m as one or two returns; which one
depends on the beam phase. Averaged per detection, the per-return pi/4 depth put the centre
2.5-6 mm short there (the range-proportional bias behind the FSDS track's map scale error); the
depth integrated over the axis positions the returns allow leaves no bias at any range.
"""

from __future__ import annotations

import numpy as np
import pytest

from graphloc.config.landmarks import ConeGeometry, DetectionConfig
from graphloc.core.rejections import Rejections
from graphloc.landmarks.detection import detect_planar, expected_depth
from graphloc.types import LidarScan

CONE = ConeGeometry()
H = 0.18
RAD = float(CONE.radius_at(H))
COLUMNS = 533


def _scan(rng_m: float, phase: float) -> LidarScan:
    """Exact ray casting of one circle at (rng_m, 0) by a 533-column scanner whose beams are offset by
    ``phase`` of a step, plus three beams on a far wall behind (a real scan always shows neighbours)."""
    ang = -np.pi + 2 * np.pi * (np.arange(COLUMNS) + phase) / COLUMNS
    d = np.column_stack([np.cos(ang), np.sin(ang)])
    c = np.array([rng_m, 0.0])
    b = d @ c
    disc = b ** 2 - (c @ c - RAD ** 2)
    hit = (disc >= 0) & (b > 0)
    r = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
    wall = np.arange(COLUMNS) < 3
    r = np.where(wall & ~hit, 11.5, r)
    ok = np.isfinite(r)
    pts = np.column_stack([r[ok] * d[ok, 0], r[ok] * d[ok, 1], np.zeros(ok.sum())])
    return LidarScan(t=0.0, points=pts, ranges=r[ok], angles=ang[ok], origin="synthetic")


def _radial_errors(rng_m: float, n_phase: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """(detector's radial error, the fixed pi/4 rule's radial error) over evenly spread beam phases."""
    new, old = [], []
    for ph in (np.arange(n_phase) + 0.5) / n_phase:
        scan = _scan(rng_m, ph)
        dets = detect_planar(scan, DetectionConfig(), CONE, H, Rejections())
        near = [d for d in dets if abs(d.position[0] - rng_m) < 0.3]
        assert len(near) == 1
        new.append(near[0].position[0] - rng_m)
        cone_pts = scan.points[np.abs(scan.points[:, 0] - rng_m) < 0.3, :2]
        m = cone_pts.mean(axis=0)
        old.append(float(np.hypot(*m)) + np.pi / 4 * RAD - rng_m)
    return np.array(new), np.array(old)


@pytest.mark.parametrize("rng_m", [2.0, 4.0, 6.0, 7.0, 8.0, 9.0])
def test_planar_depth_unbiased_over_beam_phase(rng_m):
    new, old = _radial_errors(rng_m)
    assert abs(new.mean()) < 0.4e-3, (rng_m, new.mean())
    if 6.0 <= rng_m <= 8.0:  # where one or two returns alternate, the per-return pi/4 was mm short
        assert old.mean() < -2.0e-3, (rng_m, old.mean())


def test_expected_depth_limits():
    r = 0.05
    # one return, beams further apart than the cone: the axis can be anywhere within r -> pi/4 r
    assert expected_depth(np.array([0.01]), 0.2, r) == pytest.approx(np.pi / 4 * r, rel=1e-12)
    assert expected_depth(np.array([0.01]), None, r) == pytest.approx(np.pi / 4 * r, rel=1e-12)
    # one return with neighbours 6 cm away on both sides that missed: the axis is within 1 cm of it
    d = expected_depth(np.array([0.0]), 0.06, r)
    c = np.linspace(-0.01, 0.01, 20001)
    assert d == pytest.approx(np.mean(np.sqrt(r * r - c * c)), rel=1e-6)
    assert d > 0.99 * r
    # two returns 9 cm apart on a 10 cm wide cone lie near its edges: shallow
    assert expected_depth(np.array([-0.045, 0.045]), 0.09, r) < 0.45 * r
    # dense returns across the whole cone: the per-return average again
    y = np.arange(-0.0495, 0.05, 0.001)
    assert expected_depth(y, 0.001, r) == pytest.approx(np.pi / 4 * r, rel=5e-3)
    # returns wider than the cone (a bearing error): falls back to pi/4 r
    assert expected_depth(np.array([-0.06, 0.06]), 0.12, r) == pytest.approx(np.pi / 4 * r)
