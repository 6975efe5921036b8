"""``policy-tools`` end to end: build-tpm -> solve -> inspect, help texts and error messages."""
from __future__ import annotations

import argparse
import subprocess
import sys

import yaml
from conftest import small_config
from test_readers import raw_fields, scenario_rows

from lane_change_cli.main import parser
from policy_tools.policy import load_policy


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lane_change_cli.main", *args], capture_output=True, text=True, timeout=600)


def test_every_option_has_help():
    p = parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    assert {"build-tpm", "solve", "inspect", "defaults", "evaluate", "validate-tpm", "replay", "calibrate"} <= set(sub.choices)
    for name, sp in sub.choices.items():
        for act in sp._actions:
            if act.option_strings and act.dest != "help":
                assert act.help and len(act.help) > 10, f"{name} {act.option_strings} lacks a help text"
    out = run("build-tpm", "--help").stdout
    for opt in ("--role", "--ngsim", "--commonroad", "--out", "--kappa", "--sigma-bins"):
        assert opt in out


def test_build_solve_inspect(tmp_path):
    data = tmp_path / "traj.csv"
    data.write_text("\n".join(",".join(raw_fields(*r)) for r in scenario_rows()))
    tpm = tmp_path / "lkv_tpm.npz"
    r = run("build-tpm", "--role", "lkv", "--ngsim", str(data), "--out", str(tpm))
    assert r.returncode == 0, r.stderr
    assert "1 interactions" in r.stdout
    cfg = small_config("lkv")
    cfg["grid"].update(x_rel=[-20.0, 20.0, 6], v_int=[-4.0, 4.0, 3])
    cfg_file = tmp_path / "lkv.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg))
    pol = tmp_path / "lkv.npz"
    r = run("solve", "--config", str(cfg_file), "--tpm", str(tpm), "--out", str(pol), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "converged True" in r.stdout and "policy changes" in r.stdout
    p = load_policy(pol)
    assert p.role == "lkv" and len(p.meta["tpm_sha256"]) == 64
    r = run("inspect", str(pol), "--plot", str(tmp_path / "pol.png"))
    assert r.returncode == 0 and "policy for the LKV" in r.stdout
    assert (tmp_path / "pol.png").stat().st_size > 5000
    r = run("inspect", str(tpm), "--plot", str(tmp_path / "tpm.png"))
    assert r.returncode == 0 and "TPM for the LKV" in r.stdout and "sha256" in r.stdout
    assert (tmp_path / "tpm.png").stat().st_size > 5000


def test_mismatched_role_and_bad_inputs(tmp_path):
    cfg_file = tmp_path / "lcv.yaml"
    cfg_file.write_text(yaml.safe_dump(small_config("lcv")))
    from policy_tools.defaults import tpm_path

    r = run("solve", "--config", str(cfg_file), "--tpm", str(tpm_path("lkv")), "--out", str(tmp_path / "x.npz"))
    assert r.returncode != 0 and "needs a TPM built with --role lcv" in r.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("role: lkv\ndt: 0.5\n")
    r = run("solve", "--config", str(bad), "--tpm", str(tpm_path("lkv")), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and "bad.yaml: missing field 'gamma'" in r.stderr
    r = run("build-tpm", "--role", "lkv", "--ngsim", str(tmp_path / "none.csv"), "--out", str(tmp_path / "t.npz"))
    assert r.returncode == 2 and "none.csv: no such NGSIM file" in r.stderr
