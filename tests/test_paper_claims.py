"""The paper's Section IV results reproduced by the simulation core with the default SDP policies.

The default policies are solved on first use and cached (LANE_CHANGE_CACHE, ~/.cache/lane_change_sim).
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from lane_change_cli.main import main as policy_tools_main
from sim_bridge.core.scenario import ScenarioConfig
from sim_bridge.evaluation.batch import run_one

SEEDS = range(20)


def _mean_accel(role: str, lkv: str, lcv: str, seconds: float = 4.0) -> float:
    cfg = ScenarioConfig()
    n = int(seconds / cfg.dt)
    return float(np.mean([run_one(lkv, lcv, s, cfg, keep_trace=True)["trace"][role]["ax"][1:n].mean() for s in SEEDS]))


@pytest.mark.slow
def test_figs_6_7_sdp_lkv_against_conservative_and_aggressive_lcv():
    assert _mean_accel("lkv", "sdp", "sdp:conservative") > 0.05  # Fig. 6: accelerates, the LCV yields
    assert _mean_accel("lkv", "sdp", "sdp:aggressive") < -0.05  # Fig. 7: decelerates, the LCV goes ahead


@pytest.mark.slow
def test_figs_8_9_sdp_lcv_against_conservative_and_aggressive_lkv():
    assert _mean_accel("lcv", "sdp:conservative", "sdp") > 0.05  # Fig. 8
    assert _mean_accel("lcv", "sdp:aggressive", "sdp") < -0.05  # Fig. 9


@pytest.mark.slow
@pytest.mark.parametrize("role", ["lkv", "lcv"])
def test_figs_10_11_speed_rises_with_the_character_weight(role):
    """alpha_agg (LKV) / beta_agg (LCV) = -0.01, 0, +0.01: the shipped conservative, neutral, aggressive."""
    speeds = []
    for character in ("conservative", "", "aggressive"):
        names = {"lkv": "sdp", "lcv": "sdp", role: f"sdp:{character}" if character else "sdp"}
        speeds.append(np.mean([run_one(names["lkv"], names["lcv"], s, ScenarioConfig())["metrics"][f"{role}_mean_speed"]
                               for s in SEEDS]))
    assert speeds[0] < speeds[1] < speeds[2]


@pytest.mark.slow
def test_table3_ordering(tmp_path):
    """Table II/III: the four pairs in nominal conditions and SDP/SDP in harsh ones, 1000 runs each (the other
    pairs' harsh rows, which no claim here is about, are left to `make bench` and the README's table)."""
    out, harsh = tmp_path / "eval", tmp_path / "harsh"
    assert policy_tools_main(["evaluate", "--runs", "1000", "--conditions", "nominal", "--out", str(out)]) == 0
    assert policy_tools_main(["evaluate", "--pairs", "sdp/sdp", "--conditions", "harsh", "--runs", "1000", "--no-figures",
                              "--out", str(harsh)]) == 0
    rows = {(r["lkv"], r["lcv"], r["condition"]): r for f in (out, harsh) for r in csv.DictReader(open(f / "results.csv"))}
    assert len(rows) == 5
    rate = {k: float(r["collision_rate"]) for k, r in rows.items()}
    assert int(rows["sdp", "sdp", "nominal"]["collisions"]) == 0
    nominal = {k[:2]: v for k, v in rate.items() if k[2] == "nominal"}
    assert nominal["idm", "gt"] == max(nominal.values()) and nominal["idm", "gt"] > 3 * max(
        v for k, v in nominal.items() if k != ("idm", "gt"))
    # SDP lowers its partner's collision rate (tests 2 and 3 against test 1)
    assert nominal["idm", "sdp"] < nominal["idm", "gt"] and nominal["sdp", "gt"] < nominal["idm", "gt"]
    # SDP's jerk extremes are smaller than IDM's (as the LKV), in nominal conditions
    s, i = rows["sdp", "sdp", "nominal"], rows["idm", "sdp", "nominal"]
    assert float(i["lkv_jerk_min"]) < float(s["lkv_jerk_min"]) and float(s["lkv_jerk_max"]) < float(i["lkv_jerk_max"])
    # harsh conditions raise SDP/SDP's collision rate by at most about one percentage point
    assert rate["sdp", "sdp", "harsh"] - rate["sdp", "sdp", "nominal"] <= 0.015
    for col in ("collision_ci_low", "collision_ci_high", "lane_change_rate", "dt", "lkv_jerk_rms", "mean_distance"):
        assert col in rows["sdp", "sdp", "nominal"]
    table = (out / "table3.md").read_text()
    assert "SDP / SDP (nominal)" in table and "Collision rate" in table
    for png in ("safety_comfort.png", "sdp_lkv_vs_aggressive_lcv.png", "sdp_lcv_vs_conservative_lkv.png"):
        assert (out / png).stat().st_size > 10_000


def test_single_run_summary_matches_the_core(tmp_path):
    out = tmp_path / "one"
    assert policy_tools_main(["evaluate", "--pairs", "idm/gt", "--runs", "1", "--seed", "7",
                              "--conditions", "nominal", "--out", str(out), "--no-figures"]) == 0
    summary = json.loads((out / "runs" / "idm-gt-nominal-7" / "summary.json").read_text())
    direct = run_one("idm", "gt", 7, ScenarioConfig())
    assert summary["seed"] == 7 and summary["models"] == {"lkv": "idm", "lcv": "gt"}
    assert summary["collision"] == direct["collision"] and summary["end_reason"] == direct["end_reason"]
    assert summary["final"]["lcv"]["x"] == pytest.approx(direct["final"]["lcv"]["x"], abs=1e-12)
    assert set(summary["metrics"]) >= {"min_distance", "min_ttc", "lkv_jerk_rms", "mean_distance", "dt"}


def test_jerk_extremes_with_vehicle_dynamics(tmp_path):
    """The comfort claim on the kinematic single-track model (actuator lag, like the paper's driving
    simulators): SDP's jerk extremes are smaller than IDM's (LKV, against the SDP LCV) and GT's (LCV,
    against the SDP LKV).  On the point-mass model, whose accelerations change instantly, the SDP LCV's
    decision flips near the yield/go boundary give it a larger maximum than GT's (see the README)."""
    out = tmp_path / "ks"
    assert policy_tools_main(["evaluate", "--pairs", "idm/sdp,sdp/gt,sdp/sdp", "--runs", "200", "--conditions", "nominal",
                              "--vehicle-model", "ks", "--no-figures", "--out", str(out)]) == 0
    rows = {(r["lkv"], r["lcv"]): r for r in csv.DictReader((out / "results.csv").open())}
    sdp, idm_lkv, gt_lcv = rows["sdp", "sdp"], rows["idm", "sdp"], rows["sdp", "gt"]
    f = lambda r, k: float(r[k])  # noqa: E731
    assert f(idm_lkv, "lkv_jerk_min") < f(sdp, "lkv_jerk_min") and f(sdp, "lkv_jerk_max") < f(idm_lkv, "lkv_jerk_max")
    assert f(gt_lcv, "lcv_jerk_min") < f(sdp, "lcv_jerk_min") and f(sdp, "lcv_jerk_max") < f(gt_lcv, "lcv_jerk_max")
