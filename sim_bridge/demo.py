"""``make demo``: the networked SDP-vs-SDP lane change.

It solves (or finds cached) the default LKV and LCV policies, runs the scenario as separate ROS 2
processes over DDS with ``ros2_ws/launch/run_scenario.sh`` (lockstep clock, two vehicles, two SDP
drivers, supervisor, MCAP recorder), and prints where the outputs are: the run's bag folder (rosbag2:
``metadata.yaml`` and the ``.mcap``) with its ``summary.json`` and Rerun recording ``run.rrd``, and, from the
in-process core with the same seed, a trajectory figure (the two must agree).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from policy_tools.defaults import default_policy

from .core.scenario import ScenarioConfig
from .evaluation import report
from .evaluation.batch import run_one

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, help="bag folder to create (default bags/demo-<date>-<time>)")
    a = p.parse_args(argv)
    a.out = a.out or Path("bags") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    for role in ("lkv", "lcv"):
        print(f"{role.upper()} policy: {default_policy(role)}")
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))  # a domain of this run's own
    env["PATH"] = f"{Path(sys.executable).parent}:{env.get('PATH', '')}"
    print(f"networked run: ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, discovery {env['ROS_AUTOMATIC_DISCOVERY_RANGE']}")
    rc = subprocess.call(["bash", str(REPO / "ros2_ws" / "launch" / "run_scenario.sh"), "--lkv", "sdp", "--lcv", "sdp",
                          "--seed", str(a.seed), "--out", str(a.out)], env=env)
    if not (a.out / "summary.json").is_file():
        print(f"the networked run failed (exit {rc}); node logs are in {a.out}/logs", file=sys.stderr)
        return rc or 1
    summary = json.loads((a.out / "summary.json").read_text())
    core = run_one("sdp", "sdp", a.seed, ScenarioConfig(), keep_trace=True)
    png = a.out / "trajectories.png"
    report.plot_run(core, png, f"SDP LKV vs SDP LCV, seed {a.seed} (simulation core)")
    dx = max(abs(summary["final"][r][f] - core["final"][r][f]) for r in ("lkv", "lcv") for f in ("x", "y", "vx", "vy"))
    m = summary["metrics"]
    print(f"run ended: {summary['end_reason']} after {summary['duration']:.2f} s; collision {summary['collision']}, "
          f"lane change at {summary['lane_change_time'] or float('nan'):.2f} s, min distance {m['min_distance']:.2f} m")
    print(f"networked run vs in-process core: final states differ by {dx:.1e}")
    print(f"outputs: the bag {a.out}/ (metadata.yaml, {a.out.name}_0.mcap), {a.out}/summary.json, {png}, "
          f"node logs in {a.out}/logs")
    rrd = a.out / "run.rrd"
    if rrd.is_file():
        print(f"Rerun recording: {rrd}\n  open it with `.venv/bin/rerun {rrd}`, or in a browser with "
              f"`.venv/bin/rerun --serve-web {rrd}` (then http://127.0.0.1:9090)")
    print(f"replay it onto DDS: .venv/bin/bag_player {a.out} --rate 1")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
