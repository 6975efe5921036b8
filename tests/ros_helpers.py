"""Helpers of the ROS tests: an isolated environment per run, the scenario script, stray-process check,
an independent rclpy subscriber, and every step's odometry (from it or from a bag) against the core's trace."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import rclpy
from conftest import REPO

SCRIPT = REPO / "ros2_ws" / "launch" / "run_scenario.sh"
#: each ros_env() gets the next of this pytest process's ROS domains, in a cycle that starts where this session's
#: ROS_DOMAIN_ID points.  They used to count up without end and passed 232 late in a long `make test` (how late
#: depended on that ROS_DOMAIN_ID): the script then refused every run, and Fast DDS ends a process whose domain
#: has no ports, exit 1 without an exception, which took pytest with it when a test's own node joined one.
#: ``make test`` runs two pytest-xdist workers: they share the 99 domains 1-99, each a slice of its own, so that
#: the runs of one never meet the other's.  A run started without ROS_DOMAIN_ID picks one of 100-199 for itself
#: (run_scenario.sh, from its pid): the tests' domains stay out of that range (they were 120-219, and such a run
#: of one worker once landed on the domain of the other's fault-matrix run, whose clean-up then killed its clock).
#: (Domains 1-99 also keep Fast DDS's ports, 7650-32400, below the kernel's ephemeral ports.)
ALL_DOMAINS = range(1, 100)
#: the domains run_scenario.sh picks from when ROS_DOMAIN_ID is unset
SCRIPT_DOMAINS = range(100, 200)


def worker_domains(worker: str = os.environ.get("PYTEST_XDIST_WORKER", "gw0"),
                   workers: int = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))) -> range:
    """The domains of xdist worker ``worker`` ("gw0", "gw1", ...) among ``workers`` (all of them without xdist)."""
    i, n = int(worker.removeprefix("gw")), len(ALL_DOMAINS)
    return ALL_DOMAINS[i * n // workers:(i + 1) * n // workers]


DOMAINS = worker_domains()
_domain = [int(os.environ.get("ROS_DOMAIN_ID", "100")) % len(DOMAINS)]


def ros_env() -> dict[str, str]:
    _domain[0] = (_domain[0] + 1) % len(DOMAINS)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(DOMAINS[_domain[0]]))
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    return env


def node_processes() -> list[str]:
    """The node processes of this pytest process's runs still alive, as "pid command line".  Under xdist: those
    started by this worker (its PYTEST_XDIST_WORKER in their environment, whatever domain a run picked for itself);
    another worker's runs are not its own.  Alone: those on one of its DOMAINS, on a domain a run picks for itself
    (SCRIPT_DOMAINS) or on none (a node started without ROS_DOMAIN_ID)."""
    names = ("sim_clock", "vehicle_dynamics", "_driver", "scenario_supervisor", "mcap_recorder", "rerun_bridge",
             "bag_player", "teleop_")
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    tag = f"PYTEST_XDIST_WORKER={worker}".encode()
    mine = {f"ROS_DOMAIN_ID={d}".encode() for d in (*DOMAINS, *SCRIPT_DOMAINS)}
    found = []
    for pid, cmd, env in _processes():
        if "--ros-args" not in cmd or not any(n in cmd for n in names):
            continue
        domain = next((v for v in env if v.startswith(b"ROS_DOMAIN_ID=")), None)
        if (tag in env) if worker else (domain is None or domain in mine):
            found.append(f"{pid} {cmd}")
    return found


def _processes() -> Iterator[tuple[int, str, list[bytes]]]:
    """(pid, command line, environment entries) of every process that can be read."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / "environ").read_bytes().split(b"\0")
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if cmd:
            yield int(d.name), cmd, env


class Spinning:
    """A node of the test's own, in a context of its own, spun on a thread until ``close()``."""

    def _start(self, name: str, domain: int) -> None:
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node(name, context=self.ctx)

    def _spin_in_background(self) -> None:
        self.ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self.stop:
            self.ex.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.stop = True
        self.thread.join()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


class Listener(Spinning):
    """An independent rclpy subscriber: /clock and both vehicles' odometry (k -> x, y, vx, vy; stamps)."""

    def __init__(self, domain: int) -> None:
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock

        os.environ["ROS_DOMAIN_ID"] = str(domain)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self._start("test_listener", domain)
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.clock: list[int] = []
        self.odom: dict[str, dict[int, tuple[float, float, float, float]]] = {"lkv": {}, "lcv": {}}
        self.stamps: dict[str, list[int]] = {"lkv": [], "lcv": []}
        self.node.create_subscription(Clock, "/clock", lambda m: self.clock.append(m.clock.sec * 10**9 + m.clock.nanosec), qos)
        for r in ("lkv", "lcv"):
            self.node.create_subscription(Odometry, f"/{r}/odom", lambda m, r=r: self._odom(r, m), qos)
        self._spin_in_background()

    def _odom(self, role, m) -> None:
        from lane_change_sim.common import from_odometry

        ns = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        self.stamps[role].append(ns)
        k = round(ns / 50_000_000)
        s = from_odometry(m)
        self.odom[role][k] = (s.x, s.y, s.vx, s.vy)

def run_script(args: list[str], env: dict[str, str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout)


def bag_odometry(bag: Path, dt_ns: int = 50_000_000) -> dict[str, dict[int, tuple[float, float, float, float]]]:
    """Both vehicles' odometry of every step in a recorded bag (k -> x, y, vx, vy road frame), read with
    the project's bag reader.  A step the vehicle repeated (the clock repeats a step while it waits) must
    have gone out with the same bytes each time."""
    from lane_change_sim.common import from_odometry
    from policy_tools.data.bag import decode, read_bag

    odom: dict[str, dict[int, tuple[float, float, float, float]]] = {"lkv": {}, "lcv": {}}
    raw: dict[tuple[str, int], bytes] = {}
    for m in read_bag(bag, {"/lkv/odom", "/lcv/odom"}):
        role, o = m.topic.split("/")[1], decode(m)
        k = round((o.header.stamp.sec * 10**9 + o.header.stamp.nanosec) / dt_ns)
        assert raw.setdefault((role, k), m.data) == m.data, f"{m.topic}: step {k} repeated with other content"
        s = from_odometry(o)
        odom[role][k] = (s.x, s.y, s.vx, s.vy)
    return odom


def assert_odometry_is_the_trace(odom: dict[str, dict[int, tuple]], direct: dict, tol: float = 1e-9) -> float:
    """Every step's x, y, vx, vy of both vehicles (``odom``: role -> k -> tuple, from a bag or a Listener)
    against the in-process core's trace (``run_one(..., keep_trace=True)``); returns the largest difference."""
    tr, n = direct["trace"], direct["steps"]
    worst = 0.0
    for role in ("lkv", "lcv"):
        missing = sorted(set(range(n)) - set(odom[role]))
        assert not missing, f"{role}: odometry missing for steps {missing[:10]}"
        got = np.array([odom[role][k] for k in range(n)])
        want = np.stack([tr[role][f] for f in ("x", "y", "vx", "vy")], axis=1)
        assert got.shape == want.shape, (role, got.shape, want.shape)
        diff = np.abs(got - want)
        k, f = np.unravel_index(np.argmax(diff), diff.shape)
        assert diff[k, f] < tol, f"{role} step {k} {('x', 'y', 'vx', 'vy')[f]}: {got[k, f]!r} != core {want[k, f]!r}"
        worst = max(worst, float(diff[k, f]))
    return worst


def run_processes(domain: str) -> list[tuple[int, str]]:
    """The processes started with ROS_DOMAIN_ID=domain (the run's nodes), as (pid, command line)."""
    entry = f"ROS_DOMAIN_ID={domain}".encode()
    return [(pid, cmd) for pid, cmd, env in _processes() if entry in env and "--ros-args" in cmd]


def node_pid(domain: str, ros_name: str) -> int | None:
    ns, _, exe = ros_name.rpartition("/")
    for pid, cmd in run_processes(domain):
        first = cmd.split(" ", 2)[1] if cmd.startswith(("/", ".")) and "python" in cmd.split(" ", 1)[0] else cmd.split(" ", 1)[0]
        if first.endswith(f"/{exe}") and (not ns or f"__ns:={ns}" in cmd):
            return pid
    return None


def dds_segments(pid: int) -> list[Path]:
    """The Fast DDS shared-memory segments process ``pid`` owns: those whose ``_el`` lock file it holds (its flocks
    in /proc/locks, found in /dev/shm by inode)."""
    shm = os.stat("/dev/shm").st_dev
    dev = f"{os.major(shm):02x}:{os.minor(shm):02x}"
    inodes = set()
    for line in Path("/proc/locks").read_text().splitlines():
        f = line.split()
        if len(f) > 5 and f[1] == "FLOCK" and f[4] == str(pid) and f[5].rpartition(":")[0] == dev:
            inodes.add(int(f[5].rpartition(":")[2]))
    return [Path(e.path[:-3]) for e in os.scandir("/dev/shm")
            if e.name.startswith("fastrtps_") and e.name.endswith("_el") and not e.name.startswith("fastrtps_port")
            and e.inode() in inodes]


def rosbags_read(folder: Path) -> tuple[int, float]:
    """Messages in the bag (rosbags, an independent reader) and the last odometry time, s."""
    from rosbags.highlevel import AnyReader

    with AnyReader([folder]) as reader:
        n, last = 0, -1.0
        for conn, t, _raw in reader.messages():
            n += 1
            if conn.topic.endswith("/odom"):
                last = max(last, t * 1e-9)
        return n, last
