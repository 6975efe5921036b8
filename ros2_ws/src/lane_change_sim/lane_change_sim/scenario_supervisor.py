"""scenario_supervisor: sets the run's initial conditions, judges it with the core's metrics, ends it.

It publishes the initial conditions (``/run/initial_conditions``, latched JSON: seeded Table I or harsh
starts, explicit values, or a real scene's: ``scene``, the people's states, target speeds and sizes), a
status per step (``/run/status``, diagnostic_msgs/DiagnosticArray: state running / collision / completed /
timeout / off_road / fault), road and vehicle markers (``/run/markers``,
visualization_msgs/MarkerArray), and at the end ``summary.json`` in ``out`` with the same fields as the
batch evaluation's per-run summary.  On a real scene it judges with the core's scene judge
(:class:`sim_bridge.core.scene_run.Judge`: collisions with every vehicle, at fault or not, the lane change)
and the summary holds the scene's scores against its people (the row ``evaluate --scenes`` writes).
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, Point
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from policy_tools.defaults import data_dir
from policy_tools.scenes import load_scene
from sim_bridge.core.drivers import Command
from sim_bridge.core.scenario import (
    CONDITIONS,
    InitialConditions,
    ScenarioConfig,
    Trace,
    check_steps,
    initial_conditions,
    summarize,
)
from sim_bridge.core.scene_run import Judge, SceneConfig, bodies, last_step, run_times, start_states, target_speeds
from sim_bridge.core.traffic import BACKGROUNDS
from sim_bridge.core.vehicle import LENGTH, WIDTH
from sim_bridge.evaluation.scenes import SceneRun, score
from sim_bridge.recording.cdr import AccelView, OdometryView, accel_view, odometry_view

from .common import (
    EXIT_CODES,
    LATCHED,
    RELIABLE,
    ROLES,
    StartupError,
    TrafficView,
    declare,
    dt_to_ns,
    foreign_data,
    from_odometry,
    json_msg,
    publisher_nodes,
    refuse_a_second_run,
    run,
    stamp,
    status_msg,
    status_state,
    step_at,
    step_of,
    watch_clock,
    without_sim_clock,
)


class ScenarioSupervisor(Node):
    def __init__(self) -> None:
        super().__init__("scenario_supervisor", parameter_overrides=without_sim_clock())
        self.seed = declare(self, "seed", 0, "seed of the initial conditions and the sensing noise", 0, 2**31 - 1)
        condition = declare(self, "condition", "nominal", "nominal or harsh (near-collision start, noisy sensing)",
                            choices=CONDITIONS)
        dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        decision_dt = declare(self, "decision_dt", 0.1, "decision period, s (a multiple of dt)", 0.01, 1.0)
        try:
            check_steps(dt, decision_dt, ("parameter 'dt'", "parameter 'decision_dt'"))
        except ValueError as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: {exc}") from None
        self.cfg = ScenarioConfig(dt=dt, decision_dt=decision_dt,
                                  t_max=declare(self, "t_max", 20.0, "time limit, s", 0.1, 3600.0),
                                  lane_width=declare(self, "lane_width", 3.5, "lane width, m", 2.5, 5.0),
                                  shoulder=declare(self, "shoulder", 1.0, "shoulder beyond each outer lane, m (a "
                                                   "footprint beyond it ends the run off_road)", 0.0, 10.0),
                                  vehicle_model=declare(self, "vehicle_model", "point_mass", "vehicle model",
                                                        choices=("point_mass", "ks", "st")),
                                  condition=condition)
        explicit = {f: declare(self, f, math.nan, f"explicit initial {f} in m or m/s (NaN: from the seed)")
                    for f in ("x_lkv", "v_lkv", "x_lcv", "v_lcv")}
        ic = initial_conditions(self.seed, condition)
        self.ic = InitialConditions(**{f: (v if math.isfinite(explicit[f]) else getattr(ic, f)) for f, v in vars(ic).items()})
        self.models = {r: declare(self, f"{r}_model", "", f"name of the {r.upper()}'s decision-maker (for the summary)")
                       for r in ROLES}
        self.out = declare(self, "out", "", "folder for summary.json ('' = do not write)")
        self.dt_ns = dt_to_ns(dt)
        self.scene = self._load_scene(dt, decision_dt)
        self.trace = Trace(self.cfg)
        self.states: dict[str, dict[int, OdometryView]] = {r: {} for r in ROLES}
        self.accels: dict[str, dict[int, tuple[float, float]]] = {r: {} for r in ROLES}
        self.cmds: dict[str, Command] = {r: Command(0.0) for r in ROLES}
        self.k = 0
        self.shown: tuple[int, dict] | None = None  # the latest step with markers, and its states (a repeat repeats them)
        self.exit_code = None
        self.status_pub = self.create_publisher(DiagnosticArray, "/run/status", RELIABLE)
        self.marker_pub = self.create_publisher(MarkerArray, "/run/markers", RELIABLE)
        checked = declare(self, "domain_checked", False, "the launcher's clock has made sure that no other run uses "
                          "this ROS domain (no discovery wait here)")
        refuse_a_second_run(self, "/run/initial_conditions", "scenario_supervisor", 0.0 if checked else 2.0)
        init_pub = self.create_publisher(String, "/run/initial_conditions", LATCHED)
        init_pub.publish(json_msg({"seed": self.seed, "condition": condition, "lane_width": self.cfg.lane_width,
                                   "shoulder": self.cfg.shoulder,
                                   "initial": vars(self.ic), "dt": dt, **self._scene_conditions()}))
        for r in ROLES:
            # read off the CDR bytes (odometry_view, accel_view): rclpy's deserialising costs 0.05-0.14 ms a message
            self.create_subscription(Odometry, f"/{r}/odom", lambda b, r=r: self._on_odom(r, b), RELIABLE, raw=True)
            self.create_subscription(AccelStamped, f"/{r}/accel", lambda b, r=r: self._on_accel(r, b), RELIABLE, raw=True)
            self.create_subscription(AccelStamped, f"/{r}/cmd", lambda b, r=r: self._on_cmd(r, b), RELIABLE, raw=True)
        self.create_subscription(DiagnosticArray, "/sim_clock/status", self._on_clock_status, RELIABLE)
        watch_clock(self, lambda message: self._finish("fault", self.k, message, node="/sim_clock"))
        # human drivers report when they fall back to the safe behaviour (and when the person is back)
        self.driver_state: dict[str, str] = {}
        self.driver_events: list[dict] = []
        for r in ROLES:
            self.create_subscription(DiagnosticArray, f"/{r}/driver_status", lambda d, r=r: self._on_driver(r, d), RELIABLE)

    def _load_scene(self, dt: float, decision_dt: float):
        """The real scene of parameter ``scene`` ('' = Table I), with its run's judge; the road is the scene's."""
        key = declare(self, "scene", "", "a real scene as policy-tools scenes prints it (FILE:LCV_ID@Ts; '' = Table I)")
        data = declare(self, "data", "", "the data folder scene files are relative to ('' = $LANE_CHANGE_DATA or "
                       "../shared/data)")
        self.scene_cfg = SceneConfig(dt=dt, decision_dt=decision_dt,
                                     background=declare(self, "background", "log", "a scene's other vehicles: log or "
                                                        "idm (for the summary; traffic_player plays them)",
                                                        choices=BACKGROUNDS),
                                     safe_distance=declare(self, "safe_distance", True, "a scene's models keep a safe "
                                                           "distance to the vehicle ahead (the drivers apply it)"),
                                     extend_s=declare(self, "extend_s", SceneConfig.extend_s, "s a scene run goes on "
                                                      "after the recording", 0.0, 60.0))
        if not key:
            return None
        try:
            scene = load_scene(key, data or data_dir())
        except (ValueError, OSError) as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'scene': {exc}") from None
        self.cfg = replace(self.cfg, lane_width=scene.lane_width, t_max=last_step(scene, self.scene_cfg) * dt)
        self.judge = Judge(self.scene_cfg, edges=scene.road_edges)
        self.scene_steps: dict[str, list] = {r: [] for r in ROLES}
        self.traffic = TrafficView(self, self._advance)
        return scene

    def _scene_conditions(self) -> dict:
        if self.scene is None:
            return {}
        start, v0 = start_states(self.scene), target_speeds(self.scene)
        tr = {"lkv": self.scene.lkv, "lcv": self.scene.lcv}
        return {"scene": self.scene.key, "states": {r: [start[r].x, start[r].y, start[r].vx, start[r].vy] for r in ROLES},
                "v0": v0, "ids": {r: tr[r].vid for r in ROLES}, "sizes": {r: [tr[r].length, tr[r].width] for r in ROLES},
                "safe_distance": self.scene_cfg.safe_distance, "background": self.scene_cfg.background}

    def _refused(self, role: str, topic: str, m: OdometryView | AccelView) -> bool:
        """End the run as a fault if ``m`` on /role/topic cannot be this run's data (see ``foreign_data``)."""
        why = foreign_data(m, role)
        if why is None:
            return False
        if self.exit_code is None:
            name = f"/{role}/{topic}"
            senders = ", ".join(publisher_nodes(self, name)) or "an unknown node"
            self._finish("fault", self.k, f"foreign data on {name} at t = {self.k * self.cfg.dt:.2f} s: {why}; "
                         f"published by {senders}", node=name)
        return True

    def _on_cmd(self, role: str, data: bytes) -> None:
        m = accel_view(data)
        if not self._refused(role, "cmd", m):
            self.cmds[role] = Command(m.ax, m.ay)

    def _on_accel(self, role: str, data: bytes) -> None:
        m = accel_view(data)
        if self._refused(role, "accel", m):
            return
        self.accels[role][step_at(m.stamp_ns, self.dt_ns)] = (m.ax, m.ay)
        self._advance()

    def _on_odom(self, role: str, data: bytes) -> None:
        m = odometry_view(data)
        if self._refused(role, "odom", m):
            return
        k = step_at(m.stamp_ns, self.dt_ns)
        if k < self.k and self.trace.t:
            self._status(k)  # a repeated step: repeat the answer, and its markers (for an observer that joined late)
            self._show(k)
            return
        self.states[role][k] = m
        self._advance()

    def _advance(self) -> None:
        while self.exit_code is None and all(self.k in self.states[r] and self.k in self.accels[r] for r in ROLES):
            k = self.k
            if self.scene is not None and not self.traffic.ready(k):
                return
            s = {r: from_odometry(self.states[r].pop(k), self.accels[r].pop(k)) for r in ROLES}
            if self.scene is None:
                reason = self.trace.add(k * self.cfg.dt, s["lkv"], s["lcv"], self.cmds["lkv"], self.cmds["lcv"])
            else:  # the scene's judge decides; Trace keeps the states for the summary
                self.trace.record(k * self.cfg.dt, s["lkv"], s["lcv"], self.cmds["lkv"], self.cmds["lcv"])
                reason = self.trace.end_reason = self._judge_scene(k, s)
            self.shown = (k, s) if k % 5 == 0 or reason else None
            if reason:  # the last markers before the end, on which the observers stop
                self._show(k)
                self._finish(reason, k)
            else:  # the status first: the clock waits for it, nothing waits for the markers (0.25 ms to build and send)
                self._status(k)
                self._show(k)
            self.k += 1

    def _show(self, k: int) -> None:
        """Step k's markers, if it is the latest step with markers and something reads them."""
        if self.shown is not None and self.shown[0] == k and self.marker_pub.get_subscription_count() > 0:
            self.marker_pub.publish(self._markers(self.shown[1], k))

    def _judge_scene(self, k: int, s: dict) -> str | None:
        """The scene judge's verdict on step k: collision, or at the last step completed / timeout."""
        for r in ROLES:
            self.scene_steps[r].append(s[r])
        ended = self.judge.add(k * self.cfg.dt, bodies(self.scene, s), self.traffic.bodies(k))
        self.trace.in_lane_since = self.judge.in_lane_since  # the summary's lane_change_time
        if ended:
            self.trace.off_road = self.judge.off_road or None
            self.trace.collision_time = k * self.cfg.dt if self.judge.end == "collision" else None
            return self.judge.end
        if k >= last_step(self.scene, self.scene_cfg):
            return "completed" if self.judge.settled else "timeout"
        return None

    def _scene_summary(self) -> dict:
        """The scene's row of scenes.csv for this run, and its judge's verdict."""
        n = len(self.scene_steps["lkv"])
        times = run_times(self.scene, self.scene_cfg)
        at = [i for i, t in enumerate(times) if int(round(t / self.cfg.dt)) < n]
        idx = [int(round(times[i] / self.cfg.dt)) for i in at]
        arr = {r: {f: np.array([getattr(self.scene_steps[r][j], f) for j in idx]) for f in ("x", "y", "vx", "vy")}
               for r in ROLES}
        run = SceneRun({}, arr["lkv"], arr["lcv"], {}, self.judge.end, self.judge.hit, self.judge.fault,
                       self.judge.settled)
        row = score(self.scene, run, self.models["lkv"], self.models["lcv"])
        return {"scene": row, "background": self.scene_cfg.background, "safe_distance": self.scene_cfg.safe_distance}

    def _on_driver(self, role: str, d: DiagnosticArray) -> None:
        state, text = status_state(d), d.status[0].message if d.status else ""
        if self.driver_state.get(role) != f"{state}: {text}":
            self.driver_state[role] = f"{state}: {text}"
            self.driver_events.append({"t": step_of(d.header.stamp, self.dt_ns) * self.cfg.dt, "role": role,
                                       "state": state, "reason": text})
            self.get_logger().warning(f"{role.upper()} driver: {state} ({text})")

    def _status(self, k: int, state: str = "running", message: str = "running") -> None:
        values = {"seed": self.seed, "t": k * self.cfg.dt}
        fallback = {r: v for r, v in self.driver_state.items() if v.startswith("fallback")}
        for r, v in fallback.items():
            values[f"{r}_driver"] = v
        if fallback and state == "running":
            message = "running; " + "; ".join(f"{r.upper()} driver {v}" for r, v in fallback.items())
        self.status_pub.publish(status_msg("scenario_supervisor", state, message, k, self.dt_ns, values))

    def _on_clock_status(self, d: DiagnosticArray) -> None:
        forwarded = any(kv.key == "forwarded" for kv in d.status[0].values)  # this supervisor's own end, replayed
        if status_state(d) == "fault" and not forwarded and self.exit_code is None:
            node = next((kv.value for kv in d.status[0].values if kv.key == "node"), "")
            self._finish("fault", self.k, d.status[0].message, node=node)

    def _finish(self, reason: str, k: int, message: str = "", node: str = "") -> None:
        self.trace.end_reason = self.trace.end_reason or reason
        meta = {"seed": self.seed, "models": self.models, "initial": vars(self.ic), "source": "ros2"}
        if self.trace.t:
            summary = summarize(self.trace, meta)
            if self.scene is not None:
                summary |= self._scene_summary()
        else:
            summary = {**meta, "end_reason": reason}
        if reason == "fault":
            summary["end_reason"], summary["fault"], summary["node"] = "fault", message, node
        if self.driver_events:
            summary["driver_events"] = self.driver_events
        written = self._write_summary(summary) if self.out else True
        off = f" (the {self.trace.off_road.upper()} left the road)" if reason == "off_road" else ""
        msg = message or f"run ended: {reason} at t = {k * self.cfg.dt:.2f} s{off}"
        self._status(k, reason, msg)
        self.get_logger().info(msg)
        self.exit_code = EXIT_CODES[reason] if written else EXIT_CODES["fault"]

    def _write_summary(self, summary: dict) -> bool:
        """Write ``out``/summary.json unless a judge wrote it first; False (logged) if the disk refuses it."""
        path = Path(self.out) / "summary.json"
        try:  # the first judge of the run writes it: the launcher may have found a fault first
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "x") as f:
                f.write(json.dumps(summary, indent=2, sort_keys=True))
        except FileExistsError:
            self.get_logger().warning(f"{path} exists already (the launcher judged the run); not overwritten")
        except OSError as exc:  # a full or read-only disk: the run's result is on the terminal, not in the file
            path.unlink(missing_ok=True)
            self.get_logger().error(f"could not write {path}: {exc.strerror} (the run ended: {summary['end_reason']})")
            return False
        return True

    def _markers(self, s, k: int) -> MarkerArray:
        arr = MarkerArray()
        for i, (r, color) in enumerate((("lkv", (0.2, 0.4, 1.0)), ("lcv", (1.0, 0.3, 0.2)))):
            m = Marker()
            m.header.frame_id, m.header.stamp = "map", stamp(k, self.dt_ns)
            m.ns, m.id, m.type, m.action = "vehicles", i, Marker.CUBE, Marker.ADD
            m.pose.position.x, m.pose.position.y, m.pose.position.z = s[r].x, s[r].y, 0.75
            m.pose.orientation.z, m.pose.orientation.w = math.sin(s[r].yaw / 2), math.cos(s[r].yaw / 2)
            m.scale.x, m.scale.y, m.scale.z = LENGTH, WIDTH, 1.5
            m.color.r, m.color.g, m.color.b, m.color.a = (*color, 1.0)
            arr.markers.append(m)
        for j, y in enumerate((-self.cfg.lane_width / 2, self.cfg.lane_width / 2, 1.5 * self.cfg.lane_width)):
            m = Marker()
            m.header.frame_id, m.header.stamp = "map", stamp(k, self.dt_ns)
            m.ns, m.id, m.type, m.action = "road", j, Marker.LINE_STRIP, Marker.ADD
            x0 = min(s["lkv"].x, s["lcv"].x) - 50
            m.points = [Point(x=x0, y=y), Point(x=x0 + 150, y=y)]
            m.scale.x = 0.15
            m.color.r = m.color.g = m.color.b = m.color.a = 1.0
            arr.markers.append(m)
        return arr


def main(argv: list[str] | None = None) -> int:
    return run(ScenarioSupervisor, argv)


if __name__ == "__main__":
    raise SystemExit(main())
