"""Recording, replay and viewing: the recorder's bags read by two independent readers, a recorder killed
mid-run, replay onto DDS and the Rerun recording read back (the web viewer in a real browser: test_scenes_dds)."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed: pip install -e '.[ros]'")
from ros_helpers import SCRIPT, Listener, node_processes, ros_env, run_script  # noqa: E402

DT_NS = 50_000_000
STEP_TOPICS = ("/clock", "/lkv/odom", "/lcv/odom", "/lkv/accel", "/lcv/accel", "/lkv/cmd", "/lcv/cmd")
TYPES = {"/clock": "rosgraph_msgs/msg/Clock", "/lkv/odom": "nav_msgs/msg/Odometry", "/lcv/odom": "nav_msgs/msg/Odometry",
         "/lkv/accel": "geometry_msgs/msg/AccelStamped", "/lkv/cmd": "geometry_msgs/msg/AccelStamped",
         "/run/status": "diagnostic_msgs/msg/DiagnosticArray", "/run/markers": "visualization_msgs/msg/MarkerArray",
         "/run/initial_conditions": "std_msgs/msg/String", "/lkv/driver_info": "std_msgs/msg/String"}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """One recorded SDP/SDP run (seed 1: the LCV merges ahead of the LKV)."""
    bag = tmp_path_factory.mktemp("rec") / "sdp-sdp-1"
    r = run_script(["--seed", "1", "--out", str(bag)], ros_env())
    assert r.returncode == 0, r.stderr
    return bag


def _rosbags_read(bag: Path):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        conns = {c.topic: c for c in reader.connections}
        msgs = [(c.topic, t, reader.deserialize(d, c.msgtype), bytes(d)) for c, t, d in reader.messages()]
    return conns, msgs


@contextlib.contextmanager
def _stand_in_run(env: dict[str, str], observer: subprocess.Popen, name: str):
    """A node of the test's own on ``env``'s domain standing in for a run's publishers, beside the ``observer``
    process (node ``name``): yields (node, executor, readers), ``readers(topic)`` counting the observer's readers
    of a topic; afterwards the observer, if still running, is killed."""
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("run_stand_in", context=ctx)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)

    def readers(topic: str) -> int:
        return sum(i.node_name == name for i in node.get_subscriptions_info_by_topic(topic))

    try:
        yield node, ex, readers
    finally:
        if observer.poll() is None:
            observer.kill()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_two_independent_readers_agree_with_the_run(recorded):
    summary = json.loads((recorded / "summary.json").read_text())
    meta = yaml.safe_load((recorded / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    conns, msgs = _rosbags_read(recorded)
    for topic, msgtype in TYPES.items():
        assert conns[topic].msgtype == msgtype, topic
    assert "/rosout" not in conns and "/parameter_events" not in conns
    n = summary["steps"]
    for t in STEP_TOPICS:  # every step's message; the clock repeats a step while it waits, and so do the others
        steps: dict[int, set[bytes]] = {}
        for tp, ts, _, raw in msgs:
            if tp == t:
                steps.setdefault(round(ts / DT_NS), set()).add(raw)
        assert sorted(steps) == list(range(n)), t
        assert all(len(v) == 1 for v in steps.values()), f"{t}: a repeated step with other content"
    # each driver's perceived opponent at every decision (every second step): nominal, so the truth, with a
    # zero covariance
    for r, other in (("lkv", "lcv"), ("lcv", "lkv")):
        per = {round(ts / DT_NS): m for tp, ts, m, _ in msgs if tp == f"/{r}/perceived"}
        assert conns[f"/{r}/perceived"].msgtype == "nav_msgs/msg/Odometry"
        assert set(range(0, n - 1, 2)) <= set(per)
        truth = {round(ts / DT_NS): m for tp, ts, m, _ in msgs if tp == f"/{other}/odom"}
        k = max(k for k in per if k in truth)
        assert per[k].pose.pose.position.x == truth[k].pose.pose.position.x and max(per[k].pose.covariance) == 0.0
    # the supervisor's markers (both vehicles and the road's three lines) every fifth step and at the last one
    marked = {round(ts / DT_NS): m for tp, ts, m, _ in msgs if tp == "/run/markers"}
    assert set(marked) == set(range(0, n, 5)) | {n - 1}, sorted(marked)
    assert all(len(m.markers) == 5 for m in marked.values())
    # log time is simulation time: each odometry is logged at its own stamp
    for tp, ts, m, _ in msgs:
        if tp.endswith("/odom"):
            assert ts == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
    # values against the run's own summary
    from sim_bridge.core import metrics

    odom = {r: {} for r in ("lkv", "lcv")}
    for tp, ts, m, _ in msgs:
        if tp.endswith("/odom"):
            odom[tp.split("/")[1]][round(ts / DT_NS)] = m
    pose = {r: np.array([[o.pose.pose.position.x, o.pose.pose.position.y, 2 * np.arctan2(o.pose.pose.orientation.z,
                         o.pose.pose.orientation.w), o.twist.twist.linear.x] for _, o in sorted(odom[r].items())])
            for r in odom}
    for r in ("lkv", "lcv"):
        assert pose[r][-1, 0] == pytest.approx(summary["final"][r]["x"], abs=1e-12)
        assert pose[r][-1, 1] == pytest.approx(summary["final"][r]["y"], abs=1e-12)
        vx = pose[r][:, 3] * np.cos(pose[r][:, 2])  # body-frame twist -> road frame (vy is ~0 here)
        assert np.mean(vx) == pytest.approx(summary["metrics"][f"{r}_mean_speed"], abs=0.05)
    A, B = pose["lkv"], pose["lcv"]
    assert metrics.min_distance(A[:, 0], A[:, 1], A[:, 2], B[:, 0], B[:, 1], B[:, 2]) == pytest.approx(
        summary["metrics"]["min_distance"], abs=1e-9)

    # the second reader: mcap + mcap-ros2-support, on the file itself
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    mcap_file = recorded / meta["relative_file_paths"][0]
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summ = reader.get_summary()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
        decoded = [(c.topic, m.log_time, d) for s, c, m, d in reader.iter_decoded_messages()]
    assert header.profile == "ros2"
    assert {s.encoding for s in summ.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summ.channels.values()} == {"cdr"}
    assert all("offered_qos_profiles" in c.metadata for c in summ.channels.values())
    assert len(decoded) == len(msgs) == meta["message_count"]
    x2 = [d.pose.pose.position.x for tp, _, d in decoded if tp == "/lcv/odom"]
    x1 = [m.pose.pose.position.x for tp, _, m, _ in msgs if tp == "/lcv/odom"]
    assert x1 == x2
    # the run's parameters, seed and policy hashes as MCAP metadata
    from policy_tools.npzfile import sha256_of

    assert json.loads(records["run"]["seed"]) == 1 and records["run"]["condition"] == "nominal"
    for r in ("lkv", "lcv"):
        info = records[f"{r}_driver"]
        assert info["kind"] == "sdp" and info["policy_sha256"] == sha256_of(info["policy"])
        assert len(info["tpm_sha256"]) == 64
    assert "--seed 1" in records["scenario"]["args"]
    assert not node_processes()


def test_the_recorder_loads_every_type_of_a_run_before_it_joins(recorded):
    """The recorder loads the run's message types (classes, type support, schemas) before it joins the domain
    (mcap_recorder.RUN_TYPES): every type in a recorded run is one of them."""
    from lane_change_sim.mcap_recorder import RUN_TYPES

    conns, _ = _rosbags_read(recorded)
    assert {c.msgtype for c in conns.values()} <= set(RUN_TYPES)


def test_a_stamp_read_off_the_cdr_bytes_is_the_messages():
    """The clock and the recorder read a message's stamp off its CDR bytes (no deserialising): rclpy's own
    serialiser writes the bytes here, for stamped types of every size and for /clock; the big-endian form is
    the same message with its bytes swapped by hand."""
    import struct

    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from sim_bridge.recording.bag_writer import header_stamp_ns
    from sim_bridge.recording.cdr import leading_time_ns

    for sec, nsec in ((0, 0), (3, 250_000_000), (2**31 - 1, 999_999_999), (-5, 1)):
        odom, accel = Odometry(), AccelStamped()
        odom.header.stamp = accel.header.stamp = Time(sec=sec, nanosec=nsec)
        odom.header.frame_id, odom.child_frame_id = "map", "lkv/base_link"
        clock = Clock(clock=Time(sec=sec, nanosec=nsec))
        want = sec * 1_000_000_000 + nsec
        for msgtype, m in (("nav_msgs/msg/Odometry", odom), ("geometry_msgs/msg/AccelStamped", accel),
                           ("rosgraph_msgs/msg/Clock", clock)):
            data = serialize_message(m)
            assert leading_time_ns(data) == want == header_stamp_ns(msgtype, data), (msgtype, sec, nsec)
        big = b"\x00\x00\x00\x00" + struct.pack(">iI", sec, nsec)
        assert leading_time_ns(big) == want
    assert leading_time_ns(b"\x00\x01\x00\x00\x01") is None
    assert header_stamp_ns("std_msgs/msg/String", serialize_message(String(data="x"))) is None
    # a MarkerArray (no header of its own) is stamped by its first marker; an empty one not at all
    from visualization_msgs.msg import Marker, MarkerArray

    first, second = Marker(), Marker()
    first.header.stamp, second.header.stamp = Time(sec=7, nanosec=50_000_000), Time(sec=9)
    first.header.frame_id = "map"
    assert header_stamp_ns("visualization_msgs/msg/MarkerArray",
                           serialize_message(MarkerArray(markers=[first, second]))) == 7_050_000_000
    assert header_stamp_ns("visualization_msgs/msg/MarkerArray", serialize_message(MarkerArray())) is None


def test_an_odometry_read_off_its_cdr_bytes_is_the_deserialised_one():
    """The drivers and the supervisor read odometry off the CDR bytes (odometry_view): for frame names of every
    length modulo 8 (each moves the doubles' alignment), values random and non-finite, what it reads is what
    rclpy deserialises, to the bit; the same from rosbags' big-endian serialisation; a cut message is refused."""
    import struct

    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message, serialize_message

    from lane_change_sim.common import odometry_of
    from policy_tools.data.bag import typestore
    from sim_bridge.recording.cdr import odometry_view

    rng = np.random.default_rng(5)
    bits = lambda view: (view[:2], struct.pack("<6d", *view[2:]))  # noqa: E731  (nan compares by its bits)
    for n1 in range(8):
        for n2 in range(8):
            m = Odometry()
            m.header.stamp.sec, m.header.stamp.nanosec = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9))
            m.header.frame_id, m.child_frame_id = "f" * n1, "lkv/base_link"[:n2]
            values = rng.normal(size=16) * 100
            values[rng.integers(0, 16)] = [np.nan, np.inf, -np.inf][n2 % 3]
            p, q, t = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
            p.x, p.y, p.z, q.x, q.y, q.z, q.w, t.linear.x, t.linear.y, t.linear.z, t.angular.z = map(float, values[:11])
            m.pose.covariance[7] = m.twist.covariance[35] = float(values[11])
            data = serialize_message(m)
            want = bits(odometry_of(deserialize_message(data, Odometry)))
            assert bits(odometry_view(data)) == want, (n1, n2)
            big = typestore().serialize_cdr(typestore().deserialize_cdr(data, "nav_msgs/msg/Odometry"),
                                            "nav_msgs/msg/Odometry", little_endian=False)
            assert bytes(big[:2]) == b"\x00\x00" and bits(odometry_view(bytes(big))) == want, (n1, n2)
    with pytest.raises(ValueError, match="not a CDR nav_msgs/msg/Odometry"):
        odometry_view(data[:200])


def test_an_accel_and_a_status_read_off_their_cdr_bytes_are_the_deserialised_ones():
    """The supervisor and the vehicles read commands and accelerations off the CDR bytes (accel_view): what rclpy
    deserialises, to the bit, for frame names of every length modulo 8 and from rosbags' big-endian bytes.  The
    nodes deserialise a status only when it may hold an end state (run_end): one whose text merely mentions
    'completed' still reads as running."""
    import struct

    from geometry_msgs.msg import AccelStamped
    from rclpy.serialization import deserialize_message, serialize_message

    from lane_change_sim.common import run_end, stamp_ns, status_msg
    from policy_tools.data.bag import typestore
    from sim_bridge.recording.cdr import accel_view

    rng = np.random.default_rng(6)
    for n1 in range(8):
        m = AccelStamped()
        m.header.stamp.sec, m.header.stamp.nanosec = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9))
        m.header.frame_id = "m" * n1
        m.accel.linear.x, m.accel.linear.y = float(rng.normal()), [np.nan, np.inf, float(rng.normal())][n1 % 3]
        m.accel.linear.z, m.accel.angular.z = 7.0, 8.0
        data = serialize_message(m)
        d = deserialize_message(data, AccelStamped)
        want = (stamp_ns(d.header.stamp), struct.pack("<2d", d.accel.linear.x, d.accel.linear.y))
        v = accel_view(data)
        assert (v.stamp_ns, struct.pack("<2d", v.ax, v.ay)) == want, n1
        big = typestore().serialize_cdr(typestore().deserialize_cdr(data, "geometry_msgs/msg/AccelStamped"),
                                        "geometry_msgs/msg/AccelStamped", little_endian=False)
        v = accel_view(bytes(big))
        assert (v.stamp_ns, struct.pack("<2d", v.ax, v.ay)) == want, n1
    with pytest.raises(ValueError, match="not a CDR geometry_msgs/msg/AccelStamped"):
        accel_view(data[:20])
    for state, message, want in (("running", "", None), ("running", "not completed yet", None),
                                 ("completed", "lane change completed", "completed"), ("collision", "", "collision"),
                                 ("fault", "/lkv/sdp_driver killed", "fault")):
        assert run_end(serialize_message(status_msg("/scenario_supervisor", state, message, 3, DT_NS))) == want


def test_metadata_yaml_after_every_flush_is_what_yaml_writes_of_the_bag(tmp_path):
    """metadata.yaml is emitted once per set of topics with placeholders, the numbers put in at each flush: after
    each flush and at the close its text is what PyYAML's own (pure-Python) safe_dump writes of the bag's
    information, as topics are added and counts grow past a digit, and it describes the file (counts, times)."""
    from policy_tools.data.bag import typestore
    from sim_bridge.recording.bag_writer import BagWriter

    ts = typestore()
    String = ts.types["std_msgs/msg/String"]
    cdr = bytes(ts.serialize_cdr(String(data="x"), "std_msgs/msg/String"))

    def expected(w: BagWriter) -> str:
        return yaml.safe_dump({"rosbag2_bagfile_information": w._info()}, sort_keys=False)

    w = BagWriter(tmp_path / "bag", chunk_size=512)
    meta = tmp_path / "bag" / "metadata.yaml"
    assert meta.read_text() == expected(w)
    w.add_topic("/a", "std_msgs/msg/String")
    for i in range(12):
        w.write("/a", 2_000_000_000 + i * 50_000_000, cdr)
    w.flush()
    assert meta.read_text() == expected(w)
    w.add_topic("/b", "std_msgs/msg/String")  # a topic discovered mid-run
    for i in range(120):
        w.write("/b", 1_000_000_000 + i * 10_000_000, cdr)  # an earlier start
        if i in (0, 9, 99):
            w.flush()
            assert meta.read_text() == expected(w)
    info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 12 + 100 and info["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    assert [t["message_count"] for t in info["topics_with_message_count"]] == [12, 100]
    assert info["duration"]["nanoseconds"] == 2_550_000_000 - 1_000_000_000
    w.close()
    assert meta.read_text() == expected(w) and "-10000" not in meta.read_text()


def test_killed_recorder_leaves_a_readable_bag(tmp_path):
    from policy_tools.data.bag import BagContents, read_bag

    env = ros_env()
    bag = tmp_path / "killed"
    p = subprocess.Popen(["bash", str(SCRIPT), "--seed", "2", "--realtime", "1", "--out", str(bag)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    meta = bag / "metadata.yaml"
    deadline = time.monotonic() + 60
    flushed = 0
    moving = bag / "logs" / ".moving"  # the clock's mark that step 0 is over: the kill is mid-run
    while (flushed < 40 or not moving.exists()) and time.monotonic() < deadline:  # a few flushes (1 s simulated each)
        time.sleep(0.2)
        try:
            flushed = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]["message_count"]
        except (OSError, TypeError, KeyError, yaml.YAMLError):
            pass
    pid = next(int(ln.split()[0]) for ln in node_processes() if ln.split()[2].endswith("/mcap_recorder"))
    time.sleep(0.7)
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.2)
    snapshot = tmp_path / "snapshot.mcap"
    shutil.copy(bag / "killed_0.mcap", snapshot)  # the file as the killed recorder left it
    unrepaired = tmp_path / "unrepaired"
    unrepaired.mkdir()
    shutil.copy(snapshot, unrepaired / "killed_0.mcap")
    shutil.copy(meta, unrepaired / "metadata.yaml")
    listed = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
    rc = p.wait(timeout=60)
    assert rc == 21, p.stderr.read()  # the run itself goes on and completes; its record does not
    summary = json.loads((bag / "summary.json").read_text())
    assert summary["end_reason"] == "completed" and summary["observer_faults"][0]["node"] == "/mcap_recorder"
    # an independent streaming reader reads the file to its end
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader
    from mcap.records import Message

    n = 0
    with snapshot.open("rb") as f:
        try:
            for rec in StreamReader(f).records:
                n += isinstance(rec, Message)
        except EndOfFile:
            pass
    assert n >= listed["message_count"] >= 40  # metadata.yaml describes what had been flushed
    contents = BagContents()  # the file ends as a complete MCAP file, with the summary of its last flush
    assert len(list(read_bag(snapshot, None, contents))) == n and not contents.truncated and not contents.unindexed
    # rosbags opens the file as the killed recorder left it, before any repair, with the same messages
    assert len(_rosbags_read(unrepaired)[1]) == n
    # the script completed the bag (reindex): rosbags opens it, with data up to the kill and not after
    assert (bag / "killed_0.mcap.unindexed").is_file()
    conns, msgs = _rosbags_read(bag)
    summary = json.loads((bag / "summary.json").read_text())
    assert n <= len(msgs) < summary["steps"] * len(STEP_TOPICS)
    assert (bag / "run.rrd").is_file()
    assert not node_processes()


def test_replay_gives_the_recorded_stamps_and_metrics(recorded, tmp_path):
    from geometry_msgs.msg import AccelStamped

    env = ros_env()
    listener = Listener(int(env["ROS_DOMAIN_ID"]))
    for t in ("/lkv/accel", "/lcv/accel", "/lkv/cmd", "/lcv/cmd"):  # so that the player can wait for it on every topic
        listener.node.create_subscription(AccelStamped, t, lambda m: None, 200)
    summary = json.loads((recorded / "summary.json").read_text())
    out = tmp_path / "replay"
    out.mkdir()
    exe = Path(sys.executable).parent
    sup = subprocess.Popen([str(exe / "scenario_supervisor"), "--ros-args", "-p", "use_sim_time:=true", "-p", "seed:=1",
                            "-p", f"out:={out}", "-p", "lkv_model:=sdp", "-p", "lcv_model:=sdp"], env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        play = subprocess.run([str(exe / "bag_player"), str(recorded), "--rate", "4", "--wait-for-subscribers", "2",
                               "--topics", "/lkv/odom", "/lcv/odom", "/lkv/accel", "/lcv/accel", "/lkv/cmd", "/lcv/cmd",
                               "/clock"], env=env, capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        assert sup.wait(timeout=30) == 0, sup.stderr.read()
        time.sleep(0.3)
    finally:
        if sup.poll() is None:
            sup.kill()
        listener.close()
    from policy_tools.data.bag import read_bag

    recorded_stamps = {r: sorted({m.log_time for m in read_bag(recorded, {f"/{r}/odom"})}) for r in ("lkv", "lcv")}
    for r in ("lkv", "lcv"):
        assert sorted(set(listener.stamps[r])) == recorded_stamps[r]
    replayed = json.loads((out / "summary.json").read_text())
    assert replayed["end_reason"] == summary["end_reason"] and replayed["steps"] == summary["steps"]
    assert replayed["lane_change_time"] == pytest.approx(summary["lane_change_time"], abs=1e-12)
    for key, v in summary["metrics"].items():
        assert replayed["metrics"][key] == pytest.approx(v, abs=1e-12), key
    # /clock followed the bag's time
    ticks = np.array(listener.clock)
    assert ticks.max() == max(m.log_time for m in read_bag(recorded, {"/lkv/odom"}))



def test_a_repeated_step_repeats_its_markers_for_a_reader_that_came_late(recorded):
    """The supervisor sends a step's markers once, on its last answer, and none while nothing reads them; a
    MarkerArray reader matched after that (a recorder discovered during step 0's hold) gets step 0's once the
    clock repeats the step.  (A CI run's bag lacked them.)  Driven by the recorded run's own step 0."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from visualization_msgs.msg import MarkerArray

    from policy_tools.data.bag import read_bag

    inputs = {"/lkv/odom": Odometry, "/lcv/odom": Odometry, "/lkv/accel": AccelStamped, "/lcv/accel": AccelStamped}
    step0 = {m.topic: m.data for m in read_bag(recorded, set(inputs) | {"/clock"}) if m.log_time == 0}
    env = ros_env()
    sup = subprocess.Popen([str(Path(sys.executable).parent / "scenario_supervisor"), "--ros-args", "-p", "seed:=1",
                            "-p", "lkv_model:=sdp", "-p", "lcv_model:=sdp"], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    with _stand_in_run(env, sup, "scenario_supervisor") as (node, ex, _):
        clock = node.create_publisher(Clock, "/clock", qos)
        pubs = {t: node.create_publisher(cls, t, qos) for t, cls in inputs.items()}
        statuses, markers = [], []
        node.create_subscription(DiagnosticArray, "/run/status", statuses.append, qos)

        def spin_until(done, what: str, repeat: bool = False, timeout: float = 20.0) -> None:
            last = time.monotonic()
            end = last + timeout
            while not done():
                assert time.monotonic() < end and sup.poll() is None, f"no {what} (supervisor's exit: {sup.poll()})"
                if repeat and time.monotonic() - last > 0.2:  # a repeat of step 0 and the vehicles' answers
                    last = time.monotonic()
                    clock.publish(step0["/clock"])
                    for t in ("/lkv/odom", "/lcv/odom"):
                        pubs[t].publish(step0[t])
                ex.spin_once(timeout_sec=0.05)

        spin_until(lambda: all(p.get_subscription_count() for p in pubs.values())
                   and node.count_publishers("/run/status") > 0, "the supervisor's readers of its inputs")
        clock.publish(step0["/clock"])
        for t, p in pubs.items():
            p.publish(step0[t])
        spin_until(lambda: statuses, "step 0's status", repeat=True)
        node.create_subscription(MarkerArray, "/run/markers", markers.append, qos)  # the late reader
        spin_until(lambda: markers, "step 0's markers after its repeat", repeat=True)
    assert {(m.header.stamp.sec, m.header.stamp.nanosec) for m in markers[0].markers} == {(0, 0)}
    assert len(markers[0].markers) == 5


def _rrd_positions(rrd: Path) -> dict[str, list]:
    from rerun.chunk import RrdReader

    positions: dict[str, list] = {"lkv": [], "lcv": []}
    for chunk in RrdReader(str(rrd)).stream():
        role = str(chunk.entity_path).removeprefix("/world/").removesuffix("/position")
        if role in positions:
            batch = chunk.to_record_batch()
            rows = zip(batch.column("sim_time").to_pylist(), batch.column("Points2D:positions").to_pylist())
            positions[role] += [p[0] for _, p in sorted(rows, key=lambda r: r[0])]
    return positions


def test_rrd_verifies_and_holds_the_positions(recorded):
    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    rrd = recorded / "run.rrd"
    r = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert r.returncode == 0, r.stdout + r.stderr
    positions = _rrd_positions(rrd)
    summary = json.loads((recorded / "summary.json").read_text())
    for role in positions:
        assert len(positions[role]) == summary["steps"]
        last = positions[role][-1]
        assert last[0] == pytest.approx(summary["final"][role]["x"], abs=1e-4)
        assert last[1] == pytest.approx(summary["final"][role]["y"], abs=1e-4)


def test_the_view_logs_the_runs_end_once_and_the_clocks_faults():
    """The Rerun view's text log of the run: the supervisor's end (not its every-step "running"), a fault of the
    clock's own, and not the clock's forwarded copy of the supervisor's end (it would say the end twice)."""
    import rerun as rr

    from lane_change_sim.common import status_msg
    from sim_bridge.recording.rerun_view import RunView

    class Stream:  # what the view logs, as (entity path, text)
        def __init__(self) -> None:
            self.texts: list[tuple[str, str]] = []

        def log(self, path: str, what, static: bool = False) -> None:
            if isinstance(what, rr.TextLog):
                self.texts.append((path, str(what.text.as_arrow_array()[0])))

        def set_time(self, *args, **kwargs) -> None:
            pass
    rec = Stream()
    view = RunView(rec)
    dt = 50_000_000
    view.on_message("/run/status", status_msg("scenario_supervisor", "running", "running", 1, dt))
    view.on_message("/sim_clock/status", status_msg("sim_clock", "fault", "/lkv/odom stopped answering", 2, dt,
                                                     {"node": "/lkv/vehicle_dynamics"}))
    view.on_message("/run/status", status_msg("scenario_supervisor", "collision", "run ended: collision", 3, dt))
    view.on_message("/sim_clock/status", status_msg("sim_clock", "collision", "run ended by the supervisor: ...", 3, dt,
                                                     {"forwarded": "/run/status"}))
    assert rec.texts == [("run/status", "fault: /lkv/odom stopped answering"),
                         ("run/status", "collision: run ended: collision")]


def test_a_converter_started_ahead_waits_for_its_mark_then_writes_the_runs_rrd(recorded, tmp_path):
    """run_scenario.sh starts ``bag_tools to-rrd --after MARK`` beside the run: it loads (Rerun's SDK), says so, and
    writes nothing until MARK exists; then its .rrd holds the same positions as the run's (every step)."""
    mark, out = tmp_path / ".bag_closed", tmp_path / "ahead.rrd"
    tools = Path(sys.executable).parent / "bag_tools"
    p = subprocess.Popen([tools, "to-rrd", str(recorded), "-o", str(out), "--after", str(mark)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline() == f"bag_tools to-rrd: loaded; converting once {mark} exists\n", p.stderr.read()
        time.sleep(0.5)
        assert p.poll() is None and not out.exists()
        mark.touch()
        assert p.wait(timeout=120) == 0, p.stderr.read()
    finally:
        p.kill()
    assert _rrd_positions(out) == _rrd_positions(recorded / "run.rrd")


def _running(pid: int) -> bool:
    """A process that exists and is not a zombie (an orphan's may wait for a reaper)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_converter_waiting_for_its_mark_ends_with_its_launcher(tmp_path):
    """A converter started ahead by a launcher that is then killed (SIGKILL: no clean-up of its own) ends too."""
    tools = Path(sys.executable).parent / "bag_tools"
    mark = tmp_path / ".bag_closed"
    launcher = subprocess.Popen(["bash", "-c", f'export LCS_LAUNCHER_PID=$$; "{tools}" to-rrd "{tmp_path}" --after '
                                 f'"{mark}" & echo $!; wait'], stdout=subprocess.PIPE, text=True)
    converter = int(launcher.stdout.readline())
    try:
        assert launcher.stdout.readline().startswith("bag_tools to-rrd: loaded")
        launcher.kill()
        launcher.wait(timeout=10)
        deadline = time.monotonic() + 30
        while _running(converter) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _running(converter)
    finally:
        launcher.kill()
        if _running(converter):  # a failed test leaves no orphan behind
            os.kill(converter, signal.SIGKILL)
    assert not mark.exists() and not (tmp_path / "run.rrd").exists()


def test_live_rerun_bridge_logs_the_run(tmp_path):
    out = tmp_path / "live"
    r = run_script(["--seed", "1", "--no-record", "--rerun", "save", "--out", str(out)], ros_env())
    assert r.returncode == 0, r.stderr
    assert not (out / "metadata.yaml").exists()
    summary = json.loads((out / "summary.json").read_text())
    positions = _rrd_positions(out / "live.rrd")
    for role in positions:  # every step, once, and the final state of the run
        assert len(positions[role]) == summary["steps"]
        assert positions[role][-1][0] == pytest.approx(summary["final"][role]["x"], abs=1e-4)
    assert not node_processes()


def test_bag_is_driving_data_for_build_tpm(recorded, tmp_path):
    from lane_change_cli.main import main
    from policy_tools.tpm import TPM

    out = tmp_path / "lkv_from_bag.npz"
    assert main(["build-tpm", "--role", "lkv", "--bag", str(recorded), "--out", str(out)]) == 0
    tpm = TPM.load(out)
    src = tpm.provenance["sources"][0]
    assert src["format"] == "rosbag2/mcap" and src["interactions"] == 1
    assert tpm.provenance["samples"] > 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_closes_the_bag_on_a_signal(tmp_path, sig):
    """A recorder stopped by Ctrl-C or SIGTERM finishes the file: summary, index, final metadata.yaml."""
    from mcap.reader import make_reader
    from std_msgs.msg import String

    from lane_change_sim.common import OBSERVERS

    env = ros_env()
    bag = tmp_path / "sig"
    rec = subprocess.Popen([str(Path(sys.executable).parent / "mcap_recorder"), "--ros-args", "-p", f"out:={bag}",
                            "-p", "required_topics:=/test/chatter"], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    with _stand_in_run(env, rec, "mcap_recorder") as (node, ex, _):
        pub = node.create_publisher(String, "/test/chatter", 10)
        ready = []
        node.create_subscription(String, "/observers/ready", lambda m: ready.append(m.data), OBSERVERS)
        deadline = time.monotonic() + 30
        while not ready:
            assert time.monotonic() < deadline, "the recorder never reported ready"
            pub.publish(String(data="hello"))
            ex.spin_once(timeout_sec=0.1)
        for i in range(20):
            pub.publish(String(data=f"n{i}"))
            ex.spin_once(timeout_sec=0.02)
        time.sleep(0.5)
        rec.send_signal(sig)
        assert rec.wait(timeout=20) == 0, rec.stderr.read()
    with (bag / "sig_0.mcap").open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # finished, not truncated
        data = [m.data for _, _, m in reader.iter_messages(topics=["/test/chatter"])]
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts["/test/chatter"] == len(data) >= 21
    from policy_tools.data.bag import BagMessage, decode

    assert decode(BagMessage("/test/chatter", "std_msgs/msg/String", 0, data[-1])).data == "n19"


def test_the_recorder_reads_each_topic_once_and_ends_with_the_run(tmp_path):
    """Each reader more is a delivery more per step (for its publisher and for the recorder): the recorder reads
    /clock and /run/status once, as the launcher starts it (use_sim_time on), and takes the run's end, the stopped
    clock and its time for messages without a stamp off those readers, even for topics ``include`` does not
    record.  Before, it read /clock three times (its own, the clock watchdog's, use_sim_time's).  It takes its
    messages in batches, in the order they arrived: a message without a stamp published right after a /clock
    has that clock's time, not that of the batch's last /clock (taken topic by topic, 39 of 40 would not)."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from lane_change_sim.common import OBSERVERS, RELIABLE, status_msg
    from policy_tools.data.bag import read_bag

    env = ros_env()
    bag = tmp_path / "once"
    rec = subprocess.Popen([str(Path(sys.executable).parent / "mcap_recorder"), "--ros-args", "-p", "use_sim_time:=true",
                            "-p", f"out:={bag}", "-p", "include:=^/(test/|clock$)",
                            "-p", "required_topics:=/test/chatter"],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with _stand_in_run(env, rec, "mcap_recorder") as (node, ex, readers):
        clock = node.create_publisher(Clock, "/clock", RELIABLE)
        status = node.create_publisher(DiagnosticArray, "/run/status", RELIABLE)
        chatter = node.create_publisher(String, "/test/chatter", 10)
        ready = []
        node.create_subscription(String, "/observers/ready", lambda m: ready.append(m.data), OBSERVERS)
        deadline = time.monotonic() + 30
        while not ready or readers("/run/status") < 1:
            assert time.monotonic() < deadline, "the recorder never reported ready"
            clock.publish(Clock(clock=Time(sec=7, nanosec=500_000_000)))
            status.publish(status_msg("scenario_supervisor", "running", "", 150, 50_000_000))
            chatter.publish(String(data="hello"))
            ex.spin_once(timeout_sec=0.1)
        time.sleep(1.0)  # any reader the recorder makes late is known by now
        assert (readers("/clock"), readers("/run/status"), readers("/test/chatter")) == (1, 1, 1)
        for i in range(40):  # back to back: the recorder takes them in one or two batches
            clock.publish(Clock(clock=Time(sec=8 + i)))
            chatter.publish(String(data=f"c{i}"))
        chatter.publish(String(data="last"))
        ex.spin_once(timeout_sec=0.2)
        status.publish(status_msg("scenario_supervisor", "completed", "done", 151, 50_000_000))
        assert rec.wait(timeout=20) == 0, rec.stderr.read()  # it ended with the run, by itself
    from policy_tools.data.bag import BagMessage, decode

    msgs = list(read_bag(bag))
    assert {m.topic for m in msgs} == {"/clock", "/test/chatter"}  # /run/status was read, not recorded
    last = [m for m in msgs if m.topic == "/test/chatter"][-1]
    assert decode(BagMessage(last.topic, last.msgtype, 0, last.data)).data == "last"
    assert last.log_time == 47_000_000_000  # String has no stamp: the latest /clock's time (0 without one)
    interleaved = {decode(BagMessage(m.topic, m.msgtype, 0, m.data)).data: m.log_time for m in msgs
                   if m.topic == "/test/chatter"}
    assert [interleaved[f"c{i}"] for i in range(40)] == [(8 + i) * 10**9 for i in range(40)]


def test_the_rerun_bridge_reads_each_topic_once_and_ends_with_the_run(tmp_path):
    """The live viewer's bridge, as the launcher starts it (use_sim_time on), reads /clock, /run/status and
    /sim_clock/status once each (the statuses' bytes go to the run's end, their messages to the view) and ends
    with the run by itself.  Before, it read each of them twice."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock

    from lane_change_sim.common import RELIABLE, status_msg

    env = ros_env()
    bridge = subprocess.Popen([str(Path(sys.executable).parent / "rerun_bridge"), "--ros-args", "-p", "use_sim_time:=true",
                               "-p", "sink:=save", "-p", f"out:={tmp_path / 'live.rrd'}"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with _stand_in_run(env, bridge, "rerun_bridge") as (node, ex, readers):
        clock = node.create_publisher(Clock, "/clock", RELIABLE)
        status = node.create_publisher(DiagnosticArray, "/run/status", RELIABLE)
        clock_status = node.create_publisher(DiagnosticArray, "/sim_clock/status", RELIABLE)
        deadline = time.monotonic() + 30
        while min(readers(t) for t in ("/clock", "/run/status", "/sim_clock/status")) < 1:
            assert time.monotonic() < deadline and bridge.poll() is None, "the bridge never subscribed"
            clock.publish(Clock())
            ex.spin_once(timeout_sec=0.1)
        time.sleep(1.0)  # any reader the bridge makes late is known by now
        assert (readers("/clock"), readers("/run/status"), readers("/sim_clock/status")) == (1, 1, 1)
        status.publish(status_msg("scenario_supervisor", "running", "", 1, 50_000_000))
        clock_status.publish(status_msg("sim_clock", "completed", "done", 1, 50_000_000))
        assert bridge.wait(timeout=20) == 0, bridge.stderr.read()  # the clock's end status ended it
    assert (tmp_path / "live.rrd").stat().st_size > 0
