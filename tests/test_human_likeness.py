"""Human-likeness: the merge metrics by hand, held-out TPM validation on data with a known answer, the
replay against recorded drivers, and the evaluation's human-likeness columns."""
from __future__ import annotations

import csv
import importlib.util
import json

import numpy as np
import pytest

from policy_tools.defaults import HUMAN_REFERENCE
from policy_tools.grid import Axis
from policy_tools.tpm import DEFAULT_COND_AXES, DEFAULT_OUT_AX, Samples
from policy_tools.validation import TpmAxes, assign_folds, cross_validate, pooled_probs, unsmoothed_probs
from sim_bridge.core import metrics
from sim_bridge.evaluation import replay as rp


def test_merge_headways_by_hand():
    # the LCV 20 m ahead (centres) then 19 m; both 4.5 m long; the LKV follows at 10 m/s, then 12 m/s
    gap, thw = metrics.merge_headways(np.array([20.0, 21.0]), np.array([11.0, 11.0]), np.array([0.0, 2.0]),
                                      np.array([10.0, 12.0]), 0)
    assert gap == pytest.approx(15.5)
    assert thw == pytest.approx(min(15.5 / 10, 14.5 / 12))
    # the LCV behind (it yielded): the follower is the LCV, at its own speed
    gap, thw = metrics.merge_headways(np.array([-10.0]), np.array([8.0]), np.array([0.0]), np.array([30.0]), 0,
                                      4.0, 5.0)
    assert gap == pytest.approx(10 - 4.5) and thw == pytest.approx(5.5 / 8)
    assert metrics.crossing_index(np.array([3.5, 2.5, 1.75, 0.5]), 1.75) == 2
    assert metrics.crossing_index(np.array([3.5, 3.0]), 1.75) is None


def _synthetic(n_inter: int = 12, per: int = 40, informative: bool = True, seed: int = 0):
    """The opponent accelerates at +2 m/s^2 when the LCV is ahead (X_rel > 0), -2 when behind (+- noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_inter):
        x = rng.uniform(-25, 45, per)
        a = np.where(x > 0, 2.0, -2.0) if informative else rng.choice([-2.0, 2.0], per)
        a = a + rng.normal(0, 0.3, per)
        out.append(Samples(x, np.full(per, 2.0), np.zeros(per), a, np.zeros(per)))
    return out


def test_assign_folds_keeps_groups_whole_and_balances():
    groups = [0] * 5 + [1] * 3 + [2] * 3 + [3] * 2 + [4]
    fold = assign_folds(groups, 3)
    for g in set(groups):
        assert len({fold[i] for i in range(len(groups)) if groups[i] == g}) == 1
    assert sorted(np.bincount(fold)) == [4, 5, 5]
    with pytest.raises(ValueError, match="only 5 groups"):
        assign_folds(groups, 6)


def test_cross_validation_finds_a_state_dependence_that_exists():
    axes = TpmAxes("lcv", DEFAULT_COND_AXES, DEFAULT_OUT_AX, Axis("ay", 0, 0, 1))
    v = cross_validate(_synthetic(), list(range(12)), axes, 4)
    pooled, chosen = v.scores["pooled"].mean, v.chosen.mean
    # the pooled marginal is a 50/50 mixture of +-2: about log(1/2) at best; knowing the state is worth ~log 2
    assert pooled < -0.6 and chosen > pooled + 0.4
    assert v.scores["unsmoothed"].mean > pooled
    # with no state dependence, conditioning gains nothing worth speaking of
    flat = cross_validate(_synthetic(informative=False), list(range(12)), axes, 4)
    assert flat.chosen.mean < flat.scores["pooled+prior"].mean + 0.05


def test_baseline_models_are_distributions():
    counts = np.zeros((3, 2, 2, 4, 1))
    counts[0, 0, 0, 1, 0] = 3.0
    counts[2, 1, 1, 3, 0] = 1.0
    for p in (pooled_probs(counts), pooled_probs(counts, 2.0), unsmoothed_probs(counts)):
        assert np.allclose(p.sum(axis=(3, 4)), 1.0) and np.all(p >= 0)
    assert unsmoothed_probs(counts)[0, 0, 0, 1, 0] == 1.0  # own frequency
    assert unsmoothed_probs(counts)[1, 0, 0, :, 0] == pytest.approx([0, 0.75, 0, 0.25])  # empty bin: pooled
    assert pooled_probs(counts, 2.0)[0, 0, 0, :, 0] == pytest.approx([0.5 / 6, 3.5 / 6, 0.5 / 6, 1.5 / 6])


def _case(a_lkv: float = -1.0, dt: float = 0.1, T: float = 6.0) -> rp.Case:
    """A recorded LKV decelerating at ``a_lkv`` from 15 m/s behind an LCV that merges 20 m ahead at 15 m/s."""
    t = np.round(np.arange(0, T + 1e-9, dt), 6)
    lkv = {"x": 15 * t + 0.5 * a_lkv * t**2, "y": np.zeros_like(t), "vx": 15 + a_lkv * t, "vy": np.zeros_like(t)}
    y = np.clip(3.5 - 3.5 * (t - 1) / 3, 0, 3.5)
    lcv = {"x": 20 + 15 * t, "y": y, "vx": np.full_like(t, 15.0), "vy": np.gradient(y, t)}
    return rp.Case("synthetic:1@2.5s", 0, t, lcv, lkv, (4.5, 4.5), int(np.flatnonzero(y <= 1.75)[0]))


def test_replay_constant_velocity_error_by_hand():
    c = _case()
    row = rp.score(c, "lkv", rp.drive(c, "lkv", rp.ConstantVelocity("lkv")))
    # the model keeps 15 m/s: position error 0.5 t^2, speed error t, at the recording's samples
    assert row["rmse_x"] == pytest.approx(np.sqrt(np.mean((0.5 * c.t**2) ** 2)), rel=1e-9)
    assert row["rmse_v"] == pytest.approx(np.sqrt(np.mean(c.t**2)), rel=1e-9)
    tc = c.t[c.i_cross]
    assert row["gap"] == pytest.approx(20 - 4.5) and row["gap_human"] == pytest.approx(20 + 0.5 * tc**2 - 4.5)
    assert row["agree"] and row["lcv_ahead"] and row["lcv_ahead_human"]
    # the human's own trajectory scores zero error
    perfect = rp.score(c, "lkv", c.lkv)
    assert perfect["rmse_x"] == perfect["rmse_v"] == 0 and perfect["gap"] == perfect["gap_human"]


def test_replay_lcv_models_drive_both_axes():
    c = _case(a_lkv=0.0)
    const = rp.drive(c, "lcv", rp.ConstantVelocity("lcv"))
    np.testing.assert_allclose(const["y"], c.lcv["y"], atol=1e-9)  # the null model keeps the human's path
    gt = rp.drive(c, "lcv", rp.baseline("lcv", "gt")(0))
    row = rp.score(c, "lcv", gt)
    assert row["lcv_crossed"] and gt["y"][-1] < 1.0  # GT changes lanes by itself
    with pytest.raises(ValueError, match="not a model of the LCV"):
        rp.baseline("lcv", "idm")


def test_replay_on_real_interactions(data_dir, tmp_path):
    from lane_change_cli.main import main

    out = tmp_path / "rep"
    drivers = "constant,idm" + (",highway:idm" if importlib.util.find_spec("highway_env") else "")  # a peer: if installed
    assert main(["replay", "--role", "lkv", "--driver", drivers, "--folds", "3", "--out", str(out)]) == 0
    rows = (out / "replay.csv").read_text().splitlines()
    assert len(rows) == 1 + len(drivers.split(",")) * 30  # 30 unique interactions, per model
    text = (out / "summary.md").read_text()
    assert "| constant |" in text and "| idm |" in text and (out / "replay.png").stat().st_size > 10_000
    assert "highway" not in drivers or "| highway:idm |" in text
    # the replay's human values are the shipped reference's
    ref = json.loads(HUMAN_REFERENCE.read_text())
    with open(out / "replay.csv") as fh:
        hum = {r["interaction"]: float(r["gap_human"]) for r in csv.DictReader(fh)}
    for r in ref["interactions"]:
        assert hum[r["interaction"]] == pytest.approx(r["gap"], rel=1e-5)


def test_evaluate_reports_human_likeness(tmp_path):
    from scipy.stats import ks_2samp

    from policy_tools.defaults import load_human_reference
    from sim_bridge.core.scenario import ScenarioConfig
    from sim_bridge.evaluation.batch import aggregate, run_one
    from lane_change_cli.evaluation import human_ks

    runs = [run_one("idm", "gt", s, ScenarioConfig()) for s in range(12)]
    gaps = np.array([r["metrics"]["gap_at_crossing"] for r in runs if r["metrics"]["gap_at_crossing"] is not None])
    thws = np.array([r["metrics"]["min_thw_after_crossing"] for r in runs
                     if r["metrics"]["min_thw_after_crossing"] is not None])
    row = aggregate("idm", "gt", "nominal", runs)
    assert row["gap_median"] == pytest.approx(np.median(gaps)) and row["thw_p5"] == pytest.approx(np.percentile(thws, 5))
    assert row["thw_under_0_5"] == pytest.approx(np.mean(thws < 0.5))
    ks = human_ks({("idm", "gt", "nominal"): runs}, [row])
    assert row["gap_ks"] == pytest.approx(ks_2samp(gaps, load_human_reference()["gap"]).statistic)
    assert ks["idm/gt"][1] == row["thw_ks"]


def test_calibration_selects_on_training_folds_and_scores_held_out(tmp_path, monkeypatch):
    """Two candidates x two folds on a small MDP: the reported errors are the replay errors of the cached
    policies, recomputed here independently; each fold's choice minimises its training error."""
    from conftest import small_config

    from policy_tools.policies import cached_policy
    from policy_tools.mdp import MDPConfig
    from policy_tools.tpm import build
    from sim_bridge.evaluation.calibration import Candidate, calibrate, candidate_config, replay_errors

    monkeypatch.setenv("LANE_CHANGE_CACHE", str(tmp_path / "cache"))
    base = MDPConfig.from_dict(small_config("lkv"))
    cases = [_case(a) for a in (-1.0, -0.5, 0.0, 0.5)]
    fold = np.array([0, 0, 1, 1])
    samples = _synthetic(4, 30)
    tpms = {f: build(Samples.concat([s for s, fi in zip(samples, fold) if fi != f]), "lkv") for f in (0, 1)}
    res = calibrate(cases, fold, "lkv", tpms, [1.0, 0.0625], [0.05], workers=1, progress=False, base=base)
    assert res["solves"] == 4 and res["default"] == "safety x1, comfort 0.05"
    train = np.zeros((2, 2))
    held = np.zeros((2, 4))
    for ci, c in enumerate((Candidate(1.0, 0.05), Candidate(0.0625, 0.05))):
        for f in (0, 1):
            e = replay_errors(cases, "lkv", cached_policy(candidate_config("lkv", c, base), tpms[f]))
            train[ci, f] = e[fold != f].mean()
            held[ci, fold == f] = e[fold == f]
    np.testing.assert_allclose(res["train_error"], train)
    np.testing.assert_allclose(res["held_out_error_by_candidate"], held.mean(axis=1))
    pick = train.argmin(axis=0)
    assert res["selection_held_out_error"] == pytest.approx(np.mean([held[pick[f], i] for i, f in enumerate(fold)]))
    assert res["final"]["safety_scale"] == (1.0, 0.0625)[int(train.mean(axis=1).argmin())]
