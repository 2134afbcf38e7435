"""Wheel-spin detection: wheel speeds checked against the accelerometer, one sample at a time.

Why: a spinning (or locked) wheel reads a speed the car does not have, 15 % over for half a second
in the track simulator, for a whole launch on a wet road. The calibrated wheel steps are as tight as
the encoders' white noise (``wheel_calibration``), so one such step outweighs every landmark near
it, and a robust kernel on the step does not help enough: it loosens the step in all six axes at
once and the pose drifts off in height too. The accelerometer knows: the speed it integrates cannot
jump by 1.8 m/s within a 20 ms sample.

A Kalman filter on the forward speed and the slip per acceleration (``SpinDetector``), predicted
with the mean forward specific force between two wheel samples and corrected by the wheel speed. A sample whose innovation lies beyond
``gate_sigmas`` is flagged and does not correct the filter; a spell longer than ``max_spell_s`` is
taken as a real change (a bump, an accelerometer gap) and the filter restarts at the wheel speed.
Each flagged sample carries its residual, so a step over it can be loosened by the distance the
wheel over- or under-read (``excess_distance``), and the landmarks decide.
"""

from __future__ import annotations

import bisect
from typing import Callable, Optional

import numpy as np

__all__ = ["SpinDetector"]


class SpinDetector:
    """Flags the wheel-speed samples that the accelerometer contradicts.

    State (speed v, slip per acceleration k): the wheel reads v (1 + k a), so a change of traction
    (the simulator's bang-bang throttle flips a from +6 to -8 m/s^2 at once: 2 m/s of wheel speed at
    14 m/s) is explained by the accelerometer through k, which each such flip measures; a jump of the
    reading with no change of a is not."""

    def __init__(self, speed_sigma: float, accel_sigma: float, gate_sigmas: float, max_spell_s: float,
                 slip_prior: float = 0.01, slip_prior_sigma: float = 0.02, slip_walk: float = 1e-4) -> None:
        self.speed_sigma = float(speed_sigma)  # white noise of one wheel-speed sample, m/s
        self.accel_sigma = float(accel_sigma)  # unmodelled acceleration (noise, grade), m/s^2
        self.gate = float(gate_sigmas)
        self.max_spell_s = float(max_spell_s)
        self.slip_walk = float(slip_walk)  # random walk of k per sqrt(s)
        self._x: Optional[np.ndarray] = None  # (v, k)
        self._P = np.diag([speed_sigma ** 2, slip_prior_sigma ** 2])
        self._k0 = (float(slip_prior), float(slip_prior_sigma))
        self._spell_start: Optional[float] = None
        self._done = 0  # wheel samples processed
        self.flag_t: list[float] = []  # start of each flagged sample's hold interval
        self.flag_end: list[float] = []
        self.flag_res: list[float] = []  # wheel speed minus its prediction, m/s
        self.spells = 0
        self.restarts = 0

    def _restart(self, z: float, a: float) -> None:
        """Start at the wheel speed: v = z / (1 + k a), uncertain by the noise and by what k does not know."""
        k, pkk = (self._k0[0], self._k0[1] ** 2) if self._x is None else (float(self._x[1]), float(self._P[1, 1]))
        g = 1.0 + k * a
        v = z / g
        self._x = np.array([v, k])
        pvk = -v * a * pkk / g
        self._P = np.array([[(self.speed_sigma ** 2 + (v * a) ** 2 * pkk) / g ** 2, pvk], [pvk, pkk]])
        self._spell_start = None

    def feed(self, times: list[float], speed: Callable[[int], float], accel: Callable[[float, float], Optional[float]],
             upto: float) -> None:
        """Process the wheel samples (``speed(k)``, forward m/s, at ``times[k]``) up to ``upto``."""
        n = len(times)
        memo: dict[int, Optional[float]] = {}  # interval j..j+1 -> mean acceleration; each is asked for thrice

        def acc(j: int) -> Optional[float]:
            if j not in memo:
                memo[j] = accel(times[j], times[j + 1])
            return memo[j]

        # a sample is checked once the next one is in: the acceleration after it is part of the check
        while self._done + 1 < n and times[self._done + 1] <= upto:
            k = self._done
            self._done += 1
            t, z = times[k], float(speed(k))
            dt = t - times[k - 1] if k else 0.0
            a = acc(k - 1) if dt > 0 else None  # mean over the interval: the speed's change
            if a is None or self._x is None:  # nothing to check against (yet): start at this sample
                a0 = a if a is not None else accel(t, t + 1e-3)  # the slip it reads needs its acceleration
                self._restart(z, 0.0 if a0 is None else a0)
                continue
            # the slip follows the acceleration at the sample's own instant, which the two sensors' clocks
            # place a sample apart at worst: the change of acceleration to the neighbouring intervals
            # bounds what that misplacement does to k a
            near = [acc(k - 2) if k >= 2 else None, acc(k)]
            da = max([abs(an - a) for an in near if an is not None], default=0.0)
            v, kk = self._x
            x = np.array([v + a * dt, kk])
            P = self._P + np.diag([(self.accel_sigma * dt) ** 2, self.slip_walk ** 2 * dt])
            H = np.array([1.0 + kk * a, x[0] * a])
            k_hi = abs(kk) + 2.0 * np.sqrt(P[1, 1])  # before the first throttle change k is barely known
            S = float(H @ P @ H) + self.speed_sigma ** 2 + (k_hi * x[0] * da) ** 2
            r = z - x[0] * (1.0 + kk * a)
            if r * r > self.gate ** 2 * S:
                if self._spell_start is None:
                    self._spell_start = times[k - 1]
                    self.spells += 1
                if t - self._spell_start > self.max_spell_s:
                    self._restart(z, a)
                    self.restarts += 1
                    continue
                self._x, self._P = x, P
                self.flag_t.append(t)
                self.flag_end.append(times[k + 1])
                self.flag_res.append(float(r))
                continue
            K = P @ H / S
            self._x, self._P = x + K * r, P - np.outer(K, H @ P)
            self._spell_start = None

    def excess_distance(self, t0: float, t1: float) -> tuple[int, float]:
        """(flagged samples, metres the wheel over- or under-read) within [t0, t1]."""
        a = bisect.bisect_left(self.flag_end, t0)
        n, d = 0, 0.0
        for i in range(a, len(self.flag_t)):
            s, e = self.flag_t[i], self.flag_end[i]
            if s >= t1:
                break
            span = min(e, t1) - max(s, t0)
            if span > 0:
                n += 1
                d += abs(self.flag_res[i]) * span
        return n, d

    def samples_dropped(self, n: int) -> None:
        """The caller cut its first ``n`` wheel samples (the daemon's history trim): indices move down."""
        self._done = max(0, self._done - int(n))

    def forget_before(self, t: float) -> None:
        """Drop flags that end before ``t`` (no step will ask about them again)."""
        a = bisect.bisect_left(self.flag_end, t)
        if a:
            del self.flag_t[:a], self.flag_end[:a], self.flag_res[:a]

