"""A tracker between a noisy sensor and the planner: a constant-velocity Kalman filter of the opponent.

The sensor (``condition=harsh``) measures the opponent's position and velocity with zero-mean Gaussian
noise (:class:`~sim_bridge.core.scenario.NoiseSpec`: a 24 GHz lane-change radar's accuracy).  Along
and across the road the filter is a constant-velocity model with white-noise acceleration of spectral
density ``q`` (m^2/s^3) over the measurement period ``dt``::

    F = [[1, dt], [0, 1]]        Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]        H = I,  R = diag(s_p^2, s_v^2)

Tuning (measured on SDP/SDP harsh runs, see the README): with the velocity measured directly, the
velocity estimate follows the target with a time constant of about ``dt / sqrt(q dt / s_v^2)``: 0.5 s
along the road for ``q_x = 0.1`` (a 2 m/s^2 manoeuvre is followed with about 1 m/s of lag), 0.3 s
across for ``q_y = 0.05``.  Larger ``q`` follows faster and passes more noise to the planner (q_x = 1:
twice the jerk), smaller ``q`` lags more for little less jerk.  The first measurement initialises the
estimate with the measurement's own covariance.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrackerSpec:
    q_x: float = 0.1  # m^2/s^3, white-noise acceleration along the road
    q_y: float = 0.05  # m^2/s^3, across


class AxisFilter:
    """One constant-velocity Kalman filter on (position, velocity) with both measured (the 2 x 2 algebra
    written out in floats: it runs at every decision of every harsh run)."""

    def __init__(self, q: float, sigma_p: float, sigma_v: float) -> None:
        self.q = q
        self.rp, self.rv = sigma_p**2, sigma_v**2
        self.x: tuple[float, float] | None = None
        self._p: tuple[float, float, float] | None = None  # the covariance's (p11, p12, p22)

    @property
    def P(self) -> np.ndarray | None:
        """The estimate's 2 x 2 covariance (None before the first measurement)."""
        if self._p is None:
            return None
        a, b, d = self._p
        return np.array([[a, b], [b, d]])

    def step(self, zp: float, zv: float, dt: float) -> tuple[float, float]:
        """Predict over ``dt`` (none before the first measurement), update with the measurement (zp, zv); the
        estimate."""
        if self.x is None:
            self.x, self._p = (zp, zv), (self.rp, 0.0, self.rv)
            return self.x
        a, b, d = self._p
        q = self.q
        # predict: x = F x, P = F P F' + Q
        xp, xv = self.x[0] + dt * self.x[1], self.x[1]
        a, b, d = a + 2 * dt * b + dt * dt * d + q * dt**3 / 3, b + dt * d + q * dt**2 / 2, d + q * dt
        # update with H = I: K = P (P + R)^-1, x += K (z - x), P = (I - K) P
        s11, s22 = a + self.rp, d + self.rv
        det = s11 * s22 - b * b
        k11, k12 = (a * s22 - b * b) / det, (b * s11 - a * b) / det
        k21, k22 = (b * s22 - d * b) / det, (d * s11 - b * b) / det
        ep, ev = zp - xp, zv - xv
        self.x = (xp + k11 * ep + k12 * ev, xv + k21 * ep + k22 * ev)
        self._p = ((1 - k11) * a - k12 * b, (1 - k11) * b - k12 * d, -k21 * b + (1 - k22) * d)
        return self.x


class Tracker:
    """The opponent's (x, y, vx, vy) from noisy measurements, and the estimate's covariance."""

    def __init__(self, spec: TrackerSpec, sigma_x: float, sigma_y: float, sigma_vx: float, sigma_vy: float) -> None:
        self.fx = AxisFilter(spec.q_x, sigma_x, sigma_vx)
        self.fy = AxisFilter(spec.q_y, sigma_y, sigma_vy)

    def step(self, x: float, y: float, vx: float, vy: float, dt: float) -> tuple[float, float, float, float]:
        ex, evx = self.fx.step(float(x), float(vx), dt)
        ey, evy = self.fy.step(float(y), float(vy), dt)
        return ex, ey, evx, evy

    def covariance(self) -> np.ndarray:
        """4x4 covariance in the order (x, y, vx, vy) (x-axis and y-axis errors are independent)."""
        C = np.zeros((4, 4))
        if self.fx.P is not None:
            C[np.ix_([0, 2], [0, 2])] = self.fx.P
            C[np.ix_([1, 3], [1, 3])] = self.fy.P
        return C
