"""SUMO's drivers through libsumo: ``sumo:lc2013`` and ``sumo:sl2015`` for either role.

A world is one SUMO simulation (libsumo holds one per process) on a two-lane straight road generated for the
run (a net file written to a temporary folder, read at start and removed), stepped once per decision with
``--step-length`` = the decision period.  Each driver is a SUMO vehicle of its own vType: our footprint
(4.5 x 1.8 m), speedFactor 1 (its desired speed is the run's target speed), every other attribute SUMO's
default unless named: ``sumo:lc2013@tau=1.2@lcCooperative=0.5@carFollowModel=Krauss``.  World options:
``duration`` (LC2013's ``--lanechange.duration``, s, default 3: a continuous lane change; SUMO's
instantaneous one teleports sideways, which no vehicle here can follow) and ``lateralResolution`` (SL2015's
sublane width, default 0.8 m).  The LCV is given SUMO's lane-change request into the target lane for the whole
run (TraCI ``changeLane``; SL2015's request is released once it is in the lane); the LKV keeps its lane
(laneChangeMode 0: SUMO still lets it brake for a neighbour's announced change).  An opponent that is not a
SUMO driver is a remote-controlled vehicle put at its perceived state before every step.  Krauss' dawdling
(``sigma``) is seeded from the run's initial states.
"""
from __future__ import annotations

import os
import tempfile
import zlib
from pathlib import Path
from typing import ClassVar
from xml.sax.saxutils import quoteattr

from policy_tools.values import number

from ..drivers import Command, Observation
from ..vehicle import LENGTH, WIDTH
from .params import Lanes, command, library

#: vType attributes a driver may set (SUMO's names; numbers except the three string-valued ones)
VTYPE_KEYS = ("accel", "decel", "emergencyDecel", "apparentDecel", "tau", "minGap", "sigma", "delta", "stepping",
              "speedFactor", "actionStepLength", "lcStrategic", "lcCooperative", "lcSpeedGain", "lcKeepRight",
              "lcAssertive", "lcLookaheadLeft", "lcSpeedGainRight", "lcSigma", "lcImpatience", "lcTimeToImpatience",
              "lcAccelLat", "lcCooperativeSpeed", "lcMaxSpeedLatStanding", "lcMaxSpeedLatFactor", "lcPushy",
              "lcPushyGap", "lcTurnAlignmentDistance", "minGapLat", "maxSpeedLat", "carFollowModel", "latAlignment")
TEXT_KEYS = ("carFollowModel", "latAlignment")
WORLD_KEYS = ("duration", "lateralResolution")
MODELS = {"lc2013": "LC2013", "sl2015": "SL2015"}
ROAD_LENGTH = 100_000.0  # m: longer than any run
X_OFFSET = 1000.0  # m of road behind the vehicles' start
PIP = "libsumo"
LATERAL_TAU = 0.5  # s: how fast our vehicle closes a gap to SUMO's lateral position


def _traci():
    os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")  # libsumo prints a pyarrow version note at import otherwise
    return library("libsumo", PIP, "sumo")


class SumoDriver:
    """One SUMO vehicle as a driver (see the module docstring)."""

    def __init__(self, role: str, model: str, params: dict[str, str], decision_dt: float, name: str) -> None:
        self.ts = _traci()
        self.role, self.name, self.model, self.dt = role, name, MODELS[model], decision_dt
        self.vtype: dict[str, str] = {"carFollowModel": "IDM"}
        self.options: dict[str, float] = {"duration": 3.0, "lateralResolution": 0.8}
        for key, value in params.items():
            if key in WORLD_KEYS:
                self.options[key] = number(value, key, where=f"driver {name!r}")
            elif key in VTYPE_KEYS:
                self.vtype[key] = value if key in TEXT_KEYS else repr(number(value, key, where=f"driver {name!r}"))
            else:
                raise ValueError(f"driver {name!r}: unknown SUMO parameter {key!r} (vType attributes: "
                                 f"{', '.join(VTYPE_KEYS)}; world options: {', '.join(WORLD_KEYS)})")
        if self.model == "LC2013" and not self.options["duration"] > 0:
            raise ValueError(f"driver {name!r}: duration={self.options['duration']:g} s: SUMO's instantaneous lane "
                             "change teleports the vehicle sideways, which no vehicle here can follow; give duration > 0")
        if self.model == "SL2015" and not self.options["lateralResolution"] > 0:
            raise ValueError(f"driver {name!r}: lateralResolution must be > 0 m for SL2015")
        self.world: SumoWorld | None = None
        self.reported: list[tuple[float, float, float, float, int]] = []  # SUMO's (t, x, y, speed, lane) each step

    def world_key(self) -> tuple:
        return self.model, self.dt, self.options["duration"] if self.model == "LC2013" else self.options["lateralResolution"]

    def reset(self) -> None:
        self.world = SumoWorld({self.role: self})
        self.reported = []

    def decide(self, obs: Observation) -> Command:
        return self.world.decide(self.role, obs)


class SumoWorld:
    """One SUMO simulation for one run, with the SUMO drivers of the run as its vehicles ``natives``."""

    _open: ClassVar["SumoWorld | None"] = None  # libsumo runs one simulation per process

    def __init__(self, natives: dict[str, SumoDriver]) -> None:
        self.natives = natives
        self.first = next(iter(natives.values()))
        self.ts = self.first.ts
        self.started = False
        self.t: float | None = None
        self.pre: dict[str, tuple[float, float, float]] = {}  # (x, y, speed) before the step
        self.post: dict[str, tuple[float, float]] = {}  # (speed, lateral speed) after it
        self.lanes: Lanes | None = None

    @classmethod
    def shared(cls, lkv: SumoDriver, lcv: SumoDriver) -> None:
        lkv.world = lcv.world = cls({"lkv": lkv, "lcv": lcv})

    # --- the step -------------------------------------------------------------------------------------
    def decide(self, role: str, obs: Observation) -> Command:
        ts, drv = self.ts, self.natives[role]
        if self.t is None or obs.t > self.t + 1e-9:  # the first decision of this step: sync, step once
            if not self.started:
                self._start(role, obs)
            self._place(role, obs.ego)
            ts.vehicle.setMaxSpeed(role, max(obs.v0, 0.1))
            other = "lcv" if role == "lkv" else "lkv"
            if other not in self.natives:
                self._place(other, obs.other)
                ts.vehicle.setSpeed(other, max(obs.other.vx, 0.0))  # drives on at its speed within the step
            self.pre = {r: (*self.position(r), ts.vehicle.getSpeed(r)) for r in self.natives}
            ts.simulationStep()
            self.post = {r: (ts.vehicle.getSpeed(r), ts.vehicle.getLateralSpeed(r)) for r in self.natives}
            self.t = obs.t
            self._release_request()
            for r, d in self.natives.items():
                d.reported.append((obs.t + drv.dt, *self.position(r), *self._speed_lane(r)))
        else:  # a second SUMO driver of this step: shift it by where our simulation has it
            ts.vehicle.setMaxSpeed(role, max(obs.v0, 0.1))
            shift = obs.ego.x - self.pre[role][0]
            if shift:
                ts.vehicle.moveTo(role, ts.vehicle.getLaneID(role), ts.vehicle.getLanePosition(role) + shift)
                d = drv.reported[-1]
                drv.reported[-1] = (d[0], d[1] + shift, *d[2:])
        speed, lateral = self.post[role]
        # across: SUMO's lateral speed, plus closing the gap to SUMO's lateral position in LATERAL_TAU (SUMO puts a
        # non-sublane vehicle back on its lane's centre at the end of a change: a scene's LCV starts off it)
        return command(obs, speed, lateral + (self.pre[role][1] - obs.ego.y) / LATERAL_TAU, drv.dt)

    def position(self, role: str) -> tuple[float, float]:
        """SUMO's (x, y) of a vehicle in this simulator's frame."""
        ts = self.ts
        return (ts.vehicle.getLanePosition(role) - self.x0,
                self.lanes.centre(ts.vehicle.getLaneIndex(role)) + ts.vehicle.getLateralLanePosition(role))

    def _speed_lane(self, role: str) -> tuple[float, int]:
        return self.ts.vehicle.getSpeed(role), self.ts.vehicle.getLaneIndex(role)

    def _place(self, role: str, s) -> None:
        """Put a vehicle at a state of ours: along its lane (a native keeps its lane and lateral position, which
        SUMO's lane change owns), across it too for a remote-controlled opponent; its speed now."""
        ts = self.ts
        if role in self.natives:
            ts.vehicle.moveTo(role, ts.vehicle.getLaneID(role), s.x + self.x0)
        else:
            lane = self.lanes.index(s.y)
            ts.vehicle.moveTo(role, f"road_{lane}", s.x + self.x0)
            ts.vehicle.setLateralLanePosition(role, s.y - self.lanes.centre(lane))
        ts.vehicle.setPreviousSpeed(role, max(s.vx, 0.0))

    def _release_request(self) -> None:
        """SL2015: the LCV's lane-change request ends once it is in the target lane (else it keeps pressing
        sideways); LC2013's ends with its manoeuvre."""
        if "lcv" in self.natives and self.first.model == "SL2015" and not self.released:
            if self.ts.vehicle.getLaneIndex("lcv") == self.lanes.target:
                self.ts.vehicle.changeLane("lcv", self.lanes.target, 0.0)
                self.released = True

    # --- the run's simulation -----------------------------------------------------------------------------
    def _start(self, role: str, obs: Observation) -> None:
        ts = self.ts
        if SumoWorld._open is not None and SumoWorld._open is not self:
            SumoWorld._open.close()
        self.lanes = Lanes.of(role, obs)
        other = "lcv" if role == "lkv" else "lkv"
        states = {role: obs.ego, other: obs.other}
        self.x0 = X_OFFSET - min(s.x for s in states.values())
        seed = zlib.crc32(repr(sorted((r, s.x, s.y, s.vx) for r, s in states.items())).encode()) & 0x7FFFFFFF
        model, d = self.first.model, self.first
        with tempfile.TemporaryDirectory(prefix="lane_change_sumo_") as tmp:
            net, routes = Path(tmp, "road.net.xml"), Path(tmp, "road.rou.xml")
            net.write_text(network(self.lanes.width))
            routes.write_text(vtypes(model, {r: n.vtype for r, n in self.natives.items()}))
            opts = (["--lateral-resolution", repr(d.options["lateralResolution"])] if model == "SL2015"
                    else ["--lanechange.duration", repr(d.options["duration"])])
            try:
                ts.start(["sumo", "-n", str(net), "-r", str(routes), "--step-length", repr(d.dt), "--seed", str(seed),
                          "--no-step-log", "--no-warnings", "--collision.action", "none", "--begin", "0", *opts])
            except Exception as exc:  # libsumo raises its own TraCIException / FatalError types
                raise ValueError(f"SUMO refused the drivers {sorted({n.name for n in self.natives.values()})}: "
                                 f"{exc}") from None
        SumoWorld._open = self
        for i, (r, s) in enumerate(states.items()):  # inserted far apart (SUMO checks the gaps), then moved
            lane = self.lanes.index(s.y)
            ts.vehicle.add(r, "road", typeID=r if r in self.natives else "opponent", depart="now",
                           departLane=str(lane), departPos=repr(X_OFFSET + 2000.0 * (i + 1)),
                           departSpeed=repr(max(s.vx, 0.0)))
        ts.simulationStep()  # insertion
        missing = set(states) - set(ts.vehicle.getIDList())
        if missing:
            raise RuntimeError(f"SUMO did not insert {sorted(missing)} at the run's start {states}")
        for r, s in states.items():
            ts.vehicle.moveTo(r, f"road_{self.lanes.index(s.y)}", s.x + self.x0)
            ts.vehicle.setPreviousSpeed(r, max(s.vx, 0.0))
            if r in self.natives:
                ts.vehicle.setLateralLanePosition(r, s.y - self.lanes.centre(self.lanes.index(s.y)))
                ts.vehicle.setMaxSpeed(r, max(s.vx, 0.1))  # until its own decision names its target speed
            else:
                ts.vehicle.setSpeedMode(r, 0)
                ts.vehicle.setLaneChangeMode(r, 0)
        if "lkv" in self.natives:
            ts.vehicle.setLaneChangeMode("lkv", 0)
        if "lcv" in self.natives:
            ts.vehicle.changeLane("lcv", self.lanes.target, 1e9)
        self.released = False
        self.started = True

    def close(self) -> None:
        if self.started and SumoWorld._open is self:
            self.ts.close()
            SumoWorld._open = None


def network(width: float) -> str:
    """A straight two-lane edge along x (SUMO's y to the left, as ours), lane 0 on the right."""
    L = ROAD_LENGTH
    lanes = "\n".join(f'    <lane id="road_{i}" index="{i}" speed="70.00" length="{L:.2f}" width="{width:.3f}" '
                      f'shape="0.00,{(i - 1.5) * width:.3f} {L:.2f},{(i - 1.5) * width:.3f}"/>' for i in (0, 1))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50">
  <location netOffset="0.00,0.00" convBoundary="0.00,0.00,{L:.2f},0.00" origBoundary="0.00,0.00,{L:.2f},0.00" projParameter="!"/>
  <edge id="road" from="A" to="B" priority="-1">
{lanes}
  </edge>
  <junction id="A" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,{-2 * width:.3f}"/>
  <junction id="B" type="dead_end" x="{L:.2f}" y="0.00" incLanes="road_0 road_1" intLanes="" shape="{L:.2f},{-2 * width:.3f} {L:.2f},0.00"/>
</net>
"""


def vtypes(model: str, natives: dict[str, dict[str, str]]) -> str:
    """The route file: one vType per SUMO driver (by role), one for a remote-controlled opponent, the route."""
    base = {"length": repr(LENGTH), "width": repr(WIDTH), "speedFactor": "1", "speedDev": "0"}
    rows = []
    for vid, attrs in (*natives.items(), ("opponent", {})):
        a = base | {"laneChangeModel": model} | attrs
        rows.append(f'  <vType id="{vid}" ' + " ".join(f"{k}={quoteattr(v)}" for k, v in a.items()) + "/>")
    return "<routes>\n" + "\n".join(rows) + '\n  <route id="road" edges="road"/>\n</routes>\n'
