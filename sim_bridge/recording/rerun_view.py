"""A run in Rerun: the road with its lane markings, the vehicles as oriented boxes (and, thinner, each
driver's perceived opponent with its 2-sigma position ellipse; on a real scene, the other vehicles of
``/traffic/...`` in their sizes, labelled with their ids), their trajectories,
speed / acceleration / jerk / distance plots, the decision-makers' commands and the run status, on a
``sim_time`` timeline, with a blueprint that opens on that layout.

:class:`RunView` takes messages with the ROS field names (rclpy messages in the live ``rerun_bridge``
node, rosbags-decoded ones when a bag is converted), so the live view and the ``.rrd`` of a bag are
built by the same code.  Each step is logged once: the clock repeats a step while it waits, and the
repeats are dropped here.
"""
from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sim_bridge.core.metrics import distance, footprint

ROLES = ("lkv", "lcv")
TRAIL = 600  # trajectory points shown: 30 s at dt 0.05 (a whole default 20 s run)
COLORS = {"lkv": (66, 135, 245), "lcv": (245, 120, 66)}
TRAFFIC_COLOR = (60, 200, 190)  # the other vehicles of a real scene
STATUS_LEVEL = {"running": "INFO", "completed": "INFO", "timeout": "WARN", "collision": "ERROR", "off_road": "ERROR",
                "fault": "ERROR"}
SHOULDER = 1.0  # m, the scenario's default (``ScenarioConfig.shoulder``)
#: topics the view uses (the bridge subscribes to these; bag conversion reads these)
TOPICS = {**{f"/{r}/{k}": t for r in ROLES for k, t in (("odom", "nav_msgs/msg/Odometry"),
                                                        ("accel", "geometry_msgs/msg/AccelStamped"),
                                                        ("cmd", "geometry_msgs/msg/AccelStamped"),
                                                        ("perceived", "nav_msgs/msg/Odometry"))},
          "/run/status": "diagnostic_msgs/msg/DiagnosticArray", "/sim_clock/status": "diagnostic_msgs/msg/DiagnosticArray",
          "/run/initial_conditions": "std_msgs/msg/String"}
#: a real scene's other vehicles: this latched list (JSON: id, topic, length, width), then each one's odometry
TRAFFIC_LIST = "/traffic/vehicles"


def wanted(topic: str) -> bool:
    """A topic the view draws: the run's, and a scene's traffic (``/traffic/<name>/odom`` and the list)."""
    return topic in TOPICS or topic == TRAFFIC_LIST or (topic.startswith("/traffic/") and topic.endswith("/odom"))


def blueprint():
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(origin=f"plots/{q}", name=name) for q, name in
             (("speed", "speed v_X, m/s"), ("accel", "applied a_X, m/s²"), ("jerk", "jerk, m/s³"),
              ("distance", "footprint distance, m"), ("cmd", "commands a_X, a_Y, m/s²"))]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial2DView(origin="world", name="road (x along the road, y left)",
                              visual_bounds=rrb.VisualBounds2D(x_range=[-20.0, 140.0], y_range=[-12.0, 16.0])),
            rrb.Horizontal(rrb.Grid(*plots), rrb.TextLogView(origin="run", name="run status"), column_shares=[3, 1]),
            row_shares=[2, 3]),
        collapse_panels=True)


def _t(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class RunView:
    rec: Any  # rerun.RecordingStream
    lane_width: float = 3.5
    shoulder: float = SHOULDER
    road_length: float = 400.0
    # the last TRAIL positions: every step logs the strip, so a long (human) run stays linear in size
    trail: dict[str, deque] = field(default_factory=lambda: {r: deque(maxlen=TRAIL) for r in ROLES})
    last: dict[str, dict[str, int]] = field(default_factory=dict)  # topic -> last logged stamp
    poses: dict[str, dict[int, tuple[float, float, float]]] = field(default_factory=lambda: {r: {} for r in ROLES})
    accel: dict[str, tuple[int, float]] = field(default_factory=dict)
    road_logged: bool = False
    traffic: dict[str, tuple[str, float, float]] = field(default_factory=dict)  # topic -> id, length, width

    def road(self) -> None:
        """Lane markings (static): solid road edges, the dashed line between the two lanes."""
        import rerun as rr

        w, x0, x1 = self.lane_width, -50.0, self.road_length
        edges = [[[x0, -w / 2], [x1, -w / 2]], [[x0, 1.5 * w], [x1, 1.5 * w]]]
        kerbs = [[[x0, -w / 2 - self.shoulder], [x1, -w / 2 - self.shoulder]],
                 [[x0, 1.5 * w + self.shoulder], [x1, 1.5 * w + self.shoulder]]]
        self.rec.log("world/road/road_edges", rr.LineStrips2D(kerbs, colors=(200, 60, 60), radii=0.1), static=True)
        dashes = [[[a, w / 2], [a + 3.0, w / 2]] for a in np.arange(x0, x1, 12.0)]
        self.rec.log("world/road/edges", rr.LineStrips2D(edges, colors=(230, 230, 230), radii=0.08), static=True)
        self.rec.log("world/road/lane_line", rr.LineStrips2D(dashes, colors=(230, 230, 230), radii=0.06), static=True)
        for role in ROLES:  # plot styles: each vehicle in its colour
            for q in ("speed", "accel", "jerk"):
                self.rec.log(f"plots/{q}/{role}", rr.SeriesLines(colors=COLORS[role], names=role.upper()), static=True)
            self.rec.log(f"plots/cmd/{role}/a_x", rr.SeriesLines(colors=COLORS[role], names=f"{role.upper()} a_X"),
                         static=True)
        self.rec.log("plots/cmd/lcv/a_y", rr.SeriesLines(colors=(200, 60, 200), names="LCV a_Y"), static=True)
        self.rec.log("plots/distance/footprints", rr.SeriesLines(colors=(40, 160, 80), names="distance"), static=True)
        self.road_logged = True

    def _new(self, topic: str, t_ns: int) -> bool:
        if self.last.get(topic, -1) >= t_ns and topic in self.last:
            return False
        self.last[topic] = t_ns
        return True

    def on_message(self, topic: str, msg: Any, t_ns: int | None = None) -> None:
        """Log one message of the run (rclpy or rosbags object); ``t_ns`` overrides its header stamp."""
        import rerun as rr

        if topic == TRAFFIC_LIST:
            self.traffic = {v["topic"]: (v["id"], float(v["length"]), float(v["width"])) for v in json.loads(msg.data)}
            return
        if topic == "/run/initial_conditions":
            info = json.loads(msg.data)
            self.lane_width = float(info.get("lane_width", self.lane_width))
            self.shoulder = float(info.get("shoulder", self.shoulder))
            self.rec.log("run/initial_conditions", rr.TextDocument(json.dumps(info, indent=1, sort_keys=True),
                                                                   media_type="text/markdown"), static=True)
            self.road()
            return
        if not self.road_logged:
            self.road()
        t = t_ns if t_ns is not None else _t(msg.header.stamp)
        if not self._new(topic, t):
            return
        self.rec.set_time("sim_time", duration=t * 1e-9)
        parts = topic.strip("/").split("/")
        if parts[0] == "traffic":
            if topic in self.traffic:
                self._other(parts[1], self.traffic[topic], msg)
            return
        if topic in ("/run/status", "/sim_clock/status"):
            st = msg.status[0]
            state = next((kv.value for kv in st.values if kv.key == "state"), "")
            # the supervisor's ends and the clock's faults; not the clock's copy of the supervisor's end (``forwarded``)
            forwarded = any(kv.key == "forwarded" for kv in st.values)
            if (state != "running") if topic == "/run/status" else not forwarded:
                self.rec.log("run/status", rr.TextLog(f"{state}: {st.message}", level=STATUS_LEVEL.get(state, "INFO")))
            return
        role, kind = parts[0], parts[1]
        if role not in ROLES:
            return
        if kind == "odom":
            self._odom(role, t, msg)
        elif kind == "perceived":
            self._perceived(role, msg)
        elif kind == "accel":
            ax = float(msg.accel.linear.x)
            self.rec.log(f"plots/accel/{role}", rr.Scalars(ax))
            if role in self.accel and t > self.accel[role][0] > 0:  # as the summary: from the first applied one
                t0, a0 = self.accel[role]
                self.rec.log(f"plots/jerk/{role}", rr.Scalars((ax - a0) / ((t - t0) * 1e-9)))
            self.accel[role] = (t, ax)
        elif kind == "cmd":
            self.rec.log(f"plots/cmd/{role}/a_x", rr.Scalars(float(msg.accel.linear.x)))
            if role == "lcv":
                self.rec.log(f"plots/cmd/{role}/a_y", rr.Scalars(float(msg.accel.linear.y)))

    def _perceived(self, role: str, m: Any) -> None:
        """What ``role``'s driver perceives of its opponent: a thin box with a 2-sigma position ellipse."""
        import rerun as rr

        q = m.pose.pose.orientation
        yaw = 2.0 * math.atan2(q.z, q.w)
        x, y = float(m.pose.pose.position.x), float(m.pose.pose.position.y)
        sx, sy = math.sqrt(max(m.pose.covariance[0], 0.0)), math.sqrt(max(m.pose.covariance[7], 0.0))
        other = "lcv" if role == "lkv" else "lkv"
        corners = footprint(x, y, yaw)
        a = np.linspace(0, 2 * math.pi, 25)
        ellipse = np.c_[x + 2 * sx * np.cos(a), y + 2 * sy * np.sin(a)]
        col = tuple(int(c * 0.6) for c in COLORS[other])
        self.rec.log(f"world/perceived_by_{role}/box", rr.LineStrips2D([corners + corners[:1], ellipse.tolist()],
                                                                     colors=col, radii=0.04))

    def _other(self, name: str, size: tuple[str, float, float], m: Any) -> None:
        """One of a scene's other vehicles: a box of its size, labelled with its recorded id."""
        import rerun as rr

        vid, length, width = size
        q = m.pose.pose.orientation
        yaw = 2.0 * math.atan2(q.z, q.w)
        x, y = float(m.pose.pose.position.x), float(m.pose.pose.position.y)
        corners = footprint(x, y, yaw, length, width)
        self.rec.log(f"world/traffic/{name}/box", rr.LineStrips2D([corners + corners[:1]], colors=TRAFFIC_COLOR,
                                                                 radii=0.1))
        self.rec.log(f"world/traffic/{name}/position", rr.Points2D([[x, y]], colors=TRAFFIC_COLOR, radii=0.25,
                                                                  labels=[vid]))

    def _odom(self, role: str, t: int, m: Any) -> None:
        import rerun as rr

        q = m.pose.pose.orientation
        yaw = 2.0 * math.atan2(q.z, q.w)
        x, y = float(m.pose.pose.position.x), float(m.pose.pose.position.y)
        u, v = float(m.twist.twist.linear.x), float(m.twist.twist.linear.y)
        vx = math.cos(yaw) * u - math.sin(yaw) * v
        color = COLORS[role]
        corners = footprint(x, y, yaw)
        self.rec.log(f"world/{role}/box", rr.LineStrips2D([corners + corners[:1]], colors=color, radii=0.1))
        self.rec.log(f"world/{role}/position", rr.Points2D([[x, y]], colors=color, radii=0.3,
                                                         labels=[f"{role.upper()} {vx * 3.6:.0f} km/h"]))
        self.trail[role].append((x, y))
        self.rec.log(f"world/{role}/trajectory", rr.LineStrips2D([list(self.trail[role])], colors=color, radii=0.05))
        self.rec.log(f"plots/speed/{role}", rr.Scalars(vx))
        self.poses[role][t] = (x, y, yaw)
        other = self.poses["lcv" if role == "lkv" else "lkv"].get(t)
        if other is not None:
            self.rec.log("plots/distance/footprints", rr.Scalars(distance(footprint(x, y, yaw), footprint(*other))))
            for r in ROLES:
                self.poses[r] = {k: p for k, p in self.poses[r].items() if k >= t}


def load_converter() -> Any:
    """Import what :func:`bag_to_rrd` needs and make its blueprint (2-3 s on this machine: Rerun's SDK, and pandas,
    which pyarrow loads for the view's bounds), so that this can be done before the bag is there; returns the
    blueprint."""
    import rerun  # noqa: F401

    from policy_tools.data.bag import typestore

    typestore()
    return blueprint()


def bag_to_rrd(bag: str, out: str, recording_id: str | None = None, loaded: Any = None) -> int:
    """Write the ``.rrd`` of a recorded run (same layout as the live view); returns the messages used.
    ``loaded``: what :func:`load_converter` returned (else it is called now)."""
    from pathlib import Path

    import rerun as rr

    from policy_tools.data.bag import decode, read_bag

    view_blueprint = loaded if loaded is not None else load_converter()

    msgs = [m for m in read_bag(bag) if wanted(m.topic)]  # read (and check) the bag before the recording is created
    # a scene's traffic list first: the recorder may have got the latched list after the first traffic odometry
    msgs.sort(key=lambda m: m.topic != TRAFFIC_LIST)  # stable: the rest stays in log-time order
    rec = rr.RecordingStream("lane_change_sim", recording_id=recording_id or Path(bag).resolve().name)
    rec.save(out, default_blueprint=view_blueprint)
    view = RunView(rec)
    n = 0
    for m in msgs:
        view.on_message(m.topic, decode(m))
        n += 1
    rec.flush()
    rec.disconnect()
    return n
