"""Calibrating the SDP cost weights to people: nested, grouped cross-validation of replay errors.

A candidate is the role's default MDP with its safety weights multiplied by a factor (both axes alike,
so their ratio, the footprint's, stays) and its comfort weight(s) set.  For every candidate and fold
the policy is solved against the TPM of the other folds (solves are cached by the hash of the MDP and
the TPM, and run in worker processes).  The objective is the mean position RMSE of the replay
(:mod:`.replay`) over the *training* interactions of a fold; the candidate that minimises it is scored
on the fold's held-out interactions.  The held-out error of this selection, pooled over the folds, is
the honest estimate reported beside every fixed candidate (the hand-picked default among them) and the
baselines.  The weights finally proposed are those with the lowest training error averaged over the folds.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from policy_tools.defaults import cached_policy, config_path
from policy_tools.mdp import MDPConfig
from policy_tools.tpm import TPM

from .replay import Case, drive, score, sdp
from policy_tools import load_policy

SAFETY_KEYS = {"lkv": ("alpha_safe_x", "alpha_safe_y"), "lcv": ("beta_safe_x", "beta_safe_y")}
COMFORT_KEYS = {"lkv": ("alpha_comf",), "lcv": ("beta_comf_x", "beta_comf_y")}


@dataclass(frozen=True)
class Candidate:
    safety_scale: float
    comfort: float

    def label(self) -> str:
        return f"safety x{self.safety_scale:g}, comfort {self.comfort:g}"


def candidate_config(role: str, c: Candidate, character: str = "") -> MDPConfig:
    base = MDPConfig.load(config_path(role, character))
    w = {k: base.weights[k] * c.safety_scale for k in SAFETY_KEYS[role]} | {k: c.comfort for k in COMFORT_KEYS[role]}
    return base.with_weights(**w)


def default_candidate(role: str) -> Candidate:
    base = MDPConfig.load(config_path(role))
    return Candidate(1.0, base.weights[COMFORT_KEYS[role][0]])


def _solve(args: tuple[MDPConfig, TPM]) -> str:
    return str(cached_policy(*args))


def _init_worker(threads: int) -> None:
    import numba

    numba.set_num_threads(threads)


def solve_all(jobs: list[tuple[MDPConfig, TPM]], workers: int, progress: bool = True) -> list[Path]:
    """Solve (or find in the cache) every (config, TPM); ``workers`` processes share the cores."""
    from tqdm import tqdm

    if workers <= 1:
        return [Path(_solve(j)) for j in tqdm(jobs, desc="solve", unit="policy", disable=not progress)]
    threads = max(1, (os.cpu_count() or 1) // workers)
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(threads,)) as pool:
        return [Path(p) for p in tqdm(pool.map(_solve, jobs), total=len(jobs), desc="solve", unit="policy",
                                      disable=not progress)]


def replay_errors(cases: list[Case], role: str, policy_file: Path) -> np.ndarray:
    """Position RMSE of every case replayed with one policy."""
    make = sdp(role, {-1: load_policy(policy_file)})
    return np.array([score(c, role, drive(c, role, make(-1)))["rmse_x"] for c in cases])


def calibrate(cases: list[Case], fold: np.ndarray, role: str, fold_tpm: dict[int, TPM],
              safety_scales: list[float], comforts: list[float], workers: int = 2, progress: bool = True
              ) -> dict[str, Any]:
    cands = [Candidate(s, c) for s, c in product(safety_scales, comforts)]
    d = default_candidate(role)
    if d not in cands:
        cands.insert(0, d)
    folds = sorted(fold_tpm)
    t0 = time.perf_counter()
    jobs = [(candidate_config(role, c), fold_tpm[f]) for c in cands for f in folds]
    files = solve_all(jobs, workers, progress)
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
        "final_weights": candidate_config(role, cands[final]).weights,
        "solves": len(jobs), "solve_wall_s": solve_s, "wall_s": time.perf_counter() - t0,
    }
