"""``policy-tools evaluate``, ``replay`` and ``calibrate``: the decision-makers in batch, on the paper's Table I
starts and against real drivers."""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from policy_tools.checks import check_out_folder
from policy_tools.defaults import load_human_reference
from policy_tools.execution import SCHEDULER_HELP
from policy_tools.values import COUNT, SEED, Range, option, option_list, unique
from sim_bridge.core.peers import is_peer
from sim_bridge.core.peers.params import parse_params
from sim_bridge.core.scenario import CONDITIONS, ScenarioConfig, check_steps
from sim_bridge.evaluation import report
from sim_bridge.evaluation.batch import LCV_CHOICES, LKV_CHOICES, aggregate, check_runs, run_batch, run_one

from . import scenes as scene_options
from .common import add_sources, sdp_policies, sources_of

DEFAULT_PAIRS = "idm/gt,idm/sdp,sdp/gt,sdp/sdp"
LKV_NAMES = (*LKV_CHOICES, "constant")  # constant: on real scenes only
LCV_NAMES = (*LCV_CHOICES, "constant")
WORKERS = Range(1, 1024, integer=True)


def kind(name: str) -> str:
    """What a driver name is, without its argument: ``sdp:aggressive`` -> sdp, ``sumo:lc2013@tau=1`` -> sumo:lc2013."""
    return parse_params(name)[0] if is_peer(name) else name.split(":")[0]


def _split_pair(item: str) -> tuple[str, str] | None:
    """LKV/LCV, where either may be a path (sdp:/p/x.npz, sdp:zoo/dir@alpha_agg=0): the split is at the
    first '/' whose right side starts with an LCV decision-maker."""
    for i, ch in enumerate(item):
        if ch == "/" and kind(item[i + 1:]) in LCV_NAMES and kind(item[:i]) in LKV_NAMES:
            return item[:i], item[i + 1:]
    return None


def parse_pairs(text: str) -> list[tuple[str, str]]:
    """LKV/LCV pairs, each once (a pair given twice would run the same seeds twice and count them twice)."""
    pairs = []
    for item in text.split(","):
        split = _split_pair(item.strip())
        if split is None:
            raise argparse.ArgumentTypeError(f"pair {item!r} is not LKV/LCV with LKV in {LKV_CHOICES} and LCV in "
                                             f"{LCV_CHOICES} (e.g. sdp/gt)")
        if split in pairs:
            raise argparse.ArgumentTypeError(f"pair {item.strip()!r} is given twice (its runs would count twice)")
        pairs.append(split)
    return pairs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Run decision-maker pairs (LKV/LCV) over N seeded runs in nominal and harsh conditions and write "
                     "results.csv, table3.md and figures in the style of the paper's Figs. 6-13.")
    p.add_argument("--pairs", type=parse_pairs, default=None,
                   help=f"comma-separated LKV/LCV pairs; LKV in {LKV_CHOICES}, LCV in {LCV_CHOICES}; sdp may name a "
                        f"character or policy file (sdp:aggressive, sdp:/path/p.npz); a peer (sumo:..., highway:...) "
                        f"takes its library's parameters as @key=value (sumo:lc2013@tau=1.2) (default {DEFAULT_PAIRS})")
    p.add_argument("--runs", type=option(COUNT), default=None, help="runs per pair and condition, >= 1 (default 1000)")
    p.add_argument("--conditions", type=option_list(known=CONDITIONS), default=None,
                   help="comma-separated, each once: nominal (perfect information) and/or harsh (near-collision "
                        "starts, noisy sensing)")
    p.add_argument("--seed", type=option(SEED), default=0,
                   help="first seed, an integer in [0, 2^32 - 1]; run i uses seed + i for every pair (default 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    p.add_argument("--dt", type=option(Range(0.01, 0.05)), default=ScenarioConfig.dt,
                   help="simulation step, s, in [0.01, 0.05] (default 0.05)")
    p.add_argument("--decision-dt", type=option(Range(0.0, 10.0, lo_open=True)), default=ScenarioConfig.decision_dt,
                   help="decision period of every driver, s (a multiple of --dt; default 0.1)")
    p.add_argument("--vehicle-model", choices=("point_mass", "ks", "st"), default="point_mass",
                   help="vehicle dynamics: point_mass (eq. 5 exactly) or the single-track ks / st models")
    p.add_argument("--workers", type=option(WORKERS), default=None, help="worker processes, >= 1 (default: both cores)")
    p.add_argument("--no-tracker", action="store_true",
                   help="harsh runs: drivers act on the raw noisy measurements instead of the Kalman tracker's estimate")
    p.add_argument("--no-figures", action="store_true", help="write the tables only")
    p.add_argument("--sweeps", action="store_true",
                   help="also run the alpha_agg / beta_agg character sweeps of Figs. 10-11 (solves extra policies)")
    p.add_argument("--scheduler", default=None, help=SCHEDULER_HELP)
    p.add_argument("--lkv-characters", default="", metavar="LIST",
                   help="character study: SDP LKV characters (conservative, neutral, aggressive, ZOO@alpha_agg=V, a "
                        "policy file), comma-separated, each once; with --lcv-characters every combination runs (SDP vs "
                        "SDP) and characters.csv / characters.png give the matrix (not with --pairs)")
    p.add_argument("--lcv-characters", default="", metavar="LIST", help="character study: SDP LCV characters (see above)")
    scene_options.add_evaluate_arguments(p)


def run_evaluate(a: argparse.Namespace) -> int:
    check_steps(a.dt, a.decision_dt, ("--dt", "--decision-dt"))
    if a.scenes:
        given = [o for o, v in (("--runs", a.runs), ("--conditions", a.conditions), ("--lkv-characters", a.lkv_characters),
                                ("--lcv-characters", a.lcv_characters), ("--sweeps", a.sweeps)) if v]
        if given:
            raise ValueError(f"--scenes runs each pair once per real scene; {', '.join(given)} belong to the Table I "
                             "evaluation (run it without --scenes)")
        return scene_options.run_scene_evaluation(a, a.pairs or parse_pairs(scene_options.DEFAULT_SCENE_PAIRS))
    given = [o for o, v in (("--ngsim", a.ngsim), ("--commonroad", a.commonroad), ("--keep-traces", a.keep_traces),
                            ("--no-safe-distance", a.no_safe_distance), ("--background", a.background != "log")) if v]
    if given:
        raise ValueError(f"{', '.join(given)}: options of --scenes (real scenes); give --scenes, or leave them out")
    a.runs = 1000 if a.runs is None else a.runs
    a.conditions = list(CONDITIONS) if a.conditions is None else a.conditions
    cfg = ScenarioConfig(dt=a.dt, decision_dt=a.decision_dt, vehicle_model=a.vehicle_model, tracker=not a.no_tracker)
    study = _character_pairs(a)
    if study and a.pairs is not None:  # a study is its own set of pairs: refused, rather than one dropped
        raise ValueError("--lkv-characters / --lcv-characters run every SDP/SDP combination of the characters; they do "
                         "not combine with --pairs (run the pairs in an evaluation of their own)")
    pairs = study[0] if study else (a.pairs or parse_pairs(DEFAULT_PAIRS))
    scene_options.scene_pairs_ok(pairs)
    check_runs(len(pairs), len(a.conditions), a.runs, "--runs")
    out: Path = check_out_folder(a.out)
    t0 = time.perf_counter()
    results = run_batch(pairs, a.conditions, a.runs, a.seed, cfg, workers=a.workers, scheduler=a.scheduler)
    wall = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    rows = [aggregate(lkv, lcv, cond, runs) for (lkv, lcv, cond), runs in results.items()]
    ks = human_ks(results, rows)
    report.write_csv(rows, out / "results.csv")
    (out / "table3.md").write_text(report.table3(rows))
    (out / "timing.json").write_text(json.dumps({"runs": a.runs * len(rows), "wall_s": wall,
                                                 "runs_per_s": a.runs * len(rows) / wall}, indent=2))
    if a.runs == 1:
        for (lkv, lcv, cond), runs in results.items():
            name = f"{lkv}-{lcv}-{cond}-{a.seed}".replace(":", "_").replace("/", "_")
            report.write_summary(runs[0], out / "runs" / name)
    if study:
        report.write_characters(rows, *study[1:], out)
    if not a.no_figures and not study:
        _figures(a, results, rows, cfg, out)
        nominal = {f"{lkv}/{lcv}": runs for (lkv, lcv, cond), runs in results.items() if cond == "nominal"}
        if nominal:
            report.plot_human_likeness(nominal, load_human_reference(), ks, out / "human_likeness.png")
    print(report.table3(rows))
    print(f"{a.runs * len(rows)} runs in {wall:.1f} s; wrote {out}/results.csv, {out}/table3.md")
    return 0


def _character_pairs(a: argparse.Namespace):
    """(pairs, LKV characters, LCV characters) of a character study, or None: SDP characters, and peers (a peer
    name, with its parameters, is a character of its own: sumo:lc2013@lcCooperative=0)."""
    if not (a.lkv_characters or a.lcv_characters):
        return None
    def names(text: str, option: str) -> list[str]:
        out: list[str] = []
        for c in (c.strip() for c in (text or "neutral").split(",")):
            if out and "=" in c and "@" not in c:  # the next key of a selector (ZOO@a=1,b=2)
                out[-1] += "," + c
            elif c:
                out.append(c)
        return ["sdp" if c == "neutral" else c if is_peer(c) else f"sdp:{c}" for c in unique(out, option)]
    lkv, lcv = names(a.lkv_characters, "--lkv-characters"), names(a.lcv_characters, "--lcv-characters")
    return [(x, y) for x in lkv for y in lcv], lkv, lcv


def human_ks(results, rows) -> dict[str, tuple[float, float]]:
    """Two-sample Kolmogorov-Smirnov statistics of each pair's gaps and headways against the NGSIM
    humans' (set in ``rows`` as gap_ks / thw_ks); returns them per nominal pair."""
    from scipy.stats import ks_2samp

    human = load_human_reference()
    out = {}
    for row, ((lkv, lcv, cond), runs) in zip(rows, results.items()):
        d = []
        for key, hk in (("gap_at_crossing", "gap"), ("min_thw_after_crossing", "thw")):
            v = [r["metrics"][key] for r in runs if r["metrics"].get(key) is not None]
            d.append(float(ks_2samp(v, human[hk]).statistic) if v else float("nan"))
        row["gap_ks"], row["thw_ks"] = d
        if cond == "nominal":
            out[f"{lkv}/{lcv}"] = (d[0], d[1])
    return out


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
    from policy_tools.defaults import config_path, tpm_path
    from policy_tools.policies import cached_policy
    from policy_tools.mdp import MDPConfig
    from policy_tools.tpm import TPM

    for role, weight in (("lkv", "alpha_agg"), ("lcv", "beta_agg")):
        curves = {}
        for w in (-0.02, -0.01, 0.0, 0.01, 0.02):
            c = MDPConfig.load(config_path(role)).with_weights(**{weight: w})
            path = cached_policy(c, TPM.load(tpm_path(role)))  # the same files as a policy-tools sweep's
            names = {"lkv": "sdp", "lcv": "sdp", role: f"sdp:{path}"}
            runs = [run_one(names["lkv"], names["lcv"], s, replace(cfg, condition="nominal"), keep_trace=True)
                    for s in range(a.seed, a.seed + 50)]
            n = min(len(r["trace"]["t"]) for r in runs)
            curves[w] = {"t": runs[0]["trace"]["t"][:n],
                         "v": np.mean([r["trace"][role]["vx"][:n] - r["trace"][role]["vx"][0] for r in runs], axis=0)
                         + np.mean([r["trace"][role]["vx"][0] for r in runs])}
        report.plot_sweep(curves, role, out / f"sweep_{weight}.png", weight)


# ---- replay and calibrate: the models against real drivers ------------------------------------------

DEFAULT_MODELS = {"lkv": "constant,idm,sdp,sdp:conservative,sdp:aggressive",
                  "lcv": "constant,gt,sdp,sdp:conservative,sdp:aggressive"}


def add_human_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by replay and calibrate: role, sources, folds, output."""
    p.add_argument("--role", choices=("lkv", "lcv"), required=True, help="which vehicle the models drive")
    add_sources(p)
    p.add_argument("--folds", type=option(Range(2, 1000, integer=True)), default=5,
                   help="grouped folds, >= 2: each SDP policy is solved against a TPM of the other folds (default 5)")
    p.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Replay every real lane-change interaction with a model driving one vehicle from its recorded "
                     "start while the other follows its recording; compare with the human (replay.csv, summary.md, "
                     "replay.png).")
    add_human_arguments(p)
    p.add_argument("--driver", default="",
                   help="comma-separated models: constant, idm (LKV), gt (LCV), sdp[:character|:FILE.npz], the peers "
                        "sumo:lc2013, sumo:sl2015, highway:idm (LKV), highway:mobil (LCV) with @key=value parameters "
                        f"(default: {DEFAULT_MODELS['lkv']} / {DEFAULT_MODELS['lcv']})")


def _human_data(a: argparse.Namespace):
    """The unique real interactions as replay cases, their TPM samples, folds and the shipped TPM."""
    from policy_tools.data.interactions import ExtractSettings, tpm_samples
    from policy_tools.defaults import STEP_S, tpm_path
    from policy_tools.sources import collect
    from policy_tools.tpm import TPM
    from policy_tools.validation import assign_folds

    from sim_bridge.evaluation.replay import cases_from

    ngsim, commonroad, exclude, root = sources_of(a)
    col = collect(ngsim, commonroad, ExtractSettings(), root, (), frozenset(exclude))
    cases = cases_from(col.interactions, col.groups, root)
    per = [tpm_samples([it], a.role, STEP_S) for it in col.interactions]
    fold = assign_folds(col.groups, a.folds)
    return cases, per, fold, TPM.load(tpm_path(a.role))


def run_replay(a: argparse.Namespace) -> int:
    from sim_bridge.evaluation import replay as rp

    names = unique([m.strip() for m in (a.driver or DEFAULT_MODELS[a.role]).split(",") if m.strip()], "--driver")
    for name in names:  # every model known (and every peer's library there) before any data is read
        if not name.startswith("sdp"):
            rp.baseline(a.role, name)
    check_out_folder(a.out)
    cases, per, fold, shipped = _human_data(a)
    models = {}
    for name in names:
        kind, _, arg = name.partition(":")
        models[name] = (rp.sdp(a.role, sdp_policies(a.role, arg, per, fold, shipped)) if kind == "sdp"
                        else rp.baseline(a.role, name))
    a.out.mkdir(parents=True, exist_ok=True)
    rows, trajs = [], {}
    for name, make in models.items():
        trajs[name] = [rp.drive(c, a.role, make(int(f))) for c, f in zip(cases, fold)]
        rows += [{"model": name, "fold": int(f), **rp.score(c, a.role, tr)} for c, f, tr in zip(cases, fold, trajs[name])]
    rp.write_csv(rows, a.out / "replay.csv")
    note = (f"{len(cases)} unique interactions in {len(set(c.group for c in cases))} groups of files, {a.folds} grouped "
            f"folds; each SDP policy was solved against a TPM built from the other folds (held out).")
    text = rp.summary_markdown(rp.summarize(rows), rows, a.role, note)
    (a.out / "summary.md").write_text(text)
    rp.plot_cases(cases, a.role, trajs, a.out / "replay.png")
    print(text)
    print(f"wrote {a.out}/replay.csv, {a.out}/summary.md, {a.out}/replay.png")
    return 0


def add_calibrate_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Choose the SDP safety and comfort weights that minimise the replay error (position RMSE) on "
                     "training folds and report it on held-out folds, beside the hand-picked defaults and the "
                     "baselines (calibration.json, calibration.md, <role>_calibrated.yaml).")
    add_human_arguments(p)
    p.add_argument("--safety-scale", type=option_list(Range(1e-6, 1e6)), default=[4.0, 1.0, 0.25],
                   help="factors on both safety weights, each in [1e-6, 1e6] and given once (a smaller factor is a "
                        "larger safety cost; default 4,1,0.25)")
    p.add_argument("--comfort", type=option_list(Range(0.0, 1e6)), default=[0.2, 0.5, 1.0],
                   help="comfort weights to try, each in [0, 1e6] and given once (alpha_comf; beta_comf_x and "
                        "beta_comf_y alike) (default 0.2,0.5,1); the hand-picked default candidate is always added")
    p.add_argument("--workers", type=option(WORKERS), default=2, help="solver processes sharing the cores, >= 1 (default 2)")
    p.add_argument("--scheduler", default=None, help=SCHEDULER_HELP)


def run_calibrate(a: argparse.Namespace) -> int:
    import yaml

    from policy_tools.defaults import config_path
    from policy_tools.validation import fold_tpms

    from sim_bridge.evaluation import replay as rp
    from sim_bridge.evaluation.calibration import calibrate

    scales, comforts = a.safety_scale, a.comfort
    check_out_folder(a.out)
    cases, per, fold, shipped = _human_data(a)
    res = calibrate(cases, fold, a.role, fold_tpms(per, fold, shipped), scales, comforts, a.workers,
                    scheduler=a.scheduler)
    base = {name: float(np.mean([rp.score(c, a.role, rp.drive(c, a.role, rp.baseline(a.role, name)(0)))["rmse_x"]
                                 for c in cases])) for name in ("constant", "idm" if a.role == "lkv" else "gt")}
    res["baselines_error"] = base
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "calibration.json").write_text(json.dumps(res, indent=2))
    cfg = yaml.safe_load(config_path(a.role).read_text())
    cfg["weights"].update(res["final_weights"])
    cfg["name"] = f"{a.role}-calibrated"
    (a.out / f"{a.role}_calibrated.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    lines = [f"# Calibration of the {a.role.upper()} SDP weights to {len(cases)} real interactions", "",
             f"{len(res['candidates'])} candidates x {len(res['folds'])} folds = {res['solves']} solves in "
             f"{res['solve_wall_s']:.0f} s ({a.workers} workers); the whole calibration {res['wall_s']:.0f} s.", "",
             "| model | held-out position RMSE [m] |", "|---|---|",
             f"| calibrated (chosen on the training folds of each fold) | {res['selection_held_out_error']:.2f} |"]
    for c, e in zip(res["candidates"], res["held_out_error_by_candidate"]):
        tag = " (the hand-picked default)" if c["label"] == res["default"] else ""
        lines.append(f"| SDP {c['label']}{tag} | {e:.2f} |")
    lines += [f"| {k} | {v:.2f} |" for k, v in base.items()]
    lines += ["", f"Chosen per fold: {', '.join(res['chosen_per_fold'])}.  Proposed weights (lowest training error "
              f"averaged over the folds): {res['final']['label']} -> {res['final_weights']}."]
    (a.out / "calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {a.out}/calibration.json, calibration.md, {a.role}_calibrated.yaml")
    return 0
