"""Shared pieces of the nodes: message conversions, QoS, parameters with ranges, a clean main().

Time: step k of a run is at t_k = k * dt; stamps carry it in integer nanoseconds, so a stamp maps back
to its step exactly.  Odometry is in the road frame ``map`` (x along the road, y left): pose, and the
twist in the vehicle frame ``<ns>/base_link`` as REP-105 asks.
"""
from __future__ import annotations

import atexit
import contextlib
import faulthandler
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any, Callable, Collection, NoReturn, Sequence

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from policy_tools.lifetime import die_with_parent
from sim_bridge.core.traffic import Body
from sim_bridge.core.vehicle import VehicleState
from sim_bridge.recording.cdr import AccelView, OdometryView

#: reliable, keep-last 1000: replies from several publishers on one topic must not overwrite each other, and
#: observers (recorder, viewer) may fall behind the lockstep by up to 1000 steps without losing a message
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
#: the run's initial conditions, latched for late joiners
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: /observers/ready: each observer (recorder, viewer) latches its node name once it sees every run topic
OBSERVERS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)

ROLES = ("lkv", "lcv")
EXIT_CODES = {"completed": 0, "collision": 10, "timeout": 11, "off_road": 12, "fault": 20, "error": 2}


def stamp(k: int, dt_ns: int) -> Time:
    ns = k * dt_ns
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_ns(t: Time) -> int:
    return t.sec * 1_000_000_000 + t.nanosec


def step_at(t_ns: int, dt_ns: int) -> int:
    """The step a stamp (ns) is the time of."""
    return round(t_ns / dt_ns)


def step_of(t: Time, dt_ns: int) -> int:
    return step_at(stamp_ns(t), dt_ns)


#: more time for a discovered node's publishers to show (see ``refuse_a_second_run``)
EXTRA_DISCOVERY_S = 3.0


def refuse_a_second_run(node: Node, topic: str, what: str, wait_s: float = 2.0) -> None:
    """Stop at start (before publishing anything) when another run's ``what`` already publishes ``topic``
    on this ROS domain: two runs on one domain would mix their messages.  (A participant killed with
    SIGKILL stays in the DDS graph until its lease runs out, 20 s with Fast DDS.)  ``wait_s`` is how long
    discovery gets to find the others (0: check what is known at once, the domain was checked already);
    once another node is seen, its endpoints get up to ``EXTRA_DISCOVERY_S`` more to show ``topic``
    (on a busy machine a participant is discovered well before its publishers)."""
    end = time.monotonic() + wait_s  # discovery (its own threads) finds the domain's other participants
    extended = False
    while time.monotonic() < end and not node.count_publishers(topic):
        if not extended and len(node.get_node_names()) > 1:
            extended, end = True, max(end, time.monotonic() + EXTRA_DISCOVERY_S)
        time.sleep(0.05)
    if node.count_publishers(topic):
        domain = os.environ.get("ROS_DOMAIN_ID", "0")
        raise StartupError(f"{node.get_fully_qualified_name()}: another run's {what} already publishes {topic} on "
                           f"ROS_DOMAIN_ID={domain}; two runs on one domain would mix their messages: give this run "
                           f"another ROS_DOMAIN_ID (or stop the other run)")


def publisher_nodes(node: Node, topic: str) -> list[str]:
    """The fully qualified names of the nodes publishing ``topic`` (from the DDS graph; a publisher whose node
    has not been discovered yet is 'a node not yet named in the graph')."""
    names = {f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in node.get_publishers_info_by_topic(topic)}
    return sorted("a node not yet named in the graph" if "_NODE_NAME_UNKNOWN_" in n else n for n in names)


def dt_to_ns(dt: float) -> int:
    return round(dt * 1e9)


def to_odometry(s: VehicleState, k: int, dt_ns: int, ns: str) -> Odometry:
    m = Odometry()
    m.header.stamp = stamp(k, dt_ns)
    m.header.frame_id = "map"
    m.child_frame_id = f"{ns}/base_link"
    m.pose.pose.position.x, m.pose.pose.position.y = s.x, s.y
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(s.yaw / 2), math.cos(s.yaw / 2)
    c, sn = math.cos(s.yaw), math.sin(s.yaw)
    m.twist.twist.linear.x = c * s.vx + sn * s.vy
    m.twist.twist.linear.y = -sn * s.vx + c * s.vy
    return m


def perceived_odometry(s: VehicleState, cov, k: int, dt_ns: int, ns: str) -> Odometry:
    """What a driver perceives of its opponent, with the estimate's covariance: ``cov`` is 4x4 over the
    road-frame (x, y, vx, vy); the twist (and its covariance) is in the opponent's body frame, as in odom."""
    m = to_odometry(s, k, dt_ns, ns)
    m.child_frame_id = f"{ns}/perceived"
    P = [0.0] * 36
    P[0], P[1], P[6], P[7] = cov[0][0], cov[0][1], cov[1][0], cov[1][1]
    c, sn = math.cos(s.yaw), math.sin(s.yaw)
    R = ((c, sn), (-sn, c))  # road -> body
    V = [[cov[2 + i][2 + j] for j in range(2)] for i in range(2)]
    T = [0.0] * 36
    for a in range(2):
        for b in range(2):
            T[6 * a + b] = sum(R[a][i] * V[i][j] * R[b][j] for i in range(2) for j in range(2))
    m.pose.covariance, m.twist.covariance = P, T
    return m


def odometry_of(m: Odometry) -> OdometryView:
    """The :class:`OdometryView` of a deserialised Odometry (or of anything with its fields, e.g. a bag's)."""
    p, q, v = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist.linear
    return OdometryView(stamp_ns(m.header.stamp), m.child_frame_id, p.x, p.y, q.z, q.w, v.x, v.y)


def from_odometry(m: Odometry | OdometryView, accel: tuple[float, float] = (0.0, 0.0)) -> VehicleState:
    o = m if isinstance(m, OdometryView) else odometry_of(m)
    yaw = 2.0 * math.atan2(o.qz, o.qw)
    c, sn = math.cos(yaw), math.sin(yaw)
    return VehicleState(o.x, o.y, c * o.vx - sn * o.vy, sn * o.vx + c * o.vy, accel[0], accel[1], yaw)


def foreign_data(m: OdometryView | AccelView, role: str) -> str | None:
    """Why a message on one of ``role``'s run topics cannot be this run's (a non-finite number, another
    vehicle's frame), or None: a stray publisher's data must end the run, not steer it."""
    if isinstance(m, OdometryView):
        fields = {"pose.position.x": m.x, "pose.position.y": m.y, "pose.orientation.z": m.qz,
                  "pose.orientation.w": m.qw, "twist.linear.x": m.vx, "twist.linear.y": m.vy}
        if m.child_frame_id != f"{role}/base_link":
            return f"child_frame_id {m.child_frame_id!r} is not {role}/base_link"
    else:
        fields = {"accel.linear.x": m.ax, "accel.linear.y": m.ay}
    bad = [f"{k} = {v!r}" for k, v in fields.items() if not math.isfinite(v)]
    return ", ".join(bad) + " (not finite)" if bad else None


def accel_msg(ax: float, ay: float, k: int, dt_ns: int, frame: str = "map") -> AccelStamped:
    m = AccelStamped()
    m.header.stamp = stamp(k, dt_ns)
    m.header.frame_id = frame
    m.accel.linear.x, m.accel.linear.y = ax, ay
    return m


def status_msg(name: str, state: str, message: str, k: int, dt_ns: int, values: dict[str, Any] | None = None,
               level: bytes | None = None) -> DiagnosticArray:
    d = DiagnosticArray()
    d.header.stamp = stamp(k, dt_ns)
    st = DiagnosticStatus()
    st.name, st.message, st.hardware_id = name, message, "lane_change_sim"
    st.level = level if level is not None else (DiagnosticStatus.OK if state in ("running", "completed")
                                                else DiagnosticStatus.ERROR)
    st.values = [KeyValue(key="state", value=state)] + [KeyValue(key=str(a), value=str(b)) for a, b in (values or {}).items()]
    d.status = [st]
    return d


def status_state(d: DiagnosticArray) -> str:
    for kv in d.status[0].values if d.status else []:
        if kv.key == "state":
            return kv.value
    return ""


def without_sim_clock() -> list[Parameter]:
    """``parameter_overrides`` for a node that reads simulation time off the /clock bytes and the messages' stamps,
    never off its ROS clock: ``use_sim_time`` off, whatever the launcher or the command line says, so that
    rclpy keeps no /clock reader of its own in the node (each reader is a delivery more on every tick: with
    one less in each of the six nodes on a step's path the lockstep ran 1.17x as many steps a second)."""
    return [Parameter("use_sim_time", value=False)]


#: the states a run ends in (each an exit code); off_road too: the clock and the observers end on it
END_STATES = ("collision", "completed", "timeout", "off_road", "fault")
_END_WORDS = tuple(s.encode() for s in END_STATES)


def watch_clock(node: Node, on_stop: Callable[[str], None], subscribe: bool = True) -> Callable[[bytes], None]:
    """Call ``on_stop(message)`` once when ``/clock``, seen at least once, has been silent for the node's
    ``clock_timeout_s`` wall seconds.  The clock publishes every step and repeats a step every 0.5 s while it
    waits for an answer, so a silent clock has stopped (killed, stopped, or its host is gone).  Returns the
    handler of a /clock message (CDR bytes); ``subscribe=False`` leaves calling it to a node that reads /clock
    itself (the recorder: one reader of each topic per process)."""
    from rclpy.clock import Clock as RclClock
    from rclpy.clock import ClockType
    from rosgraph_msgs.msg import Clock

    timeout = declare(node, "clock_timeout_s", 5.0, "wall time without /clock after which the clock counts as "
                      "stopped and this node ends", 1.0, 600.0)
    first = declare(node, "first_clock_timeout_s", 120.0, "wall time to wait for the first /clock (the core may "
                    "start later on another host)", 1.0, 86400.0)
    seen_file = declare(node, "first_clock_file", "", "a file created when the first /clock arrives, for a "
                        "launcher that waits for a core on another host ('' = none)")
    state = {"last": None, "done": False, "checked": time.monotonic(), "created": time.monotonic()}

    def on_clock(_data: bytes) -> None:  # its arrival is all that counts here: not deserialised
        if state["last"] is None and seen_file:
            write_file(node, seen_file)
        state["last"] = time.monotonic()

    def check() -> None:
        now = time.monotonic()
        if now - state["checked"] > 1.0 and state["last"] is not None:  # this node itself was stopped or starved:
            state["last"] = max(state["last"], now)  # its backlog comes first, then the clock gets a full timeout
        state["checked"] = now
        if not state["done"] and state["last"] is None and now - state["created"] > first:
            state["done"] = True
            domain = os.environ.get("ROS_DOMAIN_ID", "0")
            on_stop(f"no /clock within {first:g} s (first_clock_timeout_s): is the run's core (sim_clock) running on "
                    f"ROS_DOMAIN_ID={domain}?")
        if state["done"] or state["last"] is None:
            return
        silent = now - state["last"]
        if silent > timeout:
            state["done"] = True
            on_stop(f"/sim_clock stopped: no /clock for {silent:.1f} s (clock_timeout_s {timeout:g})")
    if subscribe:
        node.create_subscription(Clock, "/clock", on_clock, RELIABLE, raw=True)
    node.create_timer(0.1, check, clock=RclClock(clock_type=ClockType.STEADY_TIME))
    return on_clock


def run_end(data: bytes) -> str | None:
    """The end state (one of ``END_STATES``) a serialised status reports, or None: only a message holding one of
    their names is deserialised (the supervisor's status comes every step, the end once; a CDR string is its UTF-8
    bytes, so a status holding an end state always passes)."""
    if not any(w in data for w in _END_WORDS):
        return None
    from rclpy.serialization import deserialize_message

    state = status_state(deserialize_message(data, DiagnosticArray))
    return state if state in END_STATES else None


#: the topics (and their types) whose messages end a node's run (:func:`stop_on_run_end`)
RUN_END_TOPICS = {"/run/status": "diagnostic_msgs/msg/DiagnosticArray",
                  "/sim_clock/status": "diagnostic_msgs/msg/DiagnosticArray", "/clock": "rosgraph_msgs/msg/Clock"}


def stop_on_run_end(node: Node, fed: Collection[str] = ()) -> dict[str, Callable[[bytes], None]]:
    """Make ``node`` exit once the clock reports the end of the run on /sim_clock/status (code 0): a fault it
    found, or the supervisor's end, which the clock forwards there; or once the clock has stopped (code 20, the
    fault's code: it logs why).  Returns the handler of each of ``RUN_END_TOPICS`` (CDR bytes in); the topics
    in ``fed`` are read by the node itself, which calls their handlers (one reader of a topic per process: each
    reader more is a delivery more per step).  /run/status is read only where fed: the supervisor publishes it
    every step, to every reader."""
    def on_status(data: bytes) -> None:
        if (state := run_end(data)) and getattr(node, "exit_code", None) is None:
            node.get_logger().info(f"the run ended ({state}): ending")
            node.exit_code = 0

    def on_clock_stop(message: str) -> None:
        if getattr(node, "exit_code", None) is None:
            node.get_logger().error(f"{message}; ending")
            node.exit_code = EXIT_CODES["fault"]
    if "/sim_clock/status" not in fed:
        node.create_subscription(DiagnosticArray, "/sim_clock/status", on_status, RELIABLE, raw=True)
    on_clock = watch_clock(node, on_clock_stop, subscribe="/clock" not in fed)
    return dict(zip(RUN_END_TOPICS, (on_status, on_status, on_clock)))


class PolledReader:
    """A subscription that no executor serves: its messages wait in the DDS reader's history (the QoS's depth)
    until :meth:`take_all` takes them, CDR bytes with their receipt time.  For an observer that reads every
    message of a run but need not answer any: taken in batches (on a timer) a message costs it 30-35 us of CPU,
    against 70-95 us served one by one by the events executor (its wake-up per message; measured with 2,000
    messages/s).  The node destroys it (:meth:`destroy`) before it destroys itself."""

    def __init__(self, node: Node, msg_type: type, topic: str, qos: QoSProfile) -> None:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.type_support import check_for_type_support

        check_for_type_support(msg_type)
        self.msg_type = msg_type
        with node.handle:
            self._sub = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())

    def take_all(self, into: list[tuple[int, int, "PolledReader", bytes]], order: int) -> None:
        """Append (receipt time ns, ``order``, self, CDR bytes) of every message waiting."""
        take = self._sub.take_message
        with self._sub:
            while (got := take(self.msg_type, True)) is not None:
                into.append((got[1]["received_timestamp"], order, self, got[0]))

    def destroy(self) -> None:
        self._sub.destroy_when_not_in_use()


def report_ready(node: Node, is_ready: Callable[[], bool]) -> None:
    """Publish ``node``'s name on /observers/ready (latched) once ``is_ready()`` holds (checked on a
    wall-clock timer).  Observers call it ready once a message of every run topic has arrived: a matched
    subscription alone is not enough, as each publisher may match it later."""
    from rclpy.clock import Clock as RclClock
    from rclpy.clock import ClockType

    pub = node.create_publisher(String, "/observers/ready", OBSERVERS)
    state = {"done": False}

    def check() -> None:
        if not state["done"] and is_ready():
            state["done"] = True
            pub.publish(String(data=node.get_name()))
    node.create_timer(0.1, check, clock=RclClock(clock_type=ClockType.STEADY_TIME))


class GettingReady:
    """Says on ``<ns>/driver_status`` (state ``preparing``, every 0.5 s from a thread of its own) that the node
    is busy getting ready before it can answer, e.g. solving its policy; :meth:`done` says ``ready``.  The
    clock holds step 0 for it (``prepare_timeout_s``) instead of calling a busy node silent.  The message
    stays the same (the supervisor lists each change in the summary's driver events); the progress is a
    value of its own."""

    def __init__(self, node: Node, message: str) -> None:
        self.node, self.message, self.progress = node, message, "starting"
        self.pub = node.create_publisher(DiagnosticArray, "driver_status", RELIABLE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._repeat, daemon=True)
        self._thread.start()

    def _status(self, state: str) -> DiagnosticArray:
        return status_msg(self.node.get_fully_qualified_name(), state, self.message, 0, 1,
                          {"progress": self.progress}, level=DiagnosticStatus.OK)

    def _repeat(self) -> None:
        while True:
            self.pub.publish(self._status("preparing"))
            if self._stop.wait(0.5):
                return

    def update(self, progress: str) -> None:
        self.progress = progress

    def stop(self) -> None:
        """Stop repeating 'preparing' (the preparation failed or was stopped: no 'ready')."""
        self._stop.set()
        self._thread.join()

    def done(self) -> None:
        self.stop()
        self.progress = "done"
        self.pub.publish(self._status("ready"))


def write_file(node: Node, path: str, text: str = "") -> bool:
    """Write a small file for the launcher (a mark, stats, a fault); a disk that refuses it is logged, not raised."""
    try:
        with open(path, "w") as f:
            f.write(text)
    except OSError as exc:
        node.get_logger().error(f"could not write {path}: {exc.strerror}")
        return False
    return True


def json_msg(obj: Any) -> String:
    return String(data=json.dumps(obj, sort_keys=True))


def declare(node: Node, name: str, default: Any, description: str, lo: float | None = None, hi: float | None = None,
            choices: tuple[str, ...] | None = None) -> Any:
    """Declare a parameter with its description and range; a value of the wrong type or out of range
    stops the node with a message naming the parameter.  Float parameters also accept integers (6 = 6.0)."""
    d = ParameterDescriptor(description=description)
    is_float = isinstance(default, float)
    if lo is not None and is_float:
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    elif lo is not None and isinstance(default, int) and not isinstance(default, bool):
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    if choices:
        d.additional_constraints = f"one of {', '.join(choices)}"
    where = f"{node.get_fully_qualified_name()}: parameter '{name}'"
    if is_float:
        d.dynamic_typing = True  # accept an integer literal; the range is checked below
        d.floating_point_range = []
    try:
        value = node.declare_parameter(name, default, d).value
    except Exception as exc:  # rclpy raises InvalidParameterValueException for out-of-range values
        raise StartupError(f"{where}: {exc}") from None
    if is_float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StartupError(f"{where} is {value!r}, expected a number")
        value = float(value)
        if not math.isfinite(value) and not (math.isnan(value) and math.isnan(default)):  # NaN default: 'unset'
            raise StartupError(f"{where} is {value}: expected a finite number")
        if lo is not None and not lo <= value <= hi:
            raise StartupError(f"{where} is {value}, outside its range [{lo}, {hi}]")
    if choices and value not in choices:
        raise StartupError(f"{where} is {value!r}, expected one of {choices}")
    return value


class StartupError(RuntimeError):
    """A node cannot start: a parameter out of range, a missing or mismatched policy file."""


def executor():
    try:
        from rclpy.experimental import EventsExecutor

        return EventsExecutor()
    except ImportError:  # older rclpy
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor()


class _StoppedWhileMaking(BaseException):
    """SIGINT, SIGTERM or SIGHUP while the node was being made (a BaseException: no ``except Exception`` in the
    making swallows it)."""


#: run_scenario.sh starts the nodes of the core host together with the clock and names here the file the clock
#: creates once it has made sure that no other run uses the ROS domain: each node does its imports meanwhile, and
#: joins the domain (makes its node) only once the file is there
START_AFTER_ENV = "LCS_START_AFTER"


def _await_domain_check(stop: list[int]) -> None:
    """Wait until the file named by ``$LCS_START_AFTER`` exists (no wait without it), or a signal came."""
    gate = os.environ.get(START_AFTER_ENV, "")
    while gate and not stop and not os.path.exists(gate):
        time.sleep(0.02)


#: once its node has stopped spinning, a process exits within this many seconds, with its node's code, even if the
#: middleware's teardown (the executor's, the node's destruction, the DDS participant and its threads) does not
#: return: a driver started by hand once stayed after its run had ended, silent, in a make test (2026-12-22), and a
#: run whose summary was written never ended, its launcher waiting for the supervisor's exit (2026-12-24, two test
#: workers' load).  Within the launcher's 5 s for the observers to end by themselves.
TEARDOWN_S = 3.0
#: ... and at the latest this much later with exit status 1 and every thread's traceback on stderr (faulthandler's
#: own thread, which needs no GIL): Fast DDS 2.14 can spin in the DDS participant's deletion holding the GIL, for
#: minutes (``DomainParticipant::set_listener`` waiting for a discovery callback that waits for the lock it spins
#: on; eProsima/Fast-DDS#6513), out of reach of the timer above (found 2026-12-24: a supervisor at 100 % CPU in
#: ``rcl_node_fini`` for 12 min after its summary was written)
HUNG_S = 1.0


def _flush_stdio() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed or broken pipe: nothing left to say
            stream.flush()


def exit_within(seconds: float, code: int | Callable[[], int]) -> None:
    """End the process with ``code`` (or what ``code()`` gives then) after ``seconds`` unless it has exited by then
    (a daemon timer)."""
    def end() -> None:
        _flush_stdio()
        os._exit(code() if callable(code) else code)

    timer = threading.Timer(seconds, end)
    timer.daemon = True
    timer.start()


def end_process(code: int) -> NoReturn:
    """Run the exit handlers (``atexit``: Rerun's flush, logging's, teleop_keyboard's terminal), flush stdout and
    stderr, and end the process with ``code`` at once, without the interpreter's teardown."""
    atexit._run_exitfuncs()
    _flush_stdio()
    os._exit(code)


def _ended(nodes: Sequence[Node]) -> bool:
    """Every node has asked to stop (set its ``exit_code``)."""
    return all(getattr(n, "exit_code", None) is not None for n in nodes)


def _first_code(nodes: Sequence[Node], default: int = 0) -> int:
    """The process's code: the first node's ``exit_code`` that is set and not 0, else ``default``."""
    return next((c for n in nodes if (c := getattr(n, "exit_code", None))), default)


def run(make: Callable[[], Node | tuple[Node, ...]], argv: list[str] | None = None, stop_while_making: bool = True,
        before_joining: Callable[[], None] | None = None) -> NoReturn:
    """rclpy main: spin until Ctrl-C, SIGTERM, SIGHUP or the node asks to stop; then end the process with the
    node's exit code.  A node started by run_scenario.sh (``LCS_LAUNCHER_PID``) gets SIGTERM when the script dies,
    however it died.  ``make`` may make several nodes (a tuple: the ``simulator``'s vehicle and driver), spun by
    one executor until each has asked to stop; the process's code is then the first of theirs that is not 0.

    It is a process's main, not a call to embed: it does not return.  Once the node stops spinning the process
    ends within ``TEARDOWN_S`` whatever the middleware does; with the node's code, or 1 for a node that did not get
    through its destruction and had an output to close (``stop_while_making=False``: the launcher then completes
    the bag); one stuck holding the GIL ends ``HUNG_S`` later with 1 and its threads' tracebacks (the launcher
    then takes a judged run's result from its summary).  After the node's destruction and rclpy's shutdown (which
    deletes the DDS participant: its shared-memory segments are gone then) the process ends with
    :func:`end_process`, not through the interpreter's teardown: that took 0.45-0.75 s a node on an idle machine
    (seconds under load), and what runs in it (C++ static destructors, after the interpreter stopped its threads)
    is out of any timer's reach.

    ``before_joining`` is the part of the making that needs neither the node nor its parameters (imports, compiled
    kernels loaded from numba's cache, message schemas): it runs first, while the clock checks the domain, so that
    the making after the check (the critical path of a run's start) is short.

    SIGINT, SIGTERM and SIGHUP only ask the loop to stop (rclpy's own handlers raise wherever the signal lands, and
    a second one, as a terminal and ``timeout`` both send on Ctrl-C, then escaped as a traceback).  The first one
    that comes while the node is still being made (waiting for the clock's domain check, ``LCS_START_AFTER``;
    loading a policy; waiting for another process's solve) ends the making there and the node exits 0: a
    launcher stopping a run that failed at start is not kept waiting.
    ``stop_while_making=False`` (the recorder, the Rerun bridge: their making opens their output, which only
    a made node closes) lets the making finish first, as every signal does later.  A node that raises exits 1
    with its traceback, at once (see below)."""
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=argv if argv is not None else sys.argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # malformed --ros-args
        print(f"error: {exc}", file=sys.stderr)
        end_process(EXIT_CODES["error"])
    stop: list[int] = []
    making = [stop_while_making]

    def on_signal(signum: int, _frame: Any) -> None:
        stop.append(signum)
        if making[0]:
            making[0] = False  # once: a second signal only asks, and cannot escape from the unwinding
            raise _StoppedWhileMaking

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # a closed terminal too: a clean stop, bag closed
        signal.signal(sig, on_signal)
    if os.environ.get("LCS_LAUNCHER_PID", "").isdigit():  # started by run_scenario.sh: end with it, killed or not
        die_with_parent(signal.SIGTERM, int(os.environ["LCS_LAUNCHER_PID"]))
    code = 0
    nodes: tuple[Node, ...] = ()
    ex = None
    crashed = False
    try:
        try:
            if before_joining is not None:
                before_joining()
            _await_domain_check(stop)
            made = None if stop else make()
            nodes = () if made is None else made if isinstance(made, tuple) else (made,)
        finally:
            making[0] = False
        if nodes:
            ex = executor()
            for node in nodes:
                ex.add_node(node)
            while not stop and rclpy.ok() and not _ended(nodes):
                ex.spin_once(timeout_sec=0.1)
            code = _first_code(nodes)
            linger = time.monotonic() + 0.3  # let the last messages (the final status) reach their readers
            while not stop and rclpy.ok() and time.monotonic() < linger:
                ex.spin_once(timeout_sec=0.05)
    except StartupError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = EXIT_CODES["error"]
    except (ExternalShutdownException, _StoppedWhileMaking):
        code = _first_code(nodes)
    except Exception:  # a crash: its traceback, then the exit below
        traceback.print_exc()
        crashed = True
    finally:
        destroyed = not nodes
        exit_within(TEARDOWN_S, lambda: 1 if crashed or not (destroyed or stop_while_making) else code)
        faulthandler.dump_traceback_later(TEARDOWN_S + HUNG_S, exit=True)
        if ex is not None:  # the executor lets go of the nodes before they are destroyed (Jazzy's order)
            try:
                for node in nodes:
                    ex.remove_node(node)
                ex.shutdown()
            except Exception:  # noqa: BLE001  (an executor that failed mid-spin: the nodes are destroyed all the same)
                traceback.print_exc()
        for node in nodes:
            node.destroy_node()  # it may still find a fault (a recorder whose disk is full as it closes the bag)
        code = _first_code(nodes, code)
        destroyed = True
        if rclpy.ok():
            rclpy.try_shutdown()
    end_process(1 if crashed else code)  # a crash: exit 1, as for any uncaught exception


def traffic_name(vid: str) -> str:
    """A recorded vehicle's id as a ROS name token (``v`` and the id, other characters as ``_``)."""
    return "v" + "".join(c if c.isalnum() else "_" for c in vid)


class TrafficView:
    """The other vehicles of a scene run as a node receives them: the list on ``/traffic/vehicles`` (latched JSON:
    id, topic, length, width of each), each one's ``/traffic/<name>/odom``, and ``/traffic/status`` per step
    naming those on the road.  ``ready(k)`` once all of step k are in; ``on_update`` is called on each message."""

    def __init__(self, node: Node, on_update: Callable[[], None]) -> None:
        self.node, self.on_update = node, on_update
        self.sizes: dict[str, tuple[float, float]] = {}
        self.odom: dict[str, dict[int, Odometry]] = {}
        self.present: dict[int, list[str]] = {}
        self.dt_ns = node.dt_ns
        node.create_subscription(String, "/traffic/vehicles", self._on_list, LATCHED)
        node.create_subscription(DiagnosticArray, "/traffic/status", self._on_status, RELIABLE)

    def _on_list(self, msg: String) -> None:
        if self.sizes:
            return
        for v in json.loads(msg.data):
            self.sizes[v["id"]] = (float(v["length"]), float(v["width"]))
            self.odom[v["id"]] = {}
            self.node.create_subscription(Odometry, v["topic"], lambda m, vid=v["id"]: self._on_odom(vid, m), RELIABLE)
        self.on_update()

    def _on_odom(self, vid: str, m: Odometry) -> None:
        self.odom[vid][step_of(m.header.stamp, self.dt_ns)] = m
        self.on_update()

    def _on_status(self, d: DiagnosticArray) -> None:
        ids = next((kv.value for kv in d.status[0].values if kv.key == "present"), "") if d.status else ""
        self.present[step_of(d.header.stamp, self.dt_ns)] = [i for i in ids.split(",") if i]
        self.on_update()

    def ready(self, k: int) -> bool:
        return k in self.present and all(k in self.odom.get(v, {}) for v in self.present[k])

    def bodies(self, k: int) -> list:
        """The vehicles on the road at step k (call once ``ready(k)``); older steps are forgotten."""
        out = [Body(v, from_odometry(self.odom[v][k]), *self.sizes[v]) for v in self.present[k]]
        for v in self.odom:
            for old in [j for j in self.odom[v] if j < k - 2]:
                del self.odom[v][old]
        return out
