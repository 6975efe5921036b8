"""Human-likeness replay: a model drives one vehicle of a real NGSIM interaction from its recorded start
while the other vehicle follows its recording; the model is scored against what the human did.

Frame: the interaction's target-lane frame (x along the lane, y to its left, mirrored so that the LCV
comes from +y, the simulator's convention), x shifted so that the LKV starts at 0.  The driven vehicle is
a point mass (eq. 5) stepped at 0.05 s with a decision every 0.1 s, as in the evaluation; its target
speed is its recorded initial speed (the paper sets the target to the initial speed).  The recorded
vehicle is interpolated linearly between its samples.  Models:

* ``constant``: constant velocity (the null model); as the LCV it keeps the human's lateral path;
* ``idm`` (LKV) and ``gt`` (LCV): the project's baselines;
* the peers ``sumo:lc2013``, ``sumo:sl2015``, ``highway:idm`` (LKV), ``highway:mobil`` (LCV), run by their
  libraries (:mod:`sim_bridge.core.peers`);
* ``sdp[:character]``: the SDP policy; with ``folds`` the policy of each fold is solved against a TPM
  built from the other folds only, so no interaction is scored by a policy whose opponent model saw
  it; ``sdp:FILE.npz`` uses that policy as it is.

Scores per interaction (at the recording's sample times): RMSE of the driven vehicle's speed and of its
longitudinal position over the interaction, the bumper gap and the smallest time headway from the
human's lane-line crossing on (:func:`sim_bridge.core.metrics.merge_headways`, with the vehicles' real
lengths), and who ends up ahead (yield or go) against the human's outcome.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from ..core import metrics
from ..core.drivers import Command, GtDriver, IdmDriver, Observation, SdpDriver
from ..core.peers import PEERS, is_peer, make_peer
from ..core.vehicle import PointMass, VehicleState

SIM_DT = 0.05
DECISION_DT = 0.1
LANE_WIDTH = 3.5
FIELDS = ("x", "y", "vx", "vy")


@dataclass(frozen=True)
class Case:
    """One real interaction, ready to replay."""

    key: str  # "<file>:<LCV id>@<crossing time>s"
    group: int  # the file group (files sharing traffic)
    t: np.ndarray  # s from the window's start
    lcv: dict[str, np.ndarray]
    lkv: dict[str, np.ndarray]
    lengths: tuple[float, float]  # (LCV, LKV) m
    i_cross: int  # the human LCV's first sample in the target lane

    def vehicle(self, role: str) -> dict[str, np.ndarray]:
        return self.lkv if role == "lkv" else self.lcv

    def human(self) -> dict[str, float]:
        gap, thw = metrics.merge_headways(self.lcv["x"], self.lcv["vx"], self.lkv["x"], self.lkv["vx"], self.i_cross,
                                          *self.lengths)
        return {"gap": gap, "thw": thw, "lcv_ahead": bool(self.lcv["x"][-1] >= self.lkv["x"][-1])}


def cases_from(interactions: Iterable, groups: Iterable[int], root: Path | None = None) -> list[Case]:
    out = []
    for it, g in zip(interactions, groups):
        m = it.side
        x0 = it.lkv.x[0]
        kin = [{"x": k.x - x0, "y": m * k.y, "vx": k.vx, "vy": m * k.vy} for k in (it.lcv, it.lkv)]
        src = Path(it.source)
        name = str(src.relative_to(root)) if root and src.is_relative_to(root) else src.name
        out.append(Case(f"{name}:{it.lcv_id}@{it.t_cross:.1f}s", int(g), it.lcv.t - it.lcv.t[0], kin[0], kin[1],
                        tuple(float(v) for v in it.lengths), int(np.argmin(np.abs(it.lcv.t - it.t_cross)))))
    return out


class ConstantVelocity:
    """The null model: no acceleration (as the LCV, the lateral path is the human's)."""

    name = "constant"

    def __init__(self, role: str) -> None:
        self.role = role

    def reset(self) -> None:
        pass

    def decide(self, obs: Observation) -> Command:
        return Command(0.0)


def _at(track: dict[str, np.ndarray], t: np.ndarray, tq: float) -> VehicleState:
    x, y, vx, vy = (float(np.interp(tq, t, track[f])) for f in FIELDS)
    return VehicleState(x, y, vx, vy, yaw=math.atan2(vy, max(vx, 1e-6)))


def drive(case: Case, role: str, driver) -> dict[str, np.ndarray]:
    """The driven vehicle's x, y, vx, vy at the recording's sample times."""
    ego_h, opp = case.vehicle(role), case.vehicle("lcv" if role == "lkv" else "lkv")
    recorded_lateral = role == "lcv" and isinstance(driver, ConstantVelocity)
    vy0 = float(ego_h["vy"][0]) if role == "lcv" else 0.0
    car = PointMass(VehicleState(float(ego_h["x"][0]), float(ego_h["y"][0]), float(ego_h["vx"][0]), vy0))
    v0 = float(ego_h["vx"][0])
    every = int(round(DECISION_DT / SIM_DT))
    n = int(round(case.t[-1] / SIM_DT))
    sample = {int(round(ti / SIM_DT)): i for i, ti in enumerate(case.t)}
    out = {f: np.zeros(len(case.t)) for f in FIELDS}
    driver.reset()
    cmd = Command(0.0)
    for k in range(n + 1):
        s = car.state
        if k in sample:
            for f in FIELDS:
                out[f][sample[k]] = getattr(s, f)
        if k == n:
            break
        tk = k * SIM_DT
        if k % every == 0:
            cmd = driver.decide(Observation(tk, s, _at(opp, case.t, tk), v0, LANE_WIDTH, 0.0))
        car.step(cmd.ax, cmd.ay, SIM_DT)
        if recorded_lateral:
            h = _at(ego_h, case.t, tk + SIM_DT)
            car.state = VehicleState(car.state.x, h.y, car.state.vx, h.vy, car.state.ax, 0.0, car.state.yaw)
    return out


def score(case: Case, role: str, traj: dict[str, np.ndarray]) -> dict[str, Any]:
    """One replay.csv row (without the model's name)."""
    h = case.vehicle(role)
    lcv, lkv = (traj, case.lkv) if role == "lcv" else (case.lcv, traj)
    gap, thw = metrics.merge_headways(lcv["x"], lcv["vx"], lkv["x"], lkv["vx"], case.i_cross, *case.lengths)
    hum = case.human()
    ahead = bool(lcv["x"][-1] >= lkv["x"][-1])
    row = {"interaction": case.key, "group": case.group, "role": role,
           "rmse_x": float(np.sqrt(np.mean((traj["x"] - h["x"]) ** 2))),
           "rmse_v": float(np.sqrt(np.mean((traj["vx"] - h["vx"]) ** 2))),
           "gap": gap, "gap_human": hum["gap"], "thw": thw, "thw_human": hum["thw"],
           "lcv_ahead": ahead, "lcv_ahead_human": hum["lcv_ahead"], "agree": ahead == hum["lcv_ahead"],
           "duration": float(case.t[-1])}
    if role == "lcv":
        row["lcv_crossed"] = metrics.crossing_index(traj["y"], LANE_WIDTH / 2) is not None
    return row


#: a factory of the driver for the interactions of one fold
DriverFor = Callable[[int], Any]


def baseline(role: str, name: str) -> DriverFor:
    """A driver that is not an SDP policy: constant velocity, the IDM (LKV), GT (LCV) or a peer."""
    if is_peer(name):
        make_peer(role, name, DECISION_DT)  # a bad name or a missing library fails now
        return lambda fold: make_peer(role, name, DECISION_DT)
    if name == "constant":
        return lambda fold: ConstantVelocity(role)
    if name == "idm" and role == "lkv":
        return lambda fold: IdmDriver(role="lkv")
    if name == "gt" and role == "lcv":
        return lambda fold: GtDriver(role="lcv")
    raise ValueError(f"--driver {name}: not a model of the {role.upper()} "
                     f"(choose constant, {'idm' if role == 'lkv' else 'gt'}, sdp[:character|:FILE] or a peer: "
                     f"{', '.join(p for p, roles in PEERS.items() if role in roles)})")


def sdp(role: str, policies: dict[int, Any]) -> DriverFor:
    """SDP drivers from one policy per fold (``policies[-1]``: the one policy for every fold)."""
    def make(fold: int):
        pol = policies.get(fold, policies.get(-1))
        pol.lookup = "linear"
        return SdpDriver(pol, role)
    return make


def replay_all(cases: list[Case], folds: np.ndarray, role: str, models: dict[str, DriverFor]) -> list[dict[str, Any]]:
    rows = []
    for name, make in models.items():
        for case, f in zip(cases, folds):
            rows.append({"model": name, "fold": int(f), **score(case, role, drive(case, role, make(int(f))))})
    return rows


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per model: means with 95 % CIs of the errors, medians of gap and headway, agreement rate."""
    out = []
    for name in dict.fromkeys(r["model"] for r in rows):
        R = [r for r in rows if r["model"] == name]
        col = lambda k: np.array([r[k] for r in R], float)  # noqa: E731
        s: dict[str, Any] = {"model": name, "n": len(R)}
        for k, v in (("rmse_x", col("rmse_x")), ("rmse_v", col("rmse_v")),
                     ("gap_error", np.abs(col("gap") - col("gap_human"))),
                     ("thw_error", np.abs(col("thw") - col("thw_human")))):
            s[k] = metrics.mean_ci(v)
        s["gap_median"] = float(np.median(col("gap")))
        s["thw_median"] = float(np.median(col("thw")))
        k = int(sum(r["agree"] for r in R))
        s["agree"] = (k / len(R), *metrics.wilson_interval(k, len(R)))
        if "lcv_crossed" in R[0]:
            s["crossed"] = sum(r["lcv_crossed"] for r in R) / len(R)
        out.append(s)
    return out


def summary_markdown(summ: list[dict[str, Any]], rows: list[dict[str, Any]], role: str, note: str) -> str:
    hum = [r for r in rows if r["model"] == summ[0]["model"]]
    lines = [f"# Replay of {len(hum)} real interactions: models driving the {role.upper()}", "", note, "",
             "| model | position RMSE [m] | speed RMSE [m/s] | gap error at the crossing [m] | "
             "headway error [s] | gap median [m] | min headway median [s] | same yield/go as the human |"
             + (" LCV crossed the line |" if role == "lcv" else ""),
             "|---|---|---|---|---|---|---|---|" + ("---|" if role == "lcv" else "")]
    ci = lambda t, d=2: f"{t[0]:.{d}f} ({t[1]:.{d}f}-{t[2]:.{d}f})"  # noqa: E731
    for s in summ:
        a = s["agree"]
        line = (f"| {s['model']} | {ci(s['rmse_x'])} | {ci(s['rmse_v'])} | {ci(s['gap_error'])} | {ci(s['thw_error'])} | "
                f"{s['gap_median']:.1f} | {s['thw_median']:.2f} | {100 * a[0]:.0f} % ({100 * a[1]:.0f}-{100 * a[2]:.0f}) |")
        if role == "lcv":
            line += f" {100 * s['crossed']:.0f} % |"
        lines.append(line)
    g = np.array([r["gap_human"] for r in hum])
    h = np.array([r["thw_human"] for r in hum])
    lines += ["", f"The humans: gap at the crossing median {np.median(g):.1f} m, smallest headway after it median "
              f"{np.median(h):.2f} s; the LCV ended ahead in {100 * np.mean([r['lcv_ahead_human'] for r in hum]):.0f} % "
              "of the interactions.  Means with 95 % confidence intervals (normal for errors, Wilson for rates)."]
    return "\n".join(lines) + "\n"


def plot_cases(cases: list[Case], role: str, trajectories: dict[str, list[dict[str, np.ndarray]]], png: Path,
               n: int = 4) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pick = np.linspace(0, len(cases) - 1, min(n, len(cases))).round().astype(int)
    fig, axes = plt.subplots(2, len(pick), figsize=(4 * len(pick), 6), squeeze=False)
    for col, i in enumerate(pick):
        c = cases[i]
        h = c.vehicle(role)
        other = c.vehicle("lcv" if role == "lkv" else "lkv")
        sign = 1 if role == "lkv" else -1  # X_rel = X_LCV - X_LKV
        ax_v, ax_x = axes[0, col], axes[1, col]
        ax_v.plot(c.t, h["vx"], "k-", lw=2.5, label="human")
        ax_x.plot(c.t, sign * (other["x"] - h["x"]), "k-", lw=2.5, label="human")
        for name, trajs in trajectories.items():
            tr = trajs[i]
            ax_v.plot(c.t, tr["vx"], lw=1.2, label=name)
            ax_x.plot(c.t, sign * (other["x"] - tr["x"]), lw=1.2, label=name)
        for a in (ax_v, ax_x):
            a.axvline(c.t[c.i_cross], color="0.6", ls=":", lw=1)
        ax_v.set_title(c.key.rsplit("/", 1)[-1], fontsize=7)
        ax_v.set_ylabel(f"{role.upper()} speed [m/s]")
        ax_x.set_ylabel("X_rel = X_LCV - X_LKV [m]")
        ax_x.set_xlabel("t [s] (dotted: the human's crossing)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Replay: models drive the {role.upper()}, the other vehicle is the recorded human")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
