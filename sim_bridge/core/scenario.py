"""The lane-change scenario of the paper's Fig. 5 and Table I, and the loop that runs it.

Road: straight, two lanes of ``lane_width``; the LKV's lane is centred on y = 0, the LCV starts in the
lane to its left (y = lane_width) and must change into the LKV's lane.  Initial conditions come from a
seed: nominal = Table I (X ~ U(-5, 5) m each, v_X ~ U(32.8, 47.2) km/h each, target speed = initial);
harsh = near-collision starts (the LCV within +-1 m and +-0.5 m/s of the LKV) plus noisy sensing of the
opponent (zero-mean Gaussian, radar-like sigmas: 0.5 m along, 0.2 m across, 0.5 m/s, 0.2 m/s; seeded),
filtered by a constant-velocity Kalman tracker (``tracker=False``: the raw measurements, as before).

A run ends on collision, when a footprint leaves the road (two lanes plus a ``shoulder`` on each side:
``off_road``), on a completed lane change that stays settled for ``settle_s``, or at ``t_max``.  :class:`Simulation` is the in-process loop; the ROS nodes use its parts
(:class:`Sensor`, :class:`Trace`, :func:`summarize`) and the same vehicle models and drivers.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import metrics, peers
from .drivers import Command, Driver, Observation
from .tracker import Tracker, TrackerSpec
from .vehicle import LENGTH, WIDTH, VehicleState, make_vehicle

CONDITIONS = ("nominal", "harsh")
#: the largest lateral half extent of a footprint (any yaw), with a margin for rounding
_REACH = math.hypot(LENGTH, WIDTH) / 2 + 1e-6
KMH = 1 / 3.6


@dataclass(frozen=True)
class NoiseSpec:
    sigma_x: float = 0.5
    sigma_y: float = 0.2
    sigma_vx: float = 0.5
    sigma_vy: float = 0.2


def check_steps(dt: float, decision_dt: float, names: tuple[str, str] = ("dt", "decision_dt")) -> None:
    """The simulation step in [0.01, 0.05] s and the decision period a whole multiple of it; ``names``
    are what the message calls them (the fields, or a tool's options)."""
    if not 0.01 - 1e-12 <= dt <= 0.05 + 1e-12:
        raise ValueError(f"{names[0]} must be in [0.01, 0.05] s, got {dt}")
    n = decision_dt / dt
    if abs(n - round(n)) > 1e-9 or round(n) < 1:
        raise ValueError(f"{names[1]} ({decision_dt}) must be a multiple of {names[0]} ({dt})")


@dataclass(frozen=True)
class ScenarioConfig:
    dt: float = 0.05
    decision_dt: float = 0.1
    t_max: float = 20.0
    lane_width: float = 3.5
    settle_s: float = 1.0
    lane_tol: float = 0.5  # m: |y - target| for "in the target lane" (footprint inside it with 0.35 m margin)
    shoulder: float = 1.0  # m of paved shoulder beyond each outer lane; a footprint beyond it is off the road
    vehicle_model: str = "point_mass"
    condition: str = "nominal"
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    tracker: bool = True  # harsh: drivers act on a Kalman filter's estimate (False: on the raw measurement)
    tracking: TrackerSpec = field(default_factory=TrackerSpec)

    def __post_init__(self) -> None:
        check_steps(self.dt, self.decision_dt)
        if self.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {self.condition!r}")

    @property
    def road_edges(self) -> tuple[float, float]:
        """(right, left) edges of the road: two lanes centred on y = 0 and y = lane_width, plus shoulders."""
        return -self.lane_width / 2 - self.shoulder, 1.5 * self.lane_width + self.shoulder

    @property
    def decision_every(self) -> int:
        return int(round(self.decision_dt / self.dt))

    @property
    def steps(self) -> int:
        return int(round(self.t_max / self.dt))


@dataclass(frozen=True)
class InitialConditions:
    x_lkv: float
    v_lkv: float
    x_lcv: float
    v_lcv: float

    def states(self, lane_width: float) -> tuple[VehicleState, VehicleState]:
        return VehicleState(self.x_lkv, 0.0, self.v_lkv), VehicleState(self.x_lcv, lane_width, self.v_lcv)


def initial_conditions(seed: int, condition: str = "nominal") -> InitialConditions:
    """Table I (nominal) or a near-collision start (harsh), from ``seed``."""
    rng = np.random.default_rng([seed, 0])
    x_lkv, x_lcv = rng.uniform(-5, 5, 2)
    v_lkv, v_lcv = rng.uniform(32.8 * KMH, 47.2 * KMH, 2)
    if condition == "harsh":
        x_lcv = x_lkv + rng.uniform(-1.0, 1.0)
        v_lcv = v_lkv + rng.uniform(-0.5, 0.5)
    return InitialConditions(float(x_lkv), float(v_lkv), float(x_lcv), float(v_lcv))


class Sensor:
    """What a driver perceives of its opponent, called once per decision: the truth (nominal), or the
    truth plus seeded noise (harsh) filtered by a :class:`~sim_bridge.core.tracker.Tracker` (unless
    ``cfg.tracker`` is off: then the raw measurement)."""

    def __init__(self, seed: int, role: str, cfg: ScenarioConfig) -> None:
        self.noisy = cfg.condition == "harsh"
        self.n = cfg.noise
        self.dt = cfg.decision_dt
        self.rng = np.random.default_rng([seed, 1 if role == "lkv" else 2])
        n = cfg.noise
        self.tracker = Tracker(cfg.tracking, n.sigma_x, n.sigma_y, n.sigma_vx, n.sigma_vy) if self.noisy and cfg.tracker else None

    def observe(self, s: VehicleState) -> VehicleState:
        if not self.noisy:
            return s
        e = self.rng.normal(0.0, 1.0, 4).tolist()  # floats: the same arithmetic, without numpy scalars
        n = self.n
        z = (s.x + n.sigma_x * e[0], s.y + n.sigma_y * e[1], s.vx + n.sigma_vx * e[2], s.vy + n.sigma_vy * e[3])
        if self.tracker is not None:
            z = self.tracker.step(*z, self.dt)
        return VehicleState(*z, s.ax, s.ay, s.yaw)

    def covariance(self) -> np.ndarray:
        """Covariance of the last perceived (x, y, vx, vy): zero (truth), the measurement's, or the tracker's."""
        if not self.noisy:
            return np.zeros((4, 4))
        if self.tracker is None:
            return np.diag([self.n.sigma_x**2, self.n.sigma_y**2, self.n.sigma_vx**2, self.n.sigma_vy**2])
        return self.tracker.covariance()


class Trace:
    """Both vehicles' states and commands at every step, and the run's termination logic."""

    FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "yaw")

    def __init__(self, cfg: ScenarioConfig, target_y: float = 0.0) -> None:
        self.cfg, self.target_y = cfg, target_y
        self.road_edges = cfg.road_edges
        self.t: list[float] = []
        self.rows: dict[str, list[tuple[float, ...]]] = {"lkv": [], "lcv": []}
        self.cmds: dict[str, list[tuple[float, float]]] = {"lkv": [], "lcv": []}
        self.collision_time: float | None = None
        self.off_road: str | None = None  # the vehicle whose footprint left the road
        self.in_lane_since: float | None = None
        self.end_reason: str | None = None

    def record(self, t: float, lkv: VehicleState, lcv: VehicleState, cmd_lkv: Command, cmd_lcv: Command) -> None:
        """Record one step, without judging it (a real scene's run is judged by its own judge)."""
        self.t.append(t)
        for role, s in (("lkv", lkv), ("lcv", lcv)):
            self.rows[role].append((s.x, s.y, s.vx, s.vy, s.ax, s.ay, s.yaw))  # FIELDS
        self.cmds["lkv"].append((cmd_lkv.ax, cmd_lkv.ay))
        self.cmds["lcv"].append((cmd_lcv.ax, cmd_lcv.ay))

    def add(self, t: float, lkv: VehicleState, lcv: VehicleState, cmd_lkv: Command, cmd_lcv: Command) -> str | None:
        """Record one step; returns the end reason once the run is over."""
        self.record(t, lkv, lcv, cmd_lkv, cmd_lcv)
        if metrics.collide(lkv.x, lkv.y, lkv.yaw, lcv.x, lcv.y, lcv.yaw):
            self.collision_time = t
            self.end_reason = "collision"
            return self.end_reason
        lo, hi = self.road_edges
        for role, v in (("lkv", lkv), ("lcv", lcv)):
            if lo + _REACH < v.y < hi - _REACH:  # no yaw takes the footprint off the road
                continue
            half = metrics.lateral_half_extent(v.yaw)
            if v.y - half < lo or v.y + half > hi:
                self.off_road = role
                self.end_reason = "off_road"
                return self.end_reason
        in_lane = abs(lcv.y - self.target_y) <= self.cfg.lane_tol
        if in_lane and self.in_lane_since is None:
            self.in_lane_since = t
        elif not in_lane:
            self.in_lane_since = None
        if self.in_lane_since is not None and t - self.in_lane_since >= self.cfg.settle_s - 1e-9:
            self.end_reason = "completed"
        elif t >= self.cfg.t_max - 1e-9:
            self.end_reason = "timeout"
        return self.end_reason

    def arrays(self, role: str) -> dict[str, np.ndarray]:
        a = np.array(self.rows[role], float).reshape(-1, len(self.FIELDS))
        return {f: a[:, i] for i, f in enumerate(self.FIELDS)}


def summarize(trace: Trace, meta: dict[str, Any]) -> dict[str, Any]:
    """The per-run summary (the same fields for the batch evaluation and the ROS supervisor)."""
    cfg = trace.cfg
    t = np.array(trace.t)
    A, B = trace.arrays("lkv"), trace.arrays("lcv")
    centre = np.hypot(B["x"] - A["x"], B["y"] - A["y"])
    ttc = [metrics.time_to_collision(A["x"][i], A["y"][i], A["vx"][i], B["x"][i], B["y"][i], B["vx"][i])
           for i in range(len(t))]
    m: dict[str, Any] = {"dt": cfg.dt, "min_distance": metrics.min_distance(A["x"], A["y"], A["yaw"], B["x"], B["y"], B["yaw"]),
                         "min_ttc": float(np.min(ttc)),
                         "mean_distance": float(centre.mean())}
    i_cross = metrics.crossing_index(B["y"], cfg.lane_width / 2)
    gap, thw = (metrics.merge_headways(B["x"], B["vx"], A["x"], A["vx"], i_cross) if i_cross is not None
                else (math.nan, math.nan))
    m |= {"crossing_time": float(t[i_cross]) if i_cross is not None else None, "gap_at_crossing": gap,
          "min_thw_after_crossing": thw}
    for role, S in (("lkv", A), ("lcv", B)):
        j = metrics.jerk(S["ax"][1:], cfg.dt)  # from the first applied acceleration (t=0 has none)
        m[f"{role}_mean_speed"] = float(S["vx"].mean())
        m[f"{role}_jerk_min"] = float(j.min()) if len(j) else 0.0
        m[f"{role}_jerk_max"] = float(j.max()) if len(j) else 0.0
        m[f"{role}_jerk_rms"] = float(np.sqrt(np.mean(j**2))) if len(j) else 0.0
    completed = trace.end_reason == "completed"
    final = {role: {f: float(S[f][-1]) for f in ("x", "y", "vx", "vy", "ax", "ay")} for role, S in (("lkv", A), ("lcv", B))}
    return {
        **meta,
        "condition": cfg.condition,
        "collision": trace.collision_time is not None,
        "collision_time": trace.collision_time,
        "off_road": trace.off_road,
        "lane_change_completed": completed,
        "lane_change_time": trace.in_lane_since if completed else None,
        "end_reason": trace.end_reason,
        "duration": float(t[-1]) if len(t) else 0.0,
        "steps": len(t),
        "metrics": {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in m.items()},
        "final": final,
        "scenario": {k: v for k, v in asdict(cfg).items() if k != "noise"} | {"noise": asdict(cfg.noise)},
    }


class Simulation:
    """Both vehicles and both drivers in one process: decide (at the decision rate), then integrate."""

    def __init__(self, lkv: Driver, lcv: Driver, ic: InitialConditions, cfg: ScenarioConfig, seed: int) -> None:
        self.cfg, self.seed, self.ic = cfg, seed, ic
        s_lkv, s_lcv = ic.states(cfg.lane_width)
        self.vehicles = {"lkv": make_vehicle(cfg.vehicle_model, s_lkv), "lcv": make_vehicle(cfg.vehicle_model, s_lcv)}
        self.drivers = {"lkv": lkv, "lcv": lcv}
        self.v0 = {"lkv": ic.v_lkv, "lcv": ic.v_lcv}
        self.sensors = {r: Sensor(seed, r, cfg) for r in ("lkv", "lcv")}
        self.cmd = {"lkv": Command(0.0), "lcv": Command(0.0)}
        for d in self.drivers.values():
            d.reset()
        peers.pair(lkv, lcv)
        self.k = 0
        self.every, self.dt = cfg.decision_every, cfg.dt
        self.trace = Trace(cfg)

    def observation(self, role: str) -> Observation:
        other = "lcv" if role == "lkv" else "lkv"
        return Observation(self.k * self.dt, self.vehicles[role].state,
                           self.sensors[role].observe(self.vehicles[other].state), self.v0[role],
                           self.cfg.lane_width, 0.0)

    def step(self) -> str | None:
        if self.k % self.every == 0:
            for role in ("lkv", "lcv"):
                self.cmd[role] = self.drivers[role].decide(self.observation(role))
        for role in ("lkv", "lcv"):
            self.vehicles[role].step(self.cmd[role].ax, self.cmd[role].ay, self.dt)
        self.k += 1
        return self.trace.add(self.k * self.dt, self.vehicles["lkv"].state, self.vehicles["lcv"].state,
                              self.cmd["lkv"], self.cmd["lcv"])

    def run(self) -> str:
        lkv, lcv = self.vehicles["lkv"].state, self.vehicles["lcv"].state
        self.trace.add(0.0, lkv, lcv, self.cmd["lkv"], self.cmd["lcv"])
        reason = None
        while reason is None:
            reason = self.step()
        return reason
