"""Bad input gets a one-line message naming the option (or file) and its value, and a non-zero exit,
never a traceback (a catalogue; each case asserts the exit status and the message): options, output
folders, a TPM of another step, unconverged policies, the same file twice, sizes over the memory budget,
and broken MCAP files; nothing is written or changed before the input is checked."""
from __future__ import annotations

import os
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
    (["--seed", "-3"], "--seed must be an integer in [0, 4294967295], got '-3'"),
    (["--only", "foo"], "--only takes core, lkv, lcv (comma-separated) or all, got 'foo'"),
    (["--only", ","], "--only takes core, lkv, lcv (comma-separated) or all, got ','"),
    (["--lkv", "idm", "--lkv-policy", "aggressive"], "--lkv-policy is for an SDP LKV, but --lkv is idm"),
    (["--lcv", "gt", "--lcv-policy", "x.npz"], "--lcv-policy is for an SDP LCV, but --lcv is gt"),
    (["--lkv", "gt"], "--lkv must be sdp, idm, human or a peer (sumo:lc2013, sumo:sl2015, highway:idm), got 'gt'"),
    (["--lcv", "highway:idm"], "--lcv must be sdp, gt, human or a peer (sumo:lc2013, sumo:sl2015, highway:mobil), got 'highway:idm'"),
    (["--lcv", "sumo:lc2013@tau=1 2"], "a driver name must not contain quotes or spaces"),
    (["--human-vehicle-model", "tank"], "--human-vehicle-model must be point_mass, ks or st, got 'tank'"),
    (["--frobnicate"], "unknown option --frobnicate"),
])
def test_run_scenario_usage_errors(tmp_path, args, message):
    r = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert r.returncode == 64 and message in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "bags").exists()  # nothing written before the input is validated


@pytest.mark.parametrize("args, message", [
    (["evaluate", "--runs", "0", "--out", "{tmp}/e"], "argument --runs: expected an integer >= 1, got '0'"),
    (["evaluate", "--runs", "-1", "--out", "{tmp}/e"], "argument --runs: expected an integer >= 1, got '-1'"),
    (["evaluate", "--pairs", "gt/idm", "--out", "{tmp}/e"], "pair 'gt/idm' is not LKV/LCV"),
    (["inspect", "{tmp}/none.npz"], "none.npz"),
    (["inspect", "{model}", "--at", "0", "nan", "0", "0", "0"], "argument --at: expected a finite number, got 'nan'"),
    (["validate-tpm", "--role", "lkv", "--folds", "1"], "argument --folds: expected an integer in [2, 1000], got '1'"),
    (["evaluate", "--pairs", "sdp:{tmp}@alpha_agg=0/gt", "--runs", "2", "--out", "{tmp}/e"], "index.json does not exist"),
    (["sweep", "--alpha-agg", "x", "--out", "{tmp}/z"], "argument --alpha-agg: 'x': item 'x' is not a finite number"),
    (["sweep", "--alpha-agg=0", "--out", "{tmp}/z", "--scheduler", "tcp://127.0.0.1"], "give the port too"),
])
def test_policy_tools_errors(tmp_path, data_dir, args, message):
    from policy_tools.defaults import tpm_path

    args = [a.format(tmp=tmp_path, model=tpm_path("lkv")) for a in args]
    r = subprocess.run([str(TOOLS), *args], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and message in r.stderr and "Traceback" not in r.stderr, r.stderr


# ---- policy-tools: options, output folders, sizes (nothing is written before the input is checked) ----

def _tools(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(TOOLS), *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def _tree(root: Path) -> dict[str, bytes]:
    """Every path under ``root`` with its bytes (folders as b'/'): to see that nothing was written or changed."""
    return {str(p.relative_to(root)): b"/" if p.is_dir() else p.read_bytes() for p in sorted(root.rglob("*"))}


def _expect(r: subprocess.CompletedProcess, status: int, *messages: str) -> None:
    assert r.returncode == status, (r.returncode, r.stderr)
    for m in messages:
        assert m in r.stderr, (m, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr


CFG = REPO / "policy_tools/models/lkv.yaml"
TPM_FILE = REPO / "policy_tools/models/lkv_tpm.npz"


@pytest.mark.parametrize("args, messages", [
    # 1. --runs: not an integer, and an integer whose results could not be held
    (["evaluate", "--runs", "1e20", "--out", "{tmp}/e"], ["--runs 100000000000000000000: 800,000,000,000,000,000,000 runs",
                                                         "over the memory budget"]),
    (["evaluate", "--runs", "x", "--out", "{tmp}/e"], ["argument --runs: expected an integer >= 1, got 'x'"]),
    (["evaluate", "--runs", str(10**20), "--pairs", "idm/gt", "--out", "{tmp}/e"],
     [f"--runs {10**20}: 200,000,000,000,000,000,000 runs (1 pairs x 2 conditions)", "over the memory budget of"]),
    # 5. --out: a non-empty folder (only a sweep resumes in its own zoo), a file, a path under a file
    (["evaluate", "--runs", "1", "--pairs", "idm/gt", "--out", "{tmp}/full"],
     ["--out {tmp}/full: folder is not empty (holds notes.txt); give a new or empty folder"]),
    (["evaluate", "--runs", "1", "--pairs", "idm/gt", "--out", "{tmp}/afile"],
     ["--out {tmp}/afile: is a file, not a folder"]),
    (["evaluate", "--runs", "1", "--pairs", "idm/gt", "--out", "{tmp}/afile/e"],
     ["--out {tmp}/afile/e: {tmp}/afile is a file, not a folder"]),
    (["sweep", "--alpha-agg=0", "--role", "lkv", "--out", "{tmp}/full"], ["--out {tmp}/full: folder is not empty"]),
    (["replay", "--role", "lkv", "--out", "{tmp}/full"], ["--out {tmp}/full: folder is not empty"]),
    (["calibrate", "--role", "lkv", "--out", "{tmp}/afile"], ["--out {tmp}/afile: is a file, not a folder"]),
    (["solve", "--config", str(CFG), "--tpm", str(TPM_FILE), "--out", "{tmp}/afile/p.npz"],
     ["--out {tmp}/afile/p.npz: {tmp}/afile is a file, not a folder"]),
    (["build-tpm", "--role", "lkv", "--ngsim", "{tmp}/none.csv", "--out", "{tmp}/full"],
     ["--out {tmp}/full: is a folder"]),
    (["inspect", str(TPM_FILE), "--plot", "{tmp}/afile/x.png"], ["--plot {tmp}/afile/x.png: {tmp}/afile is a file"]),
    # 7. a TPM axis of a million bins, refused before any data is read
    (["build-tpm", "--role", "lkv", "--ngsim", "{tmp}/none.csv", "--x-rel=-30,50,1000000", "--out", "{tmp}/t.npz"],
     ["a TPM of x_rel 1000000 x y_rel 6 x vx_rel 11 bins and 9 x 5 outcomes would need about 177 GiB, over the "
      "memory budget"]),
    # 8. steps that are not multiples of the step, or not steps
    (["evaluate", "--decision-dt", "0.07", "--runs", "1", "--out", "{tmp}/e"],
     ["--decision-dt (0.07) must be a multiple of --dt (0.05)"]),
    (["evaluate", "--dt", "0.2", "--runs", "1", "--out", "{tmp}/e"], ["argument --dt: expected a finite number in [0.01, 0.05], got '0.2'"]),
    (["build-tpm", "--role", "lkv", "--ngsim", "{tmp}/none.csv", "--step", "0", "--out", "{tmp}/t.npz"],
     ["argument --step: expected a finite number in (0, 10], got '0'"]),
])
def test_policy_tools_refuses_before_writing(tmp_path, args, messages):
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("someone's notes")
    before = _tree(tmp_path)
    r = _tools(*(a.format(tmp=tmp_path) for a in args))
    _expect(r, 2, *(m.format(tmp=tmp_path) for m in messages))
    assert _tree(tmp_path) == before  # nothing written or changed


def test_a_sweep_resumes_in_its_own_zoo_only(tmp_path):
    """5. A sweep's --out may be its own zoo (it resumes there, solving nothing again), not another folder."""
    zoo = tmp_path / "zoo"
    args = ["sweep", "--role", "lkv", "--alpha-agg=0", "--lkv-config", str(_small_cfg(tmp_path)), "--out", str(zoo),
            "--quiet"]
    first = _tools(*args)
    assert first.returncode == 0 and "1 policies" in first.stdout, first.stderr
    files = _tree(zoo)
    again = _tools(*args)
    assert again.returncode == 0 and "1 policies" in again.stdout, again.stderr
    assert _tree(zoo).keys() == files.keys()
    (zoo / "results.csv").write_text("")
    _expect(_tools(*args), 2, f"--out {zoo}: folder is not empty (holds index.json, lkv-")


def _small_cfg(tmp_path: Path, role: str = "lkv", **changes) -> Path:
    import yaml
    from conftest import small_config

    cfg = small_config(role)
    cfg["grid"].update(x_rel=[-20.0, 20.0, 6], v_int=[-4.0, 4.0, 3])
    for k, v in changes.items():
        cfg[k] = v if k != "grid" else {**cfg["grid"], **v}
    path = tmp_path / f"{role}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_a_tpm_of_another_step_is_refused(tmp_path):
    """2. A TPM built for 1 s with an MDP of dt 0.5 s, in solve and in sweep (its --lkv-config)."""
    from policy_tools.tpm import TPM

    tpm = TPM.load(TPM_FILE)
    tpm.provenance = {**tpm.provenance, "step_s": 1.0}
    tpm_file = tmp_path / "tpm_1s.npz"
    tpm.save(tpm_file)
    cfg = _small_cfg(tmp_path)
    r = _tools("solve", "--config", str(cfg), "--tpm", str(tpm_file), "--out", str(tmp_path / "p.npz"), "--quiet")
    _expect(r, 2, f"{cfg}: field 'dt' is 0.5 s, but {tpm_file} was built for a step of 1 s", "--step 0.5")
    assert not (tmp_path / "p.npz").exists()
    cfg_quarter = _small_cfg(tmp_path, dt=0.25)
    r = _tools("sweep", "--role", "lkv", "--alpha-agg=0", "--lkv-config", str(cfg_quarter),
               "--out", str(tmp_path / "z"))
    _expect(r, 2, f"{cfg_quarter}: field 'dt' is 0.25 s, but {TPM_FILE} was built for a step of 0.5 s")
    assert not (tmp_path / "z").exists()


def test_an_unconverged_policy_does_not_drive(tmp_path):
    """3. ``solve --max-iter 1`` writes a policy whose report says converged: false; the loader of every
    driver (evaluate, the ROS driver node: load_policy) refuses it, inspect still reads it."""
    from policy_tools import load_policy
    from policy_tools.npzfile import ModelFileError
    from policy_tools.policy import Policy

    pol = tmp_path / "p.npz"
    r = _tools("solve", "--config", str(_small_cfg(tmp_path)), "--tpm", str(TPM_FILE), "--out", str(pol),
               "--max-iter", "1", "--quiet")
    assert r.returncode == 3 and "converged False in 1 iterations" in r.stdout, r.stdout + r.stderr
    refusal = f"{pol}: field 'solver.converged' is false (policy iteration stopped after 1 iterations)"
    r = _tools("evaluate", "--pairs", f"sdp:{pol}/gt", "--runs", "1", "--out", str(tmp_path / "e"))
    _expect(r, 2, refusal, "larger --max-iter")
    assert not (tmp_path / "e").exists()
    with pytest.raises(ModelFileError, match=r"field 'solver.converged' is false"):
        load_policy(pol)
    assert load_policy(pol, allow_unconverged=True).meta["solver"]["converged"] is False
    assert Policy.load(pol).role == "lkv"
    assert _tools("inspect", str(pol)).returncode == 0


def test_a_grid_over_the_memory_budget_is_refused(tmp_path, monkeypatch):
    """7. A 4e8-state MDP: the solver's arrays are estimated and refused before anything is allocated."""
    from policy_tools.checks import BudgetError, memory_budget
    from policy_tools.mdp import MDPConfig
    from policy_tools.solve_checks import check_memory
    from policy_tools.tpm import TPM

    grid = {"x_rel": [-40.0, 40.0, 400], "y_rel": [-0.5, 4.5, 100], "vx_rel": [-5.0, 5.0, 100],
            "vy_rel": [-1.5, 1.5, 10], "v_int": [-7.0, 7.0, 10]}
    cfg = _small_cfg(tmp_path, grid=grid)
    r = _tools("solve", "--config", str(cfg), "--tpm", str(TPM_FILE), "--out", str(tmp_path / "p.npz"))
    _expect(r, 2, f"{cfg}: a solve of its grid 400 x 100 x 100 x 10 x 10 (400,000,000 states) would need about "
            "53.1 GiB",
            "over the memory budget of", "LANE_CHANGE_MEMORY_BUDGET")
    assert not (tmp_path / "p.npz").exists()
    # the budget: the environment raises (or lowers) it; a bad value is named
    big = MDPConfig.load(cfg)
    monkeypatch.setenv("LANE_CHANGE_MEMORY_BUDGET", "1TiB")
    assert memory_budget() == (2**40, "LANE_CHANGE_MEMORY_BUDGET=1TiB")
    check_memory(big, TPM.load(TPM_FILE))
    monkeypatch.setenv("LANE_CHANGE_MEMORY_BUDGET", "lots")
    with pytest.raises(BudgetError, match="LANE_CHANGE_MEMORY_BUDGET='lots': expected a size such as 16GiB"):
        memory_budget()


def _npy_header(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    import io

    import numpy as np

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_an_array_header_claiming_73_tib_is_refused_before_loading(tmp_path):
    """7. A policy whose 'value' header claims 10^13 float64 (73 TiB): refused from the header, by inspect
    and by the loader, before numpy allocates; an honest array over a (lowered) budget is refused too."""
    import zipfile

    src = tmp_path / "p.npz"
    r = _tools("solve", "--config", str(_small_cfg(tmp_path)), "--tpm", str(TPM_FILE), "--out", str(src), "--quiet")
    assert r.returncode == 0, r.stderr
    bad = tmp_path / "huge.npz"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(bad, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            zout.writestr(info.filename, _npy_header((10**13,)) + b"\0" * 16 if info.filename == "value.npy" else data)
    claim = (f"{bad}: array 'value' claims shape (10000000000000,) of float64 (80,000,000,000,000 bytes) but the "
             "file holds 16")
    _expect(_tools("inspect", str(bad)), 2, claim)
    _expect(_tools("evaluate", "--pairs", f"sdp:{bad}/gt", "--runs", "1", "--out", str(tmp_path / "e")), 2, claim)
    over = "its arrays would need about"
    _expect(_tools("inspect", str(src), env={"LANE_CHANGE_MEMORY_BUDGET": "1000B"}), 2, f"{src}: {over}",
            "over the memory budget of 1000 B (LANE_CHANGE_MEMORY_BUDGET=1000B")
    assert _tools("inspect", str(src)).returncode == 0


def test_the_same_file_twice_is_counted_once(tmp_path, data_dir):
    """4. build-tpm and validate-tpm given one CommonRoad file twice: its interactions count once."""
    from policy_tools.tpm import TPM

    f = str(data_dir / "commonroad_ngsim" / "USA_US101-10_1_T-1.xml")
    g = str(data_dir / "commonroad_ngsim" / "USA_US101-12_1_T-1.xml")
    once, twice = tmp_path / "once.npz", tmp_path / "twice.npz"
    for out, files in ((once, [f]), (twice, [f, f])):
        r = _tools("build-tpm", "--role", "lkv", "--commonroad", *files, "--out", str(out))
        assert r.returncode == 0, r.stderr
    a, b = TPM.load(once), TPM.load(twice)
    assert a.provenance["interactions"] == b.provenance["interactions"] > 0
    assert a.provenance["samples"] == b.provenance["samples"] and (a.counts == b.counts).all()
    assert "2 duplicates" in r.stdout
    v1 = _tools("validate-tpm", "--role", "lkv", "--commonroad", f, g, "--folds", "2")
    v2 = _tools("validate-tpm", "--role", "lkv", "--commonroad", f, f, g, "--folds", "2")
    assert v1.returncode == v2.returncode == 0, v1.stderr + v2.stderr
    first = lambda r: r.stdout.splitlines()[0]  # noqa: E731  "N unique interactions (G groups of files), S samples"
    assert first(v1) == first(v2) and "2 groups of files" in first(v2)


# ---- bag_tools and build-tpm --bag: truncated, bit-flipped, foreign and empty MCAP files ------------

BAG_TOOLS = Path(sys.executable).parent / "bag_tools"


def _bag(folder: Path) -> Path:
    """A small bag of this project's kind (BagWriter, several chunks); returns its .mcap file."""
    from policy_tools.data.bag import typestore
    from sim_bridge.recording.bag_writer import BagWriter

    ts = typestore()
    String = ts.types["std_msgs/msg/String"]

    def cdr(text: str) -> bytes:
        return bytes(ts.serialize_cdr(String(data=text), "std_msgs/msg/String"))

    with BagWriter(folder, chunk_size=1024) as w:
        w.add_metadata("run", {"seed": 1})
        w.add_topic("/run/initial_conditions", "std_msgs/msg/String")
        w.add_topic("/notes", "std_msgs/msg/String")
        w.write("/run/initial_conditions", 0, cdr('{"lane_width": 3.5, "dt": 0.05}'))
        for i in range(300):
            w.write("/notes", i * 50_000_000, cdr(f"note {i}"))
    return w.path


def _foreign(path: Path) -> None:
    """A valid MCAP file of another program: JSON messages, no ros2 profile."""
    import json

    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        ch = w.register_channel("/points", "json", w.register_schema("Point", "jsonschema", b'{"type": "object"}'))
        for i in range(5):
            w.add_message(ch, log_time=i, publish_time=i, data=json.dumps({"x": i}).encode())
        w.finish()


def _broken(kind: str, folder: Path) -> Path:
    """A bag folder whose .mcap file is ``kind``; returns the file."""
    f = _bag(folder)
    data = f.read_bytes()
    if kind == "flipped":
        f.write_bytes(data[:len(data) // 2] + bytes([data[len(data) // 2] ^ 0x04]) + data[len(data) // 2 + 1:])
    elif kind == "foreign":
        _foreign(f)
    elif kind == "empty":
        f.write_bytes(b"")
    elif kind == "header-only":  # cut inside the MCAP header record
        f.write_bytes(data[:20])
    return f


BAD_MCAP = {"flipped": "corrupt MCAP file (CRCValidationError: crc validation failed in",
            "foreign": "MCAP profile '', expected 'ros2': not a rosbag2 bag",
            "empty": "empty file, not an MCAP bag",
            "header-only": "ends before its MCAP header is complete: nothing to read"}


@pytest.mark.parametrize("kind", sorted(BAD_MCAP))
@pytest.mark.parametrize("command", ["info", "reindex", "to-rrd", "build-tpm"])
def test_a_bad_mcap_is_one_line_and_changes_nothing(tmp_path, kind, command):
    bag = tmp_path / "bag"
    f = _broken(kind, bag)
    before = _tree(tmp_path)
    if command == "build-tpm":
        r = _tools("build-tpm", "--role", "lkv", "--bag", str(bag), "--out", str(tmp_path / "t.npz"))
        prefix = "policy-tools build-tpm: error: "
    else:
        r = subprocess.run([str(BAG_TOOLS), command, str(bag)], capture_output=True, text=True, timeout=120)
        prefix = f"bag_tools {command}: "
    _expect(r, 2, f"{prefix}{f}: {BAD_MCAP[kind]}")
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert _tree(tmp_path) == before  # reindex did not rewrite it, to-rrd wrote no .rrd


def test_a_foreign_mcap_is_not_reindexed_and_a_killed_bag_is(tmp_path):
    """A truncated bag (a killed recorder's) is read up to its last complete chunk and reindexed once;
    a second reindex, a bare .mcap file and an -o under a file are refused without changes."""
    bag = tmp_path / "bag"
    f = _bag(bag)
    whole = f.read_bytes()
    f.write_bytes(whole[:len(whole) // 2])
    r = subprocess.run([str(BAG_TOOLS), "info", str(bag)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ends early (not closed by its recorder)" in r.stdout, r.stdout + r.stderr
    n = int(r.stdout.split("messages: ")[1].split()[0])
    assert 0 < n < 301
    refused = [(["reindex", str(f)], f"bag_tools reindex: {f}: reindex takes a bag folder (metadata.yaml and its "
                                     f".mcap file), not a file"),
               (["to-rrd", str(bag), "-o", str(f / "run.rrd")],
                f"bag_tools to-rrd: --out {f / 'run.rrd'}: {f} is a file")]
    for args, message in refused:
        before = _tree(tmp_path)
        r = subprocess.run([str(BAG_TOOLS), *args], capture_output=True, text=True, timeout=120)
        _expect(r, 2, message)
        assert _tree(tmp_path) == before
    r = subprocess.run([str(BAG_TOOLS), "reindex", str(bag)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and f"{n} messages; original kept as {f.name}.unindexed" in r.stdout, r.stderr
    r = subprocess.run([str(BAG_TOOLS), "info", str(bag)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and f"messages: {n} " in r.stdout and "ends early" not in r.stdout
    before = _tree(tmp_path)
    r = subprocess.run([str(BAG_TOOLS), "reindex", str(bag)], capture_output=True, text=True, timeout=120)
    _expect(r, 2, f"{f.name}.unindexed exists already (reindexed before)")
    assert _tree(tmp_path) == before


class _KillPoints:
    """The bag's raw file with every write short (at most ``step`` bytes: the writer must finish it) and the
    file's bytes kept after each system call that changes it: what a SIGKILL at that moment leaves."""

    def __init__(self, f, path: Path, step: int, flushed) -> None:
        self.f, self.path, self.step, self.flushed = f, path, step, flushed
        self.states: list[tuple[bytes, int]] = []  # (the file, messages whose flush had returned)

    def write(self, data) -> int:
        n = self.f.write(data[:self.step])
        self.states.append((self.path.read_bytes(), self.flushed()))
        return n

    def truncate(self, *size) -> int:
        n = self.f.truncate(*size)
        self.states.append((self.path.read_bytes(), self.flushed()))
        return n

    def seek(self, *args) -> int:
        return self.f.seek(*args)

    def tell(self) -> int:
        return self.f.tell()

    def close(self) -> None:
        self.f.close()


def test_a_recorder_killed_at_any_write_leaves_every_flushed_message(tmp_path):
    """CI once found a bag that neither reader could open (the writer had written a chunk over the
    provisional end of its last flush, a kill came before the next one, and the old end's footer was left
    at the file's end, its index pointing into the new chunk).  Here the file is taken after every system
    call of a recording (writes cut short at 200 bytes, many chunks and flushes): each state reads with
    no error, holds every message flushed before it and nothing but the first messages written, in order;
    and the states a kill leaves unfinished are reindexed into bags that rosbags opens."""
    from rosbags.highlevel import AnyReader

    from policy_tools.data.bag import BagContents, read_bag, typestore
    from sim_bridge.recording.bag_writer import BagWriter, reindex

    ts = typestore()
    String = ts.types["std_msgs/msg/String"]
    sent: list[bytes] = []
    flushed = [0]
    w = BagWriter(tmp_path / "bag", chunk_size=1024)
    kills = _KillPoints(w._file._f, w.path, 200, lambda: flushed[0])
    w._file._f = kills
    w.add_topic("/notes", "std_msgs/msg/String")
    for i in range(240):
        sent.append(bytes(ts.serialize_cdr(String(data=f"note {i} " + "x" * (i % 37)), "std_msgs/msg/String")))
        w.write("/notes", i * 50_000_000, sent[-1])
        if i % 12 == 11:
            w.flush()
            flushed[0] = i + 1
    w.close()
    flushed[0] = len(sent)
    meta = (tmp_path / "bag" / "metadata.yaml").read_bytes()
    assert len(kills.states) > 100
    unfinished = 0
    for k, (data, done) in enumerate(kills.states):
        f = tmp_path / f"state{k}.mcap"
        f.write_bytes(data)
        contents = BagContents()
        got = [m.data for m in read_bag(f, None, contents)]
        assert done <= len(got) and got == sent[:len(got)], (k, done, len(got), contents)
        if contents.truncated and unfinished % 4 == 0:  # a sample of the states without an end: reindexed
            folder = tmp_path / f"killed{k}"
            folder.mkdir()
            f.rename(folder / "bag_0.mcap")
            (folder / "metadata.yaml").write_bytes(meta)
            assert reindex(folder).truncated
            with AnyReader([folder]) as reader:
                assert [bytes(d) for _, _, d in reader.messages()] == got
        unfinished += bool(contents.truncated)
        f.unlink(missing_ok=True)
    assert unfinished > 0  # the cut writes were seen
    assert got == sent and not contents.truncated  # the last state: the closed bag


class _FullDisk(_KillPoints):
    """A raw file whose disk fills up once ``full`` is set: every write then fails with ENOSPC."""

    full = False

    def write(self, data) -> int:
        if self.full:
            import errno

            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def test_a_disk_that_stays_full_while_the_bag_rolls_back_leaves_it_readable(tmp_path):
    """The space a full disk's roll-back frees can be gone before the last seal's end is written back: the
    writer still refuses every later write with one DiskFullError that says so, closes without a traceback,
    and the file reads (cut short) with every message flushed before the disk filled."""
    from policy_tools.data.bag import BagContents, read_bag, typestore
    from sim_bridge.recording.bag_writer import BagWriter, DiskFullError

    ts = typestore()
    String = ts.types["std_msgs/msg/String"]
    w = BagWriter(tmp_path / "bag", chunk_size=1024)
    disk = _FullDisk(w._file._f, w.path, 1 << 20, lambda: 0)
    w._file._f = disk
    w.add_topic("/notes", "std_msgs/msg/String")
    sent = [bytes(ts.serialize_cdr(String(data=f"note {i}"), "std_msgs/msg/String")) for i in range(60)]
    for i, data in enumerate(sent[:40]):
        w.write("/notes", i * 50_000_000, data)
    w.flush()
    disk.full = True
    for i, data in enumerate(sent[40:], 40):
        try:
            w.write("/notes", i * 50_000_000, data)
        except DiskFullError:
            pass
    with pytest.raises(DiskFullError, match="ends without its index"):
        w.flush()
    w.close()
    contents = BagContents()
    got = [m.data for m in read_bag(w.path, None, contents)]
    assert got == sent[:40] and contents.truncated


# ---- numbers: one check (policy_tools.values) for options, config fields, node parameters and the environment:
# finite, of its kind, in its range; the message names the option or field, the file, the value and the range ----

BAG_PLAYER = Path(sys.executable).parent / "bag_player"
SIM_CLOCK = Path(sys.executable).parent / "sim_clock"


@pytest.mark.parametrize("args, message", [
    # each of these started a solve that never ended, or wrote a meaningless file with exit 0
    (["calibrate", "--role", "lkv", "--comfort", "nan", "--out", "{tmp}/c"],
     "argument --comfort: 'nan': item 'nan' is not a finite number in [0, 1e+06]"),
    (["calibrate", "--role", "lkv", "--safety-scale", "inf", "--out", "{tmp}/c"],
     "argument --safety-scale: 'inf': item 'inf' is not a finite number in [1e-06, 1e+06]"),
    (["sweep", "--alpha-agg=nan", "--role", "lkv", "--out", "{tmp}/z"],
     "argument --alpha-agg: 'nan': item 'nan' is not a finite number"),
    (["sweep", "--alpha-agg=1e308", "--role", "lkv", "--out", "{tmp}/z"],
     "field 'weights.alpha_agg' is 1e+308: expected a finite number in [-1e+06, 1e+06]"),
    (["solve", "--config", str(CFG), "--tpm", str(TPM_FILE), "--max-iter", "-3", "--out", "{tmp}/p.npz"],
     "argument --max-iter: expected an integer in [1, 100000], got '-3'"),
    (["build-tpm", "--role", "lkv", "--kappa", "inf", "--out", "{tmp}/t.npz"],
     "argument --kappa: expected a finite number in [0, 1e+12], got 'inf'"),
    (["build-tpm", "--role", "lkv", "--kappa", "nan", "--out", "{tmp}/t.npz"],
     "argument --kappa: expected a finite number in [0, 1e+12], got 'nan'"),
    (["build-tpm", "--role", "lkv", "--smooth-window", "0", "--out", "{tmp}/t.npz"],
     "argument --smooth-window: expected a finite number in (0, 30], got '0'"),
    (["build-tpm", "--role", "lkv", "--smooth-window=-5", "--out", "{tmp}/t.npz"],
     "argument --smooth-window: expected a finite number in (0, 30], got '-5'"),
    (["evaluate", "--seed", "-5", "--out", "{tmp}/e"], "argument --seed: expected an integer in [0, 4294967295], got '-5'"),
    (["evaluate", "--runs", "2.5", "--out", "{tmp}/e"], "argument --runs: expected an integer >= 1, got '2.5'"),
    (["evaluate", "--workers", "0", "--runs", "2", "--out", "{tmp}/e"], "argument --workers"),
])
def test_every_number_is_checked_before_any_work(tmp_path, args, message):
    r = _tools(*(a.format(tmp=tmp_path) for a in args))
    _expect(r, 2, message)
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize("args, message", [
    (["--rate", "nan"], "argument --rate: expected a finite number in (0, 1000], got 'nan'"),
    (["--rate", "0"], "argument --rate: expected a finite number in (0, 1000], got '0'"),
    (["--clock-hz", "0"], "argument --clock-hz: expected a finite number in (0, 10000], got '0'"),
    (["--delay", "-1"], "argument --delay: expected a finite number in [0, 3600], got '-1'"),
])
def test_bag_player_numbers(tmp_path, args, message):
    r = subprocess.run([str(BAG_PLAYER), str(tmp_path / "none"), *args], capture_output=True, text=True, timeout=60)
    _expect(r, 2, message)


@pytest.mark.parametrize("args, env, message", [
    (["--duration", "nan"], {}, "--duration must be a number in [0.1, 3600], got 'nan'"),
    (["--duration", "1e9"], {}, "--duration must be a number in [0.1, 3600], got '1e9'"),
    (["--realtime", "1e9"], {}, "--realtime SPEED must be a number in [0.05, 20], got '1e9'"),
    (["--dt", "0"], {}, "--dt must be a number in [0.01, 0.05], got '0'"),
    (["--decision-dt", "inf"], {}, "--decision-dt must be a number in [0.01, 1], got 'inf'"),
    (["--start-delay", "-1"], {}, "--start-delay must be a number in [0, 60], got '-1'"),
    (["--seed", "4294967296"], {}, "--seed must be an integer in [0, 4294967295], got '4294967296'"),
    ([], {"ROS_DOMAIN_ID": "300"}, "ROS_DOMAIN_ID must be an integer in [0, 232] (the ROS 2 range), got '300'"),
    ([], {"ROS_DOMAIN_ID": "x"}, "ROS_DOMAIN_ID must be an integer in [0, 232] (the ROS 2 range), got 'x'"),
])
def test_run_scenario_numbers(tmp_path, args, env, message):
    r = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30, cwd=tmp_path,
                       env={**os.environ, "ROS_DOMAIN_ID": "201", **env})
    assert r.returncode == 64 and message in r.stderr, r.stderr
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("param, message", [
    ("dt:=nan", "/sim_clock: parameter 'dt' is nan: expected a finite number"),
    ("dt:=inf", "/sim_clock: parameter 'dt' is inf: expected a finite number"),
    ("speed:=high", "/sim_clock: parameter 'speed' is 'high', expected a number"),
])
def test_node_parameters(param, message):
    from ros_helpers import ros_env  # the clock joins its domain before it reads its parameters

    env = ros_env()
    r = subprocess.run([str(SIM_CLOCK), "--ros-args", "-p", param], capture_output=True, text=True, timeout=60, env=env)
    _expect(r, 2, message)


def _cfg_file(tmp_path: Path, role: str = "lkv", weights: dict | None = None, **fields) -> Path:
    import yaml
    from conftest import small_config

    cfg = small_config(role)
    cfg["weights"].update(weights or {})
    cfg.update(fields)
    path = tmp_path / f"{role}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("role, weights, fields, message", [
    ("lkv", {"alpha_comf": float("inf")}, {}, "field 'weights.alpha_comf' is inf: expected a finite number in [0, 1e+06]"),
    ("lkv", {"alpha_comf": 1e308}, {}, "field 'weights.alpha_comf' is 1e+308: expected a finite number in [0, 1e+06]"),
    ("lkv", {"alpha_comf": -0.5}, {}, "field 'weights.alpha_comf' is -0.5: expected a finite number in [0, 1e+06]"),
    ("lkv", {"alpha_comf": "high"}, {}, "field 'weights.alpha_comf' is 'high': expected a finite number in [0, 1e+06]"),
    ("lkv", {"alpha_safe_x": 0.0}, {}, "field 'weights.alpha_safe_x' is 0.0: expected a finite number in (0, 1e+06]"),
    ("lkv", {}, {"gamma": 1.0}, "field 'gamma'"),
    ("lkv", {}, {"solver": {"eval_rtol": 0.0}}, "field 'solver.eval_rtol' is 0.0: expected a finite number in (0, 0.1]"),
    ("lkv", {}, {"solver": {"speed": 2}}, "unknown solver option(s) ['speed']"),
    ("lcv", {}, {"actions": {"ax": [-4.0, 4.0, 9]}}, "actions"),
])
def test_config_fields_are_checked_before_solving(tmp_path, role, weights, fields, message):
    cfg = _cfg_file(tmp_path, role, weights, **fields)
    tpm = REPO / f"policy_tools/models/{role}_tpm.npz"
    r = _tools("solve", "--config", str(cfg), "--tpm", str(tpm), "--out", str(tmp_path / "p.npz"))
    _expect(r, 2, f"{cfg}: ", message)
    assert not (tmp_path / "p.npz").exists()


def test_a_cache_that_is_a_file_is_named_at_once(tmp_path):
    (tmp_path / "cache").write_text("not a folder")
    r = _tools("prepare", env={"LANE_CHANGE_CACHE": str(tmp_path / "cache")})
    _expect(r, 2, f"LANE_CHANGE_CACHE={tmp_path}/cache: {tmp_path}/cache is a file, not a folder")


def test_inspect_outside_the_grid_says_where_it_draws(tmp_path):
    r = _tools("inspect", str(TPM_FILE), "--at", "1e9", "0", "0", "0", "0", "--plot", str(tmp_path / "x.png"))
    assert r.returncode == 0, r.stderr
    assert "--at X_REL=1e+09 is outside the grid [-30, 50]" in r.stdout + r.stderr and "nearest edge" in r.stdout + r.stderr


# ---- lists: an item given twice or unknown is refused, naming it; options that do not combine are refused ----

@pytest.mark.parametrize("args, message", [
    (["evaluate", "--pairs", "idm/gt,idm/gt", "--runs", "2", "--out", "{tmp}/e"],
     "argument --pairs: pair 'idm/gt' is given twice (its runs would count twice)"),
    (["evaluate", "--conditions", "nominal,nominal", "--runs", "2", "--out", "{tmp}/e"],
     "argument --conditions: 'nominal,nominal': 'nominal' is given twice"),
    (["evaluate", "--conditions", "nominal,wet", "--runs", "2", "--out", "{tmp}/e"],
     "argument --conditions: 'nominal,wet': unknown item 'wet' (expected nominal, harsh)"),
    (["evaluate", "--lkv-characters", "neutral,neutral", "--runs", "2", "--out", "{tmp}/e"],
     "--lkv-characters: 'neutral' is given twice"),
    (["evaluate", "--lkv-characters", "neutral", "--pairs", "idm/gt", "--runs", "2", "--out", "{tmp}/e"],
     "they do not combine with --pairs"),
    (["sweep", "--weights", "foo=1", "--alpha-agg=0", "--role", "lkv", "--out", "{tmp}/z"],
     "argument --weights: unknown item 'foo'"),
    (["sweep", "--weights", "alpha_comf=1,alpha_comf=2", "--alpha-agg=0", "--role", "lkv", "--out", "{tmp}/z"],
     "argument --weights: 'alpha_comf' is given twice"),
    (["sweep", "--alpha-agg=0,0", "--role", "lkv", "--out", "{tmp}/z"], "argument --alpha-agg: '0,0': '0' is given twice"),
    (["sweep", "--role", "lkv", "--beta-agg=0", "--out", "{tmp}/z"], "--beta-agg is for the LCV, which --role lkv does not sweep"),
    (["sweep", "--role", "lkv,lkv", "--alpha-agg=0", "--out", "{tmp}/z"], "argument --role: 'lkv,lkv': 'lkv' is given twice"),
    (["replay", "--role", "lkv", "--driver", "sdp,sdp", "--out", "{tmp}/r"], "--driver: 'sdp' is given twice"),
    (["calibrate", "--role", "lkv", "--comfort", "0.2,0.2", "--out", "{tmp}/c"], "argument --comfort: '0.2,0.2': '0.2' is given twice"),
])
def test_every_list_counts_each_item_once(tmp_path, args, message):
    r = _tools(*(a.format(tmp=tmp_path) for a in args))
    _expect(r, 2, message)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("only", ["lkv,lkv", "core,lcv,core"])
def test_run_scenario_only_counts_each_part_once(tmp_path, only):
    r = subprocess.run(["bash", str(SCRIPT), "--only", only], capture_output=True, text=True, timeout=30, cwd=tmp_path,
                       env={**os.environ, "ROS_DOMAIN_ID": "201"})
    assert r.returncode == 64 and "twice" in r.stderr and f"('{only}')" in r.stderr, r.stderr
