"""Shared test set-up: network isolation for every ROS test, data location, small MDP grids."""
from __future__ import annotations

import os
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


#: the default policies most networked tests use from their first run on, as `policy-tools prepare` takes them
NEUTRAL = ["lkv", "lcv"]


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
def policies_and_kernels_made_first() -> None:
    """On a fresh clone the networked tests' first runs would solve the neutral default policies (about 40 s on 2
    cores, plus the solver's compilation) and the first GT driver would compile the game's kernels: both are made
    before any test starts, by the first xdist worker to get there (the other waits for its files, under the
    policy's and the compile lock), so that no run's time-out or fault bound counts a solve or a compilation.
    The character policies (Figs. 6-11, test_paper_claims only, about 110 s) are solved where first used, while
    the other worker goes on.  (They were all solved at the lowest priority beside the first tests: with two
    workers the CPU is seldom idle, and a GT driver waiting for the compile lock held by that starved process timed
    its run out.)  The tests of solving on first use have caches of their own."""
    tools = Path(sys.executable).parent / "policy-tools"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    subprocess.run([tools, "prepare", "--quiet", *NEUTRAL], **quiet)
    subprocess.run([sys.executable, "-c", "import policy_tools; from sim_bridge.core.drivers import load_gt_kernels; "
                    "load_gt_kernels()"], **quiet)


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
