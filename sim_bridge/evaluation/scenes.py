"""Closed loop on real scenes: both roles driven by models from where the people were, among the other
recorded vehicles (:mod:`sim_bridge.core.traffic`), scored against those people.

The run itself is :mod:`sim_bridge.core.scene_run`'s (shared with the ROS nodes).  ``constant`` is the null
model: no acceleration, and as the LCV the human's lateral path (after the recording, its last offset).

Scores per run, at the recording's sample times: the bumper gap at the LCV's crossing of the lane line
(centre at half the lane width) and the smallest time headway from then on
(:func:`sim_bridge.core.metrics.merge_headways`, the vehicles' real lengths; over as long after the crossing
as the people's window lasted after theirs), who is ahead at the end of that span, the
speed RMSE of each modelled vehicle against its human, collisions (at fault or not) and whether the lane
change was completed (the LCV within ``lane_tol`` of the target lane's centre for ``settle_s``).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..core import metrics, peers
from ..core.drivers import Command, Observation
from ..core.scene_run import (
    ROLES,
    Judge,
    SceneConfig,
    bodies,
    bounded,
    last_step,
    run_times,
    scene_dt,
    start_states,
    target_speeds,
)
from ..core.traffic import Background
from ..core.vehicle import PointMass, VehicleState
from .replay import ConstantVelocity

FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "yaw")

COLUMNS = ("scene", "group", "lkv", "lcv", "end_reason", "collision", "at_fault", "collided_with", "lane_change",
           "gap", "thw", "lcv_ahead", "human_gap", "human_thw", "human_lcv_ahead", "speed_rmse_lkv", "speed_rmse_lcv")
TRACE_COLUMNS = ("t", "vehicle", "x", "y", "vx", "vy", "length")


@dataclass
class SceneRun:
    """What happened in one closed-loop run of a scene: every step's states (``steps``: role -> field -> array), and
    the same at the scene's sample times (``lkv``, ``lcv``, ``others``), up to the run's end."""

    steps: dict[str, dict[str, np.ndarray]]
    lkv: dict[str, np.ndarray]
    lcv: dict[str, np.ndarray]
    others: dict[str, dict[str, np.ndarray]]  # vid -> t, x, y, vx, vy, length
    end_reason: str  # collision (at fault, or between the modelled vehicles) | off_road | end
    collided_with: str
    at_fault: bool
    lane_change: bool


def run_scene(scene, lkv_driver, lcv_driver, cfg: SceneConfig = SceneConfig()) -> SceneRun:
    """Both drivers on ``scene`` (a :class:`policy_tools.scenes.TrafficScene`) in closed loop."""
    width = scene.lane_width
    cars = {r: PointMass(s) for r, s in start_states(scene).items()}
    drivers = {"lkv": lkv_driver, "lcv": lcv_driver}
    v0 = target_speeds(scene)
    bg = Background(scene.others, scene_dt(scene), cfg.dt, cfg.background, width, window_samples=len(scene.t),
                    extend_s=cfg.extend_s)
    times = run_times(scene, cfg)
    n = last_step(scene, cfg)
    sample = {int(round(ti / cfg.dt)): i for i, ti in enumerate(times)}
    steps = {r: {f: [] for f in FIELDS} for r in ROLES}
    others: dict[str, dict[str, list[float]]] = {}
    for d in drivers.values():
        d.reset()
    peers.pair(drivers["lkv"], drivers["lcv"])
    cmd = {r: Command(0.0) for r in ROLES}
    judge = Judge(cfg, edges=scene.road_edges)
    for k in range(n + 1):
        t = k * cfg.dt
        mine = bodies(scene, {r: cars[r].state for r in ROLES})
        around = bg.bodies()
        for r in ROLES:
            for f in FIELDS:
                steps[r][f].append(getattr(cars[r].state, f))
        if k in sample:
            for b in around:
                o = others.setdefault(b.vid, {f: [] for f in ("t", "x", "y", "vx", "vy", "length")})
                for f, v in (("t", times[sample[k]]), ("x", b.state.x), ("y", b.state.y), ("vx", b.state.vx),
                             ("vy", b.state.vy), ("length", b.length)):
                    o[f].append(float(v))
        if judge.add(t, mine, around) or k == n:
            break
        if k % cfg.decision_every == 0:
            for r in ROLES:
                o = "lcv" if r == "lkv" else "lkv"
                c = drivers[r].decide(Observation(t, cars[r].state, cars[o].state, v0[r], width, 0.0))
                cmd[r] = bounded(c, r, mine, around, width, cfg)
        for r in ROLES:
            cars[r].step(cmd[r].ax, cmd[r].ay, cfg.dt)
        if isinstance(lcv_driver, ConstantVelocity):  # the null LCV keeps the human's lateral path
            after = t + cfg.dt > scene.t[-1]
            y = float(np.interp(t + cfg.dt, scene.t, scene.lcv.y))
            vy = 0.0 if after else float(np.interp(t + cfg.dt, scene.t, scene.lcv.vy))
            s = cars["lcv"].state
            cars["lcv"].state = VehicleState(s.x, y, s.vx, vy, s.ax, 0.0, math.atan2(vy, max(s.vx, 1e-6)))
        bg.step(list(mine.values()))
    full = {r: {f: np.array(v, float) for f, v in d.items()} for r, d in steps.items()}
    at = [k for k in sorted(sample) if k < len(full["lkv"]["x"])]
    sampled = {r: {f: v[at] for f, v in full[r].items() if f in ("x", "y", "vx", "vy")} for r in ROLES}
    return SceneRun(full, sampled["lkv"], sampled["lcv"],
                    {vid: {f: np.array(v, float) for f, v in o.items()} for vid, o in others.items()},
                    judge.end, judge.hit, judge.fault, judge.settled)


def human(scene) -> dict[str, Any]:
    """The people's own gap at their crossing, smallest headway after it, and who ended ahead."""
    lengths = (scene.lcv.length, scene.lkv.length)
    gap, thw = metrics.merge_headways(scene.lcv.x, scene.lcv.vx, scene.lkv.x, scene.lkv.vx, scene.i_cross, *lengths)
    return {"human_gap": gap, "human_thw": thw, "human_lcv_ahead": bool(scene.lcv.x[-1] >= scene.lkv.x[-1])}


def score(scene, run: SceneRun, lkv: str, lcv: str) -> dict[str, Any]:
    """One scenes.csv row."""
    lengths = (scene.lcv.length, scene.lkv.length)
    i = metrics.crossing_index(run.lcv["y"], scene.lane_width / 2)
    span = len(scene.t) - scene.i_cross  # the people's samples from their crossing to the window's end
    j = len(run.lcv["x"]) if i is None else min(i + span, len(run.lcv["x"]))
    cut = {r: {f: v[:j] for f, v in d.items()} for r, d in (("lkv", run.lkv), ("lcv", run.lcv))}
    gap, thw = ((metrics.merge_headways(cut["lcv"]["x"], cut["lcv"]["vx"], cut["lkv"]["x"], cut["lkv"]["vx"], i, *lengths))
                if i is not None else (math.nan, math.nan))
    m = min(len(run.lkv["x"]), len(scene.t))  # speeds against the people over their window
    rmse = {r: float(np.sqrt(np.mean((run_v[:m] - getattr(scene, r).vx[:m]) ** 2)))
            for r, run_v in (("lkv", run.lkv["vx"]), ("lcv", run.lcv["vx"]))}
    return {"scene": scene.key, "group": scene.group, "lkv": lkv, "lcv": lcv, "end_reason": run.end_reason,
            "collision": bool(run.collided_with), "at_fault": run.at_fault, "collided_with": run.collided_with,
            "lane_change": run.lane_change, "gap": gap, "thw": thw,
            "lcv_ahead": bool(cut["lcv"]["x"][-1] >= cut["lkv"]["x"][-1]), **human(scene),
            "speed_rmse_lkv": rmse["lkv"], "speed_rmse_lcv": rmse["lcv"]}


def write_rows(rows: list[dict[str, Any]], path: Path, columns=COLUMNS) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def write_trace(scene, run: SceneRun, path: Path, cfg: SceneConfig = SceneConfig()) -> None:
    """t, vehicle (lkv, lcv or the other's id), x, y, vx, vy, length in the scene's frame."""
    rows = []
    times = run_times(scene, cfg)
    for role, d in (("lkv", run.lkv), ("lcv", run.lcv)):
        length = getattr(scene, role).length
        rows += [{"t": float(times[i]), "vehicle": role, **{f: float(d[f][i]) for f in ("x", "y", "vx", "vy")},
                  "length": length} for i in range(len(d["x"]))]
    for vid, o in run.others.items():
        rows += [{"t": o["t"][i], "vehicle": vid, **{f: float(o[f][i]) for f in ("x", "y", "vx", "vy")},
                  "length": o["length"][i]} for i in range(len(o["t"]))]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_rows(sorted(rows, key=lambda r: r["t"]), path, TRACE_COLUMNS)


def trace_folder(lkv: str, lcv: str) -> str:
    """``<lkv>-<lcv>`` with a policy path's separators made safe for one folder name."""
    return f"{lkv}-{lcv}".replace("/", "_").replace(":", "_")


#: a factory of the driver of one role for the scenes of one fold
DriverFor = Callable[[int], Any]


def evaluate_scenes(scenes, folds: np.ndarray, pairs: dict[tuple[str, str], tuple[DriverFor, DriverFor]],
                    cfg: SceneConfig = SceneConfig(), traces: Path | None = None, progress: bool = True) -> list[dict]:
    """Every pair on every scene; ``traces``: write each run's trace under ``traces/<lkv>-<lcv>/<n>.csv``."""
    from tqdm import tqdm

    rows = []
    bar = tqdm(total=len(pairs) * len(scenes), desc="scenes", unit="run", disable=not progress)
    for (lkv, lcv), (make_lkv, make_lcv) in pairs.items():
        for n, (scene, f) in enumerate(zip(scenes, folds)):
            run = run_scene(scene, make_lkv(int(f)), make_lcv(int(f)), cfg)
            rows.append(score(scene, run, lkv, lcv))
            if traces is not None:
                write_trace(scene, run, traces / trace_folder(lkv, lcv) / f"{n}.csv", cfg)
            bar.update()
    bar.close()
    return rows


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per pair: KS D of gap and headway against the people, yield-or-go agreement, collisions, completions."""
    from scipy.stats import ks_2samp

    out = []
    for pair in dict.fromkeys((r["lkv"], r["lcv"]) for r in rows):
        R = [r for r in rows if (r["lkv"], r["lcv"]) == pair]
        n = len(R)
        s: dict[str, Any] = {"lkv": pair[0], "lcv": pair[1], "n": n}
        for k in ("gap", "thw"):
            v = np.array([r[k] for r in R], float)
            v = v[np.isfinite(v)]
            h = np.array([r[f"human_{k}"] for r in R], float)
            s[f"{k}_ks"] = float(ks_2samp(v, h).statistic) if len(v) else math.nan
            s[f"{k}_median"] = float(np.median(v)) if len(v) else math.nan
        for k, test in (("agree", lambda r: r["lcv_ahead"] == r["human_lcv_ahead"]), ("lane_change", lambda r: r["lane_change"]),
                        ("at_fault", lambda r: r["collision"] and r["at_fault"]),
                        ("not_at_fault", lambda r: r["collision"] and not r["at_fault"])):
            c = sum(1 for r in R if test(r))
            s[k] = (c / n, *metrics.wilson_interval(c, n))
        s["speed_rmse_lkv"] = metrics.mean_ci(np.array([r["speed_rmse_lkv"] for r in R]))
        s["speed_rmse_lcv"] = metrics.mean_ci(np.array([r["speed_rmse_lcv"] for r in R]))
        out.append(s)
    return out


def markdown(summ: list[dict[str, Any]], rows: list[dict[str, Any]], note: str) -> str:
    pct = lambda t: f"{100 * t[0]:.0f} % ({100 * t[1]:.0f}-{100 * t[2]:.0f})"  # noqa: E731
    n = summ[0]["n"] if summ else 0
    first = [r for r in rows if (r["lkv"], r["lcv"]) == (summ[0]["lkv"], summ[0]["lcv"])] if summ else []
    lines = [f"# Closed loop on {n} real scenes", "", note, "",
             "| LKV/LCV | gap KS D | headway KS D | gap median [m] | min headway median [s] | same yield/go as the "
             "people | collisions at fault | collisions not at fault | lane changes completed | speed RMSE LKV / LCV "
             "[m/s] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summ:
        lines.append(f"| {s['lkv']}/{s['lcv']} | {s['gap_ks']:.2f} | {s['thw_ks']:.2f} | {s['gap_median']:.1f} | "
                     f"{s['thw_median']:.2f} | {pct(s['agree'])} | {pct(s['at_fault'])} | {pct(s['not_at_fault'])} | "
                     f"{pct(s['lane_change'])} | {s['speed_rmse_lkv'][0]:.2f} / {s['speed_rmse_lcv'][0]:.2f} |")
    if first:
        g = np.array([r["human_gap"] for r in first])
        h = np.array([r["human_thw"] for r in first])
        lines += ["", f"The people on these scenes: gap at the crossing median {np.median(g):.1f} m, smallest headway "
                  f"after it median {np.median(h):.2f} s, the LCV ended ahead in "
                  f"{100 * np.mean([r['human_lcv_ahead'] for r in first]):.0f} %.  KS D: two-sample Kolmogorov-Smirnov "
                  "statistic against the people's values on the same scenes (runs whose LCV never crossed have no gap "
                  "and are left out of it); rates with 95 % Wilson intervals."]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], png: Path) -> None:
    """Empirical distributions of gap and headway per pair, beside the people's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    pairs = list(dict.fromkeys((r["lkv"], r["lcv"]) for r in rows))
    for ax, k, unit in ((axes[0], "gap", "m"), (axes[1], "thw", "s")):
        first = [r for r in rows if (r["lkv"], r["lcv"]) == pairs[0]]
        h = np.sort([r[f"human_{k}"] for r in first])
        ax.step(h, np.arange(1, len(h) + 1) / len(h), "k-", lw=2.5, where="post", label="people")
        for p in pairs:
            v = np.sort([r[k] for r in rows if (r["lkv"], r["lcv"]) == p and np.isfinite(r[k])])
            if len(v):
                ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", lw=1.3, label=f"{p[0]}/{p[1]}")
        ax.set_xlabel({"gap": "gap at the crossing", "thw": "smallest time headway after it"}[k] + f" [{unit}]")
        ax.set_ylabel("fraction of scenes")
    axes[0].legend(fontsize=8)
    fig.suptitle("Closed loop on real scenes: the models' merges against the people's")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
