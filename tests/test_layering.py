"""The architecture as the imports show it: every package imports only from the packages below it, and no
two modules import each other (directly or round a longer circle), read from the source with ``ast``
(imports inside functions count: a lazy import is still a dependency)."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import small_config

ROOT = Path(__file__).resolve().parents[1]
#: bottom to top: the data-to-policy tools, the simulation core and its adapters, the command line, the ROS nodes
LAYERS = {"policy_tools": ROOT / "policy_tools", "sim_bridge": ROOT / "sim_bridge",
          "lane_change_cli": ROOT / "lane_change_cli",
          "lane_change_sim": ROOT / "ros2_ws" / "src" / "lane_change_sim" / "lane_change_sim"}
RANK = {name: i for i, name in enumerate(LAYERS)}


def module_name(pkg: str, path: Path) -> str:
    rel = path.relative_to(LAYERS[pkg]).with_suffix("")
    parts = [pkg, *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(pkg: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports (``from .x import y`` resolved; ``y`` when it is a module)."""
    me = module_name(pkg, path)
    base = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                root = ".".join(base[: len(base) - node.level + 1])
                mod = f"{root}.{node.module}" if node.module else root
            else:
                mod = node.module or ""
            names = [f"{mod}.{a.name}" for a in node.names]  # a module imported by name, else the module it is in
        else:
            continue
        for n in names:
            while n and n not in known:
                n = n.rpartition(".")[0]
            if n and n != me:
                out.add(n)
    return out


def graph() -> dict[str, set[str]]:
    files = {module_name(pkg, f): (pkg, f) for pkg, d in LAYERS.items() for f in sorted(d.rglob("*.py"))}
    known = set(files)
    return {m: imports_of(pkg, f, known) for m, (pkg, f) in files.items()}


def upward_imports(g: dict[str, set[str]]) -> list[str]:
    rank = lambda m: RANK[m.split(".")[0]]  # noqa: E731
    return sorted(f"{m} imports {d}" for m, deps in g.items() for d in deps if rank(d) > rank(m))


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_module_imports_from_a_package_above_it():
    assert upward_imports(graph()) == []


def test_no_two_modules_import_each_other():
    assert circles(graph()) == []


def test_the_checker_finds_an_upward_import_and_a_circle():
    """The two checks can fail: a made-up graph with both faults is caught."""
    g = {"policy_tools.a": {"sim_bridge.b"}, "sim_bridge.b": {"policy_tools.a"}, "policy_tools.c": set()}
    assert upward_imports(g) == ["policy_tools.a imports sim_bridge.b"]
    assert circles(g) == [["policy_tools.a", "sim_bridge.b"]]
    assert len(graph()) > 40  # the real tree is read (every package found)


def test_a_runs_start_imports_no_numba_where_nothing_is_compiled(tmp_path):
    """numba's import costs 0.3-0.9 s on this machine: the launcher's `policy-tools prepare` of policies already
    solved (before the clock starts) and the modules of the nodes (before any joins the domain) do without it, and
    so does an SDP driver loading and querying its policy (the interpreter's look-up; the numba one would fail
    this); a GT driver loads it before it joins (``before_joining``).  Checked in a fresh interpreter, with the
    default policies' cache files present (solving would need numba)."""
    pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed")
    code = """
import sys
from policy_tools.policies import default_policy_file
for role in ("lkv", "lcv"):
    f = default_policy_file(role, "")
    f.parent.mkdir(parents=True, exist_ok=True)
    f.touch()
from lane_change_cli.main import main
assert main(["prepare", "--quiet"]) == 0
print("prepare", "numba" in sys.modules)
import lane_change_sim.drivers, lane_change_sim.mcap_recorder, lane_change_sim.rerun_bridge
import lane_change_sim.scenario_supervisor, lane_change_sim.sim_clock, lane_change_sim.vehicle_dynamics
print("nodes", "numba" in sys.modules)
import numpy as np
from lane_change_sim.drivers import _load_sdp_code
from policy_tools import load_policy
from policy_tools.mdp import MDPConfig
from policy_tools.policy import Policy
from sim_bridge.core.drivers import SdpDriver
_load_sdp_code()
cfg = MDPConfig.from_dict(CONFIG)
Policy(cfg, np.zeros(cfg.shape, np.int32), np.zeros(cfg.shape), compiled=False).save("p.npz")
SdpDriver(load_policy("p.npz", "linear", compiled=False), "lcv").policy.action(np.zeros(5))
print("sdp driver", "numba" in sys.modules)
"""
    env = {**os.environ, "LANE_CHANGE_CACHE": str(tmp_path / "cache")}
    code = f"CONFIG = {small_config('lcv')!r}\n" + code
    r = subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[-4:] == ["prepare False", "nodes False", "sdp driver False", ""], r.stdout


def test_a_refused_solve_or_sweep_loads_no_numba(tmp_path):
    """A solve or sweep refused for its inputs (a config field, the other role's TPM, a grid over the memory
    budget, a weight of the role not swept) says so before the compiled solver is imported: 0.3 s a refusal
    instead of 0.85-1.0 s.  Checked in a fresh interpreter; each refusal exits 2."""
    import yaml

    models = ROOT / "policy_tools" / "models"
    cfg = yaml.safe_load((models / "lkv.yaml").read_text())
    bad = tmp_path / "gamma.yaml"
    bad.write_text(yaml.safe_dump({**cfg, "gamma": 1.5}))
    huge = tmp_path / "huge.yaml"
    huge.write_text(yaml.safe_dump({**cfg, "grid": {**cfg["grid"], "x_rel": [-40.0, 40.0, 4001]}}))
    out = str(tmp_path / "p.npz")
    code = f"""
import sys
from lane_change_cli.main import main
for args in (["solve", "--config", {str(bad)!r}, "--tpm", {str(models / 'lkv_tpm.npz')!r}, "--out", {out!r}],
             ["solve", "--config", {str(models / 'lkv.yaml')!r}, "--tpm", {str(models / 'lcv_tpm.npz')!r}, "--out", {out!r}],
             ["solve", "--config", {str(huge)!r}, "--tpm", {str(models / 'lkv_tpm.npz')!r}, "--out", {out!r}],
             ["sweep", "--role", "lkv", "--beta-agg=0", "--out", {str(tmp_path / 'zoo')!r}]):
    print(main(args), "numba" in sys.modules)
"""
    env = {**os.environ, "LANE_CHANGE_MEMORY_BUDGET": "1GiB"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[-5:] == ["2 False"] * 4 + [""], r.stdout + r.stderr
    for says in ("field 'gamma'", "lcv_tpm.npz is the LCV's model", "huge.yaml: a solve of its grid 4001 x",
                 "--beta-agg is for the LCV"):
        assert says in r.stderr, (says, r.stderr)
