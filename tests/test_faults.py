"""The fault-injection matrix: every node kind x SIGKILL mid-run, SIGSTOP for 10 s mid-run, a crash at
start.  For each: run_scenario.sh ends within a stated bound, its exit status and summary.json name the
fault and the node, no process of the run is left, and the bag opens in rosbags up to the fault.  Every
bound counts from the fault: the moment of the kill or stop, or, for a crash at start, the moment the
injected exception was raised (the crashing node writes it down), never from the launch, so start-up time
under load cannot break them.

The runs are paced to the wall clock (``--realtime 1``) so that "mid-run" is a moment the test can aim
at: it waits for /clock to pass 1 s of simulated time, then strikes.  Four runs go at once, each on its
own ROS domain.  The measured times go to ``test-artifacts/fault_matrix.md`` (the README's table).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import REPO
from ros_helpers import SCRIPT, Spinning, dds_segments, node_pid, node_processes, ros_env, rosbags_read, run_processes

INJECT = Path(__file__).parent / "fault_injection"
ARTIFACTS = REPO / "test-artifacts"
#: from the fault to the script's exit: a kill or a crash is seen by the script itself, a stopped participant by
#: the clock's 3 s answer timeout (a stopped clock by the others' 5 s clock timeout); observers and the teleop
#: get 12 s more, as their runs go on to the end
BOUND_S = {"SIGKILL": 10.0, "crash at start": 10.0, "SIGSTOP 10 s": 15.0}
NOTICED_S = 3.0  # from a kill or a crash to the script's noting it (summary.json: fault_noticed_unix_s)

#: node kind -> (the run it is part of, its process name in the run's logs, its ROS node name)
RUNS = {
    "sdp": ["--lkv", "sdp", "--lcv", "sdp"],
    "idm_gt": ["--lkv", "idm", "--lcv", "gt"],
    "rerun": ["--lkv", "sdp", "--lcv", "sdp", "--rerun", "save"],
    "human": ["--lkv", "sdp", "--lcv", "human", "--input", "joystick", "--no-joy-publisher", "--duration", "14"],
    "composed": ["--lkv", "sdp", "--lcv", "sdp", "--compose"],
}
KINDS = {
    "sim_clock": ("sdp", "/sim_clock"),
    "scenario_supervisor": ("sdp", "/scenario_supervisor"),
    "lkv vehicle_dynamics": ("sdp", "/lkv/vehicle_dynamics"),
    "lcv vehicle_dynamics": ("sdp", "/lcv/vehicle_dynamics"),
    "sdp_driver": ("sdp", "/lkv/sdp_driver"),
    "idm_driver": ("idm_gt", "/lkv/idm_driver"),
    "gt_driver": ("idm_gt", "/lcv/gt_driver"),
    "mcap_recorder": ("sdp", "/mcap_recorder"),
    "rerun_bridge": ("rerun", "/rerun_bridge"),
    "teleop_joystick": ("human", "/lcv/teleop_joystick"),
    "simulator": ("composed", "/lkv/simulator"),  # --compose: the LKV's dynamics and driver in one process
}
#: the nodes a stopped process may be named by, where not its own name: the clock names the node whose answer it
#: misses, which in a composed process depends on where the stop lands (before the step's odometry or between it and
#: the driver's command: both seen in fault matrices)
STOPPED_NAMED = {"simulator": ("/lkv/vehicle_dynamics", "/lkv/sdp_driver")}
FAULTS = ("SIGKILL", "SIGSTOP 10 s", "crash at start")
OBSERVERS = ("mcap_recorder", "rerun_bridge")


@dataclass
class Result:
    kind: str
    fault: str
    rc: int = -1
    stderr: str = ""
    summary: dict = field(default_factory=dict)
    seconds: float = 0.0  # fault -> script exit
    noticed_s: float | None = None  # fault -> the script noticed it (the faults the script judges)
    leftovers: list[str] = field(default_factory=list)
    bag_messages: int = 0
    bag_last_odom_s: float = -1.0
    struck_at_s: float = -1.0  # simulated time when the fault was injected
    segments: list[Path] = field(default_factory=list)  # the struck process's Fast DDS shared-memory segments
    error: str = ""


class ClockWatch(Spinning):
    """The latest /clock of one ROS domain, seen by a subscriber of the test's own (rclpy context per run)."""

    def __init__(self, domain: int) -> None:
        from rosgraph_msgs.msg import Clock

        self.t = -1.0
        self._start("fault_matrix_watch", domain)
        self.node.create_subscription(Clock, "/clock", self._on, 10)
        self._spin_in_background()

    def _on(self, m) -> None:
        self.t = max(self.t, m.clock.sec + m.clock.nanosec * 1e-9)


def run_case(kind: str, fault: str, root: Path) -> Result:
    run, ros_name = KINDS[kind]
    res = Result(kind, fault)
    env = ros_env()
    domain = env["ROS_DOMAIN_ID"]
    out = root / f"{kind.replace(' ', '-')}-{fault.split()[0]}"
    mark = root / f"{out.name}.crash"
    if fault == "crash at start":
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(INJECT), env.get("PYTHONPATH", "")]))
        exe = ros_name.rpartition("/")[2]
        ns = ros_name.rpartition("/")[0]
        env["LCS_CRASH_AT_START"] = f"{exe}:{ns}" if ns else exe
        env["LCS_CRASH_MARK"] = str(mark)
    args = ["bash", str(SCRIPT), *RUNS[run], "--seed", "7", "--realtime", "1", "--start-delay", "1", "--no-rrd",
            "--out", str(out)]
    watch = ClockWatch(int(domain)) if fault != "crash at start" else None
    t0 = time.time()  # wall time: the crash mark comes from another process
    p = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timer = None
    try:
        if watch is not None:
            deadline = time.monotonic() + 90
            while watch.t < 1.0 and time.monotonic() < deadline and p.poll() is None:
                time.sleep(0.05)
            pid = node_pid(domain, ros_name)
            if watch.t < 1.0 or pid is None:
                res.error = f"the run did not get going (t = {watch.t} s, pid {pid}, exit {p.poll()})"
                p.kill()
                return res
            res.struck_at_s = watch.t
            t0 = time.time()
            if fault == "SIGKILL":
                res.segments = dds_segments(pid)
                os.kill(pid, signal.SIGKILL)
            else:
                os.kill(pid, signal.SIGSTOP)
                timer = threading.Timer(10.0, lambda: _signal(pid, signal.SIGCONT))
                timer.start()
        _, res.stderr = p.communicate(timeout=120)
        res.rc = p.returncode
        if fault == "crash at start":
            if not mark.exists():
                res.error = f"the injected crash did not happen (no {mark.name})"
                return res
            t0 = float(mark.read_text())
        res.seconds = time.time() - t0
    except subprocess.TimeoutExpired:
        p.kill()
        res.error = "the script did not end within 120 s"
        res.stderr = p.communicate()[1]
    finally:
        if watch is not None:
            watch.close()
        if timer is not None:  # a script that ended first woke and stopped the process itself (stop_all)
            timer.cancel()
            timer.join()
    time.sleep(0.5)
    res.leftovers = [cmd for _, cmd in run_processes(domain)]
    for pid, _ in run_processes(domain):
        _signal(pid, signal.SIGCONT)
        _signal(pid, signal.SIGKILL)
    if (out / "summary.json").exists():
        res.summary = json.loads((out / "summary.json").read_text())
        if "fault_noticed_unix_s" in res.summary:
            res.noticed_s = res.summary["fault_noticed_unix_s"] - t0
    if list(out.glob("*.mcap")):
        try:
            res.bag_messages, res.bag_last_odom_s = rosbags_read(out)
        except Exception as exc:  # reported by the test, with the case
            res.error = f"rosbags cannot read the bag: {exc!r}"
    return res


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


CASES = [(k, f) for k in KINDS for f in FAULTS]


@pytest.fixture(scope="module")
def matrix(request, tmp_path_factory) -> dict[tuple[str, str], Result]:
    """Every selected case of the matrix, run four at a time (measured 2026-12-22, interleaved: 116 and 119 s
    against 133 and 140 s three at a time, 114 s five at a time; a stopped case mostly waits)."""
    root = tmp_path_factory.mktemp("faults")
    selected = [(i.callspec.params["kind"], i.callspec.params["fault"]) for i in request.session.items
                if getattr(i, "originalname", "") == "test_fault"]
    # the longest cases first (a stop waits out its 10 s; the observers' and the teleop's runs go on to the end), so
    # that the last round is not one long case alone
    longest_first = sorted(selected, key=lambda c: (("SIGSTOP 10 s", "SIGKILL", "crash at start").index(c[1]),
                                                    c[0] not in (*OBSERVERS, "teleop_joystick")))
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {case: pool.submit(run_case, *case, root) for case in longest_first}
        results = {case: futures[case].result() for case in selected}
    ARTIFACTS.mkdir(exist_ok=True)
    lines = ["| node | fault | exit | end_reason | named in summary.json | noticed after, s | script ended after, s |",
             "|---|---|---|---|---|---|---|"]
    for (kind, fault), r in results.items():
        named = r.summary.get("node") or ", ".join(f["node"] for f in r.summary.get("observer_faults", [])) or \
            ", ".join(sorted({e["reason"].split(" for ")[0].removeprefix("no command from ")
                              for e in r.summary.get("driver_events", []) if "vehicle_dynamics" not in e["reason"]
                              and e["state"] == "fallback" and e["reason"].startswith("no command")}))
        noticed = "-" if r.noticed_s is None else f"{r.noticed_s:.1f}"
        lines.append(f"| {kind} | {fault} | {r.rc} | {r.summary.get('end_reason', '-')} | {named or '-'} | {noticed} | "
                     f"{r.seconds:.1f} |")
    (ARTIFACTS / "fault_matrix.md").write_text("\n".join(lines) + "\n")
    return results


@pytest.mark.parametrize("kind, fault", CASES)
def test_fault(matrix, kind, fault):
    r = matrix[(kind, fault)]
    ros_name = KINDS[kind][1]
    where = f"{kind} / {fault}: exit {r.rc}, {r.seconds:.1f} s, summary {r.summary}\n{r.stderr[-2000:]}"
    assert not r.error, f"{r.error}\n{where}"
    assert r.seconds < BOUND_S[fault] + (12.0 if kind in OBSERVERS or kind == "teleop_joystick" else 0.0), where
    assert not r.leftovers, f"processes left: {r.leftovers}\n{where}"
    assert "Traceback" not in r.stderr, where
    if kind in OBSERVERS and fault != "crash at start":
        # not a participant: the run goes on and gives its own result; the record says what went missing
        assert r.rc == 21, where
        assert r.summary["end_reason"] == "completed", where
        assert any(f["node"] == ros_name for f in r.summary["observer_faults"]), where
    elif kind == "teleop_joystick" and fault == "SIGSTOP 10 s":
        # the person's vehicle drives itself safely (command watchdog) while its teleop is stopped
        assert r.rc == 11 and r.summary["end_reason"] == "timeout", where
        events = r.summary["driver_events"]
        assert any(e["state"] == "fallback" and ros_name in e["reason"] and "vehicle_dynamics" not in e["reason"]
                   for e in events), events
        assert any(e["state"] == "driving" and "back" in e["reason"] for e in events), events
    else:
        assert r.rc == 20, where
        named = STOPPED_NAMED.get(kind, (ros_name,)) if fault == "SIGSTOP 10 s" else (ros_name,)
        assert r.summary["end_reason"] == "fault" and r.summary["node"] in named, where
        expected = {"SIGKILL": "killed by signal 9", "crash at start": "crashed",
                    "SIGSTOP 10 s": "stopped answering" if kind != "sim_clock" else "no /clock"}[fault]
        assert expected in r.summary["fault"], where
        if fault != "SIGSTOP 10 s":  # a death the script sees itself, at once
            assert r.noticed_s is not None and 0.0 <= r.noticed_s < NOTICED_S, where
    if fault == "SIGKILL":  # a killed participant cannot delete its shared-memory segment: the script does
        assert r.segments and not [p for p in r.segments if p.exists()], f"{r.segments} left in /dev/shm\n{where}"
    if fault != "crash at start":  # the bag opens in an independent reader, and holds the run up to the fault
        assert r.bag_messages > 0, where
        assert r.bag_last_odom_s >= r.struck_at_s - 1.0, where


ANSWERS = ("lkv/odom", "lcv/odom", "lkv/cmd", "lcv/cmd", "run/status")


@pytest.mark.parametrize("case, at_23, waiting, quiet, blamed", [
    # the LKV's driver stopped before it published step 23's command: the clock waits for it alone
    ("driver stopped", {"lkv/odom": 23, "lcv/odom": 23, "lcv/cmd": 23, "run/status": 23}, {}, (0.0, 0.0), ["lkv/cmd"]),
    # ... stopped while publishing step 22's: the command reached the clock (now at 23), not the vehicle, which
    # says it waits for it; all else of step 23 waits on that vehicle (seen in a fault matrix: the vehicle named)
    ("driver stopped mid-publish", {"lcv/odom": 23}, {"lkv": 22}, (0.0, 0.0), ["lkv/cmd"]),
    # the LKV's vehicle stopped: it alone is named, not the drivers and the supervisor waiting on its state
    ("vehicle stopped", {"lcv/odom": 23}, {}, (0.0, 0.0), ["lkv/odom"]),
    # an old wait of the vehicle's (step 10) does not excuse it
    ("vehicle stopped, old wait", {"lcv/odom": 23}, {"lkv": 10}, (0.0, 0.0), ["lkv/odom"]),
    # all in but the status: a vehicle silent through the repeats stopped while it published its state or before
    # its acceleration, which the supervisor waits for; else the supervisor
    ("vehicle stopped mid-publish", {t: 23 for t in ANSWERS[:4]}, {}, (0.2, 2.0), ["lcv/odom"]),
    ("vehicle stopped before its acceleration", {t: 23 for t in ANSWERS[:4]}, {}, (1.6, 0.2), ["lkv/odom"]),
    ("supervisor stopped", {t: 23 for t in ANSWERS[:4]}, {}, (0.2, 0.3), ["run/status"]),
    # both states in, no command and no status: the LKV stopped while it published its state, which reached this
    # clock and neither driver nor the supervisor (seen in a fault matrix: both drivers and the supervisor named)
    ("vehicle stopped mid-publish, its state here only", {"lkv/odom": 23, "lcv/odom": 23}, {}, (3.0, 0.2),
     ["lkv/odom"]),
    # ... and with the vehicles answering the repeats, the drivers that stopped are named
    ("drivers stopped", {"lkv/odom": 23, "lcv/odom": 23}, {}, (0.2, 0.2), ["lkv/cmd", "lcv/cmd", "run/status"]),
])
def test_the_clock_blames_the_participant_that_stopped(case, at_23, waiting, quiet, blamed):
    """Which of step 23's missing answers the clock names (``to_blame``), from what each participant last answered
    (step 22 unless said), worked by hand for each way a participant can stop."""
    from lane_change_sim.sim_clock import to_blame

    seen = {t: at_23.get(t, 22) for t in ANSWERS}
    assert to_blame(23, seen, waiting, dict(zip(("lkv", "lcv"), quiet))) == blamed


@pytest.mark.parametrize("node", ["scenario_supervisor", "mcap_recorder"])
def test_a_node_hung_in_its_dds_teardown_holding_the_gil_ends_and_the_run_stands(tmp_path, node):
    """Fast DDS 2.14 can spin in a DDS participant's deletion holding the GIL, for minutes (eProsima/Fast-DDS#6513;
    seen here: a supervisor at 100 % CPU in rcl_node_fini for 12 min after it had written its summary), where run()'s
    timer thread cannot act.  Injected (the node's destruction holds the GIL for 10 min): the node still ends,
    by faulthandler's thread (its threads' tracebacks in its log), the run's result is its summary's, the bag
    opens, and nothing is left."""
    env = ros_env()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(INJECT), env.get("PYTHONPATH", "")]))
    env["LCS_HANG_AT_END"] = node
    out = tmp_path / "run"
    r = subprocess.run(["bash", str(SCRIPT), "--lkv", "idm", "--lcv", "gt", "--seed", "3", "--duration", "2", "--no-rrd",
                        "--out", str(out)], env=env, capture_output=True, text=True, timeout=120)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["end_reason"], r.returncode) == ("timeout", 11), r.stderr
    assert "Timeout (0:00:04)!" in (out / "logs" / f"{node}.log").read_text()
    if node == "scenario_supervisor":
        assert "/scenario_supervisor did not end cleanly after it judged the run (exit 1: crashed)" in r.stderr
    messages, last_odom_s = rosbags_read(out)
    assert messages > 0 and last_odom_s == pytest.approx(summary["duration"])
    assert not node_processes()


def test_another_run_joining_mid_run_ends_it_instead_of_mixing(tmp_path):
    """A second LKV (another run's `--only lkv`) started on a domain with a run under way: the run's topics
    then have two publishers; the clock ends the run with a fault naming the domain, within about 1 s of
    the second vehicle's discovery, instead of a silently mixed result."""
    env = ros_env()
    domain = env["ROS_DOMAIN_ID"]
    first = subprocess.Popen(["bash", str(SCRIPT), "--seed", "7", "--realtime", "0.5", "--duration", "60", "--no-rrd",
                              "--out", str(tmp_path / "a")], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    watch = ClockWatch(int(domain))
    try:
        deadline = time.monotonic() + 60
        while watch.t < 0.5 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert watch.t >= 0.5, first.stderr
    finally:
        watch.close()
    second = subprocess.Popen(["bash", str(SCRIPT), "--only", "lkv", "--seed", "3", "--out", str(tmp_path / "b")],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rc = first.wait(timeout=60)
    second.terminate()  # its nodes would wait for a clock (first_clock_timeout_s) or end on the clock's silence
    second.wait(timeout=30)
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert rc == 20, first.stderr.read()
    assert summary["end_reason"] == "fault" and summary["node"] == f"another run on ROS_DOMAIN_ID={domain}", summary
    assert "publishers on /lkv/" in summary["fault"], summary
    assert not run_processes(domain)


def test_two_runs_started_together_on_one_domain_never_mix(tmp_path):
    """Two run_scenario.sh started at the same moment on one ROS_DOMAIN_ID (seeds 7 and 3; before: both
    'completed' with the same final state, matching neither): each clock sees the other's /clock during the
    start hold and stops with exit 2 naming the domain, or a run refused at start leaves the other alone."""
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    env = ros_env()
    runs = {seed: subprocess.Popen(["bash", str(SCRIPT), "--seed", str(seed), "--no-rrd", "--out", str(tmp_path / str(seed))],
                                   env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for seed in (7, 3)}
    rcs = {seed: p.wait(timeout=120) for seed, p in runs.items()}
    assert 2 in rcs.values(), rcs
    for seed, rc in rcs.items():
        err = runs[seed].stderr.read()
        if rc == 2:
            assert f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}" in err and "another run" in err, err
        else:  # it ran alone: exactly the core's run of its seed
            summary = json.loads((tmp_path / str(seed) / "summary.json").read_text())
            direct = run_one("sdp", "sdp", seed, ScenarioConfig())
            assert summary["steps"] == direct["steps"] and summary["final"]["lcv"]["x"] == pytest.approx(
                direct["final"]["lcv"]["x"], abs=1e-9), (seed, rc, err)
    assert not run_processes(env["ROS_DOMAIN_ID"])


def test_a_crash_on_a_host_without_the_core_is_that_hosts_fault(tmp_path):
    """`--only lkv` (no clock or supervisor here): a local node that crashes makes this host's script exit 20
    and say which node, instead of 0 once its nodes are gone."""
    env = ros_env()
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(INJECT), env.get("PYTHONPATH", "")]))
    env["LCS_CRASH_AT_START"] = "vehicle_dynamics:/lkv"
    r = subprocess.run(["bash", str(SCRIPT), "--only", "lkv", "--no-rrd", "--out", str(tmp_path / "a")], env=env,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 20, r.stderr
    assert "/lkv/vehicle_dynamics stopped (exit 1: crashed)" in r.stderr and "stopping this host" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not run_processes(env["ROS_DOMAIN_ID"])


def test_only_dead_participants_shared_memory_is_removed(tmp_path):
    """A segment whose lock no process holds and older than the bound goes (with its lock file); one whose lock is
    held (a live participant), one just made (not locked yet), one without its lock file yet and Fast DDS's ports
    (reused by number) stay."""
    import fcntl

    from lane_change_sim.dds_leftovers import remove_leftovers

    def make(name: str, *files: str, age_s: float = 60.0) -> None:
        for f in (name, *files):
            (tmp_path / f).write_bytes(b"")
            os.utime(tmp_path / f, (time.time() - age_s,) * 2)

    dead, live, young, unlocked = (f"fastrtps_{c * 16}" for c in "abcd")
    make(dead, f"{dead}_el")
    make(live, f"{live}_el")
    make(young, f"{young}_el", age_s=0.0)
    make(unlocked)  # its lock file not made yet
    make("fastrtps_port10161", "fastrtps_port10161_el", "sem.fastrtps_port10161_mutex")
    make("fastrtps_0123456789abcdef_el.bak")
    before = {p.name for p in tmp_path.iterdir()}
    fd = os.open(tmp_path / f"{live}_el", os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the owner holds it (flocks of two opens conflict)
        assert remove_leftovers(tmp_path) == [dead]
        assert {p.name for p in tmp_path.iterdir()} == before - {dead, f"{dead}_el"}
    finally:
        os.close(fd)
    assert remove_leftovers(tmp_path) == [live]  # released: the owner died
    assert remove_leftovers(tmp_path, min_age_s=0.0) == [young]
