"""Vehicle models stepped at a fixed dt, all driven by a road-frame command (a_X, a_Y).

* :class:`PointMass` integrates eq. (5) exactly (explicit Euler with the command held over the step),
  so a run at the MDP's dt reproduces the MDP's transitions to machine precision.  The only deviation:
  it does not reverse (a_X is limited so that v_X stays >= 0).
* :class:`SingleTrack` is the kinematic (KS) or dynamic (ST) single-track model of
  ``commonroad-vehicle-models`` with the BMW 320i parameters (``parameters_vehicle2``), behind a
  low-level controller: a first-order longitudinal actuator (lag ``tau_s``, limits from the parameter
  set and ``brake_max``) and a steering loop that turns the lateral command into a heading reference,
  a steering-angle reference and a rate-limited steering velocity.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

LENGTH = 4.5  # m, the footprint used for collisions (issue convention)
WIDTH = 1.8


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Road frame (x along the road, y to the left), SI units; ax/ay are the applied accelerations."""

    x: float
    y: float
    vx: float
    vy: float = 0.0
    ax: float = 0.0
    ay: float = 0.0
    yaw: float = 0.0

    @property
    def speed(self) -> float:
        return math.hypot(self.vx, self.vy)


class PointMass:
    """x' = x + vX dt, vX' = vX + aX dt (and the same in y): eq. (5) per vehicle."""

    name = "point_mass"

    def __init__(self, state: VehicleState) -> None:
        self.state = state

    def step(self, ax: float, ay: float, dt: float) -> VehicleState:
        s = self.state
        vx = s.vx + ax * dt
        if vx < 0.0:
            ax = -s.vx / dt
            vx = s.vx + ax * dt
        vy = s.vy + ay * dt
        self.state = VehicleState(s.x + s.vx * dt, s.y + s.vy * dt, vx, vy, ax, ay, math.atan2(vy, max(vx, 1e-6)))
        return self.state


@functools.cache
def _bmw_320i():
    """The BMW 320i parameter set (``parameters_vehicle2``), read once per process: each read parses its YAML
    file (50 ms, more than a whole point-mass run), and the models only read the values."""
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2

    return parameters_vehicle2()


class SingleTrack:
    """commonroad-vehicle-models KS/ST single-track vehicle with a low-level controller (see module doc)."""

    def __init__(self, state: VehicleState, model: str = "ks", tau_s: float = 0.2, brake_max: float = 8.0,
                 k_heading: float = 2.5, k_steer: float = 8.0, substeps: int = 5) -> None:
        if model not in ("ks", "st"):
            raise ValueError(f"single-track model must be 'ks' or 'st', got {model!r}")
        if model == "ks":
            from vehiclemodels.vehicle_dynamics_ks import vehicle_dynamics_ks as dynamics
        else:
            from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st as dynamics
        self._dynamics = dynamics
        self.name = model
        self.p = _bmw_320i()
        self.wheelbase = self.p.a + self.p.b
        self.tau_s, self.brake_max = tau_s, brake_max
        self.k_heading, self.k_steer, self.substeps = k_heading, k_steer, substeps
        v = math.hypot(state.vx, state.vy)
        yaw = math.atan2(state.vy, state.vx) if v > 0 else 0.0
        # KS: [x, y, steer, v, yaw]; ST adds [yaw rate, slip angle]
        self.x = [state.x, state.y, 0.0, v, yaw] + ([0.0, 0.0] if model == "st" else [])
        self.a_long = 0.0
        self.vy_ref = state.vy
        self.state = replace(state, yaw=yaw)

    def step(self, ax: float, ay: float, dt: float) -> VehicleState:
        p = self.p
        a_cmd = min(max(ax, -self.brake_max), p.longitudinal.a_max)
        h = dt / self.substeps
        old = self.state
        for _ in range(self.substeps):
            self.a_long += (a_cmd - self.a_long) * min(h / self.tau_s, 1.0)
            v = max(self.x[3], 0.1)
            self.vy_ref += ay * h
            yaw_ref = math.atan2(self.vy_ref, v)
            r_des = self.k_heading * (yaw_ref - self.x[4])
            steer_ref = math.atan(self.wheelbase * r_des / v)
            steer_ref = min(max(steer_ref, p.steering.min), p.steering.max)
            steer_rate = min(max(self.k_steer * (steer_ref - self.x[2]), p.steering.v_min), p.steering.v_max)
            a = self.a_long if self.x[3] > 0 or self.a_long > 0 else 0.0
            u = [steer_rate, a]
            f = self._dynamics
            k1 = f(self.x, u, p)
            k2 = f([xi + 0.5 * h * ki for xi, ki in zip(self.x, k1)], u, p)
            k3 = f([xi + 0.5 * h * ki for xi, ki in zip(self.x, k2)], u, p)
            k4 = f([xi + h * ki for xi, ki in zip(self.x, k3)], u, p)
            self.x = [xi + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4) for xi, a1, a2, a3, a4 in zip(self.x, k1, k2, k3, k4)]
            self.x[3] = max(self.x[3], 0.0)
        v, yaw = self.x[3], self.x[4]
        vx, vy = v * math.cos(yaw), v * math.sin(yaw)
        self.state = VehicleState(self.x[0], self.x[1], vx, vy, (vx - old.vx) / dt, (vy - old.vy) / dt, yaw)
        return self.state


def make_vehicle(kind: str, state: VehicleState):
    """'point_mass', 'ks' or 'st'."""
    if kind == "point_mass":
        return PointMass(state)
    return SingleTrack(state, kind)
