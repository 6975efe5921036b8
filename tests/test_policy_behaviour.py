"""The paper's qualitative claims about the SDP policies (Sec. II, Fig. 4 discussion, Sec. III-C/D)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO, small_config

from policy_tools.mdp import MDPConfig
from policy_tools.policy import Policy
from policy_tools.solver import policy_iteration
from policy_tools.tpm import TPM, Samples, build

# states in the middle of a lane change: the LCV beside the LKV, moving in (Y_rel 2.5 -> 0)
PROBE = np.array([[x, 2.5, v, -0.75, 0.0] for x in (-2.0, 0.0, 2.0) for v in (-0.5, 0.0, 0.5)])


def _solve(cfg_dict: dict, tpm: TPM) -> Policy:
    cfg = MDPConfig.from_dict(cfg_dict)
    r = policy_iteration(cfg, tpm, progress=False)
    assert r.report["converged"]
    return Policy(cfg, r.policy, r.value)


def _opponent_tpm(role: str, ax: float) -> TPM:
    rng = np.random.default_rng(0)
    n = 3000
    s = Samples(rng.uniform(-30, 30, n), rng.uniform(0, 4, n), rng.uniform(-4, 4, n),
                np.clip(ax + rng.normal(0, 0.3, n), -4, 4), np.clip(rng.normal(-0.5, 0.3, n), -1.5, 1.5))
    return build(s, role)


@pytest.mark.slow
def test_lkv_yields_to_an_accelerating_lcv_and_passes_a_yielding_one():
    accelerating = _solve(small_config("lkv"), _opponent_tpm("lkv", +2.0))
    yielding = _solve(small_config("lkv"), _opponent_tpm("lkv", -2.0))
    a_acc = accelerating.actions(PROBE)[0][:, 0]
    a_yield = yielding.actions(PROBE)[0][:, 0]
    assert a_acc.mean() < 0 < a_yield.mean()
    assert np.all(a_acc < a_yield)


@pytest.mark.slow
def test_lcv_mirrors_the_lkv():
    accelerating = _solve(small_config("lcv"), _opponent_tpm("lcv", +2.0))
    yielding = _solve(small_config("lcv"), _opponent_tpm("lcv", -2.0))
    a_acc = accelerating.actions(PROBE)[0][:, 0]
    a_yield = yielding.actions(PROBE)[0][:, 0]
    assert a_acc.mean() < 0 < a_yield.mean()


@pytest.mark.slow
@pytest.mark.parametrize("role,weight", [("lkv", "alpha_agg"), ("lcv", "beta_agg")])
def test_character_weight_makes_the_vehicle_more_aggressive(role, weight):
    """A larger alpha_agg (LKV) / beta_agg (LCV) gives larger accelerations in the interaction states,
    with the real-data TPM as the opponent model."""
    tpm = TPM.load(REPO / "policy_tools" / "models" / f"{role}_tpm.npz")
    means = []
    for w in (-0.02, 0.0, 0.02):
        p = _solve(small_config(role, **{weight: w}), tpm)
        means.append(p.actions(PROBE)[0][:, 0].mean())
    assert means[0] < means[1] < means[2]
