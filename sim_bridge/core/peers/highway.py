"""HighwayEnv's drivers: ``highway:idm`` (LKV) and ``highway:mobil`` (LCV), HighwayEnv's own ``IDMVehicle``.

Each driver has a HighwayEnv ``Road`` of two ``StraightLane``s of the run's width (HighwayEnv's y points to the
right: ours mirrored), its vehicle an ``IDMVehicle`` (lane changes off for the LKV; MOBIL on for the LCV, with a
route into the target lane: MOBIL's route rule, change when safe for itself and its new follower) and the
opponent an IDMVehicle of the same parameters that never acts (HighwayEnv's own traffic is IDMVehicles: MOBIL
predicts a new follower's braking from the follower's target speed, taken as its perceived speed).  Every
decision puts both at our states (the opponent as perceived), calls the vehicle's ``act()`` (its IDM, MOBIL and
steering controller) and ``step(decision_dt)`` (its kinematic bicycle), and returns the velocity change.  Our footprint (4.5 x 1.8 m) and HighwayEnv's jam distance for it
(its DISTANCE_WANTED = 5 m + length); every other parameter is HighwayEnv's default unless named, by its class
attribute name: ``highway:mobil@POLITENESS=0.5@TIME_WANTED=1.0``.
"""
from __future__ import annotations

import math

import numpy as np

from policy_tools.values import number

from ..drivers import Command, Observation
from ..vehicle import LENGTH, WIDTH
from .params import Lanes, command, library

PIP = "highway-env"


class HighwayDriver:
    """One HighwayEnv IDMVehicle as a driver (see the module docstring)."""

    def __init__(self, role: str, model: str, params: dict[str, str], decision_dt: float, name: str) -> None:
        behavior = library("highway_env.vehicle.behavior", PIP, "highway")
        self.IDMVehicle = behavior.IDMVehicle
        self.role, self.name, self.dt, self.lane_change = role, name, decision_dt, model == "mobil"
        self.attrs: dict[str, float] = {"LENGTH": LENGTH, "WIDTH": WIDTH, "DISTANCE_WANTED": 5.0 + LENGTH}
        known = sorted(k for k in dir(self.IDMVehicle) if k.isupper() and isinstance(getattr(self.IDMVehicle, k), (int, float)))
        for key, value in params.items():
            if key not in known:
                raise ValueError(f"driver {name!r}: unknown HighwayEnv IDMVehicle parameter {key!r} "
                                 f"(one of {', '.join(known)})")
            self.attrs[key] = number(value, key, where=f"driver {name!r}")
        self.reset()

    def reset(self) -> None:
        self.road = None

    def _start(self, obs: Observation) -> None:
        from highway_env.road.lane import StraightLane
        from highway_env.road.road import Road, RoadNetwork

        self.lanes = Lanes.of(self.role, obs)
        net = RoadNetwork()
        # HighwayEnv numbers lanes by increasing y (its right); ours mirrored: its lane 0 is our left lane (index 1)
        for ours in (1, 0):
            y = -self.lanes.centre(ours)
            net.add_lane("a", "b", StraightLane([-1e5, y], [1e5, y], width=self.lanes.width, speed_limit=None))
        self.road = Road(net, record_history=False)
        self.me = self.IDMVehicle(self.road, self._xy(obs.ego), 0.0, 0.0, enable_lane_change=self.lane_change)
        for key, value in self.attrs.items():
            setattr(self.me, key, value)
        # the opponent as HighwayEnv's own traffic is, an IDMVehicle (never acted): MOBIL predicts a new follower's
        # braking with the follower's target speed, which a plain Vehicle lacks (HighwayEnv reads it as 0 m/s)
        self.opponent = self.IDMVehicle(self.road, self._xy(obs.other), enable_lane_change=False)
        for key, value in self.attrs.items():
            setattr(self.opponent, key, value)
        self.road.vehicles += [self.me, self.opponent]
        if self.lane_change:
            target = ("a", "b", 1 - self.lanes.target)
            self.me.route = [target]

    @staticmethod
    def _xy(s) -> np.ndarray:
        return np.array([s.x, -s.y], float)

    def _put(self, vehicle, s) -> None:
        vehicle.position = self._xy(s)
        vehicle.heading = -math.atan2(s.vy, s.vx) if s.vx or s.vy else 0.0
        vehicle.speed = math.hypot(s.vx, s.vy)
        vehicle.on_state_update()

    def decide(self, obs: Observation) -> Command:
        if self.road is None:
            self._start(obs)
        self.me.target_speed = obs.v0
        self._put(self.me, obs.ego)
        self._put(self.opponent, obs.other)
        self.opponent.target_speed = self.opponent.speed  # what it is seen to drive at: its wish is not observable
        self.me.act()
        self.me.step(self.dt)
        vx, vy = self.me.velocity
        return command(obs, float(vx), -float(vy), self.dt)
