"""Helpers of the ROS tests: an isolated environment per run, the scenario script, stray-process check,
and an independent rclpy subscriber."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import rclpy
from conftest import REPO

SCRIPT = REPO / "ros2_ws" / "launch" / "run_scenario.sh"
_domain = [int(os.environ.get("ROS_DOMAIN_ID", "100")) % 50 + 120]


def ros_env() -> dict[str, str]:
    _domain[0] += 1
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(_domain[0]))
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    return env


def node_processes() -> list[str]:
    out = subprocess.run(["ps", "-ww", "-eo", "pid,args"], capture_output=True, text=True).stdout
    names = ("sim_clock", "vehicle_dynamics", "_driver", "scenario_supervisor", "mcap_recorder", "rerun_bridge",
             "bag_player", "teleop_")
    return [ln for ln in out.splitlines() if any(n in ln for n in names) and "--ros-args" in ln]


class Listener:
    """An independent rclpy subscriber: /clock and both vehicles' odometry (k -> x, y, vx, vy; stamps)."""

    def __init__(self, domain: int) -> None:
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock

        os.environ["ROS_DOMAIN_ID"] = str(domain)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_listener", context=self.ctx)
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.clock: list[int] = []
        self.odom: dict[str, dict[int, tuple[float, float, float, float]]] = {"lkv": {}, "lcv": {}}
        self.stamps: dict[str, list[int]] = {"lkv": [], "lcv": []}
        self.node.create_subscription(Clock, "/clock", lambda m: self.clock.append(m.clock.sec * 10**9 + m.clock.nanosec), qos)
        for r in ("lkv", "lcv"):
            self.node.create_subscription(Odometry, f"/{r}/odom", lambda m, r=r: self._odom(r, m), qos)
        self.ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _odom(self, role, m) -> None:
        from lane_change_sim.common import from_odometry

        ns = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        self.stamps[role].append(ns)
        k = round(ns / 50_000_000)
        s = from_odometry(m)
        self.odom[role][k] = (s.x, s.y, s.vx, s.vy)

    def _spin(self) -> None:
        while not self.stop:
            self.ex.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.stop = True
        self.thread.join()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def run_script(args: list[str], env: dict[str, str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout)
