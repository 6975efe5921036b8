"""Evaluation outputs: ``results.csv``, the paper-style ``table3.md`` and figures in the style of
Figs. 6-13 (trajectories and velocity profiles, jerk scatter with collision-rate bars, character sweeps)."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

COLUMNS = ("lkv", "lcv", "condition", "runs", "collisions", "collision_rate", "collision_ci_low", "collision_ci_high",
           "lkv_mean_speed", "lcv_mean_speed", "lkv_jerk_min", "lkv_jerk_max", "lcv_jerk_min", "lcv_jerk_max",
           "lkv_jerk_rms", "lcv_jerk_rms", "mean_distance", "lane_change_rate", "dt",
           "lkv_mean_speed_ci_low", "lkv_mean_speed_ci_high", "lcv_mean_speed_ci_low", "lcv_mean_speed_ci_high",
           "mean_distance_ci_low", "mean_distance_ci_high", "min_distance", "lane_change_time",
           "off_road_rate", "crossed_rate", "gap_median", "gap_p5", "thw_median", "thw_p5", "thw_under_0_5", "gap_ks", "thw_ks")

# the paper's Table III and Figs. 12-13 (collision rates in %, nominal unless noted)
PAPER = {
    ("sdp", "sdp"): {"speed": "10.86 / 11.56", "jerk_min": "-26.97 / -19.98", "jerk_max": "23.63 / 22.21",
                     "collision": "0", "distance": "21.09"},
    ("idm", "gt"): {"speed": "10.70 / 10.92", "jerk_min": "-50.75 / -100", "jerk_max": "51.34 / 100",
                    "collision": "61", "distance": "11.64"},
    ("idm", "sdp"): {"collision": "37.6 (harsh: +27.6)"},
    ("sdp", "gt"): {"collision": "6.6 (harsh: +15.3)"},
}


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def table3(rows: list[dict[str, Any]]) -> str:
    """Markdown in the layout of the paper's Table III, one column per pair and condition."""
    head = ["", *[f"{r['lkv'].upper()} / {r['lcv'].upper()} ({r['condition']})" for r in rows]]
    def f(v: float, d: int = 2) -> str:
        return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{d}f}"
    lines = [
        ["Average of velocity [m/s] (LKV / LCV)", *[f"{f(r['lkv_mean_speed'])} / {f(r['lcv_mean_speed'])}" for r in rows]],
        ["Minimum of longitudinal jerk [m/s³]", *[f"{f(r['lkv_jerk_min'])} / {f(r['lcv_jerk_min'])}" for r in rows]],
        ["Maximum of longitudinal jerk [m/s³]", *[f"{f(r['lkv_jerk_max'])} / {f(r['lcv_jerk_max'])}" for r in rows]],
        ["RMS longitudinal jerk [m/s³]", *[f"{f(r['lkv_jerk_rms'])} / {f(r['lcv_jerk_rms'])}" for r in rows]],
        ["Collision rate [%] (95 % CI)", *[f"{100 * r['collision_rate']:.1f} ({100 * r['collision_ci_low']:.1f}-"
                                           f"{100 * r['collision_ci_high']:.1f})" for r in rows]],
        ["Average of distance [m]", *[f(r["mean_distance"]) for r in rows]],
        ["Lane change completed [%]", *[f"{100 * r['lane_change_rate']:.1f}" for r in rows]],
        ["Gap at the lane-line crossing [m], median (p5)", *[f"{f(r['gap_median'], 1)} ({f(r['gap_p5'], 1)})" for r in rows]],
        ["Smallest time headway after it [s], median (p5)", *[f"{f(r['thw_median'])} ({f(r['thw_p5'])})" for r in rows]],
        ["Runs with that headway under 0.5 s [%]", *[f(100 * r["thw_under_0_5"], 1) for r in rows]],
        ["Runs", *[str(r["runs"]) for r in rows]],
    ]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(line) + " |" for line in lines]
    dt = rows[0]["dt"] if rows else 0
    out.append("")
    out.append(f"Jerk is the finite difference of the applied longitudinal acceleration at the simulation step "
               f"dt = {dt} s (its extremes scale with 1/dt).")
    return "\n".join(out) + "\n"


def write_summary(run: dict[str, Any], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "summary.json"
    clean = {k: v for k, v in run.items() if k != "trace"}
    path.write_text(json.dumps(clean, indent=2, sort_keys=True))
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(run: dict[str, Any], png: Path, title: str) -> None:
    """Figs. 6-9 style: (a) the two vehicles' paths over time, (b) velocity profiles."""
    plt = _plt()
    tr = run["trace"]
    t = tr["t"]
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 6))
    for role, c in (("lkv", "tab:blue"), ("lcv", "tab:red")):
        S = tr[role]
        a.plot(S["x"], S["y"], color=c, label=role.upper())
        for i in range(0, len(t), max(1, len(t) // 8)):
            a.plot(S["x"][i], S["y"][i], "s", color=c, ms=5)
            a.annotate(f"{t[i]:.0f}s", (S["x"][i], S["y"][i]), fontsize=7, color=c)
        b.plot(t, S["vx"] * 3.6, color=c, label=role.upper())
    a.axhline(1.75, color="gray", ls="--", lw=0.8)
    a.set_xlabel("X [m]")
    a.set_ylabel("Y [m]")
    a.legend()
    a.set_title(title)
    b.set_xlabel("time [s]")
    b.set_ylabel("velocity [km/h]")
    b.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_safety_comfort(rows: list[dict[str, Any]], jerks: dict[str, dict[str, np.ndarray]], png: Path) -> None:
    """Figs. 12-13 style: collision-rate bars per pair and condition, jerk samples with min/max lines."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    labels = [f"{r['lkv']}/{r['lcv']}\n{r['condition']}" for r in rows]
    a.bar(range(len(rows)), [100 * r["collision_rate"] for r in rows],
          yerr=[[max(0.0, 100 * (r["collision_rate"] - r["collision_ci_low"])) for r in rows],
                [max(0.0, 100 * (r["collision_ci_high"] - r["collision_rate"])) for r in rows]], capsize=3,
          color=["tab:gray" if r["condition"] == "harsh" else "tab:blue" for r in rows])
    a.set_xticks(range(len(rows)), labels, fontsize=8)
    a.set_ylabel("collision rate [%]")
    a.set_title("(a) safety")
    rng = np.random.default_rng(0)
    pos = 0
    ticks = []
    for key, roles in jerks.items():
        for role, vals in roles.items():
            x = pos + rng.uniform(-0.25, 0.25, len(vals))
            b.plot(x, vals, "o", ms=2, alpha=0.3, color="tab:blue" if role == "lkv" else "tab:red")
            if len(vals):
                b.hlines([vals.min(), vals.max()], pos - 0.35, pos + 0.35, color="k")
            ticks.append((pos, f"{key}\n{role.upper()}"))
            pos += 1
    b.set_xticks([p for p, _ in ticks], [s for _, s in ticks], fontsize=7)
    b.set_ylabel("per-run min / max longitudinal jerk [m/s³]")
    b.set_title(f"(b) comfort (nominal, dt = {rows[0]['dt']} s)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_human_likeness(runs: dict[str, list[dict[str, Any]]], human: dict[str, np.ndarray],
                        ks: dict[str, tuple[float, float]], png: Path) -> None:
    """Distributions (empirical CDFs) of the gap at the crossing and of the smallest post-crossing headway
    for each pair, over the NGSIM humans' (two-sample Kolmogorov-Smirnov statistic D in the legend)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in ((axes[0], "gap_at_crossing", "gap at the lane-line crossing [m]"),
                           (axes[1], "min_thw_after_crossing", "smallest time headway after the crossing [s]")):
        hk = "gap" if key == "gap_at_crossing" else "thw"
        h = np.sort(human[hk])
        ax.step(h, np.arange(1, len(h) + 1) / len(h), "k-", lw=2.5, where="post", label=f"NGSIM humans (n = {len(h)})")
        for i, (pair, rs) in enumerate(runs.items()):
            v = np.sort([r["metrics"][key] for r in rs if r["metrics"].get(key) is not None])
            if len(v):
                d = ks[pair][0 if hk == "gap" else 1]
                ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", lw=1.3, label=f"{pair} (D = {d:.2f})")
        if hk == "thw":
            ax.axvline(0.5, color="0.6", ls=":", lw=1)
        ax.set_xlabel(label)
        ax.set_ylabel("share of runs")
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Human-likeness of the merges (nominal runs)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def plot_sweep(curves: dict[float, dict[str, np.ndarray]], role: str, png: Path, weight: str) -> None:
    """Figs. 10-11 style: the swept vehicle's velocity profile for each character weight."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    cmap = plt.get_cmap("coolwarm")
    keys = sorted(curves)
    for n, w in enumerate(keys):
        c = curves[w]
        ax.plot(c["t"], c["v"] * 3.6, color=cmap(n / max(len(keys) - 1, 1)), label=f"{weight} = {w:g}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"{role.upper()} velocity [km/h]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


CHARACTER_METRICS = (("collision_rate", "collision rate [%]", 100.0), ("lkv_mean_speed", "LKV mean speed [m/s]", 1.0),
                     ("lcv_mean_speed", "LCV mean speed [m/s]", 1.0), ("lkv_jerk_rms", "LKV RMS jerk [m/s³]", 1.0),
                     ("lcv_jerk_rms", "LCV RMS jerk [m/s³]", 1.0), ("lane_change_rate", "lane change completed [%]", 100.0))


def _char_label(name: str) -> str:
    if not name.startswith("sdp"):  # a peer is its own character: its name and parameters
        return name
    arg = name.partition(":")[2]
    return arg.partition("@")[2] or Path(arg).stem if arg else "neutral"


def write_characters(rows: list[dict[str, Any]], lkv: list[str], lcv: list[str], out: Path) -> None:
    """The LKV-character x LCV-character matrix: characters.csv and, per condition, heat maps of collision
    rate, mean speeds, RMS jerk and lane-change rate (the paper's Figs. 10-11, both characters at once)."""
    keys = ["lkv", "lcv", "condition", "runs"] + [k for k, _, _ in CHARACTER_METRICS] + ["gap_median", "thw_median"]
    with open(out / "characters.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["lkv_character", "lcv_character", *keys], extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({"lkv_character": _char_label(r["lkv"]), "lcv_character": _char_label(r["lcv"]),
                        **{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}})
    plt = _plt()
    for cond in dict.fromkeys(r["condition"] for r in rows):
        by = {(r["lkv"], r["lcv"]): r for r in rows if r["condition"] == cond}
        fig, axes = plt.subplots(2, 3, figsize=(4 + 1.3 * len(lcv) * 3, 2 + 1.1 * len(lkv) * 2), squeeze=False)
        for ax, (key, title, scale) in zip(axes.ravel(), CHARACTER_METRICS):
            m = np.array([[by[a, b][key] * scale for b in lcv] for a in lkv], float)
            im = ax.imshow(m, cmap="viridis", aspect="auto")
            for i in range(len(lkv)):
                for j in range(len(lcv)):
                    ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="w" if m[i, j] < np.nanmean(m) else "k")
            ax.set_xticks(range(len(lcv)), [_char_label(b) for b in lcv], fontsize=7, rotation=30)
            ax.set_yticks(range(len(lkv)), [_char_label(a) for a in lkv], fontsize=7)
            ax.set_xlabel("LCV character")
            ax.set_ylabel("LKV character")
            ax.set_title(title, fontsize=9)
            fig.colorbar(im, ax=ax, shrink=0.8)
        fig.suptitle(f"LKV character x LCV character ({cond}, {rows[0]['runs']} runs each)")
        fig.tight_layout()
        fig.savefig(out / ("characters.png" if cond == "nominal" else f"characters_{cond}.png"), dpi=100)
        plt.close(fig)
