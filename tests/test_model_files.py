"""TPM and policy files: round trips, every way a file can be wrong, the shipped defaults, look-ups."""
from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from conftest import small_config

from policy_tools import load_policy, npzfile
from policy_tools.defaults import check_defaults, tpm_path
from sim_bridge.evaluation.human_reference import check_human_reference
from policy_tools.mdp import MDPConfig
from policy_tools.npzfile import ModelFileError
from policy_tools.policy import Policy
from policy_tools.tpm import TPM, Samples, build


@pytest.fixture()
def policy_file(tmp_path):
    cfg = MDPConfig.from_dict(small_config("lcv"))
    rng = np.random.default_rng(0)
    table = rng.integers(0, len(cfg.action_values), cfg.shape).astype(np.int32)
    p = Policy(cfg, table, rng.normal(size=cfg.shape), {"tpm_sha256": "0" * 64})
    path = tmp_path / "p.npz"
    p.save(path)
    return path, p


def test_shipped_tpms_are_distributions_with_provenance():
    for role in ("lkv", "lcv"):
        t = TPM.load(tpm_path(role))
        assert t.role == role
        assert np.allclose(t.probs.sum(axis=(3, 4)), 1.0) and np.all(t.probs >= 0)
        assert t.provenance["interactions"] >= 15 and t.provenance["samples"] > 500
        assert all(len(s["sha256"]) == 64 for s in t.provenance["sources"])
        # every bin keeps its own and its neighbourhood's effective sample count
        assert t.n_own.sum() == pytest.approx(t.provenance["samples"])
        assert np.all(t.n_nb >= 0)
        # every real lane change counted once, with the counts per folder; the smoothing chosen by grouped CV
        by = t.provenance["interactions_by_folder"]
        assert sum(c["unique"] for c in by.values()) == t.provenance["interactions"]
        assert by["commonroad_ngsim_extra/2017a"]["duplicates"] > 0
        cv = t.provenance["smoothing_cv"]
        assert cv["chosen"]["smoothing"] == vars(t.smoothing)
        assert cv["chosen"]["mean_loglik"] > cv["baselines"]["unsmoothed"]["mean_loglik"]
        assert cv["chosen"]["mean_loglik"] >= cv["baselines"]["pooled"]["mean_loglik"]
        assert set(t.provenance["excluded"]) == {"USA_US101-3_3_T-1.xml", "USA_US101-3_5_T-1.xml",
                                                 "USA_US101-6_2_T-1.xml", "USA_US101-32_1_T-1.xml"}


def test_shipped_tpms_rederive_exactly(data_dir):
    assert check_defaults(data_dir) + check_human_reference(data_dir) == []


def test_tpm_smoothing_borrows_strength():
    s = Samples(np.zeros(20), np.full(20, 2.0), np.zeros(20), np.full(20, 1.0), np.zeros(20))
    t = build(s, "lcv")
    busy = t.distribution(0.0, 2.0, 0.0)[:, 0]
    empty = t.distribution(40.0, 0.0, 4.0)[:, 0]  # no sample anywhere near: the pooled data
    assert busy.sum() == pytest.approx(1) and empty.sum() == pytest.approx(1)
    assert busy[5] == pytest.approx(20 / 24 + 4 / 24 * 1.0, abs=1e-6)  # a_X = +1 node, kappa = 4
    assert empty[5] == pytest.approx(1.0)
    assert t.on_grid(np.array([0.0]), np.array([2.0]), np.array([0.0])).sum() == pytest.approx(1)


def test_policy_round_trip(policy_file):
    path, p = policy_file
    q = load_policy(path)
    assert q.role == "lcv" and np.array_equal(q.table, p.table) and np.allclose(q.value, p.value)
    assert q.meta["tpm_sha256"] == "0" * 64 and q.meta["version"] == 1


def _rewrite(path, change_meta=None, drop=None, replace=None):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("meta")))
    if change_meta:
        meta.update(change_meta)
    if drop:
        arrays.pop(drop)
    if replace:
        arrays.update(replace)
    with open(path, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)


def test_corrupt_truncated_and_foreign_files_are_rejected(policy_file, tmp_path):
    path, _ = policy_file
    data = path.read_bytes()
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="trunc.npz: corrupt or truncated"):
        load_policy(trunc)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(ModelFileError, match="junk.npz: corrupt or truncated"):
        load_policy(junk)
    with pytest.raises(ModelFileError, match="no such"):
        load_policy(tmp_path / "none.npz")
    with pytest.raises(ModelFileError, match="'format' is 'lane-change-policy', expected 'lane-change-tpm'"):
        TPM.load(path)


def test_version_and_grid_mismatches_are_rejected(policy_file):
    path, p = policy_file
    _rewrite(path, change_meta={"version": 99})
    with pytest.raises(ModelFileError, match="'version' is 99"):
        load_policy(path)
    _rewrite(path, change_meta={"version": 1}, replace={"action_index": p.table[:-1].astype(np.int16)})
    with pytest.raises(ModelFileError, match="'action_index' has shape"):
        load_policy(path)
    _rewrite(path, replace={"action_index": np.full(p.cfg.shape, 999, np.int16)})
    with pytest.raises(ModelFileError, match="outside the 27 actions"):
        load_policy(path)
    _rewrite(path, drop="value")
    with pytest.raises(ModelFileError, match="missing array 'value'"):
        load_policy(path)


def test_pickled_arrays_are_refused(policy_file):
    path, _ = policy_file
    with zipfile.ZipFile(path, "a") as z:
        import io
        buf = io.BytesIO()
        np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
        z.writestr("extra.npy", buf.getvalue())
    with pytest.raises(ModelFileError, match="corrupt or truncated"):
        npzfile.load(path, "lane-change-policy", 1, {})


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "interpreted"])
def test_lookup_nearest_linear_and_clamping(compiled):
    cfg = MDPConfig.from_dict(small_config("lkv"))
    # a table whose action index grows with X_rel: a_X = -4 .. 4 across the X nodes
    xi = np.arange(cfg.shape[0])
    table = np.broadcast_to((xi * 8 // (cfg.shape[0] - 1))[:, None, None, None, None], cfg.shape).astype(np.int32)
    p = Policy(cfg, table, np.zeros(cfg.shape), compiled=compiled)
    x_nodes = cfg.state_axes[0].values
    assert p.action([x_nodes[3], 2.0, 0.0, 0.0, 0.0])[0] == cfg.action_values[table[3, 0, 0, 0, 0], 0]
    assert not p.last_clamped
    between = 0.25 * x_nodes[3] + 0.75 * x_nodes[4]
    assert p.action([between, 2.0, 0.0, 0.0, 0.0])[0] == cfg.action_values[table[4, 0, 0, 0, 0], 0]
    p.lookup = "linear"
    a3, a4 = cfg.action_values[table[3, 0, 0, 0, 0], 0], cfg.action_values[table[4, 0, 0, 0, 0], 0]
    assert p.action([between, 2.0, 0.0, 0.0, 0.0])[0] == pytest.approx(0.25 * a3 + 0.75 * a4)
    assert p.action([1e6, 2.0, 0.0, 0.0, 0.0])[0] == 4.0 and p.last_clamped
    acts, clamped = p.actions([[0, 2, 0, 0, 0], [0, 99, 0, 0, 0]])
    assert acts.shape == (2, 1) and clamped.tolist() == [False, True]
    with pytest.raises(ValueError, match="5 components"):
        p.action([0, 0, 0])


def _multilinear(p: Policy, s: np.ndarray) -> np.ndarray:
    """The linear look-up written independently: the state clamped onto the grid, the 2^5 surrounding nodes'
    actions weighted by the outer product of the per-axis weights."""
    idx, wts = [], []
    for a, q in zip(p.cfg.state_axes, s):
        u = (min(max(q, a.lo), a.lo + a.step * (a.n - 1)) - a.lo) / a.step if a.n > 1 else 0.0
        i0 = min(int(np.floor(u)), max(a.n - 2, 0))
        f = u - i0
        idx.append([i0, min(i0 + 1, a.n - 1)])
        wts.append([1.0 - f, f])
    w = np.einsum("a,b,c,d,e->abcde", *map(np.array, wts))
    return np.einsum("abcde,abcdek->k", w, p.action_values[p.table[np.ix_(*idx)]])


def test_the_interpreted_lookup_gives_the_compiled_bits(policy_file):
    """A driver node queries in the interpreter (no numba), the batch runs through numba: the same function, so
    the same bits, for states inside, outside, on nodes and on the grid's edges, in both look-ups; the linear one
    is also the multilinear interpolation written another way (to rounding)."""
    path, _ = policy_file
    fast, slow = load_policy(path, compiled=True), load_policy(path, compiled=False)
    cfg = fast.cfg
    lo = np.array([a.lo for a in cfg.state_axes])
    hi = np.array([a.lo + a.step * (a.n - 1) for a in cfg.state_axes])
    rng = np.random.default_rng(3)
    inside = lo + rng.random((300, 5)) * (hi - lo)
    around = lo - 0.2 * (hi - lo) + rng.random((300, 5)) * 1.4 * (hi - lo)
    nodes = np.array([[a.lo + a.step * rng.integers(0, a.n) for a in cfg.state_axes] for _ in range(100)])
    states = np.vstack([inside, around, nodes, lo, hi])
    clamped = {}
    for mode in ("nearest", "linear"):
        fast.lookup = slow.lookup = mode
        for i, s in enumerate(states):
            a, b = fast.action(s), slow.action(s)
            assert a.tobytes() == b.tobytes() and fast.last_clamped == slow.last_clamped, (mode, s, a, b)
            clamped[i] = fast.last_clamped
            if mode == "linear":
                assert a == pytest.approx(_multilinear(fast, s), abs=1e-12), s
    assert not any(clamped[i] for i in range(300)) and any(clamped[i] for i in range(300, 600))
    assert not clamped[len(states) - 1]  # the upper edge is on the grid


def test_a_non_finite_state_is_refused_not_looked_up(policy_file):
    _, p = policy_file
    for mode in ("nearest", "linear"):
        p.lookup = mode
        with pytest.raises(ValueError, match=r"non-finite components \(y_rel=nan\)"):
            p.action([0.0, float("nan"), 0.0, 0.0, 0.0])
        with pytest.raises(ValueError, match="non-finite"):
            p.actions([[0.0, 0.0, float("inf"), 0.0, 0.0]])
