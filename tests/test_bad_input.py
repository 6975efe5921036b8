"""Bad input gets a one-line message naming the option (or file) and its value, and a non-zero exit,
never a traceback (a catalogue; each case asserts the exit status and the message)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

SCRIPT = REPO / "ros2_ws/launch/run_scenario.sh"
TOOLS = Path(sys.executable).parent / "policy-tools"


@pytest.mark.parametrize("args, message", [
    (["--seed"], "--seed needs a value"),
    (["--seed", "--out", "x"], "--seed needs a value"),
    (["--seed", "-3"], "--seed must be a non-negative integer, got '-3'"),
    (["--only", "foo"], "--only takes core, lkv, lcv (comma-separated) or all, got 'foo'"),
    (["--lkv", "idm", "--lkv-policy", "aggressive"], "--lkv-policy is for an SDP LKV, but --lkv is idm"),
    (["--lcv", "gt", "--lcv-policy", "x.npz"], "--lcv-policy is for an SDP LCV, but --lcv is gt"),
    (["--lkv", "gt"], "--lkv must be sdp, idm or human, got 'gt'"),
    (["--human-vehicle-model", "tank"], "--human-vehicle-model must be point_mass, ks or st, got 'tank'"),
    (["--frobnicate"], "unknown option --frobnicate"),
])
def test_run_scenario_usage_errors(tmp_path, args, message):
    r = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert r.returncode == 64 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "bags").exists()  # nothing written before the input is validated


@pytest.mark.parametrize("args, message", [
    (["evaluate", "--runs", "0", "--out", "{tmp}/e"], "--runs must be at least 1, got 0"),
    (["evaluate", "--runs", "-1", "--out", "{tmp}/e"], "--runs must be at least 1, got -1"),
    (["evaluate", "--pairs", "gt/idm", "--out", "{tmp}/e"], "pair 'gt/idm' is not LKV/LCV"),
    (["inspect", "{tmp}/none.npz"], "none.npz"),
    (["inspect", "{model}", "--at", "0", "nan", "0", "0", "0"], "every coordinate must be finite"),
    (["validate-tpm", "--role", "lkv", "--folds", "1"], "--folds must be at least 2, got 1"),
    (["evaluate", "--pairs", "sdp:{tmp}@alpha_agg=0/gt", "--runs", "2", "--out", "{tmp}/e"], "index.json does not exist"),
    (["sweep", "--alpha-agg", "x", "--out", "{tmp}/z"], "--alpha-agg 'x': expected comma-separated numbers"),
    (["sweep", "--alpha-agg=0", "--out", "{tmp}/z", "--scheduler", "tcp://127.0.0.1"], "give the port too"),
])
def test_policy_tools_errors(tmp_path, data_dir, args, message):
    from policy_tools.defaults import tpm_path

    args = [a.format(tmp=tmp_path, model=tpm_path("lkv")) for a in args]
    r = subprocess.run([str(TOOLS), *args], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
