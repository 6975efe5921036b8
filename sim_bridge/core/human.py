"""A person as a decision-maker: input (keys held, stick positions) -> (a_X, a_Y) command, with the
safe fallback for when the person stops driving.  ROS-free: the teleop nodes feed it and publish.

* Longitudinal: the input asks for a fraction u_X in [-1, 1] of the limits (brake ``ax_min`` ... throttle
  ``ax_max``, by default the SDP policy's +-4 m/s^2); the command moves toward it at ``ramp`` m/s^3 and,
  with no input, decays to zero (coast) at the same rate.
* Lateral (LCV), a steered car (``steering``, the default): the person turns a steering wheel.  With
  ``steer_input="rate"`` (the keyboard) a held Left/Right key turns it at ``steer_rate`` and, let go,
  it returns to the centre at ``centre_rate`` (self-centring); with ``"angle"`` (a gamepad) the stick
  is the steering angle (u_Y x ``steer_max``), reached at ``centre_rate``.  The angle (at most
  ``steer_max``) becomes the kinematic single-track's lateral acceleration v^2 tan(delta) / wheelbase,
  within +-``ay_max``, so a lane change is "steer over, steer back straight".  The lane-keeping assist
  (PD on the nearest lane centre, like a production system) is an option (``lane_assist``): it steers
  while the wheel is centred and untouched.  ``steering=False`` gives the earlier direct command:
  u_Y x ``ay_max``, with the assist whenever there is no steering input.
* Fallback: no input for ``input_timeout_s`` (0 disables), the input device gone (terminal closed,
  joystick unplugged) or the dead-man button released: decelerate gently (``fallback_decel``) and hold
  the lane.  :attr:`HumanDriver.fallback_reason` says why, for the run status.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .drivers import Command, Observation
from .vehicle import VehicleState


@dataclass(frozen=True)
class HumanParams:
    ax_min: float = -4.0  # m/s^2, the SDP policy's range (the simulator's command limits)
    ax_max: float = 4.0
    ay_max: float = 1.5
    ramp: float = 8.0  # m/s^3: how fast the command follows the input (and decays without it)
    lane_kp: float = 1.0  # 1/s^2, lane-keeping assist: a_Y = -kp (y - y_lane) - kd v_Y
    lane_kd: float = 2.0  # 1/s (critically damped with kp = 1)
    input_timeout_s: float = 0.0  # no input for this long -> fallback (0: never, e.g. a keyboard)
    fallback_decel: float = 1.0  # m/s^2
    steering: bool = True  # a steered car (False: u_Y commands a_Y directly)
    steer_input: str = "rate"  # "rate": keys turn the wheel; "angle": the input is the angle (a stick)
    steer_max: float = 0.015  # rad at the wheels (0.86 deg: 0.84 m/s^2 at 12 m/s, 1.5 at 16 m/s)
    steer_rate: float = 0.015  # rad/s while a steering key is held (1 s to full lock)
    centre_rate: float = 0.03  # rad/s: self-centring, and how fast a stick's angle is reached
    wheelbase: float = 2.578  # m, the single-track model's (BMW 320i, commonroad-vehicle-models)
    lane_assist: bool = False  # the lane-keeping assist steers while the wheel is centred and untouched


@dataclass
class HumanInput:
    """What the person asks for at time ``t``: fractions of the limits; None = no input on that axis."""

    t: float
    ux: float | None = None
    uy: float | None = None


def lane_keeping(ego: VehicleState, lane_width: float, p: HumanParams) -> float:
    """The lane-keeping assist's lateral command: a PD law towards the nearest lane centre (y = 0, w)."""
    y_lane = lane_width * max(0, round(ego.y / lane_width))
    ay = -p.lane_kp * (ego.y - y_lane) - p.lane_kd * ego.vy
    return min(max(ay, -p.ay_max), p.ay_max)


def fallback_command(ego: VehicleState, lane_width: float, ax: float, dt: float, p: HumanParams,
                     lateral: bool = True) -> Command:
    """The safe behaviour when nobody drives: from the current command ``ax``, ramp (``p.ramp``) down to a
    gentle deceleration (``p.fallback_decel``; none once stopped) and hold the nearest lane (``lateral``)."""
    target = -p.fallback_decel if ego.vx > 0.1 else 0.0
    ax = target if ax <= target else max(target, ax - p.ramp * dt)
    return Command(ax, lane_keeping(ego, lane_width, p) if lateral else 0.0)


class HumanDriver:
    def __init__(self, role: str, params: HumanParams = HumanParams()) -> None:
        self.role = role
        self.p = params
        self.reset()

    def reset(self) -> None:
        self.ax = 0.0
        self.steer = 0.0  # rad, the steering angle
        self.last_input_t: float | None = None
        self.input: HumanInput = HumanInput(0.0)
        self.device_lost = ""
        self.deadman_released = False
        self.t_prev: float | None = None

    def feed(self, u: HumanInput) -> None:
        """The person's current input (call on every key event or joystick message)."""
        self.input = u
        self.last_input_t = u.t

    def lost(self, why: str) -> None:
        """The input device is gone (terminal closed, joystick unplugged)."""
        self.device_lost = why

    @property
    def fallback_reason(self) -> str:
        return self._reason(self.t_prev if self.t_prev is not None else 0.0)

    def _reason(self, t: float) -> str:
        if self.device_lost:
            return self.device_lost
        if self.deadman_released:
            return "dead-man button released"
        if self.p.input_timeout_s > 0:  # a steady text: it names the state, not how long it has lasted
            if self.last_input_t is None:
                return f"no input yet (input_timeout_s {self.p.input_timeout_s:g})"
            if t - self.last_input_t > self.p.input_timeout_s:
                return f"no input for more than {self.p.input_timeout_s:g} s"
        return ""

    def lane_keeping(self, obs: Observation) -> float:
        return lane_keeping(obs.ego, obs.lane_width, self.p)

    def decide(self, obs: Observation, t: float) -> Command:
        """The command at time ``t`` (wall or simulation time, the same clock as the inputs)."""
        dt = 0.0 if self.t_prev is None else max(0.0, t - self.t_prev)
        self.t_prev = t
        step = self.p.ramp * dt
        if self._reason(t):
            cmd = fallback_command(obs.ego, obs.lane_width, self.ax, dt, self.p, lateral=self.role == "lcv")
            self.ax = cmd.ax
            return cmd
        ux = self.input.ux
        target = 0.0 if ux is None else (ux * self.p.ax_max if ux >= 0 else -ux * self.p.ax_min)
        self.ax += min(max(target - self.ax, -step), step)
        self.ax = min(max(self.ax, self.p.ax_min), self.p.ax_max)
        if self.role != "lcv":
            return Command(self.ax)
        uy = self.input.uy
        if not self.p.steering:
            ay = self.lane_keeping(obs) if uy is None else min(max(uy, -1.0), 1.0) * self.p.ay_max
            return Command(self.ax, ay)
        return Command(self.ax, self._steered(obs, uy, dt))

    def _steered(self, obs: Observation, uy: float | None, dt: float) -> float:
        p = self.p
        if p.steer_input == "angle":
            target = min(max(uy or 0.0, -1.0), 1.0) * p.steer_max
            self.steer += min(max(target - self.steer, -p.centre_rate * dt), p.centre_rate * dt)
        elif uy is not None:
            self.steer += min(max(uy, -1.0), 1.0) * p.steer_rate * dt
        else:
            self.steer -= min(max(self.steer, -p.centre_rate * dt), p.centre_rate * dt)
        self.steer = min(max(self.steer, -p.steer_max), p.steer_max)
        if p.lane_assist and uy is None and self.steer == 0.0:
            return self.lane_keeping(obs)
        ay = obs.ego.vx**2 * math.tan(self.steer) / p.wheelbase
        return min(max(ay, -p.ay_max), p.ay_max)
