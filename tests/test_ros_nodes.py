"""The ROS 2 node suite end to end: lockstep over DDS, determinism against the in-process core, faults,
start-up errors, colcon.  Every test runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and its own
ROS_DOMAIN_ID."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

rclpy = pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed: pip install -e '.[ros]'")
from ros_helpers import (  # noqa: E402
    DOMAINS,
    SCRIPT,
    SCRIPT_DOMAINS,
    Listener,
    assert_odometry_is_the_trace,
    bag_odometry,
    node_processes,
    ros_env,
    run_script,
    worker_domains,
)

@pytest.mark.parametrize("lkv,lcv,seed,compose", [("sdp", "sdp", 7, False), ("idm", "gt", 3, False),
                                                  pytest.param("highway:idm", "sumo:lc2013", 3, False, id="peers"),
                                                  pytest.param("sdp", "gt", 5, True, id="composed")])
def test_networked_run_matches_the_core_step_for_step(tmp_path, lkv, lcv, seed, compose):
    """Each pair's nodes over DDS equal the batch core's run; the peers (peer_driver: HighwayEnv's IDM against a
    SUMO lane changer, each library in its own node) too; and each vehicle with its driver in one process
    (``--compose``: the ``simulator`` executable)."""
    if ":" in lkv:
        pytest.importorskip("libsumo", reason="the peers need libsumo and highway-env: pip install -e '.[peers]'")
        pytest.importorskip("highway_env", reason="the peers need libsumo and highway-env: pip install -e '.[peers]'")
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    env = ros_env()
    rec = Listener(int(env["ROS_DOMAIN_ID"]))  # on the domain before any node of the run
    try:
        r = run_script(["--lkv", lkv, "--lcv", lcv, "--seed", str(seed), "--out", str(tmp_path / "run"),
                  "--start-delay", "3", *(["--compose"] if compose else [])], env)
        time.sleep(0.5)
    finally:
        rec.close()
    direct = run_one(lkv, lcv, seed, ScenarioConfig(), keep_trace=True)
    expected = {"completed": 0, "collision": 10, "timeout": 11}[direct["end_reason"]]
    assert r.returncode == expected, r.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["end_reason"] == direct["end_reason"] and summary["steps"] == direct["steps"]
    # step 0 was held the whole --start-delay after every participant had answered it (the recorder being ready
    # early does not cut it short), so the listener, which the clock does not wait for, was matched in time
    stats = json.loads((tmp_path / "run" / "clock_stats.json").read_text())
    assert 3.0 <= stats["held_after_answered_s"] < stats["hold_s"], stats
    # where a step's time goes: every awaited topic answered, within a step on average; a driver answers only
    # after a vehicle's state reached it, so its command comes after the earlier of the two states
    answer = stats["answer_ms"]
    assert set(answer) == {"/lkv/odom", "/lcv/odom", "/lkv/cmd", "/lcv/cmd", "/run/status"}
    assert all(0 < ms < 1e3 * stats["wall_s"] / (stats["steps"] - 1) for ms in answer.values()), stats
    assert min(answer["/lkv/cmd"], answer["/lcv/cmd"]) > min(answer["/lkv/odom"], answer["/lcv/odom"]), answer
    for role in ("lkv", "lcv"):
        for f in ("x", "y", "vx", "vy"):
            assert summary["final"][role][f] == pytest.approx(direct["final"][role][f], abs=1e-9)
    for key, v in direct["metrics"].items():
        assert summary["metrics"][key] == pytest.approx(v, abs=1e-9), key
    # the independent subscriber: /clock moves by exactly dt, and both vehicles' odometry every step
    ticks = np.unique(rec.clock)
    assert np.all(np.diff(ticks) == 50_000_000) and len(ticks) >= direct["steps"] - 1
    assert_odometry_is_the_trace(rec.odom, direct)
    logs = {f.name for f in (tmp_path / "run" / "logs").glob("*.log")}  # one log per process
    ran, not_ran = ("simulator", "vehicle_dynamics") if compose else ("vehicle_dynamics", "simulator")
    assert all(f"{r}-{ran}.log" in logs and f"{r}-{not_ran}.log" not in logs for r in ("lkv", "lcv")), logs
    assert not node_processes()


def test_mismatched_policy_stops_the_run_at_start(tmp_path):
    from policy_tools.defaults import default_policy

    lcv_policy = str(default_policy("lcv", progress=False))
    r = run_script(["--lkv-policy", lcv_policy, "--seed", "0", "--out", str(tmp_path / "run")], ros_env(), timeout=60)
    assert r.returncode == 2
    assert f"lkv={lcv_policy}: {lcv_policy} is an LCV policy, but it is given for the LKV" in r.stderr, r.stderr
    assert not (tmp_path / "run/logs/sim_clock.log").exists()  # refused before any node started
    assert "ROS_DOMAIN_ID was not set" not in r.stderr
    # the node refuses it too, started by hand (as `ros2 run` starts it)
    n = subprocess.run([Path(sys.executable).parent / "sdp_driver", "--ros-args", "-r", "__ns:=/lkv", "-p",
                        f"policy:={lcv_policy}"], env=ros_env(), capture_output=True, text=True, timeout=60)
    assert n.returncode == 2 and "is an LCV policy, but this driver drives the LKV" in n.stderr, n.stderr
    # and so does the simulator (its vehicle made first, then let go), which takes one driver kind
    sim = Path(sys.executable).parent / "simulator"
    n = subprocess.run([sim, "sdp", "--ros-args", "-r", "__ns:=/lkv", "-p", f"policy:={lcv_policy}"], env=ros_env(),
                       capture_output=True, text=True, timeout=60)
    assert n.returncode == 2 and "is an LCV policy, but this driver drives the LKV" in n.stderr, n.stderr
    n = subprocess.run([sim, "mpc", "--ros-args", "-r", "__ns:=/lkv"], env=ros_env(), capture_output=True, text=True,
                       timeout=60)
    assert n.returncode == 2 and "one driver kind (sdp, idm, gt, peer) before --ros-args, got ['mpc']" in n.stderr, n.stderr
    assert not node_processes()
    env = ros_env()
    del env["ROS_DOMAIN_ID"]  # unset: the run takes a domain of its own and says which
    r = run_script(["--lcv", "gt", "--lkv", "idm", "--decision-dt", "0.07", "--out", str(tmp_path / "r2")], env, timeout=60)
    assert r.returncode == 2 and "decision_dt" in r.stderr
    m = re.search(r"this run uses ROS_DOMAIN_ID=(\d+)", r.stderr)
    assert m and int(m.group(1)) in SCRIPT_DOMAINS, r.stderr
    assert not node_processes()


def test_colcon_build(tmp_path):
    colcon = shutil.which("colcon") or str(Path(sys.executable).parent / "colcon")
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed (pip install colcon-core colcon-python-setup-py colcon-ros)")
    ws = tmp_path / "ws"
    shutil.copytree(REPO / "ros2_ws" / "src", ws / "src")
    r = subprocess.run([colcon, "build"], cwd=ws, capture_output=True, text=True, timeout=300, env=ros_env())
    assert r.returncode == 0, r.stdout + r.stderr
    lib = ws / "install" / "lane_change_sim" / "lib" / "lane_change_sim"
    for exe in ("sim_clock", "vehicle_dynamics", "sdp_driver", "idm_driver", "gt_driver", "simulator",
                "scenario_supervisor", "mcap_recorder", "bag_player", "rerun_bridge", "bag_tools"):
        assert (lib / exe).is_file(), exe
    assert (ws / "install" / "lane_change_sim" / "share" / "ament_index" / "resource_index" / "packages"
            / "lane_change_sim").is_file()


def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=30)


LOSSY = {"delay": 0.020, "loss": 0.10}  # on each end of the veth, as `netem delay 20ms loss 10%` would be
LOSSY_LINK = Path(__file__).parent / "lossy_link.py"


def _what_runs_in(ns: str, logs: Path) -> str:
    """For a failure message: each process of namespace ``ns`` (its command, state and where each of its threads
    waits in the kernel) and the logs under ``logs``, as they are while the processes still run."""
    lines = []
    for pid in _sh("ip", "netns", "pids", ns).stdout.split():
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:160]
            state = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("State"))
            waits = sorted({(t / "wchan").read_text() for t in Path(f"/proc/{pid}/task").iterdir()})
        except (OSError, StopIteration):
            continue
        lines.append(f"{pid} {state.split(None, 1)[1]} threads waiting in {waits}: {cmd}")
    for log in sorted(logs.glob("*.log")):
        lines.append(f"--- {log.name}:\n{log.read_text(errors='replace')[-2000:]}")
    return "\n".join(lines)


def _stop_everything_in(ns: str) -> None:
    """SIGTERM, then SIGKILL, to the processes this test started in namespace ``ns`` (by their pids)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        pids = [int(p) for p in _sh("ip", "netns", "pids", ns).stdout.split()]
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5
        while pids and _sh("ip", "netns", "pids", ns).stdout.split() and time.monotonic() < deadline:
            time.sleep(0.1)


class _LossyLink:
    """Both ends of the veth lose and delay what they send (tests/lossy_link.py: this kernel has no netem)."""

    def __init__(self, tag: str, ends: list[tuple[str, str]], tmp: Path) -> None:
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []
        for i, (ns, dev) in enumerate(ends):
            assert _sh("ip", "netns", "exec", ns, "iptables", "-A", "OUTPUT", "-o", dev, "-j", "NFQUEUE",
                       "--queue-num", "0").returncode == 0
            ready, stats = tmp / f"{tag}{i}.ready", tmp / f"{tag}{i}.json"
            p = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, str(LOSSY_LINK),
                                  "--delay", str(LOSSY["delay"]), "--loss", str(LOSSY["loss"]), "--seed", str(i),
                                  "--ready", str(ready), "--stats", str(stats)])
            self.procs.append((ns, p, stats))
            deadline = time.monotonic() + 10
            while not ready.exists() and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert ready.exists(), f"lossy_link.py did not bind its queue in {ns}"

    def stop(self) -> dict[str, dict]:
        """Stop both ends (the link then drops everything); their counters."""
        out = {}
        for ns, p, stats in self.procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
            out[ns] = json.loads(stats.read_text()) if stats.exists() else {}
        return out


@pytest.fixture()
def two_hosts(request, tmp_path_factory):
    """Two network namespaces joined by a veth pair, 198.51.100.1 and 198.51.100.2; deleted afterwards.
    Parametrised indirectly: "clean", or "lossy" (each end delays what it sends by 20 ms and loses 10 %)."""
    link = getattr(request, "param", "clean")
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    if link == "lossy" and not shutil.which("iptables"):
        pytest.skip("the lossy link needs iptables (NFQUEUE)")
    tag = f"lcs{os.getpid() % 100000}"
    a, b = f"{tag}a", f"{tag}b"
    if _sh("ip", "netns", "add", a).returncode:
        pytest.skip("ip netns add is not permitted here")
    lossy = None
    try:
        assert _sh("ip", "netns", "add", b).returncode == 0
        assert _sh("ip", "link", "add", f"{tag}x", "type", "veth", "peer", "name", f"{tag}y").returncode == 0
        for ns, dev, addr in ((a, f"{tag}x", "198.51.100.1/24"), (b, f"{tag}y", "198.51.100.2/24")):
            assert _sh("ip", "link", "set", dev, "netns", ns).returncode == 0
            assert _sh("ip", "-n", ns, "addr", "add", addr, "dev", dev).returncode == 0
            assert _sh("ip", "-n", ns, "link", "set", dev, "up").returncode == 0
            assert _sh("ip", "-n", ns, "link", "set", "lo", "up").returncode == 0
        if link == "lossy":
            lossy = _LossyLink(tag, [(a, f"{tag}x"), (b, f"{tag}y")], tmp_path_factory.mktemp("link"))
        yield a, b, lossy
    finally:
        if lossy is not None:
            lossy.stop()
        for ns in (a, b):  # a failed run may have left its nodes: they would outlive `ip netns del`
            _stop_everything_in(ns)
            _sh("ip", "netns", "del", ns)  # takes the veth and the iptables rules with it


@pytest.mark.parametrize("two_hosts", ["clean", "lossy"], indirect=True)
def test_two_hosts_over_a_veth(tmp_path, two_hosts):
    """The LKV's processes on one host, the LCV's and the clock/supervisor on the other; the bag the core
    host records equals the in-process core step for step, also over a link that delays and loses packets."""
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    host_a, host_b, lossy = two_hosts
    env = ros_env()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # inside the namespaces: only lo and the veth exist
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)  # --network selects config/fastdds_network.xml itself

    def start(ns: str, groups: str, out: Path) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", ns, "bash", str(SCRIPT), "--network", "--only", groups,
                                 "--seed", "5", "--no-rrd", "--out", str(out), "--start-delay", "3"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    pa = start(host_a, "lkv", tmp_path / "a")
    pb = start(host_b, "core,lcv", tmp_path / "b")
    rc_b = pb.wait(timeout=120)
    try:
        rc_a = pa.wait(timeout=30)
    except subprocess.TimeoutExpired:  # seen once in a two-worker suite: what host A's processes were doing
        report = _what_runs_in(host_a, tmp_path / "a" / "logs")
        pa.kill()
        pytest.fail(f"host A's script did not end within 30 s of the core host's ({rc_b}):\n{report}\n"
                    f"--- its stderr:\n{pa.communicate()[1][-2000:]}")
    wall = time.monotonic() - t0
    link = lossy.stop() if lossy else {}
    direct = run_one("sdp", "sdp", 5, ScenarioConfig(), keep_trace=True)
    assert rc_b == {"completed": 0, "collision": 10, "timeout": 11}[direct["end_reason"]], pb.stderr.read()
    assert rc_a == 0, pa.stderr.read()
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["steps"] == direct["steps"]
    for role in ("lkv", "lcv"):
        for f in ("x", "y", "vx", "vy"):
            assert summary["final"][role][f] == pytest.approx(direct["final"][role][f], abs=1e-9)
    odom = bag_odometry(tmp_path / "b")
    assert sorted(odom["lkv"]) == sorted(odom["lcv"]) == list(range(direct["steps"]))
    worst = assert_odometry_is_the_trace(odom, direct, tol=1e-12)  # measured: about 2e-15
    clock = json.loads((tmp_path / "b" / "clock_stats.json").read_text())
    print(f"two hosts, {'lossy' if lossy else 'clean'} link: {clock['steps']} steps in {clock['wall_s']:.2f} s "
          f"({clock['steps_per_s']:.1f} steps/s; whole test run {wall:.1f} s); largest difference to the core "
          f"{worst:.1e}; link {link}")
    if lossy:  # the link really lost packets in both directions
        assert all(c["packets"] > 100 and c["dropped"] > 0 for c in link.values()), link
    # every process of the run was in the namespaces: none is left there (a check of this test's own processes,
    # unlike node_processes(), which would see other runs on the machine)
    for ns in (host_a, host_b):
        left = _sh("ip", "netns", "pids", ns).stdout.split()
        assert not left, _sh("ps", "-ww", "-o", "pid,args", "-p", ",".join(left)).stdout


def test_the_tests_ros_domains_stay_in_the_ros_range():
    """ros_env() over a suite's worth of runs and more: every domain in [0, 232] (beyond, Fast DDS ends the
    process that joins it, pytest included), one of this worker's, and a run's domain differs from the ones of
    its worker's previous len(DOMAINS) - 1 runs; the xdist workers' slices are disjoint, cover 1-99 and leave out
    the domains a run without ROS_DOMAIN_ID picks for itself (100-199)."""
    domains = [int(ros_env()["ROS_DOMAIN_ID"]) for _ in range(1000)]
    assert all(0 <= d <= 232 and d in DOMAINS for d in domains)
    n = len(DOMAINS)
    assert n >= 30 and all(len(set(domains[i:i + n])) == n for i in range(len(domains) - n))
    for workers in (1, 2, 3):
        slices = [set(worker_domains(f"gw{i}", workers)) for i in range(workers)]
        assert sum(map(len, slices)) == 99 and set().union(*slices) == set(range(1, 100))
        assert not set().union(*slices) & set(SCRIPT_DOMAINS)


def test_the_leftover_check_sees_this_workers_processes_only():
    """node_processes() (the leftover check after a run) counts a process started by this xdist worker whatever
    domain its run picked (one of the 100-199 a run without ROS_DOMAIN_ID takes), and not another worker's on the
    same domain; alone (no xdist) it counts both."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")

    def start(tag: str | None) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if k != "PYTEST_XDIST_WORKER"}
        env.update(ROS_DOMAIN_ID="150", **({"PYTEST_XDIST_WORKER": tag} if tag else {}))
        return subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)", "sim_clock", "--ros-args"], env=env)

    mine, other = start(worker), start("gw99")
    try:
        time.sleep(0.5)
        seen = {int(line.split()[0]) for line in node_processes()}
        assert mine.pid in seen and (other.pid in seen) == (worker is None), (worker, seen)
    finally:
        for p in (mine, other):
            p.kill()
            p.wait()


@pytest.mark.parametrize("node, sig", [("scenario_supervisor", signal.SIGTERM), ("sim_clock", signal.SIGTERM)])
def test_a_dying_supervisor_or_clock_is_a_fault_not_a_success(tmp_path, node, sig):
    """SIGTERM (a clean exit, code 0) to scenario_supervisor or sim_clock mid-run: the script ends with exit
    status 20 and a summary.json naming that node, and every other process stopped (before: exit 0 and no
    summary for the supervisor, a launcher waiting forever for the clock).  SIGKILL: tests/test_faults.py."""
    env = ros_env()
    out = tmp_path / "run"
    p = subprocess.Popen(["bash", str(SCRIPT), "--seed", "1", "--duration", "600", "--realtime", "0.2", "--no-rrd",
                          "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = None
    deadline = time.monotonic() + 60
    while pid is None and time.monotonic() < deadline:
        time.sleep(0.5)
        if (out / "logs" / "scenario_supervisor.log").exists():
            pid = next((int(ln.split()[0]) for ln in node_processes() if ln.split()[2].endswith(f"/{node}")), None)
    assert pid is not None
    while not (out / "logs" / ".moving").exists() and time.monotonic() < deadline:  # the clock's first tick
        time.sleep(0.05)
    assert (out / "logs" / ".moving").exists(), p.stderr.read() if p.poll() is not None else "not moving after 60 s"
    time.sleep(0.5)  # mid-run
    os.kill(pid, sig)
    rc = p.wait(timeout=60)
    err = p.stderr.read()
    assert rc == 20, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "fault" and summary["node"] == f"/{node}", summary
    assert f"exit {0 if sig == signal.SIGTERM else 128 + sig}" in summary["fault"] and node in err
    assert not node_processes()


def test_a_runs_nodes_start_once_the_clock_joined_and_announce_every_half_second(tmp_path):
    """run_scenario.sh starts the clock alone and the other nodes once it has joined the domain (their imports then
    overlap its check of the domain, not its own imports), and, with no Fast DDS profile set, gives every node
    config/fastdds_local.xml: participants announce themselves every 0.5 s (Fast DDS's default, 3 s, kept a node
    that joined after another waiting up to 3 s to hear of it)."""
    import xml.etree.ElementTree as ET

    from ros_helpers import node_pid

    env = ros_env()
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)  # as a user's shell has it
    out = tmp_path / "run"
    p = subprocess.Popen(["bash", str(SCRIPT), "--seed", "7", "--duration", "2", "--realtime", "1", "--no-record",
                          "--out", str(out)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (out / "logs" / ".moving").exists() and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.05)
        profiles = {}
        for name in ("/sim_clock", "/lkv/vehicle_dynamics", "/scenario_supervisor"):
            pid = node_pid(env["ROS_DOMAIN_ID"], name)
            assert pid is not None, (name, p.stderr.read() if p.poll() is not None else "running")
            environ = dict(kv.split("=", 1) for kv in Path(f"/proc/{pid}/environ").read_text().split("\0") if "=" in kv)
            profiles[name] = environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")
        assert p.wait(timeout=60) == 11, p.stderr.read()  # timeout: seed 7's lane change takes 5.1 s, not 2
    finally:
        if p.poll() is None:
            p.kill()
    shipped = REPO / "ros2_ws" / "src" / "lane_change_sim" / "config" / "fastdds_local.xml"
    assert {Path(f).resolve() for f in profiles.values() if f} == {shipped} and all(profiles.values()), profiles
    ns = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    period = ET.parse(shipped).find(".//d:participant/d:rtps/d:builtin/d:discovery_config/d:leaseAnnouncement", ns)
    assert int(period.find("d:sec", ns).text) + int(period.find("d:nanosec", ns).text) * 1e-9 == 0.5
    # the launcher creates each node's log as it starts it: none before the clock's mark that it joined the domain
    joined = (out / "logs" / ".clock_joined").stat().st_mtime
    started = {f.name: f.stat().st_mtime for f in (out / "logs").glob("*.log")
               if f.name not in ("sim_clock.log", "prepare.log")}  # prepare.log: the policies, before the clock
    assert len(started) == 5 and all(t >= joined for t in started.values()), (joined, started)


@pytest.mark.parametrize("lkv_repeats, named", [(False, "/lkv/odom"), (True, "/run/status")])
def test_a_vehicle_stopped_while_publishing_is_named_not_the_supervisor(tmp_path, lkv_repeats, named):
    """A vehicle stopped in the middle of a publish reaches some readers and not others (seen once in the fault
    matrix: the clock had the LKV's acceleration, the supervisor not): the clock then misses only the supervisor's
    status.  The real clock here, the test's own node as both vehicles and both drivers, no supervisor: when the LKV
    answers step 0 once and then not the clock's repeats, the clock names the LKV's vehicle (/lkv/odom); when both
    answer every repeat, the supervisor (/run/status)."""
    from geometry_msgs.msg import AccelStamped
    from nav_msgs.msg import Odometry
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from ros_helpers import Spinning
    from rosgraph_msgs.msg import Clock

    env = ros_env()
    fault = tmp_path / "fault.json"
    clock = subprocess.Popen([Path(sys.executable).parent / "sim_clock", "--ros-args", "-p", "startup_timeout_s:=3.0",
                              "-p", "hold_start_s:=0.0", "-p", f"fault_file:={fault}"], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    fake = Spinning()
    fake._start("fake_participants", int(env["ROS_DOMAIN_ID"]))
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {(r, t): fake.node.create_publisher(AccelStamped if t != "odom" else Odometry, f"/{r}/{t}", qos)
            for r in ("lkv", "lcv") for t in ("odom", "accel", "cmd")}
    answered = {"lkv": 0, "lcv": 0}

    def on_clock(m: Clock) -> None:  # step 0's answers, stamped t = 0 like the clock's tick
        for r in ("lkv", "lcv"):
            if r == "lkv" and answered[r] and not lkv_repeats:
                continue  # stopped after its first answer
            answered[r] += 1
            for (role, t), pub in pubs.items():
                if role == r:
                    msg = Odometry() if t == "odom" else AccelStamped()
                    msg.header.stamp = m.clock
                    pub.publish(msg)

    fake.node.create_subscription(Clock, "/clock", on_clock, qos)
    fake._spin_in_background()
    try:
        rc = clock.wait(timeout=60)
    finally:
        fake.close()
        if clock.poll() is None:
            clock.kill()
    out = clock.stdout.read()
    assert rc == 20 and answered["lcv"] > 3, (rc, answered, out)
    assert f"({named})" in json.loads(fault.read_text())["fault"], out


def test_a_second_run_on_the_same_domain_is_refused(tmp_path):
    """Two runs started on one ROS_DOMAIN_ID: the second stops at start with a message naming the domain
    and publishes nothing; the first completes as it would alone."""
    env = ros_env()
    # paced to the wall clock, so that the first run is still going when the second looks (its lockstep can take
    # under a second; the pacing does not change its result)
    first = subprocess.Popen(["bash", str(SCRIPT), "--seed", "7", "--no-rrd", "--start-delay", "4", "--realtime", "1",
                              "--out", str(tmp_path / "a")], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.monotonic() + 60
    started = tmp_path / "a" / "logs" / ".clock_seen"  # the first run's nodes are up (a vehicle got the first /clock)
    while not started.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # its clock and supervisor are discoverable, and its start-up no longer takes both cores
    second = subprocess.run(["bash", str(SCRIPT), "--seed", "3", "--no-rrd", "--out", str(tmp_path / "b")], env=env,
                            capture_output=True, text=True, timeout=120)
    assert second.returncode == 2
    assert f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}" in second.stderr and "another run" in second.stderr
    assert first.wait(timeout=120) == 0, first.stderr.read()
    alone = json.loads((tmp_path / "a" / "summary.json").read_text())
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    core = run_one("sdp", "sdp", 7, ScenarioConfig())
    assert alone["final"]["lcv"]["x"] == pytest.approx(core["final"]["lcv"]["x"], abs=1e-9)
    assert not node_processes()


def test_a_process_whose_teardown_hangs_still_exits_with_its_code():
    """run() bounds what follows a node's destruction (exit_within, TEARDOWN_S): a process stuck there (here a
    sleep, as a hung middleware teardown would be) exits with its code once the bound is over, not later."""
    code = "from lane_change_sim.common import exit_within; import time; exit_within(0.5, 7); time.sleep(60)"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 7, r.stderr
    assert time.monotonic() - t0 < 30  # the bound, not the sleep (imports take a few seconds under load)


@pytest.mark.parametrize("closes_output, expected", [(False, 11), (True, 1)])
def test_a_finished_node_whose_executor_hangs_on_shutdown_still_exits(closes_output, expected):
    """A node that has finished (exit code 11 set, as a supervisor sets its run's) in a process whose executor's
    shutdown then does not return (seen: a supervisor that had written its summary kept its launcher waiting):
    the bound counts from the end of the spinning, not from the node's destruction, and the process exits with
    the node's code; a node with an output to close (the recorder) that never got to its destruction exits 1,
    so that its launcher completes the bag."""
    code = ("import time, rclpy, lane_change_sim.common as c; c.TEARDOWN_S = 0.5\n"
            "made = c.executor\n"
            "class Stuck:  # the node's executor, but its shutdown does not return\n"
            "    def __init__(self): self.ex = made()\n"
            "    def __getattr__(self, name): return getattr(self.ex, name)\n"
            "    def shutdown(self, *a, **k): time.sleep(60)\n"
            "c.executor = Stuck\n"
            "def make():\n"
            "    n = rclpy.create_node('finished'); n.exit_code = 11; return n\n"
            f"raise SystemExit(c.run(make, [], stop_while_making={not closes_output}))")
    env = ros_env()
    env.pop("LCS_LAUNCHER_PID", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=40)
    assert r.returncode == expected, (r.returncode, r.stderr)


def test_a_finished_node_ends_its_process_without_the_interpreters_teardown():
    """What runs after the interpreter's teardown (C++ static destructors, exit handlers registered in C) is out of
    reach of run()'s bound, whose timer thread the interpreter has stopped by then: run() ends the process itself
    once the node is destroyed and rclpy shut down, with the node's code, after the Python exit handlers (Rerun's
    flush, teleop_keyboard's terminal).  Here a C exit handler that never returns (libc's pause) stands for a hung
    middleware destructor: the process still exits, with code 11, and the Python handler has run."""
    code = ("import atexit, ctypes, rclpy, lane_change_sim.common as c\n"
            "libc = ctypes.CDLL('libc.so.6')\n"
            "libc.on_exit(ctypes.cast(libc.pause, ctypes.c_void_p), None)  # exit() would wait here for a signal\n"
            "atexit.register(print, 'python exit handler ran', flush=True)\n"
            "def make():\n"
            "    n = rclpy.create_node('finished'); n.exit_code = 11; return n\n"
            "c.run(make, [])\n"
            "print('run() returned')")
    env = ros_env()
    env.pop("LCS_LAUNCHER_PID", None)
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 11, (r.returncode, r.stderr)
    assert r.stdout == "python exit handler ran\n", r.stdout


def test_a_crashed_node_whose_teardown_hangs_still_exits_1():
    """A node that crashes while being made, in a process whose rclpy shutdown then hangs: the bound ends the
    process with the crash's exit status 1, not 0 (the launcher would take a crash for a clean exit)."""
    code = ("import time, rclpy, lane_change_sim.common as c; c.TEARDOWN_S = 0.5; "
            "rclpy.try_shutdown = lambda *a, **k: time.sleep(60)\n"
            "def make(): raise RuntimeError('injected')\n"
            "c.run(make, [])")
    env = ros_env()
    env.pop("LCS_LAUNCHER_PID", None)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "RuntimeError: injected" in r.stderr, (r.returncode, r.stderr)
    assert time.monotonic() - t0 < 30


def test_a_node_joins_the_domain_only_once_the_clocks_check_is_done(tmp_path):
    """A node started with ``LCS_START_AFTER`` (as run_scenario.sh starts the run's nodes beside the clock) does not
    appear in the ROS graph while that file is missing, appears once it is there, and a SIGTERM while it waits ends
    it at once with exit 0 (the recorder too, whose making is otherwise not interrupted), having made nothing."""
    from ros_helpers import Spinning

    env = ros_env()
    gate = tmp_path / ".domain_checked"
    env["LCS_START_AFTER"] = str(gate)
    bin_dir = Path(sys.executable).parent
    vehicle = subprocess.Popen([bin_dir / "vehicle_dynamics", "--ros-args", "-r", "__ns:=/lkv"], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    recorder = subprocess.Popen([bin_dir / "mcap_recorder", "--ros-args", "-p", f"out:={tmp_path / 'bag'}"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = Spinning()
    watch._start("gate_watch", int(env["ROS_DOMAIN_ID"]))
    watch._spin_in_background()
    try:
        def names() -> set[str]:
            return {f"{ns.rstrip('/')}/{n}" for n, ns in watch.node.get_node_names_and_namespaces()}

        t_end = time.monotonic() + 4.0  # discovery on this machine takes well under a second
        while time.monotonic() < t_end:
            assert not names() & {"/lkv/vehicle_dynamics", "/mcap_recorder"}, names()
            time.sleep(0.1)
        assert vehicle.poll() is None and recorder.poll() is None
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(timeout=5) == 0, recorder.stdout.read()
        assert not (tmp_path / "bag").exists()  # stopped at the gate: no output opened
        gate.touch()
        t_end = time.monotonic() + 30.0
        while "/lkv/vehicle_dynamics" not in names() and time.monotonic() < t_end:
            time.sleep(0.1)
        assert "/lkv/vehicle_dynamics" in names(), names()
        vehicle.send_signal(signal.SIGTERM)
        assert vehicle.wait(timeout=10) == 0
        out = vehicle.stdout.read() + recorder.stdout.read()
        assert "Traceback" not in out, out
    finally:
        watch.close()
        for p in (vehicle, recorder):
            if p.poll() is None:
                p.kill()
                p.wait()


def test_each_node_reads_a_run_topic_once_and_the_run_end_off_the_clock(tmp_path):
    """The run's graph as the launcher makes it (its nodes given use_sim_time:=true): each node reads each of the
    run's topics at most once, none keeps a use_sim_time /clock reader (the clock reads no /clock at all), only
    the clock and the recorder read the supervisor's every-step /run/status (the others end on the clock's
    /sim_clock/status, which forwards the supervisor's end), and the clock reads no accelerations.  Before: 13
    /clock readers (two in each node and one in the clock), six of /run/status, three of each /accel."""
    from ros_helpers import Spinning

    env = dict(ros_env(), LOG_LEVEL="info")
    out = tmp_path / "run"
    p = subprocess.Popen(["bash", str(SCRIPT), "--lkv", "idm", "--lcv", "gt", "--seed", "3", "--duration", "1",
                          "--start-delay", "3", "--no-rrd", "--out", str(out)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    probe = Spinning()
    probe._start("graph_probe", int(env["ROS_DOMAIN_ID"]))
    probe._spin_in_background()
    participants = ["/lkv/vehicle_dynamics", "/lcv/vehicle_dynamics", "/lkv/idm_driver", "/lcv/gt_driver",
                    "/scenario_supervisor"]
    topics = ("/clock", "/run/status", "/sim_clock/status", "/lkv/odom", "/lcv/odom", "/lkv/cmd", "/lcv/cmd",
              "/lkv/accel", "/lcv/accel")

    def readers() -> dict[str, dict[str, int]]:
        got: dict[str, dict[str, int]] = {}
        for t in topics:
            for i in probe.node.get_subscriptions_info_by_topic(t):
                node = f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                got.setdefault(t, {})[node] = got.get(t, {}).get(node, 0) + 1
        return got
    try:
        deadline = time.monotonic() + 60  # step 0 is held 3 s once every participant answered: the graph is whole
        seen: dict[str, dict[str, int]] = {}
        while not (out / "logs" / ".moving").exists():
            assert time.monotonic() < deadline and p.poll() is None, p.stderr.read() if p.poll() is not None else ""
            seen = readers()
            time.sleep(0.1)
        assert p.wait(timeout=60) == 11, p.stderr.read()  # timeout: seed 3's collision comes at 6.3 s
    finally:
        probe.close()
        if p.poll() is None:
            p.kill()
    assert set(seen["/clock"]) == set(participants) | {"/mcap_recorder"}, seen
    assert set(seen["/run/status"]) == {"/sim_clock", "/mcap_recorder"}, seen
    assert set(seen["/sim_clock/status"]) == set(participants) | {"/mcap_recorder"}, seen
    # the accelerations go to the supervisor, which judges them, and the recorder: not to the clock (its blame
    # reads the vehicles' repeats of their states instead)
    assert set(seen["/lkv/accel"]) == set(seen["/lcv/accel"]) == {"/scenario_supervisor", "/mcap_recorder"}, seen
    assert all(n == 1 for by_node in seen.values() for n in by_node.values()), seen
    for log in ("lkv-vehicle_dynamics", "lcv-vehicle_dynamics", "lkv-idm_driver", "lcv-gt_driver"):
        assert "the run ended (timeout): ending" in (out / "logs" / f"{log}.log").read_text(), log
    assert not node_processes()
