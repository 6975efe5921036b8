"""A new user's first runs: one cache of solved policies and compiled kernels whichever way a node starts,
and a driver that must solve its policy first is waited for, with its progress on the terminal, never
called silent.

"A plain shell" here is the test's environment without LANE_CHANGE_CACHE or NUMBA_CACHE_DIR: what a user
has after `make demo` (which sets neither)."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest
from conftest import REPO

pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed: pip install -e '.[ros]'")
from ros_helpers import SCRIPT, node_processes, ros_env  # noqa: E402

from policy_tools.cache import cache_root, numba_dir, policies_dir  # noqa: E402

BIN = Path(os.environ.get("VIRTUAL_ENV", REPO / ".venv")) / "bin"
PARAMS = REPO / "ros2_ws/src/lane_change_sim/config/lane_change_sim.yaml"


def plain_env(**extra: str) -> dict[str, str]:
    env = ros_env()
    for var in ("LANE_CHANGE_CACHE", "NUMBA_CACHE_DIR"):
        env.pop(var, None)
    env.update(extra)
    return env


def _prepared(env: dict[str, str]) -> None:
    """What `make demo` leaves: both default policies solved into the cache."""
    r = subprocess.run([BIN / "policy-tools", "prepare", "--quiet"], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr


def _driver_policies(bag: Path) -> dict[str, str]:
    """The policy file each SDP driver used, from the bag's metadata (written by the recorder)."""
    from mcap.reader import make_reader

    with open(next(bag.glob("*.mcap")), "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return {r: meta.get(f"{r}_driver", {}).get("policy", "") for r in ("lkv", "lcv")}


def test_one_cache_in_the_users_cache_folder(tmp_path):
    """No variable set: the user's cache folder (XDG), the same for policies and compiled kernels; a
    process started elsewhere (another working directory) finds the same folder."""
    env = plain_env(XDG_CACHE_HOME=str(tmp_path / "xdg"))
    code = ("import os, policy_tools; from policy_tools.cache import policies_dir; "
            "print(policies_dir()); print(os.environ['NUMBA_CACHE_DIR'])")
    out = subprocess.run([BIN / "python", "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [str(tmp_path / "xdg/lane_change_sim/policies"), str(tmp_path / "xdg/lane_change_sim/numba")]
    env.pop("XDG_CACHE_HOME")
    out = subprocess.run([BIN / "python", "-c", code], env=env, cwd="/", capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [str(Path.home() / ".cache/lane_change_sim/policies"), str(Path.home() / ".cache/lane_change_sim/numba")]
    # the Makefile sets neither (it used to point both at the checkout, where nothing else looked)
    assert "LANE_CHANGE_CACHE" not in (REPO / "Makefile").read_text().replace("$LANE_CHANGE_CACHE", "")
    assert "NUMBA_CACHE_DIR" not in (REPO / "Makefile").read_text()


def test_a_policy_another_process_is_solving_is_waited_for_not_solved_twice(tmp_path):
    """Two processes needing the same default policy on an empty cache (two runs started at once) solve it once:
    while one holds the policy's lock, `policy-tools prepare` says it waits for it and does not finish; once the
    first has written the file and let go, prepare takes that file as it is (not rewritten, no solve of its own)."""
    import shutil
    import time

    from policy_tools.cache import held
    from policy_tools.defaults import default_policy

    solved = default_policy("lcv", progress=False)  # the tests' own cache: the file the "first process" writes
    env = plain_env(LANE_CHANGE_CACHE=str(tmp_path / "cache"), NUMBA_CACHE_DIR=str(numba_dir()))
    out = tmp_path / "cache/policies" / solved.name
    out.parent.mkdir(parents=True)
    err = tmp_path / "stderr.txt"
    with held(out.with_suffix(".lock")), open(err, "w") as f:
        p = subprocess.Popen([BIN / "policy-tools", "prepare", "lcv"], env=env, stdout=subprocess.PIPE, stderr=f,
                             text=True)
        try:
            deadline = time.monotonic() + 60
            while "waiting for it" not in err.read_text() and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(0.5)
            assert p.poll() is None, err.read_text()
            shutil.copyfile(solved, out)
            stamp = out.stat().st_mtime_ns
        except BaseException:
            p.kill()
            raise
    stdout = p.communicate(timeout=60)[0]
    said = err.read_text()
    assert p.returncode == 0, said
    assert f"another process is solving {out.name}: waiting for it" in said, said
    assert "policy iteration" not in said, said  # no progress bar: no solve of its own
    assert f"LCV: {out}" in stdout
    assert out.stat().st_mtime_ns == stamp and out.read_bytes() == solved.read_bytes()


def test_the_readme_line_completes_in_a_plain_shell_after_make_demo(tmp_path):
    env = plain_env()
    _prepared(env)
    out = tmp_path / "run11"
    r = subprocess.run(["bash", str(SCRIPT), "--lkv", "sdp", "--lcv", "sdp", "--seed", "11", "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "logs/prepare.log").read_text().count("(ready)") == 2
    for role in ("lkv", "lcv"):
        assert "not solved yet" not in (out / f"logs/{role}-sdp_driver.log").read_text()
        assert Path(_driver_policies(out)[role]).parent == policies_dir()
    assert not node_processes()


def _run_with_an_lcv_started_by_hand(tmp_path: Path, env: dict[str, str], node_env: dict[str, str],
                                     params: Path = PARAMS) -> tuple[subprocess.CompletedProcess, str, Path]:
    """The core and the LKV by run_scenario.sh (`--only core,lkv`), the LCV's dynamics and SDP driver
    started by hand as `ros2 run` would start them; returns the script's result, the LCV driver's terminal
    output and the bag."""
    out = tmp_path / "run"
    script = subprocess.Popen(["bash", str(SCRIPT), "--only", "core,lkv", "--seed", "7", "--out", str(out)],
                              env={**env, "PARAMS_FILE": str(params)}, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    ros_args = ["--ros-args", "-r", "__ns:=/lcv", "-p", "use_sim_time:=true"]
    log = tmp_path / "lcv-sdp_driver.txt"
    with open(log, "w") as f:
        nodes = [subprocess.Popen([BIN / "vehicle_dynamics", *ros_args], env=node_env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL),
                 subprocess.Popen([BIN / "sdp_driver", *ros_args], env=node_env, stdout=f, stderr=subprocess.STDOUT)]
        try:
            stdout, stderr = script.communicate(timeout=600)
            for n in nodes:
                n.wait(timeout=30)
        finally:
            for p in (script, *nodes):
                if p.poll() is None:
                    p.kill()
                    p.wait()
    return subprocess.CompletedProcess(script.args, script.returncode, stdout, stderr), log.read_text(), out


def test_sdp_driver_started_by_hand_uses_the_same_cache(tmp_path):
    env = plain_env()
    _prepared(env)
    r, driver_log, bag = _run_with_an_lcv_started_by_hand(tmp_path, env, env)
    assert r.returncode == 0, r.stderr + driver_log
    assert "not solved yet" not in driver_log, driver_log
    assert Path(_driver_policies(bag)["lcv"]).parent == policies_dir()


def test_a_node_stopped_while_it_solves_ends_at_once(tmp_path):
    """SIGTERM to an SDP driver still being made (about to solve its policy, 10 s and more here) ends it
    within 5 s of the signal, exit 0, no traceback (before: it finished the solve first, and a launcher
    stopping a run that failed at start waited for it)."""
    import signal
    import time

    node_env = {**plain_env(), "LANE_CHANGE_CACHE": str(tmp_path / "empty-cache"), "NUMBA_CACHE_DIR": str(numba_dir())}
    log = tmp_path / "driver.txt"
    with open(log, "w") as f:
        p = subprocess.Popen([BIN / "sdp_driver", "--ros-args", "-r", "__ns:=/lcv"], env=node_env, stdout=f,
                             stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while "solving it now" not in log.read_text() and time.monotonic() < deadline:
            assert p.poll() is None, log.read_text()
            time.sleep(0.1)
        assert p.poll() is None, log.read_text()
        p.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rc = p.wait(timeout=60)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    text = log.read_text()
    assert rc == 0 and "Traceback" not in text, text
    assert took < 5.0, f"{took:.1f} s after SIGTERM\n{text}"
    assert not (tmp_path / "empty-cache/policies").is_dir() or not list((tmp_path / "empty-cache/policies").glob("*.npz"))


def test_an_empty_cache_is_solved_first_with_progress_then_the_run_goes(tmp_path):
    """The launcher solves what is missing before any node starts, saying so, with a progress bar."""
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    cache = tmp_path / "empty-cache"
    env = plain_env(LANE_CHANGE_CACHE=str(cache), NUMBA_CACHE_DIR=str(numba_dir()))  # compiled kernels: kept
    out = tmp_path / "run"
    r = subprocess.run(["bash", str(SCRIPT), "--lkv", "idm", "--lcv", "sdp", "--seed", "3", "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=600)
    expected = {"completed": 0, "collision": 10, "timeout": 11}[run_one("idm", "sdp", 3, ScenarioConfig())["end_reason"]]
    assert r.returncode == expected, r.stderr
    assert "the LCV policy (default) is not solved yet (first use): solving it now" in r.stderr, r.stderr
    assert "policy iteration (lcv" in r.stderr, r.stderr  # the progress bar
    assert [p.name for p in (cache / "policies").glob("*.npz")] == [Path(_driver_policies(out)["lcv"]).name]
    assert "stopped answering" not in r.stderr


def test_a_node_solving_its_policy_is_waited_for_not_called_silent(tmp_path):
    """An SDP driver started by hand with nothing cached solves first: it says so on its terminal, with each
    iteration, and tells the clock it is getting ready; the clock holds step 0 for it beyond its
    startup_timeout_s (3 s here, the solve takes longer) and the run completes."""
    import yaml

    params = yaml.safe_load(PARAMS.read_text())
    params["/sim_clock"]["ros__parameters"]["startup_timeout_s"] = 3.0
    short = tmp_path / "params.yaml"
    short.write_text(yaml.safe_dump(params))
    env = plain_env()
    _prepared(env)  # the LKV's (the script's host)
    node_env = {**env, "LANE_CHANGE_CACHE": str(tmp_path / "empty-cache"), "NUMBA_CACHE_DIR": str(numba_dir())}
    r, driver_log, bag = _run_with_an_lcv_started_by_hand(tmp_path, env, node_env, short)
    clock_log = (bag / "logs/sim_clock.log").read_text()
    assert r.returncode == 0, r.stderr + driver_log + clock_log
    assert "the default LCV policy is not solved yet (first use): solving it now" in driver_log, driver_log
    assert "solving the default LCV policy: iteration 3 " in driver_log, driver_log
    assert "step 0 waits for /lcv/sdp_driver, which is getting ready: solving the default LCV policy" in clock_log
    assert "stopped answering" not in clock_log + r.stderr
    summary = json.loads((bag / "summary.json").read_text())
    states = [e["state"] for e in summary["driver_events"] if e["role"] == "lcv"]
    assert states == ["preparing", "ready"], summary["driver_events"]
    assert Path(_driver_policies(bag)["lcv"]).parent == tmp_path / "empty-cache/policies"
    assert cache_root() != tmp_path / "empty-cache"
