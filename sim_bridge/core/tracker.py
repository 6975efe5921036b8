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
    """One constant-velocity Kalman filter on (position, velocity) with both measured."""

    def __init__(self, q: float, sigma_p: float, sigma_v: float) -> None:
        self.q = q
        self.R = np.diag([sigma_p**2, sigma_v**2])
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def step(self, z: np.ndarray, dt: float) -> np.ndarray:
        """Predict over ``dt`` (none before the first measurement), update with ``z``; the estimate."""
        if self.x is None:
            self.x, self.P = np.array(z, float), self.R.copy()
            return self.x
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        x = F @ self.x
        P = F @ self.P @ F.T + Q
        K = P @ np.linalg.inv(P + self.R)
        self.x = x + K @ (np.asarray(z, float) - x)
        self.P = (np.eye(2) - K) @ P
        self.P = (self.P + self.P.T) / 2
        return self.x


class Tracker:
    """The opponent's (x, y, vx, vy) from noisy measurements, and the estimate's covariance."""

    def __init__(self, spec: TrackerSpec, sigma_x: float, sigma_y: float, sigma_vx: float, sigma_vy: float) -> None:
        self.fx = AxisFilter(spec.q_x, sigma_x, sigma_vx)
        self.fy = AxisFilter(spec.q_y, sigma_y, sigma_vy)

    def step(self, x: float, y: float, vx: float, vy: float, dt: float) -> tuple[float, float, float, float]:
        ex, evx = self.fx.step(np.array([x, vx]), dt)
        ey, evy = self.fy.step(np.array([y, vy]), dt)
        return float(ex), float(ey), float(evx), float(evy)

    def covariance(self) -> np.ndarray:
        """4x4 covariance in the order (x, y, vx, vy) (x-axis and y-axis errors are independent)."""
        C = np.zeros((4, 4))
        if self.fx.P is not None:
            C[np.ix_([0, 2], [0, 2])] = self.fx.P
            C[np.ix_([1, 3], [1, 3])] = self.fy.P
        return C
