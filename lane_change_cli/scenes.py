"""``policy-tools scenes`` (the real lane changes, each as a scene, and why the others were not kept) and
``policy-tools evaluate --scenes`` (the decision-makers in closed loop on them, scored against the people)."""
from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter
from pathlib import Path

from .common import add_sources, sdp_policies, sources_of

SCENE_COLUMNS = ("key", "file", "group", "lcv_id", "lkv_id", "t_cross", "lead_in_s", "others", "run_arg")
DEFAULT_SCENE_PAIRS = "sdp/sdp,idm/gt,constant/constant"


def _collect(a: argparse.Namespace):
    from policy_tools.data.interactions import ExtractSettings
    from policy_tools.scenes import scenes_of
    from policy_tools.sources import collect

    ngsim, commonroad, exclude, root = sources_of(a)
    col = collect(ngsim, commonroad, ExtractSettings(), root, (), frozenset(exclude), keep_tracks=True)
    return col, scenes_of(col, root), root


def funnel(col) -> list[tuple[str, int]]:
    """The counts from every lane-line crossing to the unique interactions kept."""
    def kind(reason: str) -> str:
        for prefix, label in (("lane held", "lane held < 1 s on one side"), ("duplicate", "duplicate")):
            if reason.startswith(prefix):
                return label
        return reason.split(":")[0].split(" (")[0]
    reasons = Counter(kind(v["reason"]) for v in col.verdicts)
    out = [("lane-line crossings between adjacent lanes", len(col.verdicts))]
    for r, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
        label = "kept: a unique interaction (a scene)" if not r else (
            "duplicate: the same vehicles in another file" if r.startswith("duplicate") else r)
        out.append((label, n))
    return out


def cmd_scenes(a: argparse.Namespace) -> int:
    col, scenes, _ = _collect(a)
    rows = [{"key": s.key, "file": s.file, "group": s.group, "lcv_id": s.lcv_id, "lkv_id": s.lkv_id,
             "t_cross": round(s.t_cross, 3), "lead_in_s": round(s.lead_in_s, 3), "others": len(s.others),
             "run_arg": s.run_arg()} for s in scenes]
    if a.csv:
        w = csv.DictWriter(sys.stdout, fieldnames=list(SCENE_COLUMNS), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
        return 0
    print(f"{len(scenes)} scenes (unique lane changes with a target-lane follower) in {len(set(s.group for s in scenes))} "
          f"groups of files, from {len(col.records)} files")
    for r in rows:
        print(f"  {r['key']}  group {r['group']}, LCV {r['lcv_id']}, LKV {r['lkv_id']}, crossing at {r['t_cross']:.1f} s, "
              f"lead-in {r['lead_in_s']:.1f} s, {r['others']} other vehicles")
    if a.why_dropped:
        print("\nevery lane-line crossing:")
        for label, n in funnel(col):
            print(f"  {n:4d}  {label}")
        print("\nnot kept, and why:")
        for v in col.verdicts:
            if v["reason"]:
                lkv = f", follower {v['lkv_id']}" if v["lkv_id"] else ""
                print(f"  {v['file']}: vehicle {v['vid']} lane {v['from_lane']} -> {v['to_lane']} at {v['t_cross']:.1f} s "
                      f"(track {v['lead_in_s']:.1f} s before, {v['after_s']:.1f} s after{lkv}): {v['reason']}")
    return 0


def add_scenes_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("List the real lane changes of the driving data as scenes (one per unique interaction: the two "
                     "vehicles, the road and the traffic around them), or as CSV; --why-dropped also lists every "
                     "other lane-line crossing and why it was not kept.")
    add_sources(p)
    p.add_argument("--csv", action="store_true", help=f"CSV on stdout, columns {', '.join(SCENE_COLUMNS)}")
    p.add_argument("--why-dropped", action="store_true", help="also list every crossing not kept, with the reason")


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``evaluate --scenes`` (the sources are --ngsim / --commonroad)."""
    from policy_tools.values import Range, option

    add_sources(p)
    p.add_argument("--scenes", action="store_true",
                   help="run the pairs in closed loop on the real scenes of the sources (policy-tools scenes) instead of "
                        f"the Table I starts; pairs default {DEFAULT_SCENE_PAIRS}; constant = constant velocity (as the "
                        "LCV, the human's lateral path)")
    p.add_argument("--background", choices=("log", "idm"), default="log",
                   help="--scenes: the other vehicles replayed from the log, or reactive (IDM along their recorded path "
                        "towards their recorded speed) (default log)")
    p.add_argument("--keep-traces", action="store_true",
                   help="--scenes: write DIR/traces/<lkv>-<lcv>/<n>.csv (t, vehicle, x, y, vx, vy, length)")
    p.add_argument("--folds", type=option(Range(2, 1000, integer=True)), default=5,
                   help="--scenes: grouped folds, >= 2: each SDP policy is solved against TPMs of the other folds when "
                        "the shipped TPMs saw the scenes' files (default 5)")
    p.add_argument("--no-safe-distance", action="store_true",
                   help="--scenes: no safe-distance bound on the models' longitudinal commands (on by default)")


def _drivers(pairs, col, fold, folds: int, progress: bool, decision_dt: float):
    """A driver factory (fold -> driver) per role and name, and a note on the SDP policies used."""
    from policy_tools import load_policy
    from policy_tools.data.interactions import tpm_samples
    from policy_tools.defaults import STEP_S, tpm_path
    from policy_tools.policies import resolve_policy
    from policy_tools.tpm import TPM
    from sim_bridge.evaluation import replay as rp
    from sim_bridge.evaluation.batch import make_driver

    notes = []
    made: dict[tuple[str, str], object] = {}
    scene_files = [r for r in col.records if r["interactions"] > r["duplicates"]]  # the files the scenes come from
    for role in ("lkv", "lcv"):
        shipped = TPM.load(tpm_path(role))
        seen = {s["sha256"] for s in shipped.provenance.get("sources", [])}
        overlap = [r["file"] for r in scene_files if r["sha256"] in seen]  # by content, wherever the file is
        for name in dict.fromkeys(p[0 if role == "lkv" else 1] for p in pairs):
            kind, _, arg = name.partition(":")
            if kind == "constant":
                made[role, name] = lambda f, role=role: rp.ConstantVelocity(role)
            elif kind != "sdp":
                made[role, name] = lambda f, role=role, name=name: make_driver(role, name, decision_dt=decision_dt)
            elif arg.endswith(".npz"):
                made[role, name] = rp.sdp(role, {-1: load_policy(arg)})
                notes.append(f"{role.upper()} {name}: the policy file as given (not held out)")
            elif overlap:
                per = [tpm_samples([it], role, STEP_S) for it in col.interactions]
                made[role, name] = rp.sdp(role, sdp_policies(role, arg, per, fold, shipped, progress))
                notes.append(f"{role.upper()} {name}: held out: the policy of each of {folds} grouped folds solved against a "
                             f"TPM of the other folds (the shipped TPMs were built from {len(overlap)} of the "
                             f"{len(scene_files)} files the scenes come from)")
            else:
                made[role, name] = rp.sdp(role, {-1: load_policy(resolve_policy(role, arg, progress))})
                notes.append(f"{role.upper()} {name}: the shipped policy (the shipped TPMs saw none of these files)")
    return {(lkv, lcv): (made["lkv", lkv], made["lcv", lcv]) for lkv, lcv in pairs}, notes


def run_scene_evaluation(a: argparse.Namespace, pairs) -> int:
    from policy_tools.checks import check_out_folder
    from policy_tools.validation import assign_folds
    from sim_bridge.evaluation import scenes as sc

    out: Path = check_out_folder(a.out)
    col, scenes, _ = _collect(a)
    if not scenes:
        raise ValueError("--scenes: the sources hold no lane change with a target-lane follower (see policy-tools scenes "
                         "--why-dropped)")
    fold = assign_folds(col.groups, a.folds)
    factories, notes = _drivers(pairs, col, fold, a.folds, progress=True, decision_dt=a.decision_dt)
    cfg = sc.SceneConfig(dt=a.dt, decision_dt=a.decision_dt, background=a.background,
                         safe_distance=not a.no_safe_distance)
    out.mkdir(parents=True, exist_ok=True)
    rows = sc.evaluate_scenes(scenes, fold, factories, cfg, out / "traces" if a.keep_traces else None)
    sc.write_rows(rows, out / "scenes.csv")
    note = (f"{len(scenes)} scenes in {len(set(col.groups))} groups of files; background: {a.background}; safe-distance "
            f"bound {'off' if a.no_safe_distance else 'on'}; runs last the recorded window and {cfg.extend_s:g} s more.  "
            + ("SDP policies: " + "; ".join(notes) + "." if notes else ""))
    text = sc.markdown(sc.summarize(rows), rows, note)
    (out / "scenes.md").write_text(text)
    if not a.no_figures:
        sc.plot(rows, out / "scenes.png")
    print(text)
    print(f"wrote {out}/scenes.csv, {out}/scenes.md" + ("" if a.no_figures else f", {out}/scenes.png")
          + (f", {out}/traces/" if a.keep_traces else ""))
    return 0


def scene_pairs_ok(pairs) -> None:
    """``constant`` drives only on scenes (its LCV follows a human's lateral path)."""
    for lkv, lcv in pairs:
        if "constant" in (lkv, lcv):
            raise ValueError(f"pair {lkv}/{lcv}: constant (velocity) replays a human's lateral path, so it runs only on "
                             "real scenes (evaluate --scenes)")

