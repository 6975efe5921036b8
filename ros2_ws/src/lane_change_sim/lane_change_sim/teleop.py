"""The part of the teleop nodes that does not depend on the input device.

A teleop node drives one vehicle (namespace ``/lkv`` or ``/lcv``) like the other decision-makers: for
every step k of its vehicle's ``odom`` it publishes ``cmd`` stamped t_k, here the core's
:class:`~sim_bridge.core.human.HumanDriver` command for what the person is doing now.  It publishes
``driver_status`` (diagnostic_msgs/DiagnosticArray: ``driving`` or ``fallback`` with the reason) when
that changes, and its ``driver_info`` (latched) for the recorder.
"""
from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import String

from sim_bridge.core.drivers import Command, Observation
from sim_bridge.core.human import HumanDriver, HumanParams

from .common import (
    LATCHED,
    RELIABLE,
    ROLES,
    accel_msg,
    declare,
    dt_to_ns,
    from_odometry,
    status_msg,
    status_state,
    step_of,
    stop_on_run_end,
)


class TeleopNode(Node):
    device = ""
    default_timeout = 0.0
    steer_input = "rate"  # keys turn the wheel; a stick's axis is the angle ("angle")
    default_lane_assist = True

    def __init__(self, name: str) -> None:
        super().__init__(name)
        ns = self.get_namespace().strip("/")
        self.role = declare(self, "role", ns if ns in ROLES else "lcv", "which vehicle the person drives", choices=ROLES)
        self.other = "lcv" if self.role == "lkv" else "lkv"
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        d = HumanParams()
        p = {f: declare(self, f, float(getattr(d, f)), desc, lo, hi) for f, desc, lo, hi in (
            ("ax_min", "strongest braking command, m/s^2", -10.0, 0.0),
            ("ax_max", "strongest throttle command, m/s^2", 0.0, 10.0),
            ("ay_max", "largest lateral command, m/s^2", 0.0, 5.0),
            ("ramp", "how fast the command follows the input, m/s^3", 0.1, 100.0),
            ("lane_kp", "lane-keeping assist gain on the lane offset, 1/s^2", 0.0, 10.0),
            ("lane_kd", "lane-keeping assist gain on the lateral speed, 1/s", 0.0, 10.0),
            ("fallback_decel", "deceleration of the fallback, m/s^2", 0.0, 5.0),
            ("steer_max", "largest steering angle, rad", 0.001, 0.6),
            ("steer_rate", "how fast a held steering key turns the wheel, rad/s", 0.001, 1.0),
            ("centre_rate", "self-centring rate, and how fast a stick's angle is reached, rad/s", 0.001, 1.0))}
        p["steering"] = declare(self, "steering", True, "a steered car (false: the input commands a_Y directly)")
        p["lane_assist"] = declare(self, "lane_assist", self.default_lane_assist,
                                   "lane-keeping assist while the steering is centred and untouched")
        p["steer_input"] = self.steer_input
        p["input_timeout_s"] = declare(self, "input_timeout_s", self.default_timeout,
                                       "no input for this long -> fallback (0 = never)", 0.0, 600.0)
        self.human = HumanDriver(self.role, HumanParams(**p))
        self.dt_ns = dt_to_ns(self.dt)
        self.initial: dict | None = None
        self.states: dict[str, dict[int, Odometry]] = {r: {} for r in ROLES}
        self.sent: dict[int, Command] = {}
        self.cmd = Command(0.0)
        self.run_state = "waiting"
        self.run_message = ""
        self.t_sim = 0.0
        self.exit_code = None
        self.reported = ""
        self.pub = self.create_publisher(AccelStamped, "cmd", RELIABLE)
        self.status_pub = self.create_publisher(DiagnosticArray, "driver_status", RELIABLE)
        info = {"kind": "human", "input": self.device, "role": self.role, **p}
        self.create_publisher(String, "driver_info", LATCHED).publish(String(data=json.dumps(info, sort_keys=True)))
        self.create_subscription(String, "/run/initial_conditions", self._on_initial, LATCHED)
        for r in ROLES:
            self.create_subscription(Odometry, f"/{r}/odom", lambda m, r=r: self._on_odom(r, m), RELIABLE)
        self.create_subscription(DiagnosticArray, "/run/status", self._on_run_status, RELIABLE)
        stop_on_run_end(self)

    def _on_initial(self, msg: String) -> None:
        self.initial = self.initial or json.loads(msg.data)
        for k in sorted(set(self.states[self.role]) & set(self.states[self.other])):
            self._step(k)

    def _on_run_status(self, d: DiagnosticArray) -> None:
        self.run_state = status_state(d)
        self.run_message = d.status[0].message if d.status else ""

    def _on_odom(self, role: str, m: Odometry) -> None:
        k = step_of(m.header.stamp, self.dt_ns)
        self.states[role][k] = m
        if k in self.states[self.role] and k in self.states[self.other]:
            self._step(k)

    def state(self, role: str):
        """The latest state of a vehicle (or None)."""
        s = self.states[role]
        return from_odometry(s[max(s)]) if s else None

    def _step(self, k: int) -> None:
        if self.initial is None:
            return
        if k in self.sent:  # the clock repeats a step: repeat the answer
            self.pub.publish(accel_msg(self.sent[k].ax, self.sent[k].ay, k, self.dt_ns))
            return
        ego, other = from_odometry(self.states[self.role][k]), from_odometry(self.states[self.other][k])
        self.t_sim = k * self.dt
        obs = Observation(self.t_sim, ego, other, self.initial["initial"][f"v_{self.role}"], self.initial["lane_width"], 0.0)
        self.poll_input()
        self.cmd = self.human.decide(obs, time.monotonic())
        self.sent[k] = self.cmd
        self.pub.publish(accel_msg(self.cmd.ax, self.cmd.ay, k, self.dt_ns))
        reason = self.human.fallback_reason
        report = f"fallback: {reason}" if reason else "driving"
        if report != self.reported:
            self.reported = report
            state = "fallback" if reason else "driving"
            self.status_pub.publish(status_msg(self.get_name(), state, reason or "the person drives", k, self.dt_ns,
                                               level=DiagnosticStatus.WARN if reason else DiagnosticStatus.OK))
            if reason:  # (rclpy: one severity per call site)
                self.get_logger().warning(report)
            else:
                self.get_logger().info(report)
        for r in ROLES:
            for old in [j for j in self.states[r] if j < k - 2]:
                del self.states[r][old]
        self.sent.pop(k - 5, None)

    def poll_input(self) -> None:
        """Bring the person's input up to date (devices read on demand override this)."""
