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
from ros_helpers import SCRIPT, Listener, node_processes, ros_env, run_script  # noqa: E402

@pytest.mark.parametrize("lkv,lcv,seed", [("sdp", "sdp", 7), ("idm", "gt", 3)])
def test_networked_run_matches_the_core_step_for_step(tmp_path, lkv, lcv, seed):
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    env = ros_env()
    rec = Listener(int(env["ROS_DOMAIN_ID"]))
    try:
        time.sleep(1.0)  # let the recorder be discovered before the run starts
        r = run_script(["--lkv", lkv, "--lcv", lcv, "--seed", str(seed), "--out", str(tmp_path / "run"),
                  "--start-delay", "6"], env)
        time.sleep(0.5)
    finally:
        rec.close()
    direct = run_one(lkv, lcv, seed, ScenarioConfig(), keep_trace=True)
    expected = {"completed": 0, "collision": 10, "timeout": 11}[direct["end_reason"]]
    assert r.returncode == expected, r.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["end_reason"] == direct["end_reason"] and summary["steps"] == direct["steps"]
    # step 0 was held the whole --start-delay (the recorder being ready early does not cut it short), so the
    # listener, which the clock does not wait for, was matched in time
    assert json.loads((tmp_path / "run" / "clock_stats.json").read_text())["hold_s"] >= 6.0
    for role in ("lkv", "lcv"):
        for f in ("x", "y", "vx", "vy"):
            assert summary["final"][role][f] == pytest.approx(direct["final"][role][f], abs=1e-9)
    for key, v in direct["metrics"].items():
        assert summary["metrics"][key] == pytest.approx(v, abs=1e-9), key
    # the independent subscriber: /clock moves by exactly dt, and both vehicles' odometry every step
    ticks = np.unique(rec.clock)
    assert np.all(np.diff(ticks) == 50_000_000) and len(ticks) >= direct["steps"] - 1
    tr = direct["trace"]
    n = direct["steps"]
    for role in ("lkv", "lcv"):
        assert set(range(n)) <= set(rec.odom[role]), f"{role}: odometry missing for some steps"
        got = np.array([rec.odom[role][k] for k in range(n)])
        want = np.stack([tr[role][f] for f in ("x", "y", "vx", "vy")], axis=1)
        assert np.max(np.abs(got - want)) < 1e-9
    assert not node_processes()


def test_killed_vehicle_ends_the_run_naming_it(tmp_path):
    env = ros_env()
    out = tmp_path / "run"
    p = subprocess.Popen(["bash", str(SCRIPT), "--seed", "1", "--duration", "600", "--realtime", "0.2", "--out", str(out)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = None
    deadline = time.monotonic() + 60
    while pid is None and time.monotonic() < deadline:  # wait until the run is under way, then kill the LKV
        time.sleep(0.5)
        if (out / "logs" / "lkv-vehicle_dynamics.log").exists():
            for line in node_processes():
                if "vehicle_dynamics" in line and "__ns:=/lkv" in line:
                    pid = int(line.split()[0])
    assert pid is not None
    time.sleep(5.0)  # past the clock's start hold: the run is moving (5 s of wall time = 1 s simulated)
    killed_at = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    rc = p.wait(timeout=60)
    assert rc == 20, p.stderr.read()
    assert time.monotonic() - killed_at < 15  # the clock's answer timeout is 3 s
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "fault" and "/lkv/vehicle_dynamics" in summary["fault"]
    assert not node_processes()


def test_mismatched_policy_stops_the_run_at_start(tmp_path):
    from policy_tools.defaults import default_policy

    lcv_policy = str(default_policy("lcv", progress=False))
    r = run_script(["--lkv-policy", lcv_policy, "--seed", "0", "--out", str(tmp_path / "run")], ros_env(), timeout=60)
    assert r.returncode == 2
    assert "lkv-sdp_driver could not start" in r.stderr and "is an LCV policy" in r.stderr
    assert "ROS_DOMAIN_ID was not set" not in r.stderr
    assert not node_processes()
    env = ros_env()
    del env["ROS_DOMAIN_ID"]  # unset: the run takes a domain of its own and says which
    r = run_script(["--lcv", "gt", "--lkv", "idm", "--decision-dt", "0.07", "--out", str(tmp_path / "r2")], env, timeout=60)
    assert r.returncode == 2 and "decision_dt" in r.stderr
    m = re.search(r"this run uses ROS_DOMAIN_ID=(\d+)", r.stderr)
    assert m and 100 <= int(m.group(1)) <= 199, r.stderr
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
    for exe in ("sim_clock", "vehicle_dynamics", "sdp_driver", "idm_driver", "gt_driver", "scenario_supervisor",
                "mcap_recorder", "bag_player", "rerun_bridge", "bag_tools"):
        assert (lib / exe).is_file(), exe
    assert (ws / "install" / "lane_change_sim" / "share" / "ament_index" / "resource_index" / "packages"
            / "lane_change_sim").is_file()


def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=30)


@pytest.fixture()
def two_hosts():
    """Two network namespaces joined by a veth pair, 198.51.100.1 and 198.51.100.2; deleted afterwards."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    tag = f"lcs{os.getpid() % 100000}"
    a, b = f"{tag}a", f"{tag}b"
    if _sh("ip", "netns", "add", a).returncode:
        pytest.skip("ip netns add is not permitted here")
    try:
        assert _sh("ip", "netns", "add", b).returncode == 0
        assert _sh("ip", "link", "add", f"{tag}x", "type", "veth", "peer", "name", f"{tag}y").returncode == 0
        for ns, dev, addr in ((a, f"{tag}x", "198.51.100.1/24"), (b, f"{tag}y", "198.51.100.2/24")):
            assert _sh("ip", "link", "set", dev, "netns", ns).returncode == 0
            assert _sh("ip", "-n", ns, "addr", "add", addr, "dev", dev).returncode == 0
            assert _sh("ip", "-n", ns, "link", "set", dev, "up").returncode == 0
            assert _sh("ip", "-n", ns, "link", "set", "lo", "up").returncode == 0
        yield a, b
    finally:
        _sh("ip", "netns", "del", a)
        _sh("ip", "netns", "del", b)


def test_two_hosts_over_a_veth(tmp_path, two_hosts):
    """The LKV's processes on one host, the LCV's and the clock/supervisor on the other."""
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    host_a, host_b = two_hosts
    env = ros_env()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # inside the namespaces: only lo and the veth exist
    def start(ns: str, groups: str, out: Path) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", ns, "bash", str(SCRIPT), "--network", "--only", groups,
                                 "--seed", "5", "--out", str(out), "--start-delay", "3"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pa = start(host_a, "lkv", tmp_path / "a")
    pb = start(host_b, "core,lcv", tmp_path / "b")
    rc_b = pb.wait(timeout=120)
    rc_a = pa.wait(timeout=30)
    direct = run_one("sdp", "sdp", 5, ScenarioConfig())
    assert rc_b == {"completed": 0, "collision": 10, "timeout": 11}[direct["end_reason"]], pb.stderr.read()
    assert rc_a == 0, pa.stderr.read()
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["steps"] == direct["steps"]
    for role in ("lkv", "lcv"):
        for f in ("x", "y", "vx", "vy"):
            assert summary["final"][role][f] == pytest.approx(direct["final"][role][f], abs=1e-9)
    assert not node_processes()


@pytest.mark.parametrize("node, sig", [("scenario_supervisor", signal.SIGTERM), ("scenario_supervisor", signal.SIGKILL),
                                       ("sim_clock", signal.SIGKILL), ("sim_clock", signal.SIGTERM)])
def test_a_dying_supervisor_or_clock_is_a_fault_not_a_success(tmp_path, node, sig):
    """SIGTERM or SIGKILL to scenario_supervisor or sim_clock mid-run: the script ends with exit status 20
    and a summary.json naming that node, and every other process stopped (before: exit 0 and no summary
    for the supervisor, a launcher waiting forever for the clock)."""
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
    time.sleep(5.0)  # the run is moving
    os.kill(pid, sig)
    rc = p.wait(timeout=60)
    err = p.stderr.read()
    assert rc == 20, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "fault" and summary["node"] == node, summary
    assert f"exit {0 if sig == signal.SIGTERM else 128 + sig}" in summary["fault"] and node in err
    assert not node_processes()


def test_a_second_run_on_the_same_domain_is_refused(tmp_path):
    """Two runs started on one ROS_DOMAIN_ID: the second stops at start with a message naming the domain
    and publishes nothing; the first completes as it would alone."""
    env = ros_env()
    first = subprocess.Popen(["bash", str(SCRIPT), "--seed", "7", "--no-rrd", "--start-delay", "4",
                              "--out", str(tmp_path / "a")], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.monotonic() + 60
    while not any("sim_clock" in ln for ln in node_processes()) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # the first run's clock and supervisor are discoverable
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
