"""The paper's equations pinned by hand-worked numbers (eq. 5, 7, 12, the Bellman backup of eq. 9)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import small_config

from policy_tools.grid import Axis
from policy_tools.mdp import ConfigError, MDPConfig, next_state, safety_cost, stage_cost
from policy_tools.solver import Operator, initial_policy, policy_iteration, warm_start
from policy_tools.tpm import Samples, build


def tiny_tpm(role: str, ax: float = 0.0, ay: float = 0.0, n: int = 50):
    s = Samples(np.zeros(n), np.full(n, 2.0), np.zeros(n), np.full(n, ax), np.full(n, ay))
    return build(s, role)


def test_eq5_transition_by_hand():
    # X=10, Y=3.5, vX=-1, vY=-0.5, v_int=2; LCV (1, -0.5), LKV a_X=-2, the LKV decides; dt=0.5
    out = next_state(10.0, 3.5, -1.0, -0.5, 2.0, 1.0, -0.5, -2.0, -2.0, 0.5)
    assert out == pytest.approx((9.5, 3.25, 0.5, -0.75, 1.0), abs=1e-15)


def _cfg(role: str, **w) -> MDPConfig:
    d = small_config(role, **w)
    d["safety_eps"] = 1e-12
    return MDPConfig.from_dict(d)


def test_eq7_lkv_cost_by_hand():
    cfg = _cfg("lkv", alpha_safe_x=1.0, alpha_safe_y=1.0, alpha_comf=0.1, alpha_int=0.02, alpha_agg=0.01)
    # safety 1/sqrt(9+16)=0.2, comfort 0.1*4=0.4, intention 0.02*9=0.18, character 0.01*3=0.03
    assert stage_cost(cfg, 3.0, 4.0, 3.0, 2.0) == pytest.approx(0.81, abs=1e-9)


def test_eq12_lcv_cost_by_hand():
    cfg = _cfg("lcv", beta_safe_x=1.0, beta_safe_y=1.0, beta_comf_x=0.1, beta_comf_y=0.2, beta_int=0.01,
               beta_lc=0.05, beta_agg=0.02)
    # safety 1/sqrt(36+64)=0.1, comfort 0.1*1+0.2*0.25=0.15, intention 0.01*4+0.05*64=3.24, character 0.02*6
    assert stage_cost(cfg, -6.0, 8.0, 2.0, 1.0, 0.5) == pytest.approx(0.1 + 0.15 + 3.24 + 0.12, abs=1e-9)


def test_safety_cost_finite_at_zero_distance():
    cfg = MDPConfig.from_dict(small_config("lkv"))
    assert safety_cost(cfg, 0.0, 0.0) == pytest.approx(1 / np.sqrt(cfg.safety_eps))
    with pytest.raises(ConfigError, match="safety_eps"):
        MDPConfig.from_dict({**small_config("lkv"), "safety_eps": 0.0})


def test_config_errors_name_the_field():
    d = small_config("lcv")
    del d["weights"]["beta_lc"]
    with pytest.raises(ConfigError, match="weights.beta_lc"):
        MDPConfig.from_dict(d)
    with pytest.raises(ConfigError, match="gamma"):
        MDPConfig.from_dict({**small_config("lkv"), "gamma": 1.0})
    with pytest.raises(ConfigError, match="unknown weight"):
        MDPConfig.from_dict(small_config("lkv", beta_agg=1.0))


def test_one_state_bellman_backup_by_hand():
    """Q(s, a) for one grid state, interpolating by hand on a 2-node-per-axis grid."""
    d = {"role": "lkv", "dt": 0.5, "gamma": 0.9,
         "grid": {"x_rel": [0.0, 4.0, 2], "y_rel": [0.0, 2.0, 2], "vx_rel": [-1.0, 1.0, 2], "vy_rel": [-1.0, 1.0, 2],
                  "v_int": [-1.0, 1.0, 2]},
         "actions": {"ax": [-1.0, 1.0, 2]},
         "weights": {"alpha_safe_x": 1.0, "alpha_safe_y": 1.0, "alpha_comf": 0.5, "alpha_int": 0.25, "alpha_agg": 0.1}}
    cfg = MDPConfig.from_dict(d)
    # opponent: the LCV's a_X is +1 (prob 0.75) or -1 (0.25), a_Y = 0 (one outcome axis node... use a 1-node ay)
    n = 100
    ax = np.r_[np.full(75, 1.0), np.full(25, -1.0)]
    s = Samples(np.zeros(n), np.zeros(n), np.zeros(n), ax, np.zeros(n))
    tpm = build(s, "lkv", (Axis("x_rel", 0, 0, 1), Axis("y_rel", 0, 0, 1), Axis("vx_rel", 0, 0, 1)),
                Axis("ax", -1, 1, 2), Axis("ay", 0, 0, 1))
    J = np.arange(32, dtype=float).reshape(cfg.shape)  # J[i,j,k,l,m] = 16i+8j+4k+2l+m
    op = Operator(cfg, tpm)
    pol = np.zeros(cfg.shape, np.int32)  # a_X = -1 everywhere
    # state: X=0, Y=0, vX=+1, vY=+1, v_int=+1; own action a=-1
    # X' = 0.5 -> weight 0.125 on X=4; Y' = 0.5 -> 0.25 on Y=2; v_int' = 0.5 -> 0.75 on v=+1; vY' = 1 (clamped)
    # vX' = 1 + (w + 1) * 0.5: w=+1 -> 2 (clamped to node 1); w=-1 -> 1 (node 1)
    ev = 16 * 0.125 + 8 * 0.25 + 4 * 1.0 + 2 * 1.0 + 1 * 0.75
    g = 1 / np.sqrt(0 + 0 + cfg.safety_eps) + 0.5 * 1 + 0.25 * 1 + 0.1 * 0
    expected_next = op.expected_next(J, pol)[0, 0, 1, 1, 1]
    assert expected_next == pytest.approx(ev, abs=1e-12)
    pol_new, q, _ = op.improve(J, pol)
    # a=+1: v_int' = 1.5 (clamped 1); vX' = 1 + (w - 1) * 0.5 -> 1 (w=+1) or 0 (w=-1: weight 0.5 on node 1)
    ev_up = 16 * 0.125 + 8 * 0.25 + 4 * (0.75 * 1 + 0.25 * 0.5) + 2 * 1.0 + 1 * 1.0
    q_down, q_up = g + 0.9 * ev, g + 0.9 * ev_up
    assert q[0, 0, 1, 1, 1] == pytest.approx(min(q_down, q_up), abs=1e-12)
    assert pol_new[0, 0, 1, 1, 1] == int(q_up < q_down)


def test_tiny_mdp_closed_form():
    """Only v_intention matters: brake from +1 to 0 iff 4 a_comf < a_int gamma / (1 - gamma)."""
    def solve(a_comf):
        d = {"role": "lkv", "dt": 0.5, "gamma": 0.9,
             "grid": {"x_rel": [100.0, 100.0, 1], "y_rel": [0.0, 0.0, 1], "vx_rel": [0.0, 0.0, 1],
                      "vy_rel": [0.0, 0.0, 1], "v_int": [-1.0, 1.0, 3]},
             "actions": {"ax": [-2.0, 2.0, 3]},
             "weights": {"alpha_safe_x": 0.04, "alpha_safe_y": 1.0, "alpha_comf": a_comf, "alpha_int": 1.0,
                         "alpha_agg": 0.0}}
        cfg = MDPConfig.from_dict(d)
        r = policy_iteration(cfg, tiny_tpm("lkv"), progress=False)
        return cfg, r
    g_safe = 1 / np.sqrt(0.04 * 100**2 + 0.05)
    cfg, r = solve(1.0)  # 4 < 9: brake
    assert cfg.action_values[r.policy[0, 0, 0, 0, 2], 0] == -2.0
    assert r.value[0, 0, 0, 0, 2] == pytest.approx(g_safe / 0.1 + 1 + 4, rel=1e-7)
    assert r.value[0, 0, 0, 0, 1] == pytest.approx(g_safe / 0.1, rel=1e-7)
    cfg, r = solve(3.0)  # 12 > 9: keep the speed error
    assert cfg.action_values[r.policy[0, 0, 0, 0, 2], 0] == 0.0
    assert r.value[0, 0, 0, 0, 2] == pytest.approx((g_safe + 1) / 0.1, rel=1e-7)


def test_policy_iteration_never_increases_cost():
    cfg = MDPConfig.from_dict(small_config("lkv"))
    rng = np.random.default_rng(1)
    n = 400
    tpm = build(Samples(rng.uniform(-30, 30, n), rng.uniform(0, 4, n), rng.uniform(-4, 4, n),
                        rng.normal(0, 1, n), rng.normal(0, 0.5, n)), "lkv")
    op = Operator(cfg, tpm)
    pol = initial_policy(cfg)
    J, _, _ = op.evaluate(pol, None, 1e-10, 2000)
    values = [J]
    for _ in range(6):
        pol_new, _, _ = op.improve(J, pol)
        if np.array_equal(pol_new, pol):
            break
        pol = pol_new
        J, _, _ = op.evaluate(pol, J, 1e-10, 2000)
        values.append(J)
    assert len(values) >= 3
    for a, b in zip(values[:-1], values[1:]):
        assert np.all(b <= a + 1e-6 * (1 + np.abs(a)))
        assert b.sum() < a.sum()


def _small_case(role: str, seed: int, **grid: list) -> tuple[MDPConfig, object]:
    """A grid the reference implementation can hold, with a TPM from random driving samples."""
    d = small_config(role)
    d["grid"] = {"x_rel": [-20.0, 20.0, 6], "y_rel": [-0.5, 4.5, 3], "vx_rel": [-2.0, 2.0, 9],
                 "vy_rel": [-1.5, 1.5, 5], "v_int": [-4.0, 4.0, 5], **grid}
    rng = np.random.default_rng(seed)
    n = 300
    tpm = build(Samples(rng.uniform(-20, 20, n), rng.uniform(0, 4, n), rng.uniform(-2, 2, n),
                        rng.normal(0, 1, n), rng.normal(0, 0.5, n)), role)
    return MDPConfig.from_dict(d), tpm


def test_fast_solver_matches_reference():
    from policy_tools import reference

    cfg, tpm = _small_case("lkv", 2, vy_rel=[-1.5, 1.5, 9])
    P = reference.transition_matrices(cfg, tpm)
    for Pa in P:
        assert np.allclose(np.asarray(Pa.sum(axis=1)).ravel(), 1.0)
    pol_ref, J_ref, _ = reference.policy_iteration(cfg, tpm)
    r = policy_iteration(cfg, tpm, progress=False)
    assert np.allclose(r.value.ravel(), J_ref, rtol=1e-6)
    assert np.mean(r.policy.ravel() == pol_ref) > 0.999



@pytest.mark.parametrize("role", ["lkv", "lcv"])
def test_a_warm_start_from_a_neighbour_ends_at_the_cold_solves_optimum(role):
    """Policy iteration started from another weight set's solution on the same grid ends where a cold solve
    does: the same action in every state, the values within the evaluation's tolerance; a start that does not
    fit the MDP is refused, saying why."""
    cfg, tpm = _small_case(role, 3)
    weights = dict(cfg.weights)
    comfort = next(k for k in weights if "comf" in k)
    other = MDPConfig.from_dict({**cfg.to_dict(), "weights": {**weights, comfort: 4 * weights[comfort]}})
    neighbour = policy_iteration(other, tpm, progress=False)
    cold = policy_iteration(cfg, tpm, progress=False)
    assert not np.array_equal(neighbour.policy, cold.policy)  # the start is not the answer already
    warm = policy_iteration(cfg, tpm, progress=False, start=warm_start(cfg, neighbour.policy, neighbour.value))
    assert (cold.report["start"], warm.report["start"]) == ("cold", "warm") and warm.report["converged"]
    assert np.array_equal(warm.policy, cold.policy)
    assert np.allclose(warm.value, cold.value, rtol=1e-6)
    with pytest.raises(ValueError, match=r"must both have the grid's shape"):
        warm_start(cfg, neighbour.policy[:1], neighbour.value)
    with pytest.raises(ValueError, match=rf"outside the {len(cfg.action_values)} actions"):
        warm_start(cfg, neighbour.policy + len(cfg.action_values), neighbour.value)
    with pytest.raises(ValueError, match="non-finite"):
        warm_start(cfg, neighbour.policy, np.full(cfg.shape, np.nan))

def _reference_case(role: str):
    """A small MDP with the reference implementation's transition matrices P_a and costs g(s, a)."""
    from policy_tools import reference

    cfg, tpm = _small_case(role, 3)
    return cfg, tpm, reference.transition_matrices(cfg, tpm), reference.cost_matrix(cfg)


@pytest.mark.parametrize("role", ["lkv", "lcv"])
def test_improve_returns_gaps_and_searches_only_the_rows_asked(role):
    """Against Q(s, a) = g(s, a) + gamma (P_a J)(s) from the reference's explicit matrices: the best
    action, its Q, the gap to the next best; rows left out keep their action and get Q(s, pi(s))."""
    cfg, tpm, P, G = _reference_case(role)
    op = Operator(cfg, tpm)
    rng = np.random.default_rng(4)
    J = rng.uniform(0, 50, cfg.shape)
    pol = rng.integers(0, len(P), cfg.shape).astype(np.int32)
    Q = G + cfg.gamma * np.stack([Pa @ J.ravel() for Pa in P], axis=1)
    Qs = np.sort(Q, axis=1)
    new_pol, q, gap = op.improve(J, pol)
    assert np.allclose(q.ravel(), Qs[:, 0], rtol=1e-12)
    assert np.array_equal(new_pol.ravel(), Q.argmin(axis=1))  # random J: no ties
    assert np.allclose(gap.ravel(), Qs[:, 1] - Qs[:, 0], rtol=1e-9, atol=1e-9)
    rows = rng.random(cfg.shape[:-1]) < 0.3
    sub_pol, sub_q, sub_gap = op.improve(J, pol, rows)
    sel = np.broadcast_to(rows[..., None], cfg.shape)
    assert np.array_equal(sub_pol[sel], new_pol[sel]) and np.allclose(sub_q[sel], q[sel], rtol=1e-12)
    assert np.allclose(sub_gap[sel], gap[sel], rtol=1e-9, atol=1e-9)
    assert np.array_equal(sub_pol[~sel], pol[~sel]) and np.all(np.isinf(sub_gap[~sel]))
    q_pol = np.take_along_axis(Q, pol.reshape(-1, 1), axis=1).reshape(cfg.shape)
    assert np.allclose(sub_q[~sel], q_pol[~sel], rtol=1e-12)
    # a coarse tie tolerance keeps the current action when the best is not better by enough; the gap
    # is then measured from the kept action (negative: another action is slightly better)
    tie = 0.01
    op_tie = Operator(MDPConfig.from_dict({**cfg.to_dict(), "solver": {"tie_tol": tie}}), tpm)
    kept_pol, kept_q, kept_gap = op_tie.improve(J, pol)
    q_cur = q_pol.ravel()
    keep = ~(Qs[:, 0] < q_cur - tie * (np.abs(q_cur) + 1))
    assert 0 < keep.mean() < 1
    assert np.array_equal(kept_pol.ravel(), np.where(keep, pol.ravel(), Q.argmin(axis=1)))
    Q_other = Q.copy()
    Q_other[np.arange(len(Q)), kept_pol.ravel()] = np.inf
    assert np.allclose(kept_gap.ravel(), Q_other.min(axis=1) - kept_q.ravel(), rtol=1e-9, atol=1e-9)
    assert np.any(kept_gap.ravel()[keep] < 0)


@pytest.mark.parametrize("role", ["lkv", "lcv"])
def test_local_max_covers_every_reachable_next_state(role):
    """Action elimination is only sound if Q(s, .) depends on J inside the window local_max uses: a
    change of J at one node must show in local_max at every state with a transition to that node."""
    cfg, tpm, P, _ = _reference_case(role)
    op = Operator(cfg, tpm)
    reach = sum(abs(Pa) for Pa in P).tocsc()
    rng = np.random.default_rng(5)
    nodes = np.r_[0, reach.shape[1] - 1, rng.choice(reach.shape[1], 60, replace=False)]
    for node in nodes:
        spike = np.zeros(cfg.n_states)
        spike[node] = 1.0
        bound = op.local_max(spike.reshape(cfg.shape)).ravel()
        sources = reach[:, node].nonzero()[0]
        assert len(sources) > 0 and np.all(bound[sources] >= 1.0), f"node {node}"
    assert op.local_max(np.zeros(cfg.shape)).max() == 0.0


def test_bicgstab_solves_a_nonsymmetric_system():
    """The in-place BiCGSTAB against a dense solve of (I - gamma P) x = b, P a random stochastic matrix."""
    from policy_tools.solver import bicgstab

    rng = np.random.default_rng(6)
    n = 400
    P = rng.random((n, n)) ** 8
    P /= P.sum(axis=1, keepdims=True)
    A = np.eye(n) - 0.95 * P
    b = rng.normal(size=n)
    x = np.zeros(n)
    iters, res = bicgstab(lambda y, out: np.matmul(A, y, out=out), b, x, 1e-12, 500)
    assert 0 < iters < 500 and res <= 1e-12
    assert np.allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=1e-10)
    x0 = x.copy()
    assert bicgstab(lambda y, out: np.matmul(A, y, out=out), b, x, 1e-6, 500)[0] == 0  # already solved
    assert np.array_equal(x, x0)


def test_action_elimination_leaves_the_solution_unchanged():
    """The fast solver searches fewer rows once J settles; its policy is still the reference's."""
    from policy_tools import reference

    cfg, tpm, _, _ = _reference_case("lkv")
    r = policy_iteration(cfg, tpm, progress=False)
    searched = [it["searched_rows"] for it in r.report["iterations"]]
    assert min(searched) < 0.5 * np.prod(cfg.shape[:-1])  # the elimination did act
    pol_ref, J_ref, _ = reference.policy_iteration(cfg, tpm)
    assert np.allclose(r.value.ravel(), J_ref, rtol=1e-6)
    assert np.mean(r.policy.ravel() == pol_ref) > 0.999


@pytest.mark.parametrize("role", ["lkv", "lcv"])
@pytest.mark.parametrize("degenerate", ["v_int", "vy_rel"])
def test_single_node_axes_match_the_reference(role, degenerate):
    """Axes of one node (the kernels' edge cases: no next node to interpolate towards) still solve
    to the reference implementation's values."""
    from policy_tools import reference

    cfg, tpm = _small_case(role, 7, **{degenerate: [0.0, 0.0, 1]})
    pol_ref, J_ref, _ = reference.policy_iteration(cfg, tpm)
    r = policy_iteration(cfg, tpm, progress=False)
    assert r.report["converged"]
    assert np.allclose(r.value.ravel(), J_ref, rtol=1e-6)


def test_one_process_at_a_time_compiles_the_kernels(tmp_path, monkeypatch):
    """compile_lock: while one process compiles (or loads) the solver's kernels, another cannot take the lock
    (it waits, then loads what the first wrote); the lock is free again once released."""
    from policy_tools.cache import compile_lock

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    probe = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR)\n"
             "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    sys.exit(3)")
    with compile_lock():
        held = subprocess.run([sys.executable, "-c", probe, str(tmp_path / ".compile.lock")])
    free = subprocess.run([sys.executable, "-c", probe, str(tmp_path / ".compile.lock")])
    assert (held.returncode, free.returncode) == (3, 0)
