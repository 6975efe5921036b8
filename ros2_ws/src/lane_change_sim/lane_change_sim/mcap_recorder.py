"""mcap_recorder: records every topic of a run into a rosbag2-compatible MCAP bag folder.

Topics are discovered as they appear (``include`` / ``exclude`` regular expressions), each subscribed
with a QoS compatible with its publishers (reliable and transient-local where every publisher offers
it), messages stored as received (CDR, not deserialised).  Log time is simulation time: the message's
header stamp (or ``/clock``'s time; a MarkerArray's first marker's) where it has one, else the time of the latest
``/clock`` received.
One reader per topic: the run's end and a stopped clock are read off the recorded /run/status,
/sim_clock/status and /clock (subscribed even where ``include`` leaves them out), and the node keeps
no clock of its own (``use_sim_time`` is off whatever the launcher says): each reader more is a delivery
more per step for the publisher and for this process.  Its readers are polled, not served one message at a
time: every ``poll_period_s`` (wall) it takes what has arrived on every topic and records it in the order it
arrived (the receipt times), so a message without a stamp gets the time of the ``/clock`` received before it,
as it would one by one, and the recorder wakes a hundred times a second instead of at each of the run's
messages (some 2,500 a second in lockstep), each of them a core taken from the run on this 2-core machine.
The run's initial conditions, every driver's ``driver_info`` (policy file and its sha256, the TPM's
sha256, parameters) and the scenario's arguments go in as MCAP metadata records when they arrive.

The bag is flushed every ``flush_period_s`` of simulation time (and every 2 s of wall time), so a
killed recorder leaves a bag readable up to the last flush (``bag_tools reindex`` completes it).
The file is complete at every flush (readable by rosbags, mcap, ros2 bag without a repair), so nothing
that kills the recorder loses more than the messages since the last flush.  SIGINT / SIGTERM / SIGHUP and
the end of the run close it cleanly (with its summary).  A full disk stops the recording: the bag stays
readable up to its last flush, and the recorder exits with ``DISK_FULL`` (28), which run_scenario.sh turns
into a fault of the run naming the disk.  Once subscribed to every topic named in
``required_topics`` and a message of each has arrived, it reports on ``/observers/ready``; the clock can
hold step 0 (repeating it) until then, so the bag holds step 0 of every topic.
"""
from __future__ import annotations

import importlib
import json
import re
import socket
import time

from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.type_support import check_for_type_support

from sim_bridge.recording.bag_writer import BagWriter, DiskFullError, header_stamp_ns, msgdef, qos_profile
from sim_bridge.recording.cdr import leading_time_ns

from .common import (
    RUN_END_TOPICS, PolledReader, StartupError, declare, report_ready, run, stop_on_run_end, without_sim_clock,
)

#: the exit status of a recorder whose disk is full (ENOSPC is 28)
DISK_FULL = 28
#: topics whose JSON payload also goes into the bag's metadata records, by record name
METADATA_TOPICS = {"/run/initial_conditions": "run", "/lkv/driver_info": "lkv_driver", "/lcv/driver_info": "lcv_driver"}


#: the message types of a lane-change run: their classes, C type support and bag schemas are loaded before the
#: recorder joins the domain (0.9 s of its 1.3 s making, measured in a run); other types load as they are found
RUN_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/AccelStamped", "diagnostic_msgs/msg/DiagnosticArray",
             "rosgraph_msgs/msg/Clock", "std_msgs/msg/String", "visualization_msgs/msg/MarkerArray")


def message_class(msgtype: str):
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _load_run_types() -> None:
    for msgtype in RUN_TYPES:
        try:
            check_for_type_support(message_class(msgtype))
            msgdef(msgtype)
            header_stamp_ns(msgtype, b"")  # whether the type is stamped, looked up once
        except (ImportError, AttributeError, KeyError):
            continue  # not installed: _discover says so if a run publishes it


class McapRecorder(Node):
    def __init__(self) -> None:
        # the latest /clock is the recorder's time: no second /clock reader for a node clock
        super().__init__("mcap_recorder", parameter_overrides=without_sim_clock())
        out = declare(self, "out", "", "bag folder to create (metadata.yaml and the .mcap file)")
        include = declare(self, "include", ".*", "record topics matching this regular expression")
        exclude = declare(self, "exclude", r"^/(rosout|parameter_events)$", "but not those matching this one")
        self.flush_period = declare(self, "flush_period_s", 1.0, "flush the bag every this many simulated s", 0.05, 600.0)
        chunk = declare(self, "chunk_size", 262144, "MCAP chunk size, bytes", 1024, 64 * 1024 * 1024)
        compression = declare(self, "compression", "zstd", "chunk compression", choices=("zstd", "lz4", "none"))
        period = declare(self, "discovery_period_s", 0.1, "how often to look for new topics, wall s", 0.01, 10.0)
        poll = declare(self, "poll_period_s", 0.01, "how often to take the messages that arrived, wall s", 0.001, 1.0)
        required = declare(self, "required_topics", "", "comma-separated topics a message of which must "
                           "have arrived before it reports ready on /observers/ready")
        run_args = declare(self, "run_args", "", "the scenario's arguments, stored as metadata 'scenario'")
        if not out:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'out' is empty: give the bag folder")
        try:
            self.include, self.exclude = re.compile(include), re.compile(exclude)
        except re.error as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'include'/'exclude': {exc}") from None
        try:
            self.bag = BagWriter(out, chunk_size=chunk, compression=compression)
        except (FileExistsError, OSError) as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'out': {exc}") from None
        self.bag.add_metadata("recorder", {"host": socket.gethostname(), "started_unix_s": f"{time.time():.3f}",
                                           "include": include, "exclude": exclude})
        if run_args:
            self.bag.add_metadata("scenario", {"args": run_args})
        self.required = {t.strip() for t in required.split(",") if t.strip()}
        self.subs: dict[str, PolledReader | None] = {}
        self.handlers: dict[PolledReader, tuple[str, str, bool, bool]] = {}  # topic, type, recorded, watched
        self.seen: set[str] = set()
        report_ready(self, lambda: self.required <= self.seen)
        self.exit_code = None
        self.last_flush_ns = 0
        self.dirty = False
        self.received = 0
        self.sim_ns = 0  # the latest /clock's time (0 before the first, as a use_sim_time clock reads)
        steady = RclClock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(period, self._discover, clock=steady)
        self.create_timer(poll, self._take, clock=steady)
        self.create_timer(2.0, self._wall_flush, clock=steady)
        self.run_end = stop_on_run_end(self, fed=RUN_END_TOPICS)  # fed by _on
        self._discover()

    def _qos(self, topic: str) -> tuple[QoSProfile, list[dict]]:
        infos = self.get_publishers_info_by_topic(topic)
        offered = [i.qos_profile for i in infos]
        reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
        latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
        described = [qos_profile(q.reliability == ReliabilityPolicy.RELIABLE, q.durability == DurabilityPolicy.TRANSIENT_LOCAL,
                                 q.depth) for q in offered]
        return qos, described

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs:
                continue
            record = bool(self.include.search(topic)) and not self.exclude.search(topic)
            watch = RUN_END_TOPICS.get(topic) in types
            if not (record or watch) or not self.get_publishers_info_by_topic(topic):
                continue
            msgtype = RUN_END_TOPICS[topic] if watch else types[0]
            try:
                cls = message_class(msgtype)
                qos, described = self._qos(topic)
                if record:
                    self.bag.add_topic(topic, msgtype, described)
            except (ImportError, AttributeError, KeyError) as exc:
                self.get_logger().warning(f"not recording {topic}: {exc}")
                self.subs[topic] = None
                continue
            reader = self.subs[topic] = PolledReader(self, cls, topic, qos)
            self.handlers[reader] = (topic, msgtype, record, watch)
            if record:
                self.get_logger().info(f"recording {topic} ({msgtype})")

    def _disk_full(self, exc: DiskFullError) -> None:
        if self.exit_code != DISK_FULL:
            self.get_logger().error(f"disk full: {exc.strerror}; recording stops")
            self.exit_code = DISK_FULL

    def _take(self) -> None:
        """Record what has arrived on every topic, in the order it arrived."""
        batch: list[tuple[int, int, PolledReader, bytes]] = []
        for order, reader in enumerate(self.handlers):
            reader.take_all(batch, order)
        batch.sort(key=lambda m: m[:2])  # by receipt; a topic's own messages stay in their order
        for _, _, reader, data in batch:
            self._on(data, *self.handlers[reader])

    def _on(self, data: bytes, topic: str, msgtype: str, record: bool, watch: bool) -> None:
        if topic == "/clock" and watch:
            t = leading_time_ns(data)
            self.sim_ns = self.sim_ns if t is None else t
        if record:
            try:
                self._record(topic, msgtype, data)
            except DiskFullError as exc:
                self._disk_full(exc)
        if watch:
            self.run_end[topic](data)

    def _record(self, topic: str, msgtype: str, data: bytes) -> None:
        if self.bag.closed or self.bag.failed:
            return
        now = self.sim_ns
        t = header_stamp_ns(msgtype, data)
        self.bag.write(topic, t if t is not None else now, data)
        self.seen.add(topic)
        self.received += 1
        self.dirty = True
        if topic in METADATA_TOPICS:
            try:
                from policy_tools.data.bag import BagMessage, decode

                info = json.loads(decode(BagMessage(topic, msgtype, 0, data)).data)
                self.bag.add_metadata(METADATA_TOPICS[topic], dict(info))
            except (ValueError, AttributeError) as exc:
                self.get_logger().warning(f"{topic}: not JSON, not stored as metadata ({exc})")
        if now - self.last_flush_ns >= self.flush_period * 1e9:
            self.last_flush_ns = now
            self._flush()

    def _flush(self) -> None:
        self.bag.flush()
        self.dirty = False

    def _wall_flush(self) -> None:
        if self.dirty and not self.bag.closed and not self.bag.failed:
            try:
                self._flush()
            except DiskFullError as exc:
                self._disk_full(exc)

    def destroy_node(self) -> None:
        try:
            self._take()  # what arrived since the last poll
        finally:
            for reader in self.handlers:
                reader.destroy()
            self.bag.close()
        if self.bag.failed is not None:  # the disk filled up, mid-run or as the bag's summary was written
            self._disk_full(self.bag.failed)
        self.get_logger().info(f"closed {self.bag.folder}: {self.received} messages")
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    # a made recorder closes the bag it opened
    return run(McapRecorder, argv, stop_while_making=False, before_joining=_load_run_types)


if __name__ == "__main__":
    raise SystemExit(main())
