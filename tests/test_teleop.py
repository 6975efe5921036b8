"""Human drivers in the loop: teleop_keyboard in a real terminal (tmux) during a real-time run that
completes a lane change against the SDP LKV (then replayed and used as driving data), and
teleop_joystick fed Joy messages like a gamepad's (dead-zone, dead-man button, fallback)."""
from __future__ import annotations

import itertools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed: pip install -e '.[ros]'")
from ros_helpers import SCRIPT, Listener, node_processes, ros_env  # noqa: E402

W = 3.5


class Tmux:
    opened = itertools.count()

    def __init__(self, env: dict[str, str], cmd: str) -> None:
        # a socket of its own: a new session on the socket of a server that kill-server is still taking down dies
        # with it (seen: the second session of a test never ran its command)
        self.sock = f"lcs-test-{os.getpid()}-{next(Tmux.opened)}"
        self.env = env
        self.tmux("new-session", "-d", "-s", "drive", "-x", "110", "-y", "24", cmd)

    def tmux(self, *args: str) -> str:
        return subprocess.run(["tmux", "-L", self.sock, "-f", "/dev/null", *args], env=self.env, capture_output=True,
                              text=True, timeout=20).stdout

    def keys(self, key: str, seconds: float, every: float = 0.04) -> None:
        """Hold a key: the terminal's key repeat, as presses every ``every`` s."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.tmux("send-keys", "-t", "drive", "-l", key)
            time.sleep(every)

    def screen(self) -> str:
        return self.tmux("capture-pane", "-p", "-t", "drive")

    def close(self) -> None:
        self.tmux("kill-server")


def _lateral(screen: str) -> float:
    """The car's y from the teleop screen ('... y +3.50 m'), or +inf before it shows."""
    m = re.search(r"\by ([+-]\d+\.\d+) m", screen)
    return float(m.group(1)) if m else float("inf")


def _cmds(bag: Path, topic: str) -> list[tuple[float, float, float]]:
    from policy_tools.data.bag import decode, read_bag

    return [(m.log_time * 1e-9, decode(m).accel.linear.x, decode(m).accel.linear.y) for m in read_bag(bag, {topic})]


def _drive_lcv(env: dict[str, str], tmp_path: Path, out: Path, options: str = "", after: str = "") -> Tmux:
    """A real-time run with the LCV on teleop_keyboard in tmux (its exit status lands in tmp_path/rc),
    once the screen says the run is on."""
    if not shutil.which("tmux"):
        pytest.skip("tmux is not installed (apt-get install tmux)")
    run = (f"bash {SCRIPT} --lkv sdp --lcv human --seed 1 --duration 20 --start-delay 1 {options} --out {out}; "
           f"echo $? > {tmp_path}/rc; {after} sleep 120")
    tm = Tmux(env, run)
    deadline = time.monotonic() + 60
    while "you drive the LCV" not in tm.screen() or "run: running" not in tm.screen():
        if time.monotonic() > deadline:
            screen = tm.screen()
            tm.close()
            raise AssertionError(screen)
        time.sleep(0.2)
    return tm


def test_keyboard_in_a_terminal_drives_a_lane_change(tmp_path):
    env = ros_env()
    out = tmp_path / "human"
    tm = _drive_lcv(env, tmp_path, out, after=f"stty -a > {tmp_path}/stty_after;")
    try:
        # a steered car (kinematic single-track): hold Right until the screen shows the car 0.2 m out of
        # its lane centre, then let go; the wheel self-centres and the assist takes the car into the lane
        deadline = time.monotonic() + 15
        while _lateral(tm.screen()) > W - 0.2:
            assert time.monotonic() < deadline, tm.screen()
            tm.keys("d", 0.12)
        steered = tm.screen()
        deadline = time.monotonic() + 15
        while _lateral(tm.screen()) > W / 2:  # over the line
            assert time.monotonic() < deadline, tm.screen()
            time.sleep(0.1)
        tm.keys("w", 0.1)  # a touch of throttle: held for 0.6 s, ramping at 8 m/s^3
        screen = tm.screen()
        time.sleep(0.6)
        tm.keys("q", 0.05)  # stop driving: the fallback holds the (new) lane and decelerates gently
        deadline = time.monotonic() + 40
        while not (tmp_path / "rc").exists():
            assert time.monotonic() < deadline, tm.screen()
            time.sleep(0.3)
        time.sleep(0.3)
        stty = (tmp_path / "stty_after").read_text()
    finally:
        tm.close()
    # the screen: speed, commands, steering, the lateral position and the road edge, gap, status, help
    for text in ("speed", "km/h", "command a_X", "a_Y", "steering", "from its centre", "road edge",
                 "gap to the LKV", "run: running", "w/Up accelerate"):
        assert text in screen, screen
    assert re.search(r"steering -0\.[1-9]", steered), steered  # the wheel turned right (full lock: 0.86 deg)
    assert (tmp_path / "rc").read_text().strip() == "0", (out / "logs" / "lcv-teleop_keyboard.log").read_text()
    assert " icanon" in stty and " echo " in stty  # the terminal was put back
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "completed" and summary["models"]["lcv"] == "human"
    assert summary["driver_events"][-1]["state"] == "fallback" and "quit" in summary["driver_events"][-1]["reason"]
    cmds = _cmds(out, "/lcv/cmd")
    assert max(ax for _, ax, _ in cmds) > 2.0  # 'w': throttle, ramping at 8 m/s^3
    assert -1.5 <= min(ay for _, _, ay in cmds) < -0.5  # 'd': steered right, v^2 tan(delta) / L
    assert cmds[-1][1] == pytest.approx(-1.0)  # the fallback's gentle deceleration
    from policy_tools.data.bag import decode, read_bag

    statuses = [decode(m).status[0].message for m in read_bag(out, {"/run/status"})]
    assert any("LCV driver fallback: the driver quit (q)" in s for s in statuses)
    assert not node_processes()

    # the recorded human run replays onto DDS with its stamps ...
    listener = Listener(int(env["ROS_DOMAIN_ID"]))
    try:
        play = subprocess.run([str(Path(sys.executable).parent / "bag_player"), str(out), "--rate", "4", "--topics",
                               "/lcv/odom", "/lkv/odom", "--wait-for-subscribers", "1", "--delay", "0.5"], env=env,
                              capture_output=True, text=True, timeout=120)
        time.sleep(0.3)
    finally:
        listener.close()
    assert play.returncode == 0, play.stderr
    recorded = sorted({m.log_time for m in read_bag(out, {"/lcv/odom"})})
    assert sorted(set(listener.stamps["lcv"])) == recorded
    # ... and is driving data: the person's lane change, with the SDP LKV behind, is one interaction
    from lane_change_cli.main import main
    from policy_tools.tpm import TPM

    assert main(["build-tpm", "--role", "lcv", "--bag", str(out), "--out", str(tmp_path / "tpm.npz")]) == 0
    assert TPM.load(tmp_path / "tpm.npz").provenance["sources"][0]["interactions"] == 1


def test_a_person_steering_off_the_road_ends_the_run_off_road(tmp_path):
    env = ros_env()
    out = tmp_path / "offroad"
    tm = _drive_lcv(env, tmp_path, out, "--no-rrd")
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "rc").exists():  # steer left, away from the road, and keep steering
            assert time.monotonic() < deadline, tm.screen()
            tm.keys("a", 0.2)
        time.sleep(0.3)
    finally:
        tm.close()
    assert (tmp_path / "rc").read_text().strip() == "12"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["end_reason"] == "off_road" and summary["off_road"] == "lcv" and not summary["collision"]
    assert summary["final"]["lcv"]["y"] > W + 1.0  # steered away to the left: its footprint crossed the edge at 6.25 m
    # the clock ended on the supervisor's off_road, not 3 s later on a supervisor that "stopped answering" (a fault
    # in the bag after the run's end, as before off_road was an end state)
    assert not (out / "logs" / "clock_fault.json").exists() and "observer_faults" not in summary
    assert not node_processes()


class FakeRun:
    """Initial conditions and both vehicles' odometry at 20 Hz (the LCV in the left lane), /joy on demand,
    and what the teleop node answers: /lcv/cmd and /lcv/driver_status."""

    def __init__(self, domain: int) -> None:
        import threading

        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import AccelStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import Joy
        from std_msgs.msg import String

        from lane_change_sim.common import LATCHED, RELIABLE

        os.environ["ROS_DOMAIN_ID"] = str(domain)
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("fake_run", context=self.ctx)
        self.Odometry, self.Joy = Odometry, Joy
        init = self.node.create_publisher(String, "/run/initial_conditions", LATCHED)
        init.publish(String(data=json.dumps({"seed": 0, "condition": "nominal", "lane_width": W, "dt": 0.05,
                                             "initial": {"x_lkv": 0.0, "v_lkv": 12.0, "x_lcv": 5.0, "v_lcv": 12.0}})))
        self.odom = {r: self.node.create_publisher(Odometry, f"/{r}/odom", RELIABLE) for r in ("lkv", "lcv")}
        self.joy = self.node.create_publisher(Joy, "/joy", 10)
        self.cmds: list[tuple[float, float]] = []
        self.status: list[str] = []
        self.node.create_subscription(AccelStamped, "/lcv/cmd", lambda m: self.cmds.append((m.accel.linear.x, m.accel.linear.y)),
                                      RELIABLE)
        self.node.create_subscription(DiagnosticArray, "/lcv/driver_status",
                                      lambda d: self.status.append(d.status[0].message), RELIABLE)
        self.k = 0
        self.node.create_timer(0.05, self._tick)
        self.joy_state: tuple[list[float], list[int]] | None = None
        self.node.create_timer(0.05, self._joy)
        self.stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _tick(self) -> None:
        from lane_change_sim.common import to_odometry
        from sim_bridge.core.vehicle import VehicleState

        for r, s in (("lkv", VehicleState(self.k * 0.6, 0.0, 12.0)), ("lcv", VehicleState(5 + self.k * 0.6, W, 12.0))):
            self.odom[r].publish(to_odometry(s, self.k, 50_000_000, r))
        self.k += 1

    def _joy(self) -> None:
        if self.joy_state is not None:
            self.joy.publish(self.Joy(axes=self.joy_state[0], buttons=self.joy_state[1]))

    def _spin(self) -> None:
        ex = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        ex.add_node(self.node)
        while not self.stop:
            ex.spin_once(timeout_sec=0.02)

    def hold(self, seconds: float) -> tuple[float, float]:
        time.sleep(seconds)
        return self.cmds[-1]

    def close(self) -> None:
        self.stop = True
        self.thread.join()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def test_joystick_deadzone_deadman_and_fallback():
    env = ros_env()
    node = subprocess.Popen([str(Path(sys.executable).parent / "teleop_joystick"), "--ros-args", "-r", "__ns:=/lcv"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    run = FakeRun(int(env["ROS_DOMAIN_ID"]))
    try:
        deadline = time.monotonic() + 30
        while not run.cmds:
            assert time.monotonic() < deadline and node.poll() is None, node.stderr.read() if node.poll() else "no cmd"
            time.sleep(0.1)
        # the dead-man button held (LB = 4), stick full up, steering inside the dead-zone
        run.joy_state = ([0.05, 1.0, 0.0, 0.0], [0, 0, 0, 0, 1])
        ax, ay = run.hold(1.0)
        assert ax == pytest.approx(4.0) and ay == 0.0  # full throttle; no steering: the assist holds y = W
        assert run.status[-1] == "the person drives"
        run.joy_state = ([0.55, 0.0, 0.0, 0.0], [0, 0, 0, 0, 1])  # steer left beyond the dead-zone, let go of throttle
        ax, ay = run.hold(0.8)
        # rescaled (0.5 of the range): the stick is the steering angle, 0.5 x 0.015 rad, a_Y = v^2 tan(delta) / L
        assert ay == pytest.approx(12.0**2 * math.tan(0.5 * 0.015) / 2.578) and ax == pytest.approx(0.0)  # coasting
        run.joy_state = ([0.0, 1.0, 0.0, 0.0], [0, 0, 0, 0, 0])  # dead-man released: full throttle ignored
        ax, _ = run.hold(0.8)
        assert ax == pytest.approx(-1.0) and run.status[-1] == "dead-man button released"
        run.joy_state = ([0.0, 0.5, 0.0, 0.0], [0, 0, 0, 0, 1])
        ax, _ = run.hold(1.0)
        assert ax == pytest.approx((0.5 - 0.1) / 0.9 * 4.0)  # half stick, beyond the dead-zone
        assert run.status[-1] == "the person drives"
        run.joy_state = None  # the gamepad is unplugged: no more Joy messages
        ax, ay = run.hold(1.5)
        assert ax == pytest.approx(-1.0) and ay == 0.0
        assert run.status[-1] == "no input for more than 0.5 s"
    finally:
        run.close()
        node.terminate()
        node.wait(timeout=10)
    assert not node_processes()


def test_keyboard_refuses_a_background_process_group(tmp_path):
    """Under `timeout` (a process group of its own, not the terminal's foreground group) teleop_keyboard
    would be stopped by the terminal at its first read: it refuses at start and says how to run it; with
    `timeout --foreground` it starts."""
    if not shutil.which("tmux"):
        pytest.skip("tmux is not installed (apt-get install tmux)")
    exe = Path(sys.executable).parent / "teleop_keyboard"
    env = ros_env()
    tm = Tmux(env, f"timeout 30 {exe} --ros-args -r __ns:=/lcv 2> {tmp_path}/err; echo $? > {tmp_path}/rc; sleep 60")
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "rc").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (tmp_path / "rc").read_text().strip() == "2"
        err = (tmp_path / "err").read_text()
        assert "not in the terminal's foreground process group" in err and "timeout --foreground" in err, err
        assert "Traceback" not in err
    finally:
        tm.close()
    tm = Tmux(env, f"timeout --foreground 30 {exe} --ros-args -r __ns:=/lcv 2> {tmp_path}/err2; echo $? > {tmp_path}/rc2; "
                   "sleep 60")
    try:
        deadline = time.monotonic() + 30
        while "you drive the LCV" not in tm.screen() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert "you drive the LCV" in tm.screen(), (tmp_path / "err2").read_text()
        # Ctrl-C ends it, cleanly, although the terminal and timeout both send SIGINT (a closed terminal only
        # makes it fall back)
        tm.tmux("send-keys", "-t", "drive", "C-c")
        deadline = time.monotonic() + 20
        while not (tmp_path / "rc2").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (tmp_path / "rc2").read_text().strip() == "0"
        assert "Traceback" not in (tmp_path / "err2").read_text()
    finally:
        tm.close()


def test_an_interrupted_terminal_call_is_retried():
    import errno
    import termios

    from lane_change_sim.teleop_keyboard import retry_interrupted

    calls = []

    def flaky(x):
        calls.append(x)
        if len(calls) < 3:
            raise termios.error(errno.EINTR, "Interrupted system call")
        return x * 2
    assert retry_interrupted(flaky, 21) == 42 and len(calls) == 3

    def broken(_x):
        raise termios.error(errno.EBADF, "Bad file descriptor")
    with pytest.raises(termios.error):
        retry_interrupted(broken, 1)
