"""Shared test set-up: network isolation for every ROS test, data location, small MDP grids."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
# the tests' own participants announce themselves as often as the nodes of run_scenario.sh's runs do (every 0.5 s,
# not 3 s): a run's nodes, joining after a test's listener, then hear of it within the run's start hold
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(REPO / "ros2_ws" / "src" / "lane_change_sim" / "config"
                                                            / "fastdds_local.xml"))
DATA = Path(os.environ.get("LANE_CHANGE_DATA", REPO.parent / "shared" / "data"))


#: the cached policies the tests use (neutral, then the characters of Figs. 6-9), as `policy-tools prepare` takes them
PREPARE = (["lkv", "lcv"], ["lkv=conservative", "lcv=conservative"], ["lkv=aggressive", "lcv=aggressive"])


#: the test modules that take longest first (in this order; the others after them, as collected): `make test`
#: runs two pytest-xdist workers, each module on one of them (`--dist loadfile`), and a worker takes the next
#: module as it runs out, so the long ones go first and the short ones fill in at the end
LONGEST_FIRST = ("test_ros_nodes", "test_faults", "test_outside_faults", "test_bad_input", "test_dask",
                 "test_first_runs", "test_scenes_dds", "test_mdp_equations", "test_recording", "test_teleop",
                 "test_human_likeness", "test_paper_claims")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))


@pytest.fixture(scope="session", autouse=True)
def policies_solved_in_the_background():
    """On a fresh clone the tests' first uses of the default and character policies solve them (about 80 s on 2
    cores).  The neutral pair, which most networked tests use from their first run on, is solved before any test
    starts (by the first worker to get there: the other waits for its files), so that no run's time-out counts a
    solve; the characters are solved by `policy-tools prepare` at the lowest priority while the tests run, on the
    CPU they leave idle (in the first xdist worker only).  A test that gets to one first waits for that solve or
    makes it; the tests of solving on first use have caches of their own."""
    tools = Path(sys.executable).parent / "policy-tools"
    subprocess.run([tools, "prepare", "--quiet", *PREPARE[0]], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") != "gw0":
        yield
        return
    script = " && ".join(f"{tools} prepare --quiet {' '.join(p)}" for p in PREPARE[1:])
    job = subprocess.Popen(["nice", "-n", "19", "sh", "-c", script], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    yield
    if job.poll() is None:
        os.killpg(job.pid, signal.SIGKILL)
    job.wait()


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not (DATA / "commonroad_ngsim").is_dir():
        pytest.skip(f"real NGSIM data not found at {DATA} (set LANE_CHANGE_DATA to the shared/data folder)")
    return DATA


def small_grid(role: str) -> dict:
    """A ~100k-state grid with the default steps' alignment (for behaviour tests)."""
    g = {"x_rel": [-30.0, 30.0, 16], "y_rel": [-0.5, 4.5, 6], "vx_rel": [-4.0, 4.0, 17], "v_int": [-6.0, 6.0, 7]}
    g["vy_rel"] = [-1.5, 1.5, 9] if role == "lkv" else [-1.5, 1.5, 5]
    return g


def small_config(role: str, **weights: float) -> dict:
    if role == "lkv":
        w = dict(alpha_safe_x=0.01, alpha_safe_y=0.0625, alpha_comf=0.05, alpha_int=0.02, alpha_agg=0.0)
        acts = {"ax": [-4.0, 4.0, 9]}
    else:
        w = dict(beta_safe_x=0.01, beta_safe_y=0.0625, beta_comf_x=0.05, beta_comf_y=0.05, beta_int=0.02,
                 beta_lc=0.05, beta_agg=0.0)
        acts = {"ax": [-4.0, 4.0, 9], "ay": [-1.5, 1.5, 3]}
    w.update(weights)
    return {"role": role, "dt": 0.5, "gamma": 0.95, "grid": small_grid(role), "actions": acts, "weights": w}


class ConstantLkv:
    """A test LKV that keeps its speed and lane (a_X = 0)."""

    role, name = "lkv", "constant"

    def reset(self) -> None:
        pass

    def decide(self, obs):
        from sim_bridge.core.drivers import Command

        return Command(0.0)
