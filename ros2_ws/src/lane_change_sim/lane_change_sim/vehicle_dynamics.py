"""vehicle_dynamics: one vehicle's model, stepped once per simulation step (namespace /lkv or /lcv).

At /clock t_k it publishes its state at t_k (``odom``, nav_msgs/Odometry; ``accel``, the applied
acceleration); on the command for step k (``cmd``, geometry_msgs/AccelStamped: a_X, a_Y in the road
frame) it integrates to t_{k+1}, to publish once the clock gets there.  Initial state: the run's
initial conditions from the supervisor (``/run/initial_conditions``: Table I's, or a real scene's states).

Command watchdog (``cmd_timeout_s`` > 0, set by the launcher in real-time runs): when the command for a
step has not come ``cmd_timeout_s`` wall seconds after the vehicle published that step (from step 1 on),
the vehicle drives itself with the core's fallback (brake gently, hold the nearest lane) until commands
come again, and says so on ``driver_status`` (the supervisor puts it in the summary's driver events).
So no car drives on a stale command, and a stopped driver does not stall a real-time run.
"""
from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from sim_bridge.core.human import HumanParams, fallback_command
from sim_bridge.core.scenario import InitialConditions
from sim_bridge.core.vehicle import VehicleState, make_vehicle
from sim_bridge.recording.cdr import accel_view, leading_time_ns

from .common import (
    LATCHED,
    RELIABLE,
    ROLES,
    accel_msg,
    declare,
    dt_to_ns,
    foreign_data,
    publisher_nodes,
    run,
    status_msg,
    step_at,
    step_of,
    stop_on_run_end,
    to_odometry,
    without_sim_clock,
)


class VehicleDynamics(Node):
    def __init__(self) -> None:
        super().__init__("vehicle_dynamics", parameter_overrides=without_sim_clock())
        ns = self.get_namespace().strip("/")
        self.role = declare(self, "role", ns if ns in ROLES else "lkv", "which vehicle this is", choices=ROLES)
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        self.model_kind = declare(self, "vehicle_model", "point_mass", "vehicle model",
                                  choices=("point_mass", "ks", "st"))
        self.cmd_timeout = declare(self, "cmd_timeout_s", 0.0, "real-time runs: wall time without a command after "
                                   "which the vehicle brakes gently and holds its lane by itself (0 = never)", 0.0, 60.0)
        self.dt_ns = dt_to_ns(self.dt)
        self.lane_width = 3.5
        self.fallback: str = ""  # why the vehicle drives itself ('' = it follows its driver)
        self.fallback_ax = 0.0
        self.published_at = 0.0
        self.model = None
        self.k = 0  # the step of the model's current state
        self.clock_k = -1
        self.published = -1
        self.last = None
        self.exit_code = None
        self.odom_pub = self.create_publisher(Odometry, "odom", RELIABLE)
        self.accel_pub = self.create_publisher(AccelStamped, "accel", RELIABLE)
        self.create_subscription(String, "/run/initial_conditions", self._on_initial, LATCHED)
        self.create_subscription(Clock, "/clock", self._on_clock, RELIABLE, raw=True)  # its time read off the bytes
        self.create_subscription(AccelStamped, "cmd", self._on_cmd, RELIABLE, raw=True)  # read by accel_view
        self.status_pub = self.create_publisher(DiagnosticArray, "driver_status", RELIABLE)
        self.other_k, self.other_at = -1, 0.0  # the other vehicle's latest state: the driver needs both
        self.last_check = time.monotonic()
        self.behind_since: float | None = None
        self.reported_behind = -1
        if self.cmd_timeout == 0:  # lockstep: say when the clock has moved on without this vehicle's command
            self.create_timer(0.25, self._check_behind, clock=RclClock(clock_type=ClockType.STEADY_TIME))
        if self.cmd_timeout > 0:
            other = "lcv" if self.role == "lkv" else "lkv"
            self.create_subscription(Odometry, f"/{other}/odom", self._on_other_odom, RELIABLE)
            self.create_timer(0.02, self._watchdog, clock=RclClock(clock_type=ClockType.STEADY_TIME))
        self.run_end = stop_on_run_end(self, fed={"/clock"})  # its /clock reader feeds the clock watchdog too

    def _on_initial(self, msg: String) -> None:
        if self.model is not None:
            return
        d = json.loads(msg.data)
        self.lane_width = float(d["lane_width"])
        if "states" in d:  # a real scene: each vehicle where its person was
            start = VehicleState(*d["states"][self.role])
        else:
            lkv, lcv = InitialConditions(**d["initial"]).states(self.lane_width)
            start = lkv if self.role == "lkv" else lcv
        self.model = make_vehicle(self.model_kind, start)
        self._maybe_publish()

    def _on_clock(self, data: bytes) -> None:
        self.run_end["/clock"](data)
        k = step_at(leading_time_ns(data), self.dt_ns)
        self.clock_k = max(self.clock_k, k)
        if k == self.published and self.last is not None:
            for pub, m in zip((self.odom_pub, self.accel_pub), self.last):
                pub.publish(m)  # the clock repeats a step while it waits: repeat the answer
        self._maybe_publish()

    def _maybe_publish(self) -> None:
        if self.model is not None and self.published < self.k <= self.clock_k:
            self._publish()

    def _publish(self) -> None:
        s = self.model.state
        self.last = (to_odometry(s, self.k, self.dt_ns, self.get_namespace().strip("/")),
                     accel_msg(s.ax, s.ay, self.k, self.dt_ns))
        self.odom_pub.publish(self.last[0])
        self.accel_pub.publish(self.last[1])
        self.published = self.k
        self.published_at = time.monotonic()

    def _on_cmd(self, data: bytes) -> None:
        if self.model is None:
            return
        msg = accel_view(data)
        if foreign_data(msg, self.role):  # a stray publisher's NaN never enters the state (the supervisor ends the run)
            return
        k = step_at(msg.stamp_ns, self.dt_ns)
        if self.fallback and k >= self.k - 1:  # the driver answers (at most a step late): it drives again
            self._report("driving", f"commands from the {self.role.upper()}'s driver are back")
            self.fallback = ""
        if k != self.k or self.published != self.k:
            return
        self._step(msg.ax, msg.ay)

    def _step(self, ax: float, ay: float) -> None:
        self.model.step(ax, ay, self.dt)
        self.k += 1
        self._maybe_publish()

    def _check_behind(self) -> None:
        """In lockstep the clock moves past step k only once it has the driver's command for k: a vehicle still at
        k a second later never got that command (its driver stopped while publishing it), and says so on
        ``driver_status`` (state ``waiting``), so that the clock names the driver, not this vehicle."""
        if self.model is None or self.clock_k <= self.k or self.published != self.k:
            self.behind_since = None
            return
        now = time.monotonic()
        self.behind_since = self.behind_since or now
        if now - self.behind_since > 1.0 and self.reported_behind != self.k:
            self.reported_behind = self.k
            self._report("waiting", f"no command for step {self.k} from the {self.role.upper()}'s driver, though the "
                                    f"clock is at step {self.clock_k}")

    def _on_other_odom(self, msg: Odometry) -> None:
        k = step_of(msg.header.stamp, self.dt_ns)
        if k > self.other_k:
            self.other_k, self.other_at = k, time.monotonic()

    def _watchdog(self) -> None:
        """Drive on the fallback when the step's command is late (after step 0: drivers may still be loading).
        The wait counts from when the driver could answer: once both vehicles' states of the step are out."""
        now = time.monotonic()
        if now - self.last_check > 1.0:  # this node itself was stopped or starved: queued commands come first
            self.published_at = max(self.published_at, now)
        self.last_check = now
        if self.model is None or self.k == 0 or self.published != self.k or self.other_k < self.k:
            return
        waited = now - max(self.published_at, self.other_at if self.other_k == self.k else 0.0)
        if waited < (min(self.cmd_timeout, 0.05) if self.fallback else self.cmd_timeout):
            return
        if not self.fallback:
            who = ", ".join(publisher_nodes(self, f"/{self.role}/cmd")) or f"the {self.role.upper()}'s driver"
            self.fallback = (f"no command from {who} for {waited:.1f} s (cmd_timeout_s {self.cmd_timeout:g}): "
                             "braking gently and holding the lane")
            self.fallback_ax = self.model.state.ax
            self.get_logger().warning(self.fallback)
            self._report("fallback", self.fallback)
        cmd = fallback_command(self.model.state, self.lane_width, self.fallback_ax, self.dt, HumanParams())
        self.fallback_ax = cmd.ax
        self._step(cmd.ax, cmd.ay)

    def _report(self, state: str, message: str) -> None:
        self.status_pub.publish(status_msg(f"{self.get_namespace().rstrip('/')}/vehicle_dynamics", state, message,
                                           self.k, self.dt_ns))


def main(argv: list[str] | None = None) -> int:
    return run(VehicleDynamics, argv)


if __name__ == "__main__":
    raise SystemExit(main())
