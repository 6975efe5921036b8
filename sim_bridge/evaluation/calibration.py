"""Calibrating the SDP cost weights to people: nested, grouped cross-validation of replay errors.

A candidate is the role's default MDP with its safety weights multiplied by a factor (both axes alike,
so their ratio, the footprint's, stays) and its comfort weight(s) set.  For every candidate and fold
the policy is solved against the TPM of the other folds (solves are cached by the hash of the MDP and
the TPM, and run in worker processes or on a Dask cluster).  The objective is the mean position RMSE of the replay
(:mod:`.replay`) over the *training* interactions of a fold; the candidate that minimises it is scored
on the fold's held-out interactions.  The held-out error of this selection, pooled over the folds, is
the honest estimate reported beside every fixed candidate (the hand-picked default among them) and the
baselines.  The weights finally proposed are those with the lowest training error averaged over the folds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from policy_tools import load_policy
from policy_tools.cache import policies_dir
from policy_tools.defaults import config_path
from policy_tools.mdp import MDPConfig
from policy_tools.tpm import TPM
from policy_tools.zoo import Job, solve_many

from .replay import Case, drive, score, sdp

SAFETY_KEYS = {"lkv": ("alpha_safe_x", "alpha_safe_y"), "lcv": ("beta_safe_x", "beta_safe_y")}
COMFORT_KEYS = {"lkv": ("alpha_comf",), "lcv": ("beta_comf_x", "beta_comf_y")}


@dataclass(frozen=True)
class Candidate:
    safety_scale: float
    comfort: float

    def label(self) -> str:
        return f"safety x{self.safety_scale:g}, comfort {self.comfort:g}"


def candidate_config(role: str, c: Candidate, base: MDPConfig | None = None) -> MDPConfig:
    """The role's MDP (``base``, default: the shipped neutral one) with the candidate's weights."""
    base = base or MDPConfig.load(config_path(role))
    w = {k: base.weights[k] * c.safety_scale for k in SAFETY_KEYS[role]} | {k: c.comfort for k in COMFORT_KEYS[role]}
    return base.with_weights(**w)


def default_candidate(role: str, base: MDPConfig | None = None) -> Candidate:
    base = base or MDPConfig.load(config_path(role))
    return Candidate(1.0, base.weights[COMFORT_KEYS[role][0]])


def replay_errors(cases: list[Case], role: str, policy_file: Path) -> np.ndarray:
    """Position RMSE of every case replayed with one policy."""
    make = sdp(role, {-1: load_policy(policy_file)})
    return np.array([score(c, role, drive(c, role, make(-1)))["rmse_x"] for c in cases])


def calibrate(cases: list[Case], fold: np.ndarray, role: str, fold_tpm: dict[int, TPM],
              safety_scales: list[float], comforts: list[float], workers: int = 2, progress: bool = True,
              base: MDPConfig | None = None, scheduler: str | None = None) -> dict[str, Any]:
    cands = [Candidate(s, c) for s, c in product(safety_scales, comforts)]
    d = default_candidate(role, base)
    if d not in cands:
        cands.insert(0, d)
    folds = sorted(fold_tpm)
    t0 = time.perf_counter()
    jobs = [Job(candidate_config(role, c, base), fold_tpm[f]) for c in cands for f in folds]
    files = solve_many(jobs, policies_dir(), scheduler, workers, progress, warm=True)  # folds, candidates: near
    solve_s = time.perf_counter() - t0
    err = np.zeros((len(cands), len(cases)))  # the error of case i under its own fold's policy of candidate c
    train = np.zeros((len(cands), len(folds)))
    for ci in range(len(cands)):
        for fi, f in enumerate(folds):
            e = replay_errors(cases, role, files[ci * len(folds) + fi])
            err[ci, fold == f] = e[fold == f]
            train[ci, fi] = e[fold != f].mean()
    chosen_per_fold = train.argmin(axis=0)
    held_out = np.array([err[chosen_per_fold[folds.index(int(f))], i] for i, f in enumerate(fold)])
    final = int(train.mean(axis=1).argmin())
    return {
        "role": role, "candidates": [vars(c) | {"label": c.label()} for c in cands],
        "folds": folds, "fold_interactions": [int((fold == f).sum()) for f in folds],
        "train_error": train.tolist(), "held_out_error_by_candidate": err.mean(axis=1).tolist(),
        "chosen_per_fold": [cands[i].label() for i in chosen_per_fold],
        "selection_held_out_error": float(held_out.mean()), "selection_held_out_per_case": held_out.tolist(),
        "default": d.label(), "default_held_out_error": float(err[cands.index(d)].mean()),
        "final": vars(cands[final]) | {"label": cands[final].label()},
        "final_weights": candidate_config(role, cands[final], base).weights,
        "solves": len(jobs), "solve_wall_s": solve_s, "wall_s": time.perf_counter() - t0,
    }
