"""A real scene in closed loop: the two modelled vehicles among the other recorded vehicles.

* **The others** are replayed from the log (``log``: each at its recorded state while it was recorded) or
  reactive (``idm``: each starts at its first recorded state, keeps its recorded path - y as a function of
  x - and follows the vehicle ahead of it with the IDM (eq. 16) towards its recorded speed at that time).
  Either way a vehicle is on the road only over the part of the window it was recorded in; one recorded to
  the window's end stays on after it (a run may last longer than the recording, ``extend_s``): at its last
  recorded speed in its last lane (``log``), or reactive as before (``idm``).
* **Safe distance.** Every modelled vehicle keeps a safe distance to the vehicle ahead in its own lane: its
  longitudinal command is bounded by the IDM's interaction term, ``a <= a_max (1 - (s*/s)^2)`` with
  ``s* = s0 + v T + v dv / (2 sqrt(a_max b))`` (eq. 16 with the free-road term left out, the
  parameters of ``SAFE_DISTANCE``; at most ``BRAKE_MAX`` of braking).  "Ahead in its own lane": in front, with the centres less
  than (lane width + the other's width) / 2 apart across the road (a car entering the lane counts).
  The two-vehicle models (SDP, IDM, GT) see only their opponent; the bound is how they answer the rest.
* **Collisions** between oriented footprints of the vehicles' real lengths and widths.  A modelled vehicle
  is *at fault* (:func:`at_fault`) when it ran into the rear of a vehicle in its lane, or moved sideways into
  one faster than that one moved towards it; a replayed vehicle driving into a modelled one (a rear-end, a
  cut-in the log cannot take back) is a collision not at fault (nuPlan's convention).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from . import metrics
from .drivers import IdmParams, idm_acceleration
from .vehicle import VehicleState

BACKGROUNDS = ("log", "idm")
BRAKE_MAX = 8.0  # m/s^2: the strongest braking the safe-distance bound may ask (an emergency stop on dry road)
#: the bound's IDM: the highway set of Treiber & Kesting, "Traffic Flow Dynamics" (2013), Table 11.2 (T 1.0 s,
#: s0 2 m, b 1.5 m/s^2) with a_max the SDP's 4 m/s^2.  The IDM driver's own T 1.6 s (the 2000 paper's) keeps
#: more than US-101's people do (their median smallest headway is 1.15 s): as a bound on every model it braked
#: them hard behind gaps people accept (measured on all 30 scenes: speed RMSE 3.5 m/s against 1.3 unbounded)
SAFE_DISTANCE = IdmParams(T=1.0, s0=2.0, b=1.5)


@dataclass(frozen=True)
class Body:
    """A vehicle on the road at one instant: who, where, how big."""

    vid: str
    state: VehicleState
    length: float
    width: float
    modelled: bool = False


def leader(me: Body, others: Iterable[Body], lane_width: float) -> tuple[Body, float] | None:
    """The nearest vehicle ahead of ``me`` in its own lane and the bumper gap to it, or None."""
    best = None
    for o in others:
        if o.vid == me.vid or o.state.x <= me.state.x:
            continue
        if abs(o.state.y - me.state.y) >= (lane_width + o.width) / 2:
            continue
        gap = o.state.x - me.state.x - (o.length + me.length) / 2
        if best is None or gap < best[1]:
            best = (o, gap)
    return best


def safe_distance_bound(me: Body, others: Iterable[Body], lane_width: float, p: IdmParams = SAFE_DISTANCE) -> float:
    """The largest longitudinal acceleration that keeps ``me`` a safe distance behind its leader (inf: none)."""
    found = leader(me, others, lane_width)
    if found is None:
        return math.inf
    ahead, gap = found
    a = idm_acceleration(me.state.vx, math.inf, gap, me.state.vx - ahead.state.vx, p)
    return max(a, -BRAKE_MAX)


def collision(me: Body, others: Iterable[Body]) -> Body | None:
    """The first vehicle whose footprint overlaps ``me``'s, or None."""
    mine = metrics.footprint(me.state.x, me.state.y, me.state.yaw, me.length, me.width)
    for o in others:
        if o.vid == me.vid or abs(o.state.x - me.state.x) > (o.length + me.length) or abs(o.state.y - me.state.y) > 4.0:
            continue
        if metrics.overlap(mine, metrics.footprint(o.state.x, o.state.y, o.state.yaw, o.length, o.width)):
            return o
    return None


def at_fault(me: Body, other: Body, dt: float) -> bool:
    """Whether ``me`` caused its collision with ``other``: when they already overlapped across the road a step
    before, it is a rear-end and the one behind caused it when it was closing in (behind and slower, the other
    overtook and cut in); otherwise they came together sideways and the one moving towards the other faster
    caused it (a cut-in, or a lane change into a car)."""
    dy_before = (me.state.y - me.state.vy * dt) - (other.state.y - other.state.vy * dt)
    if abs(dy_before) < (me.width + other.width) / 2:
        return me.state.x < other.state.x and me.state.vx > other.state.vx
    towards = -math.copysign(1.0, dy_before)  # the direction from me to the other across the road
    return me.state.vy * towards >= -other.state.vy * towards


class Background:
    """The other vehicles of a scene, stepped at ``dt`` (``mode`` ``log`` or ``idm``).

    ``tracks`` are :class:`policy_tools.scenes.Track` records sampled every ``scene_dt`` from the scene's start."""

    def __init__(self, tracks, scene_dt: float, dt: float, mode: str = "log", lane_width: float = 3.6,
                 params: IdmParams = IdmParams(), window_samples: int | None = None, extend_s: float = 0.0) -> None:
        if mode not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {mode!r}")
        self.tracks, self.scene_dt, self.dt, self.mode, self.lane_width, self.p = list(tracks), scene_dt, dt, mode, lane_width, params
        self.by_id = {tr.vid: tr for tr in self.tracks}
        self.window_samples = window_samples if window_samples is not None else max((t.i1 for t in self.tracks), default=0)
        self.extend_s = extend_s
        self.k = 0
        self.live: dict[str, VehicleState] = {}  # idm: the reactive vehicles' states

    def _span(self, tr) -> tuple[float, float]:
        end = (tr.i1 - 1) * self.scene_dt
        return tr.i0 * self.scene_dt, end + (self.extend_s if tr.i1 >= self.window_samples else 0.0)

    def _recorded(self, tr, t: float) -> VehicleState:
        """The recorded state at ``t`` (linear between samples; after the last one, on at its last speed)."""
        ts = (tr.i0 + np.arange(len(tr.x))) * self.scene_dt
        if t > ts[-1]:
            x, vx = float(tr.x[-1] + tr.vx[-1] * (t - ts[-1])), float(tr.vx[-1])
            return VehicleState(x, float(tr.y[-1]), vx, 0.0)
        x, y, vx, vy = (float(np.interp(t, ts, getattr(tr, f))) for f in ("x", "y", "vx", "vy"))
        return VehicleState(x, y, vx, vy, yaw=math.atan2(vy, max(vx, 1e-6)))

    def bodies(self) -> list[Body]:
        """The other vehicles on the road now."""
        t = self.k * self.dt
        out = []
        for tr in self.tracks:
            t0, t1 = self._span(tr)
            if not t0 - 1e-9 <= t <= t1 + 1e-9:
                continue
            s = self.live.get(tr.vid) if self.mode == "idm" else None
            out.append(Body(tr.vid, s or self._recorded(tr, t), tr.length, tr.width))
        return out

    def step(self, modelled: list[Body]) -> None:
        """Advance by ``dt``; the reactive vehicles answer every vehicle on the road (``modelled`` included)."""
        if self.mode == "idm":
            now = self.bodies()
            everyone = now + modelled
            t = self.k * self.dt
            for b in now:
                tr = self.by_id[b.vid]
                s = b.state
                v0 = max(self._recorded(tr, t).vx, 0.5)
                found = leader(b, everyone, self.lane_width)
                a = (idm_acceleration(s.vx, v0, found[1], s.vx - found[0].state.vx, self.p) if found
                     else idm_acceleration(s.vx, v0, None, 0.0, self.p))
                a = min(max(a, -BRAKE_MAX), self.p.a_max)
                vx = max(s.vx + a * self.dt, 0.0)
                x = s.x + s.vx * self.dt
                y = float(np.interp(x, tr.x, tr.y)) if np.all(np.diff(tr.x) > 0) else s.y  # beyond it: its last y
                vy = (y - s.y) / self.dt
                self.live[b.vid] = VehicleState(x, y, vx, vy, a, 0.0, math.atan2(vy, max(vx, 1e-6)))
        self.k += 1
        if self.mode == "idm":  # a vehicle enters at its first recorded state
            t = self.k * self.dt
            for tr in self.tracks:
                t0, t1 = self._span(tr)
                if tr.vid not in self.live and t0 - 1e-9 <= t <= t1 + 1e-9:
                    self.live[tr.vid] = self._recorded(tr, t)
