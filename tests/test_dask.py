"""Scale-out on a real Dask cluster started from the command line (``dask scheduler`` and two
``dask worker`` processes over TCP on 127.0.0.1): the same sweep and evaluation as the local process
pool, a worker killed mid-run, an unreachable scheduler."""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import small_config

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.2)
    raise TimeoutError(what)


@pytest.fixture
def cluster(tmp_path):
    """A scheduler and two single-threaded workers, each its own process group (a worker and its nanny
    die together, like a machine going away)."""
    from distributed import Client

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ)
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    procs = {"scheduler": subprocess.Popen([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                            "--no-dashboard"], stdout=open(logs / "scheduler.log", "w"),
                                           stderr=subprocess.STDOUT, start_new_session=True, env=env)}
    for name in ("w1", "w2"):
        procs[name] = subprocess.Popen([BIN / "dask", "worker", addr, "--nthreads", "1", "--nworkers", "1", "--name",
                                        name, "--no-dashboard", "--host", "127.0.0.1"],
                                       stdout=open(logs / f"{name}.log", "w"), stderr=subprocess.STDOUT,
                                       start_new_session=True, env=env)
    try:
        with Client(addr, timeout=30) as c:
            c.wait_for_workers(2, timeout=60)
        yield addr, procs
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _small_configs(tmp_path) -> tuple[Path, Path]:
    """Both roles' MDPs on grids of about 10,000 states (the claims here are about where a solve runs, not its
    size: a solve takes about 0.2 s instead of 1-2 s)."""
    paths = []
    for role in ("lkv", "lcv"):
        cfg = small_config(role) | {"name": role}
        cfg["grid"] = cfg["grid"] | {"x_rel": [-20.0, 20.0, 6], "v_int": [-4.0, 4.0, 3]}
        p = tmp_path / f"{role}.yaml"
        p.write_text(yaml.safe_dump(cfg))
        paths.append(p)
    return tuple(paths)


def _tools(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([BIN / "policy-tools", *args], capture_output=True, text=True, env=env, timeout=900)


def test_sweep_and_evaluation_on_a_cli_cluster_equal_the_local_run(cluster, tmp_path):
    from policy_tools import load_policy

    addr, _ = cluster
    lkv_cfg, lcv_cfg = _small_configs(tmp_path)
    common = ["sweep", "--alpha-agg=-0.01,0.01", "--beta-agg=0", "--lkv-config", str(lkv_cfg), "--lcv-config",
              str(lcv_cfg), "--quiet"]
    local = _tools(*common, "--out", str(tmp_path / "zoo_local"))
    remote = _tools(*common, "--out", str(tmp_path / "zoo_dask"), "--scheduler", addr)
    assert local.returncode == 0, local.stderr
    assert remote.returncode == 0, remote.stderr
    files = sorted(p.name for p in (tmp_path / "zoo_local").glob("*.npz"))
    assert len(files) == 3 and files == sorted(p.name for p in (tmp_path / "zoo_dask").glob("*.npz"))
    for f in files:
        a, b = load_policy(tmp_path / "zoo_local" / f), load_policy(tmp_path / "zoo_dask" / f)
        np.testing.assert_array_equal(a.table, b.table)
        np.testing.assert_array_equal(a.value, b.value)
    # a finished sweep is not solved again
    again = _tools(*common, "--out", str(tmp_path / "zoo_dask"), "--scheduler", addr)
    assert again.returncode == 0 and "3 policies" in again.stdout
    # an evaluation that picks its LKV from the zoo: byte-identical results on the pool and on the cluster
    zoo = tmp_path / "zoo_dask"
    ev = ["evaluate", "--pairs", f"sdp:{zoo}@alpha_agg=0.01/gt,idm/sdp:{zoo}@beta_agg=0,idm/gt", "--runs", "30",
          "--no-figures"]
    r1 = _tools(*ev, "--out", str(tmp_path / "ev_pool"))
    r2 = _tools(*ev, "--out", str(tmp_path / "ev_dask"), "--scheduler", addr)
    assert r1.returncode == 0, r1.stderr
    assert r2.returncode == 0, r2.stderr
    assert (tmp_path / "ev_pool/results.csv").read_bytes() == (tmp_path / "ev_dask/results.csv").read_bytes()


def test_a_worker_killed_mid_run_loses_nothing(cluster, tmp_path):
    addr, procs = cluster
    ev = ["evaluate", "--pairs", "idm/gt,idm/sdp,sdp/gt", "--runs", "100", "--conditions", "nominal,harsh",
          "--no-figures"]  # 12 tasks of 50 runs: the kill comes after the first, long before the last
    ref = _tools(*ev, "--out", str(tmp_path / "ev_pool"))
    assert ref.returncode == 0, ref.stderr
    run = subprocess.Popen([BIN / "policy-tools", *ev, "--out", str(tmp_path / "ev_dask"), "--scheduler", addr],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    progress = ""
    while not [n for n in re.findall(r"(\d+)/600", progress) if int(n) > 0]:
        chunk = run.stderr.read(16)
        assert chunk, f"the evaluation ended before any progress: {progress}"
        progress += chunk
    os.killpg(procs["w1"].pid, signal.SIGKILL)  # the worker and its nanny: no restart
    killed_while_running = run.poll() is None
    out, err = run.communicate(timeout=600)
    assert run.returncode == 0, progress + err
    assert killed_while_running
    assert procs["w1"].wait(10) is not None
    assert (tmp_path / "ev_pool/results.csv").read_bytes() == (tmp_path / "ev_dask/results.csv").read_bytes()


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path):
    port = _free_port()  # nothing listens there
    t = time.monotonic()
    r = _tools("evaluate", "--pairs", "idm/gt", "--runs", "2", "--conditions", "nominal", "--no-figures",
               "--out", str(tmp_path / "ev"), "--scheduler", f"tcp://127.0.0.1:{port}")
    assert r.returncode == 2
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in r.stderr
    assert "Traceback" not in r.stderr and time.monotonic() - t < 60
    bad = _tools("sweep", "--alpha-agg=0", "--out", str(tmp_path / "z"), "--scheduler", "tcp://127.0.0.1")
    assert bad.returncode != 0 and "give the port too" in bad.stderr


def test_a_scheduler_without_workers_says_so_and_its_loss_is_one_line(tmp_path):
    """`--scheduler` naming a real scheduler with no worker (before: '0/4' and nothing more): the command says
    what it waits for within seconds; the scheduler then killed mid-run: one line naming it, no traceback."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    sched = subprocess.Popen([BIN / "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for(lambda: socket.socket().connect_ex(("127.0.0.1", port)) == 0, 60, "the scheduler did not start")
        run = subprocess.Popen([BIN / "policy-tools", "evaluate", "--pairs", "idm/gt", "--runs", "4", "--conditions",
                                "nominal", "--no-figures", "--out", str(tmp_path / "ev"), "--scheduler", addr],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        said = ""
        while "for Dask workers" not in said:
            line = run.stderr.readline()
            assert line, f"the command ended without saying what it waits for: {said}"
            said += line
        assert f"none is connected to {addr}; start them with `dask worker {addr}`" in said, said
        os.killpg(sched.pid, signal.SIGKILL)
        _, err = run.communicate(timeout=120)
    finally:
        if sched.poll() is None:
            os.killpg(sched.pid, signal.SIGKILL)
        sched.wait()
    assert run.returncode == 2, err
    errors = [ln for ln in err.splitlines() if "error" in ln.lower()]
    assert len(errors) == 1 and f"the Dask scheduler at {addr} went away mid-run" in errors[0], err
    assert "Traceback" not in err and not (tmp_path / "ev").exists()
