"""bag_player: replays a recorded bag onto DDS, like ``ros2 bag play --clock``.

  bag_player BAG [--rate R] [--topics T ...] [--exclude T ...] [--remap FROM:=TO ...] [--no-clock]
             [--clock-hz HZ] [--delay S] [--wait-for-subscribers [N]] [--ros-args ...]

Messages go out unchanged (the recorded CDR bytes, so header stamps are the recorded ones) at their
recorded simulation times scaled by ``--rate``, each topic with the QoS its publishers offered during
the run (reliable, transient-local for latched topics).  With the clock on (default), ``/clock`` is
published from the bag's time at ``--clock-hz`` and just before every message, and the recorded
``/clock`` is not replayed: nodes started with ``use_sim_time:=true`` follow the bag's time as they
followed the simulator's.  Exit code 0 once every message is out.
"""
from __future__ import annotations

import argparse
import sys
import time

import rclpy
import yaml
from builtin_interfaces.msg import Time
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from policy_tools.data.bag import BagContents, read_bag
from policy_tools.data.tracks import DataError
from policy_tools.values import Range, option

from .common import RELIABLE
from .mcap_recorder import message_class


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="bag_player", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", help="bag folder (metadata.yaml + .mcap) or .mcap file")
    p.add_argument("--rate", type=option(Range(0.0, 1000.0, lo_open=True)), default=1.0,
                   help="playback speed factor, in (0, 1000] (default 1)")
    p.add_argument("--topics", nargs="+", help="play only these topics")
    p.add_argument("--exclude", nargs="+", default=[], help="do not play these topics")
    p.add_argument("--remap", nargs="+", default=[], metavar="FROM:=TO", help="publish topic FROM as TO")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock from the bag's time")
    p.add_argument("--clock-hz", type=option(Range(0.0, 10000.0, lo_open=True)), default=100.0,
                   help="/clock rate in wall Hz, in (0, 10000] (default 100)")
    p.add_argument("--delay", type=option(Range(0.0, 3600.0)), default=1.0,
                   help="wall seconds between discovery and the first message, in [0, 3600] (default 1)")
    p.add_argument("--wait-for-subscribers", type=option(Range(1, 1000, integer=True)), nargs="?", const=1, default=0,
                   metavar="N",
                   help="wait (up to 60 s) until every played topic has N subscribers (default 1)")
    a = p.parse_args(argv)
    bad = [r for r in a.remap if ":=" not in r]
    if bad:
        p.error(f"--remap takes FROM:=TO, got {bad}")
    return a


def offered_qos(text: str) -> QoSProfile:
    profiles = yaml.safe_load(text or "null") or [{}]
    reliable = all(str(q.get("reliability", "reliable")) in ("reliable", "1") for q in profiles)
    latched = all(str(q.get("durability", "volatile")) in ("transient_local", "1") for q in profiles)
    depth = max(int(q.get("depth", 20) or 20) for q in profiles)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(depth, 20) if not latched else depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def play(node: Node, a: argparse.Namespace) -> int:
    contents = BagContents()
    topics = set(a.topics) if a.topics else None
    msgs = [m for m in read_bag(a.bag, topics, contents) if m.topic not in a.exclude
            and not (m.topic == "/clock" and not a.no_clock)]
    remap = dict(r.split(":=", 1) for r in a.remap)
    pubs = {}
    for topic in sorted({m.topic for m in msgs}):
        msgtype = contents.topics[topic]
        pubs[topic] = node.create_publisher(message_class(msgtype), remap.get(topic, topic), offered_qos(contents.qos[topic]))
    clock = None if a.no_clock else node.create_publisher(Clock, "/clock", RELIABLE)
    log = node.get_logger()
    log.info(f"playing {len(msgs)} messages on {len(pubs)} topics from {a.bag} at {a.rate}x")
    if a.wait_for_subscribers:
        limit = time.monotonic() + 60.0
        while rclpy.ok() and time.monotonic() < limit and not all(p.get_subscription_count() >= a.wait_for_subscribers
                                                                  for p in pubs.values()):
            rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + a.delay
    while rclpy.ok() and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    if not msgs:
        return 0
    t0_bag, t0_wall = msgs[0].log_time, time.monotonic()
    clock_period = 1.0 / a.clock_hz

    def publish_clock(t_ns: int) -> None:
        if clock is not None:
            clock.publish(Clock(clock=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)))

    last_clock = 0.0
    for m in msgs:
        due = t0_wall + (m.log_time - t0_bag) * 1e-9 / a.rate
        while rclpy.ok():
            now = time.monotonic()
            if now >= due:
                break
            if now - last_clock >= clock_period:  # the clock runs between messages too
                publish_clock(t0_bag + int((now - t0_wall) * a.rate * 1e9))
                last_clock = now
            time.sleep(min(due - now, clock_period))
        if not rclpy.ok():
            return 0
        publish_clock(m.log_time)
        pubs[m.topic].publish(m.data)
    linger = time.monotonic() + 0.5  # let the last messages reach their readers
    while rclpy.ok() and time.monotonic() < linger:
        rclpy.spin_once(node, timeout_sec=0.05)
    log.info("done")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    a = parse_args(argv[1:len(argv) - len(ros_args)])
    rclpy.init(args=[argv[0], *ros_args])
    node = Node("bag_player")
    try:
        return play(node, a)
    except DataError as exc:
        print(f"bag_player: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
