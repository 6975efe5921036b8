"""Stochastic dynamic programming by policy iteration (eq. 8-9 and 13-14).

The Bellman backup of state s under action a is::

    Q(s, a) = g(s, a) + gamma * sum_w p(w | X, Y, vX) * J(s'(s, a, w))

with s' from eq. (5) and J(s') read off the grid by multilinear interpolation.  Eq. (5) moves each
coordinate by itself plus one input, so the interpolation factors per axis: X' needs (X, vX), Y' needs
(Y, vY), vX' needs (vX, own a_X, opponent a_X), vY' needs (vY, a_Y), v_int' needs (v_int, own a_X).
Those 1-D tables are computed once (``Transitions``); the compiled kernels then visit only the corners
with non-zero weight and the outcomes with non-zero probability, without storing any matrix.

Policy iteration alternates an exact policy evaluation, a matrix-free BiCGSTAB solve of
(I - gamma P_pi) J = g_pi warm-started from the previous J, with a greedy improvement that keeps the
current action unless another is better by more than a relative ``tie_tol`` (so ties cannot cycle).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np
from scipy.sparse.linalg import LinearOperator, bicgstab
from tqdm import tqdm

from .grid import linear_weights
from .mdp import MDPConfig, action_cost, next_state, state_cost
from .tpm import TPM


@dataclass
class Transitions:
    """Per-axis interpolation tables of eq. (5) and the opponent model on the MDP grid."""

    ix0: np.ndarray
    wx1: np.ndarray  # (NX, NV): X' = X_i + vX_k dt
    iy0: np.ndarray
    wy1: np.ndarray  # (NY, NVY): Y' = Y_j + vY_l dt
    kv0: np.ndarray
    wv1: np.ndarray  # (NV, n_ax, n_wax): vX' from own a_X and opponent a_X
    lv0: np.ndarray
    wl1: np.ndarray  # (NVY, n_ay or n_way): vY' from the LCV's a_Y
    vy_own: bool  # True for the LCV (its own a_Y), False for the LKV (the opponent's)
    im0: np.ndarray
    wi1: np.ndarray  # (NI, n_ax): v_int' = v_int + own a_X dt
    act_ax: np.ndarray
    act_ay: np.ndarray  # action a -> (a_X index, a_Y index)
    w_ax: np.ndarray
    w_ay: np.ndarray  # outcome w -> (opponent a_X index, opponent a_Y index)
    probs: np.ndarray  # (NX, NY, NV, n_out) opponent model at the grid nodes
    sup_n: np.ndarray
    sup_w: np.ndarray
    sup_p: np.ndarray  # non-zero outcomes per (i, j, k)
    g_state: np.ndarray  # (NX, NY, NI)
    g_act: np.ndarray  # (n_actions,)


def check_compatible(cfg: MDPConfig, tpm: TPM) -> None:
    """An LKV MDP needs the LKV's TPM (a model of the LCV), and vice versa."""
    if cfg.role != tpm.role:
        raise ValueError(
            f"MDP role is {cfg.role!r} but the TPM is the {tpm.role.upper()}'s model "
            f"(role {tpm.role!r}); an {cfg.role.upper()} MDP needs a TPM built with --role {cfg.role}"
        )


def build_transitions(cfg: MDPConfig, tpm: TPM) -> Transitions:
    check_compatible(cfg, tpm)
    ax_x, ax_y, ax_v, ax_vy, ax_i = cfg.state_axes
    x, y, v, vy, vi = (a.values for a in cfg.state_axes)
    own_ax, own_ay = cfg.ax.values, cfg.ay.values
    opp_ax, opp_ay = tpm.out_ax.values, tpm.out_ay.values
    z = 0.0
    dt = cfg.dt
    X1 = next_state(x[:, None], z, v[None, :], z, z, z, z, z, z, dt)[0]
    Y1 = next_state(z, y[:, None], z, vy[None, :], z, z, z, z, z, dt)[1]
    if cfg.role == "lkv":  # own = LKV, opponent = LCV
        V1 = next_state(z, z, v[:, None, None], z, z, opp_ax[None, None, :], z, own_ax[None, :, None], z, dt)[2]
        VY1 = next_state(z, z, z, vy[:, None], z, z, opp_ay[None, :], z, z, dt)[3]
    else:  # own = LCV, opponent = LKV
        V1 = next_state(z, z, v[:, None, None], z, z, own_ax[None, :, None], z, opp_ax[None, None, :], z, dt)[2]
        VY1 = next_state(z, z, z, vy[:, None], z, z, own_ay[None, :], z, z, dt)[3]
    I1 = next_state(z, z, z, z, vi[:, None], z, z, z, own_ax[None, :], dt)[4]
    ix0, wx1, _ = linear_weights(ax_x, X1)
    iy0, wy1, _ = linear_weights(ax_y, Y1)
    kv0, wv1, _ = linear_weights(ax_v, V1)
    lv0, wl1, _ = linear_weights(ax_vy, VY1)
    im0, wi1, _ = linear_weights(ax_i, I1)
    n_ay = cfg.ay.n
    n_act = cfg.ax.n * n_ay
    act = np.arange(n_act)
    n_way = tpm.out_ay.n
    outc = np.arange(tpm.n_outcomes)
    probs = tpm.on_grid(x, y, v)
    nz = probs > 0
    sup_n = nz.sum(axis=-1).astype(np.int32)
    order = np.argsort(~nz, axis=-1, kind="stable")[..., : max(int(sup_n.max()), 1)]
    sup_w = order.astype(np.int32)
    sup_p = np.take_along_axis(probs, order, axis=-1)
    g_state = state_cost(cfg, x[:, None, None], y[None, :, None], vi[None, None, :])
    av = cfg.action_values
    g_act = action_cost(cfg, av[:, 0], av[:, 1] if av.shape[1] > 1 else 0.0)
    i32 = np.int32
    return Transitions(
        ix0.astype(i32), wx1, iy0.astype(i32), wy1, kv0.astype(i32), wv1, lv0.astype(i32), wl1,
        cfg.role == "lcv", im0.astype(i32), wi1,
        (act // n_ay).astype(i32), (act % n_ay).astype(i32), (outc // n_way).astype(i32), (outc % n_way).astype(i32),
        probs, sup_n, sup_w, sup_p, np.ascontiguousarray(g_state), np.asarray(g_act, float),
    )


@nb.njit(parallel=True, cache=True)
def _interp_vint(V, im0, wi1, out):
    """out[a] = V interpolated along v_int at v_int' = v_int + a_X dt (for each own a_X index a)."""
    n_ax = im0.shape[1]
    NX = V.shape[0]
    for i in nb.prange(NX):
        for a in range(n_ax):
            for j in range(V.shape[1]):
                for k in range(V.shape[2]):
                    for l in range(V.shape[3]):
                        for m in range(V.shape[4]):
                            m0 = im0[m, a]
                            f = wi1[m, a]
                            val = (1.0 - f) * V[i, j, k, l, m0]
                            if f != 0.0:
                                val += f * V[i, j, k, l, m0 + 1]
                            out[a, i, j, k, l, m] = val


@nb.njit(inline="always")
def _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, xi, yj, wc):
    """Fill the (at most 4) X'/Y' corners with non-zero weight; returns how many."""
    nc = 0
    for ci in range(2):
        wi = T_wx1[i, k] if ci else 1.0 - T_wx1[i, k]
        if wi == 0.0:
            continue
        for cj in range(2):
            wj = T_wy1[j, l] if cj else 1.0 - T_wy1[j, l]
            if wj == 0.0:
                continue
            xi[nc] = T_ix0[i, k] + ci
            yj[nc] = T_iy0[j, l] + cj
            wc[nc] = wi * wj
            nc += 1
    return nc


@nb.njit(parallel=True, cache=True, fastmath=True)
def _improve(VI, T_ix0, T_wx1, T_iy0, T_wy1, T_kv0, T_wv1, T_lv0, T_wl1, vy_own, act_ax, act_ay, w_ax, w_ay,
             sup_n, sup_w, sup_p, g_state, g_act, gamma, policy, tie_tol, out_v, out_pol):
    """Greedy backup: out_v = min_a Q(s, a) and out_pol = its action; ties (within a relative
    ``tie_tol``) keep the current ``policy``, so policy iteration cannot cycle between equal actions.

    The innermost loop runs over v_int (the last, contiguous axis) for one action at a time, so it
    vectorises.
    """
    NX, NY, NV, NVY, NI = policy.shape
    n_act = act_ax.shape[0]
    for i in nb.prange(NX):
        acc = np.empty(NI)
        best = np.empty(NI)
        best_a = np.empty(NI, np.int32)
        cur_q = np.empty(NI)
        xi = np.empty(4, np.int64)
        yj = np.empty(4, np.int64)
        wc = np.empty(4)
        for j in range(NY):
            for k in range(NV):
                ns = sup_n[i, j, k]
                for l in range(NVY):
                    nc = _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, xi, yj, wc)
                    pol = policy[i, j, k, l]
                    for m in range(NI):
                        best[m] = np.inf
                    for a in range(n_act):
                        axi = act_ax[a]
                        ayi = act_ay[a]
                        for m in range(NI):
                            acc[m] = 0.0
                        for t in range(ns):
                            w = sup_w[i, j, k, t]
                            p = sup_p[i, j, k, t]
                            k0 = T_kv0[k, axi, w_ax[w]]
                            fk = T_wv1[k, axi, w_ax[w]]
                            yi = ayi if vy_own else w_ay[w]
                            l0 = T_lv0[l, yi]
                            fl = T_wl1[l, yi]
                            for ck in range(2):
                                wk = fk if ck else 1.0 - fk
                                if wk == 0.0:
                                    continue
                                for cl in range(2):
                                    wl = fl if cl else 1.0 - fl
                                    if wl == 0.0:
                                        continue
                                    pw = p * wk * wl
                                    for c in range(nc):
                                        coef = pw * wc[c]
                                        row = VI[axi, xi[c], yj[c], k0 + ck, l0 + cl]
                                        for m in range(NI):
                                            acc[m] += coef * row[m]
                        for m in range(NI):
                            q = g_state[i, j, m] + g_act[a] + gamma * acc[m]
                            if a == pol[m]:
                                cur_q[m] = q
                            if q < best[m]:
                                best[m] = q
                                best_a[m] = a
                    for m in range(NI):
                        if best[m] < cur_q[m] - tie_tol * (abs(cur_q[m]) + 1.0):
                            out_v[i, j, k, l, m] = best[m]
                            out_pol[i, j, k, l, m] = best_a[m]
                        else:
                            out_v[i, j, k, l, m] = cur_q[m]
                            out_pol[i, j, k, l, m] = pol[m]


@nb.njit(inline="always")
def _vx_interp(flat, idx, fk, sk):
    """Linear interpolation along vX' between flat[idx] and the next vX node (sk further on)."""
    v = flat[idx]
    if fk != 0.0:
        v = (1.0 - fk) * v + fk * flat[idx + sk]
    return v


@nb.njit(parallel=True, cache=True, fastmath=True)
def _expect(VI, T_ix0, T_wx1, T_iy0, T_wy1, T_kv0, T_wv1, T_lv0, T_wl1, vy_own, act_ax, act_ay, w_ax, w_ay,
            sup_n, sup_w, sup_p, policy, out_v):
    """Policy evaluation's backup: out_v = P_pi J, the expected (interpolated) J of the next state.

    Each state may use another action, so the innermost loop over v_int gathers: the per-state
    offsets into VI (own action, vX' node) are computed once per row and outcome.
    """
    NX, NY, NV, NVY, NI = policy.shape
    n_wax = T_kv0.shape[2]
    sk = NVY * NI
    for i in nb.prange(NX):
        xi = np.empty(4, np.int64)
        yj = np.empty(4, np.int64)
        wc = np.empty(4)
        base = np.empty(NI, np.int64)
        koff = np.empty((n_wax, NI), np.int64)
        kfr = np.empty((n_wax, NI))
        acc = np.empty(NI)
        ayi_m = np.empty(NI, np.int64)
        flat = VI.reshape(-1)
        for j in range(NY):
            for k in range(NV):
                ns = sup_n[i, j, k]
                for l in range(NVY):
                    nc = _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, xi, yj, wc)
                    uniform_ay = True
                    for m in range(NI):
                        a = policy[i, j, k, l, m]
                        axi = act_ax[a]
                        ayi_m[m] = act_ay[a]
                        if ayi_m[m] != ayi_m[0]:
                            uniform_ay = False
                        base[m] = axi * (NX * NY * NV * sk) + m
                        for wx in range(n_wax):
                            koff[wx, m] = T_kv0[k, axi, wx] * sk
                            kfr[wx, m] = T_wv1[k, axi, wx]
                        acc[m] = 0.0
                    for t in range(ns):
                        w = sup_w[i, j, k, t]
                        p = sup_p[i, j, k, t]
                        wx = w_ax[w]
                        if vy_own and not uniform_ay:
                            # the LCV's own a_Y differs along the row: one state at a time
                            for m in range(NI):
                                yi = ayi_m[m]
                                l0 = T_lv0[l, yi]
                                fl = T_wl1[l, yi]
                                for cl in range(2):
                                    wl = fl if cl else 1.0 - fl
                                    if wl == 0.0:
                                        continue
                                    for c in range(nc):
                                        off = (xi[c] * NY + yj[c]) * NV * sk + (l0 + cl) * NI
                                        v = _vx_interp(flat, base[m] + off + koff[wx, m], kfr[wx, m], sk)
                                        acc[m] += p * wl * wc[c] * v
                            continue
                        yi = ayi_m[0] if vy_own else w_ay[w]
                        l0 = T_lv0[l, yi]
                        fl = T_wl1[l, yi]
                        for cl in range(2):
                            wl = fl if cl else 1.0 - fl
                            if wl == 0.0:
                                continue
                            for c in range(nc):
                                coef = p * wl * wc[c]
                                off = (xi[c] * NY + yj[c]) * NV * sk + (l0 + cl) * NI
                                for m in range(NI):
                                    acc[m] += coef * _vx_interp(flat, base[m] + off + koff[wx, m], kfr[wx, m], sk)
                    for m in range(NI):
                        out_v[i, j, k, l, m] = acc[m]


class Operator:
    """The MDP's Bellman operators on value arrays of the grid's shape."""

    def __init__(self, cfg: MDPConfig, tpm: TPM) -> None:
        self.cfg = cfg
        self.T = build_transitions(cfg, tpm)
        self.shape = cfg.shape
        self._VI = np.empty((cfg.ax.n,) + self.shape)

    def _tables(self) -> tuple:
        T = self.T
        return (T.ix0, T.wx1, T.iy0, T.wy1, T.kv0, T.wv1, T.lv0, T.wl1, T.vy_own, T.act_ax, T.act_ay,
                T.w_ax, T.w_ay, T.sup_n, T.sup_w, T.sup_p)

    def expected_next(self, J: np.ndarray, policy: np.ndarray) -> np.ndarray:
        """(P_pi J)(s): expected J of the next state under ``policy``."""
        _interp_vint(J, self.T.im0, self.T.wi1, self._VI)
        out = np.empty(self.shape)
        _expect(self._VI, *self._tables(), policy, out)
        return out

    def stage_cost(self, policy: np.ndarray) -> np.ndarray:
        """g(s, pi(s)) on the grid."""
        T = self.T
        g = T.g_state[:, :, None, None, :] + np.zeros(self.shape)
        return g + T.g_act[policy]

    def improve(self, J: np.ndarray, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Greedy policy for J (eq. 9/14) and min_a Q(s, a)."""
        _interp_vint(J, self.T.im0, self.T.wi1, self._VI)
        q = np.empty(self.shape)
        pol = np.empty(self.shape, np.int32)
        _improve(self._VI, *self._tables(), self.T.g_state, self.T.g_act, self.cfg.gamma, policy,
                 float(self.cfg.solver.get("tie_tol", 1e-9)), q, pol)
        return pol, q

    def evaluate(self, policy: np.ndarray, J0: np.ndarray | None, rtol: float, maxiter: int,
                 residual: bool = True) -> tuple[np.ndarray, int, float]:
        """Solve (I - gamma P_pi) J = g_pi matrix-free; returns (J, BiCGSTAB iterations, relative residual).
        With ``residual=False`` the true residual (one more product) is not computed: BiCGSTAB stopped at
        ``rtol`` by its own estimate, which is returned instead."""
        n = int(np.prod(self.shape))
        gamma = self.cfg.gamma
        g = self.stage_cost(policy).ravel()

        def mv(x: np.ndarray) -> np.ndarray:
            Jx = np.ascontiguousarray(x.reshape(self.shape))
            return x - gamma * self.expected_next(Jx, policy).ravel()

        A = LinearOperator((n, n), matvec=mv, dtype=float)
        count = [0]
        x0 = g / (1 - gamma) if J0 is None else J0.ravel()
        J, info = bicgstab(A, g, x0=x0, rtol=rtol, atol=0.0, maxiter=maxiter, callback=lambda _: count.__setitem__(0, count[0] + 1))
        if info < 0:
            raise RuntimeError(f"BiCGSTAB broke down (info={info})")
        res = float(np.linalg.norm(mv(J) - g) / max(np.linalg.norm(g), 1e-300)) if residual or info else rtol
        return J.reshape(self.shape), count[0], res


@dataclass
class SolveResult:
    policy: np.ndarray  # action index per state, grid-shaped
    value: np.ndarray  # J_pi per state
    report: dict[str, Any] = field(default_factory=dict)


def initial_policy(cfg: MDPConfig) -> np.ndarray:
    """Start from 'no acceleration' (the action nearest to a_X = a_Y = 0) everywhere."""
    a0 = int(np.argmin(np.abs(cfg.action_values).sum(axis=1)))
    return np.full(cfg.shape, a0, np.int32)


def policy_iteration(cfg: MDPConfig, tpm: TPM, progress: bool = True, max_iter: int | None = None) -> SolveResult:
    """Solve the MDP; the report lists per-iteration policy changes, residuals and timings.

    BLAS runs single-threaded meanwhile: BiCGSTAB's vector operations are tiny next to the compiled
    products, and OpenBLAS threads spinning after each call slowed the parallel kernels by half.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _policy_iteration(cfg, tpm, progress, max_iter)


def _policy_iteration(cfg: MDPConfig, tpm: TPM, progress: bool, max_iter: int | None) -> SolveResult:
    s = cfg.solver
    max_iter = int(max_iter or s.get("max_iter", 50))
    rtol = float(s.get("eval_rtol", 1e-8))
    eval_maxiter = int(s.get("eval_maxiter", 1000))
    # inexact policy iteration: evaluations only as accurate as the Bellman residual warrants
    inexact = float(s.get("inexact_factor", 0.1))
    t0 = time.perf_counter()
    op = Operator(cfg, tpm)
    t_setup = time.perf_counter() - t0
    pol = initial_policy(cfg)
    J, n_ev, res = op.evaluate(pol, None, max(rtol, float(s.get("init_eval_rtol", 0.1))), eval_maxiter, residual=False)
    exact = False  # is J the value of pol to the full tolerance?
    iterations = []
    converged = False
    bar = tqdm(range(1, max_iter + 1), desc=f"policy iteration ({cfg.role}, {cfg.n_states:,} states)",
               disable=not progress, unit="it", leave=False)
    for it in bar:
        ti = time.perf_counter()
        new_pol, q = op.improve(J, pol)
        changes = int(np.count_nonzero(new_pol != pol))
        bellman_res = float(np.max(np.abs(J - q)))
        rec = {"iteration": it, "policy_changes": changes, "bellman_residual": bellman_res,
               "improve_s": round(time.perf_counter() - ti, 4)}
        bar.set_postfix(changes=changes, residual=f"{bellman_res:.2e}")
        te = time.perf_counter()
        if changes == 0:
            if exact:
                converged = True
                rec.update(eval_iterations=0, eval_residual=res, eval_s=0.0)
                iterations.append(rec)
                break
            # stable under a loose evaluation: evaluate it to the full tolerance (true residual), check again
            J, n_ev, res = op.evaluate(pol, J, rtol, eval_maxiter, residual=True)
            exact = res <= rtol * 1.01
        else:
            scale = float(np.max(np.abs(J))) or 1.0
            tol_k = min(1e-2, max(rtol, inexact * bellman_res / scale))
            pol = new_pol
            J = q  # T J, one value-iteration step ahead of J: a closer start for the new policy's value
            J, n_ev, res = op.evaluate(pol, J, tol_k, eval_maxiter, residual=False)
            exact = False
        rec.update(eval_iterations=n_ev, eval_residual=res, eval_s=round(time.perf_counter() - te, 4))
        iterations.append(rec)
    bar.close()
    report = {
        "method": "policy iteration (matrix-free BiCGSTAB evaluation)",
        "converged": converged,
        "iterations": iterations,
        "n_states": cfg.n_states,
        "n_actions": len(cfg.action_values),
        "n_outcomes": int(tpm.n_outcomes),
        "mean_support": float(op.T.sup_n.mean()),
        "setup_s": round(t_setup, 4),
        "wall_s": round(time.perf_counter() - t0, 4),
    }
    return SolveResult(pol, J, report)
