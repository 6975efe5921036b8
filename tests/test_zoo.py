"""Many solves (policy_tools.zoo.solve_many) with warm starts, as a calibration asks: which start cold, which from a
neighbour, and that either way every policy is the one a solve of its own finds."""
from __future__ import annotations

import numpy as np
from conftest import small_config

from policy_tools.mdp import MDPConfig
from policy_tools.policy import Policy
from policy_tools.solver import policy_iteration
from policy_tools.tpm import Samples, build
from policy_tools.zoo import Job, solve_many


def _job(role: str, seed: int, **weights: float) -> Job:
    d = small_config(role, **weights)
    d["grid"] = {"x_rel": [-20.0, 20.0, 6], "y_rel": [-0.5, 4.5, 3], "vx_rel": [-2.0, 2.0, 9],
                 "vy_rel": [-1.5, 1.5, 5], "v_int": [-4.0, 4.0, 5]}
    rng = np.random.default_rng(seed)
    n = 300
    tpm = build(Samples(rng.uniform(-20, 20, n), rng.uniform(0, 4, n), rng.uniform(-2, 2, n),
                        rng.normal(0, 1, n), rng.normal(0, 0.5, n)), role)
    return Job(MDPConfig.from_dict(d), tpm)


def test_warm_solves_start_from_the_first_on_their_grid_and_equal_solves_of_their_own(tmp_path):
    # three LKV weight sets (the last with a TPM of its own, as a calibration's folds have), an LCV, and an LKV
    # on a finer grid: the first of each grid is solved cold, the others start from its solution
    jobs = [_job("lkv", 1, alpha_comf=c) for c in (0.05, 0.2)] + [_job("lkv", 2, alpha_comf=0.5), _job("lcv", 1)]
    finer = _job("lkv", 1)
    finer = Job(MDPConfig.from_dict({**finer.cfg.to_dict(), "grid": {**finer.cfg.to_dict()["grid"],
                                                                      "v_int": [-4.0, 4.0, 9]}}), finer.tpm)
    jobs.append(finer)
    zoo = tmp_path / "zoo"
    paths = solve_many(jobs, zoo, workers=1, progress=False, warm=True)
    policies = [Policy.load(p) for p in paths]
    assert [p.meta["solver"]["start"] for p in policies] == ["cold", "warm", "warm", "cold", "cold"]
    for job, pol in zip(jobs, policies):
        own = policy_iteration(job.cfg, job.tpm, progress=False)
        assert np.array_equal(pol.table, own.policy) and np.allclose(pol.value, own.value, rtol=1e-6)
    # resumed with the anchor on file and a warm one missing: that one starts from the anchor's file
    paths[2].unlink()
    assert solve_many(jobs, zoo, workers=1, progress=False, warm=True) == paths
    again = Policy.load(paths[2])
    assert again.meta["solver"]["start"] == "warm" and np.array_equal(again.table, policies[2].table)
    # without warm (a sweep's default) every solve starts cold, to the same policy
    paths[2].unlink()
    solve_many(jobs, zoo, workers=1, progress=False)
    cold = Policy.load(paths[2])
    assert cold.meta["solver"]["start"] == "cold" and np.array_equal(cold.table, policies[2].table)


def test_on_two_workers_the_first_solve_runs_alone_and_the_others_in_the_pool(tmp_path):
    # one grid: its first solve alone (every core for it), then the two others on two worker processes, each
    # sent the first one's solution
    jobs = [_job("lkv", 1, alpha_comf=c) for c in (0.05, 0.2, 0.5)]
    paths = solve_many(jobs, tmp_path / "zoo", workers=2, progress=False, warm=True)
    policies = [Policy.load(p) for p in paths]
    assert [p.meta["solver"]["start"] for p in policies] == ["cold", "warm", "warm"]
    for job, pol in zip(jobs[1:], policies[1:]):
        assert np.array_equal(pol.table, policy_iteration(job.cfg, job.tpm, progress=False).policy)
