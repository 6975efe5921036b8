"""``make demo``: an SDP-vs-SDP lane change with the default policies (solved and cached on first use).

It runs the scenario in the simulation core and writes ``bags/demo/summary.json`` and a trajectory
figure.  (The networked ROS 2 run with its MCAP bag and Rerun recording replaces this once the node
suite exists; see the README.)
"""
from __future__ import annotations

import argparse
from pathlib import Path

from policy_tools.defaults import default_policy

from .core.scenario import ScenarioConfig
from .evaluation import report
from .evaluation.batch import run_one


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", type=Path, default=Path("bags/demo"))
    a = p.parse_args(argv)
    for role in ("lkv", "lcv"):
        print(f"{role.upper()} policy: {default_policy(role)}")
    run = run_one("sdp", "sdp", a.seed, ScenarioConfig(), keep_trace=True)
    summary = report.write_summary(run, a.out)
    png = a.out / "trajectories.png"
    report.plot_run(run, png, f"SDP LKV vs SDP LCV, seed {a.seed}")
    m = run["metrics"]
    print(f"run ended: {run['end_reason']} after {run['duration']:.1f} s; collision {run['collision']}, "
          f"lane change at {run['lane_change_time']} s; min distance {m['min_distance']:.2f} m")
    print(f"wrote {summary} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
