"""A bare DDS ping-pong with the node suite's process layout: one clock process publishes a tick and
waits for a reply from each of N echo processes (like the vehicles, drivers and supervisor) before the
next tick.  ``python -m benchmarks.pingpong clock N TICKS`` / ``python -m benchmarks.pingpong echo I``."""
from __future__ import annotations

import json
import sys
import time

import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=20, reliability=ReliabilityPolicy.RELIABLE)


def executor():
    from rclpy.experimental import EventsExecutor

    return EventsExecutor()


def echo(i: int) -> None:
    rclpy.init()
    node = rclpy.create_node(f"echo{i}")
    pub = node.create_publisher(Clock, f"/pong{i}", QOS)
    node.create_subscription(Clock, "/ping", lambda m: pub.publish(m), QOS)
    ex = executor()
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass


def clock(n: int, ticks: int) -> None:
    rclpy.init()
    node = rclpy.create_node("ping")
    pub = node.create_publisher(Clock, "/ping", QOS)
    seen = [-1] * n
    state = {"k": 0, "t0": None}

    def on_pong(i: int, m: Clock) -> None:
        seen[i] = max(seen[i], m.clock.sec)
        if min(seen) >= state["k"]:
            if state["k"] == 0:
                state["t0"] = time.perf_counter()
            state["k"] += 1
            pub.publish(Clock(clock=Time(sec=state["k"])))

    for i in range(n):
        node.create_subscription(Clock, f"/pong{i}", lambda m, i=i: on_pong(i, m), QOS)
    ex = executor()
    ex.add_node(node)
    while node.count_subscribers("/ping") < n or any(node.count_publishers(f"/pong{i}") < 1 for i in range(n)):
        ex.spin_once(timeout_sec=0.1)
    time.sleep(1.0)
    deadline = time.monotonic() + 120
    while state["k"] < ticks and time.monotonic() < deadline:
        if state["k"] == 0:
            pub.publish(Clock())
        ex.spin_once(timeout_sec=0.2)
    wall = time.perf_counter() - state["t0"]
    print(json.dumps({"ticks": state["k"], "wall_s": wall, "ticks_per_s": state["k"] / wall}))


if __name__ == "__main__":
    if sys.argv[1] == "echo":
        echo(int(sys.argv[2]))
    else:
        clock(int(sys.argv[2]), int(sys.argv[3]))
