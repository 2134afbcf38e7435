"""Wheel-spin detection against the accelerometer: a spin is flagged, traction changes are not."""

from __future__ import annotations

import numpy as np

from graphloc.frontend.wheel_spin import SpinDetector


def _drive(seed: int = 0, lag_s: float = 0.01):
    """Bang-bang throttle (+6 / -8 m/s^2), slip 1 % per m/s^2, one 15 % spin for 0.5 s at t = 6 s.

    The IMU (100 Hz) runs ``lag_s`` behind the wheels (50 Hz): two sensors' clocks a sample apart.
    """
    rng = np.random.default_rng(seed)
    t_imu = np.arange(0.0, 12.0, 0.01)

    def accel_true(t):
        return np.where((t < 0) | ((t % 3.5) < 2.0), 6.0, -8.0)

    dt = 1e-3
    tt = np.arange(0.0, 12.0 + dt, dt)
    v_true = 8.0 + np.cumsum(accel_true(tt)) * dt
    imu = accel_true(t_imu - lag_s) + rng.standard_normal(len(t_imu)) * 0.05
    t_w = np.arange(0.0, 12.0, 0.02)
    v = np.interp(t_w, tt, v_true)
    spin = (t_w >= 6.0) & (t_w < 6.5)
    z = v * (1 + 0.01 * accel_true(t_w)) * np.where(spin, 1.15, 1.0) + rng.standard_normal(len(t_w)) * 0.02

    def accel(t0, t1):
        a = max(0, np.searchsorted(t_imu, t0, side="right") - 1)
        b = max(a + 1, np.searchsorted(t_imu, t1, side="left"))
        if t1 > t_imu[-1] + 0.05:
            return None
        return float(imu[a:b].mean())

    return t_w, z, v, spin, accel


def test_spin_flagged_and_traction_changes_not():
    t_w, z, v, spin, accel = _drive()
    det = SpinDetector(speed_sigma=0.02, accel_sigma=1.0, gate_sigmas=6.0, max_spell_s=2.0)
    times = list(t_w)
    for upto in np.arange(0.1, 12.0, 0.1):  # fed keyframe by keyframe, as the frontend does
        det.feed(times, lambda k: z[k], accel, float(upto))
    flagged = np.array(det.flag_t)
    assert det.spells == 1 and det.restarts == 0
    assert np.all((flagged >= 6.0) & (flagged <= 6.52))
    assert len(flagged) >= 0.9 * spin.sum()
    # the distance the wheels over-read during the spin, 15 % of ~0.5 s at the true speed
    n, d = det.excess_distance(5.9, 6.7)
    truth = float(np.sum(0.15 * v[spin] * 1.01) * 0.02)
    assert n == len(flagged) and abs(d - truth) < 0.2 * truth
    assert det.excess_distance(0.0, 5.9) == (0, 0.0)


def test_without_the_spin_nothing_is_flagged():
    t_w, z, v, spin, accel = _drive(seed=3)
    z = np.where(spin, z / 1.15, z)
    det = SpinDetector(speed_sigma=0.02, accel_sigma=1.0, gate_sigmas=6.0, max_spell_s=2.0)
    det.feed(list(t_w), lambda k: z[k], accel, 12.0)
    assert det.spells == 0 and not det.flag_t
    assert abs(float(det._x[1]) - 0.01) < 0.002  # the slip per acceleration, from the throttle flips


def test_history_trim_keeps_the_check_in_step():
    """The daemon trims old wheel samples; the detector's place in the list moves with them."""
    t_w, z, v, spin, accel = _drive(seed=1)
    whole = SpinDetector(0.02, 1.0, 6.0, 2.0)
    whole.feed(list(t_w), lambda k: z[k], accel, 12.0)
    times, speeds = list(t_w), list(z)
    det = SpinDetector(0.02, 1.0, 6.0, 2.0)
    det.feed(times, lambda k: speeds[k], accel, 4.0)
    n = 150  # 3 s of samples dropped from the front
    del times[:n], speeds[:n]
    det.samples_dropped(n)
    det.feed(times, lambda k: speeds[k], accel, 12.0)
    assert det.flag_t == whole.flag_t and det.spells == whole.spells == 1
