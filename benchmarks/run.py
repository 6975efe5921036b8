"""``make bench``: solver, look-up and evaluation benchmarks, reported as ratios against baselines
measured in the same run (no timing is asserted anywhere).

1. the default LKV and LCV MDPs (about 1.3 M states each): states, actions, iterations, wall time, peak
   memory (each solve three times, each in its own process: the fastest and the slowest);
2. the fast solver against the straightforward reference implementation and against pymdptoolbox's
   PolicyIteration on grids they can hold, checking that the policies agree;
3. one policy query (nearest and linear) against scipy's RegularGridInterpolator;
4. the Monte Carlo evaluation: runs per second for one test pair and for the whole Table III;
5. a calibration of the SDP weights on real drivers, with one and two solver processes;
6. the execution layer: the evaluation on the process pool and on a Dask LocalCluster, sweep solves per
   minute with one and two Dask workers.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "results.md"


def _solve_in_child(role: str) -> dict:
    code = f"""
import json, time
from policy_tools.defaults import config_path, tpm_path
from policy_tools.mdp import MDPConfig
from policy_tools.tpm import TPM
from policy_tools.solver import policy_iteration
cfg = MDPConfig.load(config_path({role!r})); tpm = TPM.load(tpm_path({role!r}))
policy_iteration(MDPConfig.from_dict({{**cfg.to_dict(), 'grid': {{'x_rel': [-4, 4, 3], 'y_rel': [0, 1, 2], 'vx_rel': [-1, 1, 5], 'vy_rel': cfg.to_dict()['grid']['vy_rel'], 'v_int': [-1, 1, 3]}}}}), tpm, progress=False)  # compile
t = time.perf_counter(); r = policy_iteration(cfg, tpm, progress=False); wall = time.perf_counter() - t
print(json.dumps({{'states': cfg.n_states, 'actions': len(cfg.action_values), 'outcomes': tpm.n_outcomes,
                  'iterations': len(r.report['iterations']), 'wall_s': wall, 'converged': r.report['converged'],
                  'changes': [i['policy_changes'] for i in r.report['iterations']]}}))
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    _, status, usage = os.wait4(proc.pid, 0)
    out = json.loads(proc.stdout.read().strip().splitlines()[-1])
    out["peak_mb"] = usage.ru_maxrss / 1024
    return out


def _streaming_pass_s(n: int = 1_278_585, repeats: int = 200) -> float:
    """The machine's speed at this minute: the best time of one numpy pass (c = a + b) over a value array of the
    default grid's size, in s.  The solver's products stream such arrays, so the ratio of a solve to this pass
    compares solves measured on different days of this machine, whose speed varies several-fold."""
    a, b, c = np.ones(n), np.ones(n), np.empty(n)
    return min(timeit.repeat(lambda: np.add(a, b, out=c), number=1, repeat=repeats))


def bench_default_solves(lines: list[str], repeats: int = 3) -> None:
    """Each default MDP solved ``repeats`` times, each in a fresh process (this machine's speed varies from
    minute to minute: the fastest and the slowest solve), each against a streaming pass measured just before."""
    lines += ["## Default MDPs (policy iteration, 2 cores)", "",
              f"| role | states | actions | opponent outcomes | iterations | wall s, fastest of {repeats} | slowest | "
              "baseline: one streaming pass, ms | fastest solve in passes | peak MB | policy changes per iteration |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for role in ("lkv", "lcv"):
        runs = []
        for _ in range(repeats):
            base = _streaming_pass_s()
            runs.append({**_solve_in_child(role), "pass_s": base})
        r = runs[0]
        fastest = min(runs, key=lambda x: x["wall_s"])
        walls = [x["wall_s"] for x in runs]
        lines.append(f"| {role.upper()} | {r['states']:,} | {r['actions']} | {r['outcomes']} | {r['iterations']} | "
                     f"{min(walls):.1f} | {max(walls):.1f} | {fastest['pass_s'] * 1e3:.2f} | "
                     f"{fastest['wall_s'] / fastest['pass_s']:,.0f} | {max(x['peak_mb'] for x in runs):.0f} | {r['changes']} |")
        print(lines[-1], flush=True)
    lines.append("")


def _small(role: str, grid: dict):
    from policy_tools.defaults import config_path, tpm_path
    from policy_tools.mdp import MDPConfig
    from policy_tools.tpm import TPM

    d = MDPConfig.load(config_path(role)).to_dict()
    d["grid"] = grid
    return MDPConfig.from_dict(d), TPM.load(tpm_path(role))


def bench_baselines(lines: list[str]) -> None:
    import mdptoolbox.mdp

    from policy_tools import reference
    from policy_tools.solver import policy_iteration

    lines += ["## Against baselines on grids they can hold", "",
              "| grid | solver | wall s | ratio to fast solver | policy agreement |", "|---|---|---|---|---|"]
    # (a) the straightforward reference: explicit sparse matrices + sparse direct solves
    cfg, tpm = _small("lkv", {"x_rel": [-40, 40, 11], "y_rel": [-0.5, 4.5, 6], "vx_rel": [-3, 3, 13],
                              "vy_rel": [-0.75, 0.75, 5], "v_int": [-7, 7, 5]})
    t = time.perf_counter(); fast = policy_iteration(cfg, tpm, progress=False); t_fast = time.perf_counter() - t
    t = time.perf_counter(); pol_ref, _, _ = reference.policy_iteration(cfg, tpm); t_ref = time.perf_counter() - t
    agree = float(np.mean(fast.policy.ravel() == pol_ref))
    name = f"LKV {cfg.n_states:,} states"
    lines.append(f"| {name} | fast (this project) | {t_fast:.2f} | 1.0 | - |")
    lines.append(f"| {name} | reference (sparse matrices, spsolve) | {t_ref:.2f} | {t_ref / t_fast:.1f} | {agree:.4f} |")
    print(lines[-1], flush=True)
    # (b) pymdptoolbox: it densifies P, so only a few thousand states fit
    cfg, tpm = _small("lkv", {"x_rel": [-40, 40, 9], "y_rel": [-0.5, 4.5, 3], "vx_rel": [-2, 2, 9],
                              "vy_rel": [-0.375, 0.375, 3], "v_int": [-7, 7, 7]})
    t = time.perf_counter(); fast = policy_iteration(cfg, tpm, progress=False); t_fast = time.perf_counter() - t
    P, R = reference.mdptoolbox_inputs(cfg, tpm)
    t = time.perf_counter()
    pi = mdptoolbox.mdp.PolicyIteration([p.toarray() for p in P], R, cfg.gamma, max_iter=1000)
    pi.run()
    t_tb = time.perf_counter() - t
    agree = float(np.mean(fast.policy.ravel() == np.asarray(pi.policy)))
    name = f"LKV {cfg.n_states:,} states"
    lines.append(f"| {name} | fast (this project) | {t_fast:.3f} | 1.0 | - |")
    lines.append(f"| {name} | pymdptoolbox PolicyIteration | {t_tb:.3f} | {t_tb / max(t_fast, 1e-9):.1f} | {agree:.4f} |")
    print(lines[-1], flush=True)
    lines.append("")


def bench_lookup(lines: list[str]) -> None:
    from scipy.interpolate import RegularGridInterpolator

    from policy_tools import load_policy
    from policy_tools.defaults import default_policy

    p = load_policy(default_policy("lkv", progress=False))
    s = np.array([3.3, 2.1, -0.7, -0.4, 0.6])
    p.action(s)
    lines += ["## One policy query (default LKV policy, 1.28 M-state table)", "",
              "| method | us per query | ratio to scipy |", "|---|---|---|"]
    rgi = RegularGridInterpolator([a.values for a in p.cfg.state_axes], p.action_values[p.table, 0], method="linear")
    n = 20000
    t_scipy = timeit.timeit(lambda: rgi(s), number=2000) / 2000 * 1e6
    for mode in ("nearest", "linear"):
        p.lookup = mode
        t = timeit.timeit(lambda: p.action(s), number=n) / n * 1e6
        lines.append(f"| Policy.action ({mode}) | {t:.2f} | {t / t_scipy:.3f} |")
    lines.append(f"| scipy RegularGridInterpolator (linear) | {t_scipy:.1f} | 1.0 |")
    print("\n".join(lines[-3:]), flush=True)
    lines.append("")


def bench_evaluation(lines: list[str]) -> None:
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_batch, run_one

    run_one("sdp", "sdp", 0, ScenarioConfig())
    lines += ["## Monte Carlo evaluation (2 worker processes)", "", "| job | runs | wall s | runs/s |", "|---|---|---|---|"]
    t = time.perf_counter()
    for s in range(200):
        run_one("sdp", "sdp", s, ScenarioConfig())
    w1 = time.perf_counter() - t
    lines.append(f"| SDP/SDP nominal, one process (baseline) | 200 | {w1:.1f} | {200 / w1:.0f} |")
    t = time.perf_counter()
    run_batch([("sdp", "sdp")], ["nominal"], 1000, 0, progress=False)
    w = time.perf_counter() - t
    lines.append(f"| SDP/SDP nominal | 1000 | {w:.1f} | {1000 / w:.0f} ({1000 / w / (200 / w1):.2f}x the baseline) |")
    walls = []
    for _ in range(3):  # this machine's speed varies from minute to minute: the fastest and slowest of 3
        t = time.perf_counter()
        run_batch([("idm", "gt"), ("idm", "sdp"), ("sdp", "gt"), ("sdp", "sdp")], ["nominal", "harsh"], 1000, 0,
                  progress=False)
        walls.append(time.perf_counter() - t)
    lines.append(f"| whole Table III (4 pairs x 2 conditions), fastest and slowest of 3 | 8000 | {min(walls):.1f}-"
                 f"{max(walls):.1f} | {8000 / min(walls):.0f} ({8000 / min(walls) / (200 / w1):.2f}x the baseline) |")
    print("\n".join(lines[-3:]), flush=True)
    lines.append("")




def _pingpong(env: dict[str, str], echoes_n: int = 5) -> dict:
    import signal

    echoes = [subprocess.Popen([sys.executable, "-m", "benchmarks.pingpong", "echo", str(i)], cwd=ROOT, env=env)
              for i in range(echoes_n)]
    try:
        out = subprocess.run([sys.executable, "-m", "benchmarks.pingpong", "clock", str(echoes_n), "2000"], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=300).stdout
        return json.loads(out.strip().splitlines()[-1])
    finally:
        for p in echoes:
            p.send_signal(signal.SIGINT)
            p.wait(timeout=10)


def _scenario(env: dict[str, str], seed: int, extra: list[str]) -> dict:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["bash", str(ROOT / "ros2_ws/launch/run_scenario.sh"), "--lkv", "idm", "--lcv", "gt", "--seed",
                        str(seed), "--out", tmp, *extra], env=env, capture_output=True, timeout=600)
        st = json.loads((Path(tmp) / "clock_stats.json").read_text())
        if "--no-record" not in extra:
            from policy_tools.data.bag import read_bag

            st["messages"] = sum(1 for _ in read_bag(tmp))
        return st


def bench_ros(lines: list[str], rounds: int = 3) -> None:
    """Lockstep steps/s of the full node graph (a 20 s scenario) without and with the recorder, against a bare DDS
    ping-pong of the same process layout (1 clock, 5 repliers), and the graph with ``--compose`` (each vehicle and
    its driver one process) against the ping-pong of its layout (1 clock, 3 repliers), each measured ``rounds``
    times, interleaved: each
    round's ratios are of figures measured minutes apart at most (this machine's speed varies several-fold over
    an hour).  The clock's statistics say where a step's time goes: the mean wall time from its tick to each
    participant's answer."""
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(150 + os.getpid() % 50))
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    seed = _full_length_seed()  # an IDM/GT run into the 20 s time limit: a full-length scenario
    rows = []
    for _ in range(rounds):
        ping = _pingpong(env)
        bare = _scenario(env, seed, ["--no-record"])
        rec = _scenario(env, seed, ["--no-rrd"])
        ping3 = _pingpong(env, 3)  # --compose's layout: the clock, the supervisor and two simulators
        composed = _scenario(env, seed, ["--no-record", "--compose"])
        rows.append((ping, bare, rec, ping3, composed))
    lines += ["## Networked simulator (lockstep over DDS, all processes on this machine)", "",
              f"{rounds} rounds, each measuring the ping-pong, the graph without and the graph with the recorder, the "
              "ping-pong of 1 + 3 processes and the graph with --compose, one after the other.", "",
              "| round | ping-pong ticks/s (baseline) | full graph, no recorder: steps/s (ratio to ping-pong) | "
              "with mcap_recorder: steps/s (ratio to ping-pong; to no recorder) | recorded messages/s | "
              "ping-pong of 1 + 3 processes, ticks/s | --compose, no recorder: steps/s (ratio to that ping-pong; "
              "to the 1 + 5 one; to the graph without --compose) |",
              "|---|---|---|---|---|---|---|"]
    for i, (ping, bare, rec, ping3, composed) in enumerate(rows, 1):
        lines.append(f"| {i} | {ping['ticks_per_s']:.0f} | {bare['steps_per_s']:.0f} ({bare['steps_per_s'] / ping['ticks_per_s']:.2f}) | "
                     f"{rec['steps_per_s']:.0f} ({rec['steps_per_s'] / ping['ticks_per_s']:.2f}; "
                     f"{rec['steps_per_s'] / bare['steps_per_s']:.2f}) | {rec['messages'] / rec['wall_s']:.0f} | "
                     f"{ping3['ticks_per_s']:.0f} | {composed['steps_per_s']:.0f} "
                     f"({composed['steps_per_s'] / ping3['ticks_per_s']:.2f}; {composed['steps_per_s'] / ping['ticks_per_s']:.2f}; "
                     f"{composed['steps_per_s'] / bare['steps_per_s']:.2f}) |")
    lines += ["", "Where a step's time goes (no recorder, mean wall ms from the tick to each answer, per round): "
              + "; ".join(", ".join(f"{t} {ms:.2f}" for t, ms in bare.get("answer_ms", {}).items())
                          + f" (step {1e3 / bare['steps_per_s']:.2f})" for _, bare, *_ in rows), ""]
    print("\n".join(lines[-(rounds + 4):]), flush=True)


#: the other 17 topics a recorded run's bag lists (their types do not matter here: metadata.yaml's size does)
RUN_TOPICS = ("/clock", "/lcv/odom", "/lkv/accel", "/lcv/accel", "/lkv/cmd", "/lcv/cmd", "/lkv/perceived", "/lcv/perceived",
              "/run/status", "/run/markers", "/run/initial_conditions", "/observers/ready", "/lkv/driver_info",
              "/lcv/driver_info", "/lkv/driver_status", "/lcv/driver_status", "/sim_clock/status")


def bench_bag_writer(lines: list[str]) -> None:
    """The recorder's write path (CDR bytes into zstd-chunked MCAP with the flushes of a run, into a bag of a run's
    18 topics: metadata.yaml, rewritten at each flush, lists them all) against serialising the same messages alone,
    in messages/s."""
    import tempfile

    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    from sim_bridge.recording.bag_writer import BagWriter

    n = 50_000
    msgs = []
    for k in range(n):
        m = Odometry()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 50_000_000, 1_000_000_000)
        m.pose.pose.position.x = 0.7 * k
        msgs.append(m)
    t = time.perf_counter()
    raw = [serialize_message(m) for m in msgs]
    base = n / (time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as tmp:
        w = BagWriter(Path(tmp) / "bench")
        w.add_topic("/lkv/odom", "nav_msgs/msg/Odometry")
        for topic in RUN_TOPICS:
            w.add_topic(topic, "std_msgs/msg/String")
        t = time.perf_counter()
        for k, data in enumerate(raw):
            w.write("/lkv/odom", k * 50_000_000, data)
            if k % 140 == 139:  # a flush per simulated second of a run (7 step topics x 20 steps)
                w.flush()
        w.close()
        rate = n / (time.perf_counter() - t)
    lines += ["## Recorder write path (in-process, nav_msgs/Odometry)", "",
              "| job | messages/s | ratio to serialise alone |", "|---|---|---|",
              f"| serialize_message alone (baseline) | {base:.0f} | 1.0 |",
              f"| BagWriter.write with a flush per simulated second, 18 topics | {rate:.0f} | {rate / base:.2f} |", ""]
    print("\n".join(lines[-4:-1]), flush=True)


def bench_calibration(lines: list[str]) -> None:
    """A calibration of the LCV weights on the real interactions (2 candidates x 5 folds = 10 solves, none
    cached): wall time with 1 and with 2 solver processes, each solve cold (the baseline: the code before warm
    starts) and as `solve_many` does it (the first solve cold, the others from its solution)."""
    import argparse
    import tempfile
    from unittest import mock

    from sim_bridge.evaluation.calibration import calibrate
    from lane_change_cli.evaluation import _human_data
    from policy_tools.validation import fold_tpms

    a = argparse.Namespace(role="lcv", ngsim=[], commonroad=[], folds=5)
    cases, per, fold, shipped = _human_data(a)
    tpms = fold_tpms(per, fold, shipped)
    lines += ["## Calibration (LCV weights, real interactions, 2 candidates x 5 folds, nothing cached)", "",
              "| solver processes | starts | solves | wall s | solves per minute | ratio to 1 process, cold |",
              "|---|---|---|---|---|---|"]
    base = None
    for workers in (1, 2):
        for starts in ("cold", "warm"):
            with tempfile.TemporaryDirectory() as cache, contextlib.ExitStack() as stack:
                os.environ["LANE_CHANGE_CACHE"] = cache
                if starts == "cold":  # every solve from scratch, as before warm starts
                    stack.enter_context(mock.patch("policy_tools.zoo._starts", lambda jobs, paths, todo: (todo, {})))
                r = calibrate(cases, fold, "lcv", tpms, [1.0, 0.25], [0.05], workers, progress=False)
            base = base or r["wall_s"]
            lines.append(f"| {workers} | {starts} | {r['solves']} | {r['wall_s']:.0f} | "
                         f"{60 * r['solves'] / r['wall_s']:.1f} | {base / r['wall_s']:.2f} |")
            print(lines[-1], flush=True)
    lines.append("")


def _cluster(workers: int):
    import logging

    from distributed import LocalCluster

    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                        host="127.0.0.1", silence_logs=logging.WARNING)


def bench_dask(lines: list[str]) -> None:
    """The execution layer: evaluation runs per second on the local process pool and on a running Dask
    cluster of as many workers (same jobs, same results; the cluster's start-up timed apart), and sweep
    solves per minute with 1 and 2 Dask workers."""
    import tempfile

    import yaml

    from policy_tools.zoo import sweep
    from sim_bridge.evaluation.batch import run_batch

    pairs, conds, runs = [("sdp", "sdp"), ("idm", "gt")], ["nominal", "harsh"], 1000
    run_batch(pairs, ["nominal"], 4, 0, progress=False)  # policies resolved and compiled
    lines += ["## Execution layer: process pool vs Dask", "",
              "| job | runs (or solves) | wall s | per second (per minute) | ratio |", "|---|---|---|---|---|"]
    t = time.perf_counter()
    pool = run_batch(pairs, conds, runs, 0, workers=2, progress=False)
    t_pool = time.perf_counter() - t
    lines.append(f"| evaluation, process pool of 2 | {4 * runs} | {t_pool:.1f} | {4 * runs / t_pool:.0f} runs/s | 1.00 |")
    print(lines[-1], flush=True)
    t = time.perf_counter()
    with _cluster(2) as cluster:
        t_start = time.perf_counter() - t
        run_batch(pairs, ["nominal"], 20, 0, progress=False, scheduler=cluster.scheduler_address)  # workers load
        t = time.perf_counter()
        dask = run_batch(pairs, conds, runs, 0, progress=False, scheduler=cluster.scheduler_address)
        t_dask = time.perf_counter() - t
    same = all(a["final"] == b["final"] for k in pool for a, b in zip(pool[k], dask[k]))
    lines.append(f"| evaluation, Dask LocalCluster of 2 workers (started in {t_start:.1f} s, not counted) | {4 * runs} | "
                 f"{t_dask:.1f} | {4 * runs / t_dask:.0f} runs/s | {t_pool / t_dask:.2f} of the pool's throughput "
                 f"(results identical: {same}) |")
    print(lines[-1], flush=True)
    # solves: a sweep of 4 LKV characters on a 100k-state grid, nothing cached
    cfg = {"name": "lkv", "role": "lkv", "dt": 0.5, "gamma": 0.95,
           "grid": {"x_rel": [-30.0, 30.0, 16], "y_rel": [-0.5, 4.5, 6], "vx_rel": [-4.0, 4.0, 17],
                    "vy_rel": [-1.5, 1.5, 9], "v_int": [-6.0, 6.0, 7]}, "actions": {"ax": [-4.0, 4.0, 9]},
           "weights": {"alpha_safe_x": 0.01, "alpha_safe_y": 0.0625, "alpha_comf": 0.05, "alpha_int": 0.02, "alpha_agg": 0.0}}
    base = None
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d, _cluster(workers) as cluster:
            (Path(d) / "lkv.yaml").write_text(yaml.safe_dump(cfg))
            sweep(["lkv"], {"lkv": [0.03 + 0.01 * w for w in range(2 * workers)]}, {}, Path(d) / "warm",
                  cluster.scheduler_address, None, False, {"lkv": Path(d) / "lkv.yaml"})  # numba compiled on every worker
            t = time.perf_counter()
            sweep(["lkv"], {"lkv": [-0.02, -0.01, 0.01, 0.02]}, {}, Path(d) / "zoo", cluster.scheduler_address, None,
                  False, {"lkv": Path(d) / "lkv.yaml"})
            wall = time.perf_counter() - t
        base = base or wall
        lines.append(f"| sweep, Dask LocalCluster, {workers} worker(s) | 4 solves | {wall:.1f} | "
                     f"{4 * 60 / wall:.1f} solves/min | {base / wall:.2f} (to 1 worker) |")
        print(lines[-1], flush=True)
    lines.append("")


def _full_length_seed() -> int:
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import run_one

    return next(s for s in range(100) if run_one("idm", "gt", s, ScenarioConfig())["end_reason"] == "timeout")


def main(argv: list[str] | None = None) -> int:
    """Run every benchmark, or those named on the command line (e.g. ``ros bag_writer``)."""
    names = sys.argv[1:] if argv is None else argv
    lines = ["# Benchmarks", "", f"Measured {time.strftime('%Y-%m-%d')} on {os.cpu_count()} cores.", ""]
    for bench in (bench_default_solves, bench_baselines, bench_lookup, bench_evaluation, bench_calibration, bench_dask,
                  bench_ros, bench_bag_writer):
        if not names or bench.__name__.removeprefix("bench_") in names:
            bench(lines)
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
