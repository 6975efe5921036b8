"""What the outside does to a run, and what is left afterwards: the run's whole process group killed or hung
up (a closed terminal), the launcher killed alone, a batch command killed while its pool works, a full
disk, a stray node publishing on a run topic, a host waiting for a core that never comes, a gamepad that
is not there.  Each ends with a bag that an independent reader (rosbags) opens without a repair, no process
left behind, and a message on the terminal that says what happened."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml
from ros_helpers import SCRIPT, Spinning, ros_env, rosbags_read, run_processes

BIN = Path(sys.executable).parent


def _start(out: Path, *args: str, env: dict[str, str]) -> subprocess.Popen:
    """A run in a process group of its own (as a terminal starts it), paced so that it is mid-run for a while."""
    return subprocess.Popen(["bash", str(SCRIPT), "--seed", "2", "--realtime", "0.5", "--duration", "30", "--no-rrd",
                             "--out", str(out), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def _flushed(out: Path) -> int:
    try:
        return yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["message_count"]
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return 0


def _wait_mid_run(out: Path, p: subprocess.Popen, flushes: int = 2, timeout: float = 120) -> None:
    """Until step 0 is over and the bag has been flushed ``flushes`` times since (so it holds moving steps)."""
    deadline = time.monotonic() + timeout
    seen: list[int] = []
    while len(seen) <= flushes:
        assert p.poll() is None, p.stderr.read()
        assert time.monotonic() < deadline, "the run did not get going"
        if (out / "logs" / ".moving").exists() and (not seen or _flushed(out) > seen[-1]):
            seen.append(_flushed(out))
        time.sleep(0.1)


def _gone(domain: str, timeout: float) -> list[tuple[int, str]]:
    """The run's processes still there after waiting up to ``timeout`` s for them to end (ideally none)."""
    deadline = time.monotonic() + timeout
    while run_processes(domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = run_processes(domain)
    for pid, _ in left:  # the test's own cleanup: nothing is left for the next test either way
        os.kill(pid, signal.SIGKILL)
    return left


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP], ids=["SIGKILL", "SIGHUP"])
def test_the_whole_run_killed_or_hung_up_leaves_a_bag_rosbags_opens(tmp_path, sig):
    """SIGKILL or SIGHUP (a closed terminal) to the run's whole process group mid-run: nothing repairs the
    bag afterwards, yet rosbags' AnyReader opens it and reads at least what metadata.yaml listed at the kill
    (the recorder leaves a complete file at every flush); no process of the run is left."""
    env = ros_env()
    out = tmp_path / "run"
    p = _start(out, env=env)
    _wait_mid_run(out, p)
    listed = _flushed(out)
    os.killpg(p.pid, sig)
    p.wait(timeout=60)
    assert not _gone(env["ROS_DOMAIN_ID"], 15)
    n, last_odom = rosbags_read(out)
    assert n >= listed > 0 and last_odom > 0


def test_a_killed_launcher_takes_its_nodes_with_it(tmp_path):
    """SIGKILL of run_scenario.sh alone (its nodes are not signalled): every node ends within a few seconds of
    it (they die with their parent), and the recorder, stopped cleanly by that, leaves a bag rosbags opens."""
    env = ros_env()
    out = tmp_path / "run"
    p = _start(out, env=env)
    _wait_mid_run(out, p)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    killed = time.monotonic()
    left = _gone(env["ROS_DOMAIN_ID"], 15)
    assert not left, left
    print(f"the launcher's nodes ended {time.monotonic() - killed:.1f} s after it")
    n, _ = rosbags_read(out)
    assert n > 0


def _marked(mark: str) -> list[int]:
    """Processes whose environment carries ``LCS_TEST_MARK=mark``: a batch command and every process it started."""
    found = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and f"LCS_TEST_MARK={mark}".encode() in (d / "environ").read_bytes().split(b"\0"):
                found.append(int(d.name))
        except OSError:
            continue
    return found


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def test_a_killed_batch_command_takes_its_pool_with_it(tmp_path):
    """A sweep killed (SIGKILL, as a time-out would) while its pool solves: the forkserver and the workers end
    with it instead of staying behind, orphaned (before: 520 MB held half an hour later)."""
    from conftest import small_config

    cfg = tmp_path / "lkv.yaml"
    cfg.write_text(yaml.safe_dump(small_config("lkv") | {"name": "lkv"}))
    mark = uuid.uuid4().hex
    p = subprocess.Popen([BIN / "policy-tools", "sweep", "--role", "lkv", "--lkv-config", str(cfg), "--alpha-agg=" +
                          ",".join(f"{v / 100:g}" for v in range(12)), "--workers", "2", "--out", str(tmp_path / "zoo")],
                         env={**os.environ, "LCS_TEST_MARK": mark}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 120
    while sum(b"forkserver" in _cmdline(pid) for pid in _marked(mark)) < 2:  # the forkserver and a worker it forked
        assert p.poll() is None, p.stderr.read()
        assert time.monotonic() < deadline, "the sweep's pool did not start"
        time.sleep(0.2)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    deadline = time.monotonic() + 10
    while _marked(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = _marked(mark)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "processes of the killed sweep are still running"



def test_a_killed_owner_not_yet_reaped_counts_as_gone():
    """A pool's worker that starts after its batch command was killed ends itself (init_worker), even while the
    command is a zombie its own parent has not reaped yet (a window a worker once stayed alive through)."""
    from policy_tools.lifetime import _alive

    p = subprocess.Popen(["sleep", "30"])
    try:
        assert _alive(p.pid)
        os.kill(p.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while b") Z " not in Path(f"/proc/{p.pid}/stat").read_bytes() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not _alive(p.pid)  # a zombie: killed, not reaped
    finally:
        p.kill()
        p.wait()
    assert not _alive(p.pid) and _alive(os.getpid())

@pytest.fixture
def small_disk(tmp_path):
    """A 16 MiB tmpfs (root only; skipped where it cannot be mounted), unmounted afterwards."""
    disk = tmp_path / "disk"
    disk.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip()})")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _fill(disk: Path) -> None:
    """Fill ``disk`` to the last byte (as another program writing there would)."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for n in (1 << 20, 4096, 1):
            try:
                while os.write(fd, b"\0" * n):
                    pass
            except OSError:
                pass
    finally:
        os.close(fd)


def test_a_full_disk_ends_the_run_as_a_fault_naming_it(tmp_path, small_disk):
    """The disk of --out filled up mid-run: the run ends with exit 20 and a message naming the disk (no
    traceback from any node), and the bag is readable up to its last flush by rosbags, unrepaired."""
    env = ros_env()
    out = small_disk / "run"
    p = _start(out, env=env)
    _wait_mid_run(out, p)
    listed = _flushed(out)
    _fill(small_disk)
    rc = p.wait(timeout=60)
    err = p.stderr.read()
    assert rc == 20, err
    assert f"the disk of {out} is full" in err and "/mcap_recorder stopped recording" in err, err
    assert "Traceback" not in err, err
    (small_disk / "filler").unlink()  # room to read the logs' last lines; the bag stays as it was
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log
    assert not _gone(env["ROS_DOMAIN_ID"], 15)
    n, last_odom = rosbags_read(out)
    assert n >= listed > 0 and last_odom > 0
    assert not list(out.glob("*.tmp"))


class Stray(Spinning):
    """A node of another program on the run's domain, publishing on one of the run's topics."""

    def __init__(self, domain: int, topic: str, msg) -> None:
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self._start("stray", domain)
        self.pub = self.node.create_publisher(type(msg), topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        self.msg = msg
        self.node.create_timer(0.1, lambda: self.pub.publish(self.msg))
        self._spin_in_background()


def _stray_odometry(frame: str, x: float):
    from nav_msgs.msg import Odometry

    m = Odometry()
    m.child_frame_id = frame
    m.pose.pose.position.x, m.pose.pose.orientation.w, m.twist.twist.linear.x = x, 1.0, 25.0
    return m


def _stray_command(ax: float):
    from geometry_msgs.msg import AccelStamped

    m = AccelStamped()
    m.accel.linear.x = ax
    return m


@pytest.mark.parametrize("topic, make, says", [
    ("/lcv/odom", lambda: _stray_odometry("lcv/base_link", math.nan), "pose.position.x = nan (not finite)"),
    ("/lcv/odom", lambda: _stray_odometry("", 10.0), "child_frame_id '' is not lcv/base_link"),
    ("/lkv/cmd", lambda: _stray_command(math.inf), "accel.linear.x = inf (not finite)"),
], ids=["nan-odometry", "foreign-frame", "inf-command"])
def test_foreign_data_on_a_run_topic_ends_the_run_naming_the_topic(tmp_path, topic, make, says):
    """A stray node publishing on a run topic mid-run (before: NaN odometry steered the run to a 'collision'
    with NaN final states): the run ends as a fault naming the topic (the supervisor refuses the data, or
    the clock sees the second publisher), and no NaN state of the run's own vehicles is judged."""
    env = ros_env()
    out = tmp_path / "run"
    p = _start(out, env=env)
    _wait_mid_run(out, p, flushes=1)
    stray = Stray(int(env["ROS_DOMAIN_ID"]), topic, make())
    try:
        rc = p.wait(timeout=60)
    finally:
        stray.close()
    err = p.stderr.read()
    assert rc == 20, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "fault" and topic in summary["fault"], summary
    if summary["node"] == topic:  # the supervisor refused the data itself
        assert summary["fault"].startswith(f"foreign data on {topic} at t = ") and says in summary["fault"], summary
        assert "/stray" in summary["fault"] or "a node not yet named" in summary["fault"], summary  # the publishers
    for role in ("lkv", "lcv"):
        assert all(math.isfinite(v) for v in summary.get("final", {}).get(role, {}).values()), summary
    assert not _gone(env["ROS_DOMAIN_ID"], 15)


def test_a_host_without_a_core_says_what_it_waits_for_and_fails(tmp_path):
    """`--only lkv` with no core anywhere (before: exit 0 after 134 s, nothing on the terminal): the script says
    every 15 s that it waits for the core's clock, and ends with exit 20 saying that no clock came."""
    env = ros_env()
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"first_clock_timeout_s": 16.0}}}))
    t0 = time.monotonic()
    r = subprocess.run(["bash", str(SCRIPT), "--only", "lkv", "--no-rrd", "--out", str(tmp_path / "run")],
                       env={**env, "PARAMS_FILE": str(params)}, capture_output=True, text=True, timeout=180)
    assert r.returncode == 20, r.stderr
    assert "still waiting for the core host's clock (sim_clock) on ROS_DOMAIN_ID=" in r.stderr, r.stderr
    assert "no /clock within 16 s (first_clock_timeout_s)" in r.stderr, r.stderr
    assert time.monotonic() - t0 < 120
    assert not _gone(env["ROS_DOMAIN_ID"], 15)


def test_a_joystick_run_without_a_gamepad_refuses_at_once(tmp_path):
    """`--input joystick` with no gamepad (before: the LCV drove in fallback to a time-out, and the terminal
    never said why): joy_publisher refuses to start, and the run stops with exit 2 saying so."""
    env = ros_env()
    r = subprocess.run(["bash", str(SCRIPT), "--lcv", "human", "--input", "joystick", "--no-rrd", "--out",
                        str(tmp_path / "run")], env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 2, r.stderr
    assert "joy_publisher could not start" in r.stderr and "no gamepad 0 found" in r.stderr, r.stderr
    assert not _gone(env["ROS_DOMAIN_ID"], 15)
