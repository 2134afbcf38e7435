"""ATE over a GNSS outage (graphloc.lines.evaluation): the window from arc length, errors unaligned."""

import numpy as np
import pytest

from graphloc.lines.evaluation import outage_ate, outage_window_times
from graphloc.types import Trajectory


def _straight(t: np.ndarray, speed: float) -> np.ndarray:
    P = np.repeat(np.eye(4)[None], len(t), 0)
    P[:, 0, 3] = speed * (t - t[0])
    return P


def test_outage_ate_is_the_error_inside_the_arc_length_window_only():
    t = 100.0 + np.arange(0.0, 60.0, 0.05)  # 2 m/s for 60 s: 120 m
    gt = Trajectory(t, _straight(t, 2.0))
    man = {"stats": {"gnss": {"outage_window_m": [40.0, 100.0]}}}
    t0, t1 = outage_window_times(gt, man)
    assert t0 == pytest.approx(120.0, abs=1e-6) and t1 == pytest.approx(150.0, abs=1e-6)
    tk = t[::4]  # keyframes at 5 Hz
    E = _straight(tk, 2.0)
    inside = (tk >= t0) & (tk <= t1)
    E[inside, 1, 3] += 3.0  # 3 m sideways during the outage
    E[inside, 2, 3] += 4.0  # and 4 m up
    E[~inside, 0, 3] += 1.0  # 1 m along outside it
    r = outage_ate(Trajectory(tk, E), gt, man)
    assert r["outage_poses"] == int(inside.sum()) == 151
    assert r["ate_outage_rmse_m"] == pytest.approx(5.0, abs=1e-9)
    assert r["ate_outage_horizontal_rmse_m"] == pytest.approx(3.0, abs=1e-9)
    assert r["ate_outage_max_m"] == pytest.approx(5.0, abs=1e-9)
    f = inside.mean()
    assert r["ate_rmse_m"] == pytest.approx(np.sqrt(f * 25.0 + (1 - f) * 1.0), abs=1e-9)


def test_no_outage_in_the_manifest_gives_none():
    t = np.arange(0.0, 10.0, 0.1)
    gt = Trajectory(t, _straight(t, 1.0))
    r = outage_ate(gt, gt, {"stats": {"gnss": {"outage_window_m": None}}})
    assert r["ate_outage_rmse_m"] is None and r["ate_rmse_m"] == 0.0 and r["outage_poses"] == 0
