"""One closed-loop run of a real scene, step by step: the pieces the batch loop
(:func:`sim_bridge.evaluation.scenes.run_scene`) and the ROS nodes (supervisor, drivers, traffic player) share,
so that a scene run over DDS equals its batch run step for step.

Each modelled vehicle is a point mass (eq. 5) stepped every ``dt`` with a decision every ``decision_dt``; its
target speed is its recorded initial speed (as in ``replay``); the LKV starts with no lateral speed, the LCV
with its recorded one.  A run lasts the recorded window and ``extend_s`` more (the recordings end as soon as
0.9 s after the people's crossing: a model that changes lanes later than its human needs the time), or ends
at a collision the modelled vehicles cause or have with each other; a replayed vehicle that drives into a
modelled one is counted (not at fault) and the run goes on (:mod:`sim_bridge.core.traffic`).  A modelled
footprint beyond the lanes the people drove in (the target and origin lanes, and one beyond where an LCV
changed twice) and a ``shoulder`` ends the run ``off_road`` (a lane change that overshoots its target lane
has failed), as on Table I's road.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import metrics
from .drivers import Command
from .traffic import Body, at_fault, collision, safe_distance_bound
from .vehicle import VehicleState

ROLES = ("lkv", "lcv")


@dataclass(frozen=True)
class SceneConfig:
    dt: float = 0.05
    decision_dt: float = 0.1
    background: str = "log"
    safe_distance: bool = True
    lane_tol: float = 0.5  # m: the LCV within this of the target lane's centre ...
    settle_s: float = 1.0  # ... for this long: the lane change is completed
    extend_s: float = 4.0
    shoulder: float = 1.0  # m beyond the scene's two lanes; a modelled footprint beyond it has left the road

    @property
    def decision_every(self) -> int:
        return int(round(self.decision_dt / self.dt))


def scene_dt(scene) -> float:
    return float(np.median(np.diff(scene.t)))


def run_times(scene, cfg: SceneConfig) -> np.ndarray:
    """The sample times of a run: the recording's, then on at its step for ``extend_s``."""
    dt = scene_dt(scene)
    extra = int(round(cfg.extend_s / dt))
    return np.concatenate([scene.t, scene.t[-1] + dt * np.arange(1, extra + 1)])


def last_step(scene, cfg: SceneConfig) -> int:
    """The index of the run's last simulation step."""
    return int(round(run_times(scene, cfg)[-1] / cfg.dt))


def start_states(scene) -> dict[str, VehicleState]:
    """The modelled vehicles' states at t = 0: the people's (the LKV without lateral speed)."""
    lkv, lcv = scene.lkv, scene.lcv
    return {"lkv": VehicleState(float(lkv.x[0]), float(lkv.y[0]), float(lkv.vx[0]), 0.0),
            "lcv": VehicleState(float(lcv.x[0]), float(lcv.y[0]), float(lcv.vx[0]), float(lcv.vy[0]))}


def target_speeds(scene) -> dict[str, float]:
    return {"lkv": float(scene.lkv.vx[0]), "lcv": float(scene.lcv.vx[0])}


def bodies(scene, states: dict[str, VehicleState]) -> dict[str, Body]:
    """The modelled vehicles as bodies of their real size."""
    tr = {"lkv": scene.lkv, "lcv": scene.lcv}
    return {r: Body(tr[r].vid, states[r], tr[r].length, tr[r].width, True) for r in ROLES}


def bounded(cmd: Command, role: str, mine: dict[str, Body], around: list[Body], lane_width: float,
            cfg: SceneConfig) -> Command:
    """A model's decision with the safe-distance bound (when on) towards everyone ahead in its lane."""
    if not cfg.safe_distance:
        return cmd
    other = mine["lcv" if role == "lkv" else "lkv"]
    return Command(min(cmd.ax, safe_distance_bound(mine[role], around + [other], lane_width)), cmd.ay)


@dataclass
class Judge:
    """The run's collisions and lane change, step by step."""

    cfg: SceneConfig
    in_lane_since: float | None = None
    settled: bool = False
    edges: tuple[float, float] = (-1.8, 5.4)  # the scene's road_edges (y of its right and left edges)
    end: str = "end"  # collision (at fault, or between the modelled vehicles) | off_road | end
    off_road: str = ""  # the modelled vehicle that left the scene's two lanes
    hit: str = ""  # the first vehicle hit (the first one at fault if any)
    fault: bool = False
    struck: set[str] = field(default_factory=set)  # vehicles already hit (a replayed one passes through: once)

    def add(self, t: float, mine: dict[str, Body], around: list[Body]) -> bool:
        """Judge the step at ``t``; True when the run ends here (a collision that ends it)."""
        in_lane = abs(mine["lcv"].state.y) <= self.cfg.lane_tol
        self.in_lane_since = (self.in_lane_since if self.in_lane_since is not None else t) if in_lane else None
        self.settled = self.settled or (self.in_lane_since is not None
                                        and t - self.in_lane_since >= self.cfg.settle_s - 1e-9)
        lo, hi = self.edges[0] - self.cfg.shoulder, self.edges[1] + self.cfg.shoulder
        for r in ROLES:
            b = mine[r]
            half = metrics.lateral_half_extent(b.state.yaw, b.length, b.width)
            if b.state.y - half < lo or b.state.y + half > hi:
                self.end, self.off_road = "off_road", r
                return True
        for r in ROLES:
            other = collision(mine[r], around + [mine["lcv" if r == "lkv" else "lkv"]])
            if other is None or other.vid in self.struck:
                continue
            self.struck.add(other.vid)
            blame = other.modelled or at_fault(mine[r], other, self.cfg.dt)  # the two modelled vehicles: one of them
            if not self.hit or (blame and not self.fault):
                self.hit, self.fault = other.vid, blame
            if blame or other.modelled:
                self.end = "collision"
                return True
        return False
