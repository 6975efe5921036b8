"""``policy-tools evaluate``: the paper's Table II test pairs over seeded Monte Carlo runs."""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.scenario import CONDITIONS, ScenarioConfig
from . import report
from .batch import LCV_CHOICES, LKV_CHOICES, aggregate, run_batch, run_one

DEFAULT_PAIRS = "idm/gt,idm/sdp,sdp/gt,sdp/sdp"


def parse_pairs(text: str) -> list[tuple[str, str]]:
    pairs = []
    for item in text.split(","):
        lkv, sep, lcv = item.strip().partition("/")
        if not sep:
            raise argparse.ArgumentTypeError(f"pair {item!r} is not LKV/LCV (e.g. sdp/gt)")
        if lkv.split(":")[0] not in LKV_CHOICES:
            raise argparse.ArgumentTypeError(f"pair {item!r}: the LKV must be one of {LKV_CHOICES} (human is not a batch option)")
        if lcv.split(":")[0] not in LCV_CHOICES:
            raise argparse.ArgumentTypeError(f"pair {item!r}: the LCV must be one of {LCV_CHOICES} (human is not a batch option)")
        pairs.append((lkv, lcv))
    return pairs


def parse_conditions(text: str) -> list[str]:
    out = [c.strip() for c in text.split(",")]
    bad = [c for c in out if c not in CONDITIONS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown condition(s) {bad}; choose from {CONDITIONS}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Run decision-maker pairs (LKV/LCV) over N seeded runs in nominal and harsh conditions and write "
                     "results.csv, table3.md and figures in the style of the paper's Figs. 6-13.")
    p.add_argument("--pairs", type=parse_pairs, default=parse_pairs(DEFAULT_PAIRS),
                   help=f"comma-separated LKV/LCV pairs; LKV in {LKV_CHOICES}, LCV in {LCV_CHOICES}; sdp may name a "
                        f"character or policy file (sdp:aggressive, sdp:/path/p.npz) (default {DEFAULT_PAIRS})")
    p.add_argument("--runs", type=int, default=1000, help="runs per pair and condition (default 1000)")
    p.add_argument("--conditions", type=parse_conditions, default=list(CONDITIONS),
                   help="comma-separated: nominal (perfect information) and/or harsh (near-collision starts, noisy sensing)")
    p.add_argument("--seed", type=int, default=0, help="first seed; run i uses seed + i for every pair (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--dt", type=float, default=ScenarioConfig.dt, help="simulation step, s (0.01-0.05; default 0.05)")
    p.add_argument("--decision-dt", type=float, default=ScenarioConfig.decision_dt,
                   help="decision period of every driver, s (a multiple of --dt; default 0.1)")
    p.add_argument("--vehicle-model", choices=("point_mass", "ks", "st"), default="point_mass",
                   help="vehicle dynamics: point_mass (eq. 5 exactly) or the single-track ks / st models")
    p.add_argument("--workers", type=int, default=0, help="worker processes (default: both cores)")
    p.add_argument("--no-figures", action="store_true", help="write the tables only")
    p.add_argument("--sweeps", action="store_true",
                   help="also run the alpha_agg / beta_agg character sweeps of Figs. 10-11 (solves extra policies)")


def run_evaluate(a: argparse.Namespace) -> int:
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    cfg = ScenarioConfig(dt=a.dt, decision_dt=a.decision_dt, vehicle_model=a.vehicle_model)
    t0 = time.perf_counter()
    results = run_batch(a.pairs, a.conditions, a.runs, a.seed, cfg, workers=a.workers or None)
    wall = time.perf_counter() - t0
    rows = [aggregate(lkv, lcv, cond, runs) for (lkv, lcv, cond), runs in results.items()]
    report.write_csv(rows, out / "results.csv")
    (out / "table3.md").write_text(report.table3(rows))
    (out / "timing.json").write_text(json.dumps({"runs": a.runs * len(rows), "wall_s": wall,
                                                 "runs_per_s": a.runs * len(rows) / wall}, indent=2))
    if a.runs == 1:
        for (lkv, lcv, cond), runs in results.items():
            name = f"{lkv}-{lcv}-{cond}-{a.seed}".replace(":", "_").replace("/", "_")
            report.write_summary(runs[0], out / "runs" / name)
    if not a.no_figures:
        _figures(a, results, rows, cfg, out)
    print(report.table3(rows))
    print(f"{a.runs * len(rows)} runs in {wall:.1f} s; wrote {out}/results.csv, {out}/table3.md")
    return 0


def _figures(a, results, rows, cfg: ScenarioConfig, out: Path) -> None:
    nominal = [r for r in rows if r["condition"] == "nominal"] or rows
    jerks = {}
    for (lkv, lcv, cond), runs in results.items():
        if cond == nominal[0]["condition"]:
            jerks[f"{lkv}/{lcv}"] = {role: np.array([v for r in runs for v in (r["metrics"][f"{role}_jerk_min"],
                                                                                 r["metrics"][f"{role}_jerk_max"])])
                                     for role in ("lkv", "lcv")}
    report.plot_safety_comfort(rows, jerks, out / "safety_comfort.png")
    # Figs. 6-9: the SDP vehicle against conservative and aggressive SDP opponents, one seed
    seed = a.seed
    for role, other in (("lkv", "lcv"), ("lcv", "lkv")):
        for character in ("conservative", "aggressive"):
            names = {role: "sdp", other: f"sdp:{character}"}
            run = run_one(names["lkv"], names["lcv"], seed, replace(cfg, condition="nominal"), keep_trace=True)
            report.plot_run(run, out / f"sdp_{role}_vs_{character}_{other}.png",
                            f"SDP {role.upper()} with a {character} {other.upper()} (seed {seed})")
    if a.sweeps:
        _sweeps(a, cfg, out)


def _sweeps(a, cfg: ScenarioConfig, out: Path) -> None:
    """Figs. 10-11: the swept vehicle's mean velocity profile over 50 seeds for each character weight."""
    from policy_tools.defaults import cache_dir, config_path, solve_to_policy, tpm_path
    from policy_tools.mdp import MDPConfig
    from policy_tools.tpm import TPM

    for role, weight in (("lkv", "alpha_agg"), ("lcv", "beta_agg")):
        curves = {}
        for w in (-0.02, -0.01, 0.0, 0.01, 0.02):
            path = cache_dir() / f"sweep-{role}-{weight}-{w:+.3f}.npz"
            if not path.is_file():
                c = MDPConfig.load(config_path(role)).with_weights(**{weight: w})
                solve_to_policy(c, TPM.load(tpm_path(role)), tpm_path(role), progress=False).save(path)
            names = {"lkv": "sdp", "lcv": "sdp", role: f"sdp:{path}"}
            runs = [run_one(names["lkv"], names["lcv"], s, replace(cfg, condition="nominal"), keep_trace=True)
                    for s in range(a.seed, a.seed + 50)]
            n = min(len(r["trace"]["t"]) for r in runs)
            curves[w] = {"t": runs[0]["trace"]["t"][:n],
                         "v": np.mean([r["trace"][role]["vx"][:n] - r["trace"][role]["vx"][0] for r in runs], axis=0)
                         + np.mean([r["trace"][role]["vx"][0] for r in runs])}
        report.plot_sweep(curves, role, out / f"sweep_{weight}.png", weight)
