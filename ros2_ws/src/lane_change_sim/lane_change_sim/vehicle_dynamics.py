"""vehicle_dynamics: one vehicle's model, stepped once per simulation step (namespace /lkv or /lcv).

At /clock t_k it publishes its state at t_k (``odom``, nav_msgs/Odometry; ``accel``, the applied
acceleration); on the command for step k (``cmd``, geometry_msgs/AccelStamped: a_X, a_Y in the road
frame) it integrates to t_{k+1}, to publish once the clock gets there.  Initial state: the run's
initial conditions from the supervisor (``/run/initial_conditions``).
"""
from __future__ import annotations

import json

from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from sim_bridge.core.scenario import InitialConditions
from sim_bridge.core.vehicle import make_vehicle

from .common import LATCHED, RELIABLE, ROLES, accel_msg, declare, dt_to_ns, run, step_of, stop_on_run_end, to_odometry


class VehicleDynamics(Node):
    def __init__(self) -> None:
        super().__init__("vehicle_dynamics")
        ns = self.get_namespace().strip("/")
        self.role = declare(self, "role", ns if ns in ROLES else "lkv", "which vehicle this is", choices=ROLES)
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        self.model_kind = declare(self, "vehicle_model", "point_mass", "vehicle model",
                                  choices=("point_mass", "ks", "st"))
        self.dt_ns = dt_to_ns(self.dt)
        self.model = None
        self.k = 0  # the step of the model's current state
        self.clock_k = -1
        self.published = -1
        self.last = None
        self.exit_code = None
        self.odom_pub = self.create_publisher(Odometry, "odom", RELIABLE)
        self.accel_pub = self.create_publisher(AccelStamped, "accel", RELIABLE)
        self.create_subscription(String, "/run/initial_conditions", self._on_initial, LATCHED)
        self.create_subscription(Clock, "/clock", self._on_clock, RELIABLE)
        self.create_subscription(AccelStamped, "cmd", self._on_cmd, RELIABLE)
        stop_on_run_end(self)

    def _on_initial(self, msg: String) -> None:
        if self.model is not None:
            return
        d = json.loads(msg.data)
        ic = InitialConditions(**d["initial"])
        lkv, lcv = ic.states(d["lane_width"])
        self.model = make_vehicle(self.model_kind, lkv if self.role == "lkv" else lcv)
        self._maybe_publish()

    def _on_clock(self, msg: Clock) -> None:
        k = step_of(msg.clock, self.dt_ns)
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

    def _on_cmd(self, msg: AccelStamped) -> None:
        if self.model is None or step_of(msg.header.stamp, self.dt_ns) != self.k or self.published != self.k:
            return
        self.model.step(msg.accel.linear.x, msg.accel.linear.y, self.dt)
        self.k += 1
        self._maybe_publish()


def main(argv: list[str] | None = None) -> int:
    return run(VehicleDynamics, argv)


if __name__ == "__main__":
    raise SystemExit(main())
