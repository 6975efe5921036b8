"""Stochastic dynamic programming by policy iteration (eq. 8-9 and 13-14).

The Bellman backup of state s under action a is::

    Q(s, a) = g(s, a) + gamma * sum_w p(w | X, Y, vX) * J(s'(s, a, w))

with s' from eq. (5) and J(s') read off the grid by multilinear interpolation.  Eq. (5) moves each
coordinate by itself plus one input, so the interpolation factors per axis: X' needs (X, vX), Y' needs
(Y, vY), vX' needs (vX, own a_X, opponent a_X), vY' needs (vY, a_Y), v_int' needs (v_int, own a_X).
Those 1-D tables are computed once (``Transitions``); the compiled kernels then visit only the outcomes
with non-zero probability, without storing any matrix.

Policy iteration alternates a policy evaluation, a matrix-free BiCGSTAB solve of
(I - gamma P_pi) J = g_pi warm-started from the previous J and only as tight as the Bellman residual
warrants (inexact policy iteration; the final one to ``eval_rtol``), with a greedy improvement that keeps
the current action unless another is better by more than a relative ``tie_tol`` (so ties cannot cycle).
Improvements skip the states whose action provably cannot change (action elimination: a bound on how
far each Q(s, a) moved since the state was last searched, from the change of J near it).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numba as nb
import numpy as np
from scipy.linalg.blas import daxpy, ddot, dnrm2, dscal
from scipy.ndimage import maximum_filter
from tqdm import tqdm

from .cache import compiled
from .grid import linear_weights
from .mdp import MDPConfig, SolveError, action_cost, next_state, state_cost
from .solve_checks import check_compatible, check_memory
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


def _on_node(i0: np.ndarray, w1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (i0, 1) of a query on an axis' last node as (i0 + 1, 0): the kernels then read one node
    instead of two (at the top clamp, which many transitions hit)."""
    top = w1 == 1.0
    return i0 + top, np.where(top, 0.0, w1)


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
    ix0, wx1 = _on_node(*linear_weights(ax_x, X1)[:2])
    iy0, wy1 = _on_node(*linear_weights(ax_y, Y1)[:2])
    kv0, wv1 = _on_node(*linear_weights(ax_v, V1)[:2])
    lv0, wl1 = _on_node(*linear_weights(ax_vy, VY1)[:2])
    im0, wi1, _ = linear_weights(ax_i, I1)  # v_int keeps i0 <= n - 2: the kernels read i0 + 1 unweighted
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


_NONE = 1e300  # 'no action yet' in the improvement's running minima


@nb.njit(inline="always")
def _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, sx, sy, off, wc):
    """The four X'/Y' corners of state row (i, j, k, l): flat offsets (strides ``sx``, ``sy``) and
    weights.  A corner of zero weight points at a valid node, so kernels can sum all four unbranched."""
    x0 = T_ix0[i, k]
    fx = T_wx1[i, k]
    x1 = x0 + 1 if fx != 0.0 else x0
    y0 = T_iy0[j, l]
    fy = T_wy1[j, l]
    y1 = y0 + 1 if fy != 0.0 else y0
    off[0] = x0 * sx + y0 * sy
    off[1] = x1 * sx + y0 * sy
    off[2] = x0 * sx + y1 * sy
    off[3] = x1 * sx + y1 * sy
    wc[0] = (1.0 - fx) * (1.0 - fy)
    wc[1] = fx * (1.0 - fy)
    wc[2] = (1.0 - fx) * fy
    wc[3] = fx * fy


@nb.njit(inline="always")
def _vm_interp(flat, idx, fm, one, fk, sk):
    """J at a next state's (vX', v_int') from node ``idx``: linear along v_int (the next element,
    ``one`` further on, weight fm) and along vX' (sk further on, weight fk)."""
    v = flat[idx] + fm * (flat[idx + one] - flat[idx])
    if fk != 0.0:
        v2 = flat[idx + sk] + fm * (flat[idx + sk + one] - flat[idx + sk])
        v += fk * (v2 - v)
    return v


@nb.njit(inline="always")
def _vy_min(T_lv0, l):
    lmin = T_lv0[l, 0]
    for yi in range(1, T_lv0.shape[1]):
        lmin = min(lmin, T_lv0[l, yi])
    return lmin


@nb.njit
def _vy_reach(T_lv0, T_wl1):
    """The most vY' nodes one state's inputs can reach."""
    n = 1
    for l in range(T_lv0.shape[0]):
        lo = _vy_min(T_lv0, l)
        hi = lo
        for yi in range(T_lv0.shape[1]):
            hi = max(hi, T_lv0[l, yi] + 1 if T_wl1[l, yi] != 0.0 else T_lv0[l, yi])
        n = max(n, hi - lo + 1)
    return n


@nb.njit(inline="always")
def _lkv_vy_weights(T_lv0, T_wl1, w_ax, w_ay, sup_w, sup_p, i, j, k, l, ns, wt):
    """wt[opponent a_X, vY' node - lowest reachable] = the probability of reaching that vY' node, for the
    LKV (whose vY' moves with the opponent's a_Y): the outcomes' vY' interpolation, summed once."""
    lmin = _vy_min(T_lv0, l)
    wt[:, :] = 0.0
    for t in range(ns):
        w = sup_w[i, j, k, t]
        p = sup_p[i, j, k, t]
        yi = w_ay[w]
        l0 = T_lv0[l, yi] - lmin
        fl = T_wl1[l, yi]
        wt[w_ax[w], l0] += p * (1.0 - fl)
        if fl != 0.0:
            wt[w_ax[w], l0 + 1] += p * fl


@nb.njit(inline="always")
def _gather_add(flat, acc, idx, kfr, mf, frac, wx, NI, o0, o1, o2, o3, w0, w1, w2, w3, one, sku):
    """acc[m] += the four X'/Y' corners' (weights w0..w3, offsets o0..o3) J at each state's (vX', v_int')."""
    if frac:
        for m in range(NI):
            b = idx[wx, m]
            f = kfr[wx, m]
            fm = mf[m]
            acc[m] += (w0 * _vm_interp(flat, b + o0, fm, one, f, sku) + w1 * _vm_interp(flat, b + o1, fm, one, f, sku)
                       + w2 * _vm_interp(flat, b + o2, fm, one, f, sku) + w3 * _vm_interp(flat, b + o3, fm, one, f, sku))
    else:
        for m in range(NI):  # _vm_interp with fk = 0, written out
            b = idx[wx, m]
            fm = mf[m]
            v0, v1, v2, v3 = flat[b + o0], flat[b + o1], flat[b + o2], flat[b + o3]
            acc[m] += (w0 * (v0 + fm * (flat[b + o0 + one] - v0)) + w1 * (v1 + fm * (flat[b + o1 + one] - v1))
                       + w2 * (v2 + fm * (flat[b + o2 + one] - v2)) + w3 * (v3 + fm * (flat[b + o3 + one] - v3)))


@nb.njit(inline="always")
def _corner_slab(flat, off, wc, kmin, kmax, lmin, run, sk, NI, slab):
    """slab[vX' - kmin, vY' - lmin, v_int'] = sum over a row's four X'/Y' corners (offsets ``off``, weights
    ``wc``) of J[X'_c, Y'_c, vX', vY', v_int'], for vX' in kmin..kmax and ``run`` contiguous (vY', v_int')
    values from vY' = lmin."""
    w0, w1, w2, w3 = wc[0], wc[1], wc[2], wc[3]
    for kk in range(kmax - kmin + 1):
        base = (kmin + kk) * sk + lmin * NI
        o0, o1, o2, o3 = base + off[0], base + off[1], base + off[2], base + off[3]
        r0, r1, r2, r3 = flat[o0:o0 + run], flat[o1:o1 + run], flat[o2:o2 + run], flat[o3:o3 + run]
        dst = slab[kk * run:(kk + 1) * run]
        for q in range(run):
            dst[q] = w0 * r0[q] + w1 * r1[q] + w2 * r2[q] + w3 * r3[q]

@nb.njit(parallel=True, cache=True, fastmath=True)
def _improve(J, T_ix0, T_wx1, T_iy0, T_wy1, T_kv0, T_wv1, T_lv0, T_wl1, vy_own, w_ax, w_ay, sup_n, sup_w, sup_p,
             T_im0, T_wi1, g_state, g_act, gamma, policy, tie_tol, rows, out_v, out_pol, out_gap):
    """Greedy backup of the state rows selected by ``rows`` (an (X, Y, vX, vY) mask): out_pol = the
    best action, out_v = its Q(s, a) and out_gap = how much worse the next best action is.  Ties
    (within a relative ``tie_tol``) keep the current ``policy``, so policy iteration cannot cycle
    between equal actions.

    The sums are linear, so a row first combines its four X'/Y' corners into one slab of J over the
    (vX', vY', v_int') nodes it can reach (long contiguous runs), then sums the opponent's outcomes per
    own a_X out of that slab, and interpolates along v_int last.  Actions are visited in index order,
    own a_X outer and a_Y inner.
    """
    NX, NY, NV, NVY, NI = policy.shape
    n_act = g_act.shape[0]
    n_ax = T_kv0.shape[1]
    n_ay = n_act // n_ax
    n_wax = T_kv0.shape[2]
    n_yi = T_lv0.shape[1]
    sk = NVY * NI
    sy = NV * sk
    sx = NY * sy
    for i in nb.prange(NX):
        flat = J.reshape(-1)
        slab = np.empty(NV * NVY * NI)
        h = np.empty(NVY * NI)
        best = np.empty(NI)
        best2 = np.empty(NI)
        best_a = np.empty(NI, np.int32)
        cur_q = np.empty(NI)
        off = np.empty(4, np.int64)
        wc = np.empty(4)
        wt = np.empty((n_wax, _vy_reach(T_lv0, T_wl1)))
        for r in range(NY * NV * NVY):
            l = r % NVY
            k = (r // NVY) % NV
            j = r // (NVY * NV)
            if not rows[i, j, k, l]:
                continue
            ns = sup_n[i, j, k]
            _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, sx, sy, off, wc)
            pol = policy[i, j, k, l]
            for m in range(NI):
                best[m] = _NONE  # finite: fastmath assumes no infinities
                best2[m] = _NONE
            # the vX' and vY' nodes this row can reach
            kmin = NV
            kmax = 0
            for axi in range(n_ax):
                for wx in range(n_wax):
                    k0 = T_kv0[k, axi, wx]
                    kmin = min(kmin, k0)
                    kmax = max(kmax, k0 + 1 if T_wv1[k, axi, wx] != 0.0 else k0)
            lmin = NVY
            lmax = 0
            for yi in range(n_yi):
                l0 = T_lv0[l, yi]
                lmin = min(lmin, l0)
                lmax = max(lmax, l0 + 1 if T_wl1[l, yi] != 0.0 else l0)
            run = (lmax - lmin + 1) * NI  # one vX' node's (vY', v_int') block
            _corner_slab(flat, off, wc, kmin, kmax, lmin, run, sk, NI, slab)
            if not vy_own:  # the LKV's vY' moves with the opponent's a_Y alone: its weights, once per row
                _lkv_vy_weights(T_lv0, T_wl1, w_ax, w_ay, sup_w, sup_p, i, j, k, l, ns, wt)
            for axi in range(n_ax):
                # h[vY' - lmin, v_int'] = sum over outcomes of p * (vX' interpolation) * slab; the LKV's
                # vY' moves with the outcome, so it sums straight into its single row
                hn = run if vy_own else NI
                for q in range(hn):
                    h[q] = 0.0
                if not vy_own:
                    for wx in range(n_wax):
                        k0 = T_kv0[k, axi, wx] - kmin
                        fk = T_wv1[k, axi, wx]
                        for ck in range(2):
                            wk = fk if ck else 1.0 - fk
                            if wk == 0.0:
                                continue
                            for c in range(lmax - lmin + 1):
                                pw = wt[wx, c] * wk
                                if pw == 0.0:
                                    continue
                                o = (k0 + ck) * run + c * NI
                                for m in range(NI):
                                    h[m] += pw * slab[o + m]
                for t in range(ns if vy_own else 0):
                    w = sup_w[i, j, k, t]
                    p = sup_p[i, j, k, t]
                    k0 = T_kv0[k, axi, w_ax[w]] - kmin
                    fk = T_wv1[k, axi, w_ax[w]]
                    for ck in range(2):
                        wk = fk if ck else 1.0 - fk
                        if wk == 0.0:
                            continue
                        src = slab[(k0 + ck) * run:(k0 + ck + 1) * run]
                        pw = p * wk
                        for q in range(run):
                            h[q] += pw * src[q]
                for ayi in range(n_ay):
                    a = axi * n_ay + ayi
                    row0 = (T_lv0[l, ayi] - lmin) * NI if vy_own else 0
                    fl = T_wl1[l, ayi] if vy_own else 0.0
                    for m in range(NI):
                        m0 = T_im0[m, axi]
                        fm = T_wi1[m, axi]
                        v = h[row0 + m0]
                        if fm != 0.0:
                            v += fm * (h[row0 + m0 + 1] - v)
                        if fl != 0.0:
                            v2 = h[row0 + NI + m0]
                            if fm != 0.0:
                                v2 += fm * (h[row0 + NI + m0 + 1] - v2)
                            v += fl * (v2 - v)
                        qv = g_state[i, j, m] + g_act[a] + gamma * v
                        if a == pol[m]:
                            cur_q[m] = qv
                        if qv < best[m]:
                            best2[m] = best[m]
                            best[m] = qv
                            best_a[m] = a
                        elif qv < best2[m]:
                            best2[m] = qv
            for m in range(NI):
                if best[m] < cur_q[m] - tie_tol * (abs(cur_q[m]) + 1.0):
                    c, qc = best_a[m], best[m]
                else:
                    c, qc = pol[m], cur_q[m]
                out_v[i, j, k, l, m] = qc
                out_pol[i, j, k, l, m] = c
                out_gap[i, j, k, l, m] = (best2[m] if c == best_a[m] else best[m]) - qc


@nb.njit(parallel=True, cache=True, fastmath=True)
def _expect(J, T_ix0, T_wx1, T_iy0, T_wy1, T_kv0, T_wv1, T_lv0, T_wl1, vy_own, w_ax, w_ay, sup_n, sup_w, sup_p,
            T_im0, T_wi1, act_ax, act_ay, policy, c_self, c_next, out_v):
    """Policy evaluation's backup for the LCV: out_v = c_self J + c_next P_pi J, with P_pi J the expected
    (interpolated) J of the next state; (1, -gamma) gives BiCGSTAB's product (I - gamma P_pi) J.

    Each state may use another action, so the innermost loop over v_int gathers straight from J: the
    per-state offsets (own action's vX' and v_int' nodes) are computed once per row, and each
    gathered offset reads all four X'/Y' corners (the LCV's few outcomes read few nodes: a slab of
    corners, as the LKV's product builds, measured slower here).  ``vy_own`` is True here: the operator
    gives the LKV's products to :func:`_expect_lkv`, which takes the same arguments.
    """
    NX, NY, NV, NVY, NI = policy.shape
    n_wax = T_kv0.shape[2]
    sk = NVY * NI
    sy = NV * sk
    sx = NY * sy
    u = np.uint64  # unsigned offsets: indexing skips the negative-index check, which blocks the gathers' speed
    sku = u(sk)
    one = u(1 if NI > 1 else 0)
    for i in nb.prange(NX):
        off = np.empty(4, np.int64)
        wc = np.empty(4)
        idx = np.empty((n_wax, NI), np.uint64)
        kfr = np.empty((n_wax, NI))
        frac = np.empty(n_wax, np.bool_)
        acc = np.empty(NI)
        mf = np.empty(NI)
        ayi_m = np.empty(NI, np.int64)
        flat = J.reshape(-1)
        for j in range(NY):
            for k in range(NV):
                ns = sup_n[i, j, k]
                for l in range(NVY):
                    _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, sx, sy, off, wc)
                    uniform_ay = True
                    for wx in range(n_wax):
                        frac[wx] = False
                    for m in range(NI):
                        a = policy[i, j, k, l, m]
                        axi = act_ax[a]
                        ayi_m[m] = act_ay[a]
                        if ayi_m[m] != ayi_m[0]:
                            uniform_ay = False
                        for wx in range(n_wax):
                            idx[wx, m] = T_kv0[k, axi, wx] * sk + T_im0[m, axi]
                            kfr[wx, m] = T_wv1[k, axi, wx]
                            if kfr[wx, m] != 0.0:
                                frac[wx] = True
                        acc[m] = 0.0
                        mf[m] = T_wi1[m, axi]
                    for t in range(ns):
                        w = sup_w[i, j, k, t]
                        p = sup_p[i, j, k, t]
                        wx = w_ax[w]
                        if not uniform_ay:
                            # the LCV's own a_Y differs along the row: one state at a time
                            for m in range(NI):
                                yi = ayi_m[m]
                                l0 = T_lv0[l, yi]
                                fl = T_wl1[l, yi]
                                for cl in range(2):
                                    wl = fl if cl else 1.0 - fl
                                    if wl == 0.0:
                                        continue
                                    b = idx[wx, m] + u((l0 + cl) * NI)
                                    f = kfr[wx, m]
                                    fm = mf[m]
                                    acc[m] += p * wl * (wc[0] * _vm_interp(flat, b + u(off[0]), fm, one, f, sku)
                                                        + wc[1] * _vm_interp(flat, b + u(off[1]), fm, one, f, sku)
                                                        + wc[2] * _vm_interp(flat, b + u(off[2]), fm, one, f, sku)
                                                        + wc[3] * _vm_interp(flat, b + u(off[3]), fm, one, f, sku))
                            continue
                        yi = ayi_m[0]
                        l0 = T_lv0[l, yi]
                        fl = T_wl1[l, yi]
                        for cl in range(2):
                            wl = fl if cl else 1.0 - fl
                            if wl == 0.0:
                                continue
                            pw = p * wl
                            lo = (l0 + cl) * NI
                            _gather_add(flat, acc, idx, kfr, mf, frac[wx], wx, NI,
                                        u(lo + off[0]), u(lo + off[1]), u(lo + off[2]), u(lo + off[3]),
                                        pw * wc[0], pw * wc[1], pw * wc[2], pw * wc[3], one, sku)
                    for m in range(NI):
                        out_v[i, j, k, l, m] = c_self * J[i, j, k, l, m] + c_next * acc[m]


@nb.njit(parallel=True, cache=True, fastmath=True)
def _expect_lkv(J, T_ix0, T_wx1, T_iy0, T_wy1, T_kv0, T_wv1, T_lv0, T_wl1, vy_own, w_ax, w_ay, sup_n, sup_w, sup_p,
                T_im0, T_wi1, act_ax, act_ay, policy, c_self, c_next, out_v):
    """Policy evaluation's backup for the LKV (as :func:`_expect`).  Its 45 outcomes read many nodes, so a
    row first sums its four X'/Y' corners into a slab of J over the (vX', vY', v_int') nodes its actions
    and outcomes reach (contiguous runs), then each state sums the outcomes' vX' and vY' nodes (the
    opponent's a_Y outcomes summed into vY' node weights once per row) out of the slab, interpolating
    along v_int.  Measured against gathering the corners per outcome: 1.15-1.3x a product alone (one thread),
    0.86x the whole solve in two of three interleaved solves on a slowed machine, 1.04x in the third on a fast one.
    """
    NX, NY, NV, NVY, NI = policy.shape
    n_wax = T_kv0.shape[2]
    n_ax = T_kv0.shape[1]
    sk = NVY * NI
    sy = NV * sk
    sx = NY * sy
    one = 1 if NI > 1 else 0
    reach = _vy_reach(T_lv0, T_wl1)
    for i in nb.prange(NX):
        off = np.empty(4, np.int64)
        wc = np.empty(4)
        wt = np.empty((n_wax, reach))
        slab = np.empty(NV * reach * NI)
        used = np.empty(n_ax, np.bool_)
        flat = J.reshape(-1)
        for j in range(NY):
            for k in range(NV):
                ns = sup_n[i, j, k]
                for l in range(NVY):
                    _xy_corners(T_ix0, T_wx1, T_iy0, T_wy1, i, j, k, l, sx, sy, off, wc)
                    _lkv_vy_weights(T_lv0, T_wl1, w_ax, w_ay, sup_w, sup_p, i, j, k, l, ns, wt)
                    lmin = _vy_min(T_lv0, l)
                    nc = 0  # vY' nodes lmin .. lmin + nc - 1 carry weight
                    for c in range(reach):
                        for wx in range(n_wax):
                            if wt[wx, c] != 0.0:
                                nc = c + 1
                    # the vX' nodes this row's actions reach
                    for axi in range(n_ax):
                        used[axi] = False
                    for m in range(NI):
                        used[act_ax[policy[i, j, k, l, m]]] = True
                    kmin = NV
                    kmax = 0
                    for axi in range(n_ax):
                        if used[axi]:
                            for wx in range(n_wax):
                                k0 = T_kv0[k, axi, wx]
                                kmin = min(kmin, k0)
                                kmax = max(kmax, k0 + 1 if T_wv1[k, axi, wx] != 0.0 else k0)
                    run = nc * NI
                    _corner_slab(flat, off, wc, kmin, kmax, lmin, run, sk, NI, slab)
                    for m in range(NI):
                        axi = act_ax[policy[i, j, k, l, m]]
                        m0 = T_im0[m, axi]
                        fm = T_wi1[m, axi]
                        acc = 0.0
                        for wx in range(n_wax):
                            o = (T_kv0[k, axi, wx] - kmin) * run + m0
                            fk = T_wv1[k, axi, wx]
                            for c in range(nc):
                                b = o + c * NI
                                v = slab[b] + fm * (slab[b + one] - slab[b])
                                if fk != 0.0:
                                    v2 = slab[b + run] + fm * (slab[b + run + one] - slab[b + run])
                                    v += fk * (v2 - v)
                                acc += wt[wx, c] * v
                        out_v[i, j, k, l, m] = c_self * J[i, j, k, l, m] + c_next * acc


class Operator:
    """The MDP's Bellman operators on value arrays of the grid's shape."""

    def __init__(self, cfg: MDPConfig, tpm: TPM) -> None:
        self.cfg = cfg
        self.T = build_transitions(cfg, tpm)
        self.shape = cfg.shape
        self._work: np.ndarray | None = None

    def _tables(self) -> tuple:
        T = self.T
        return (T.ix0, T.wx1, T.iy0, T.wy1, T.kv0, T.wv1, T.lv0, T.wl1, T.vy_own, T.w_ax, T.w_ay, T.sup_n, T.sup_w,
                T.sup_p, T.im0, T.wi1)

    def expected_next(self, J: np.ndarray, policy: np.ndarray) -> np.ndarray:
        """(P_pi J)(s): expected J of the next state under ``policy``."""
        out = np.empty(self.shape)
        self._product(J, policy, 0.0, 1.0, out)
        return out

    def _product(self, J: np.ndarray, policy: np.ndarray, c_self: float, c_next: float, out: np.ndarray) -> None:
        """out = c_self J + c_next P_pi J, in place."""
        args = (J, *self._tables(), self.T.act_ax, self.T.act_ay, policy, c_self, c_next, out)
        kernel = _expect if self.T.vy_own else _expect_lkv
        compiled(kernel, args)
        kernel(*args)

    def local_max(self, d: np.ndarray) -> np.ndarray:
        """An upper bound, per state, of ``d`` over every next-state node any action and outcome can
        reach from it: a moving maximum over the reach window of each axis (whole axes where that
        window spans most of the axis, which is cheaper)."""
        T = self.T
        size = []
        for axis, (i0, w1) in enumerate(((T.ix0, T.wx1), (T.iy0, T.wy1), (T.kv0, T.wv1), (T.lv0, T.wl1), (T.im0, T.wi1))):
            here = np.arange(i0.shape[0]).reshape((-1,) + (1,) * (i0.ndim - 1))
            half = max(int((here - i0).max()), int((i0 + (w1 != 0) - here).max()), 0)
            if 4 * half >= d.shape[axis]:
                d = d.max(axis=axis, keepdims=True)
            size.append(min(2 * half + 1, d.shape[axis]))
        return np.broadcast_to(maximum_filter(d, size=tuple(size), mode="nearest"), self.shape)

    def stage_cost(self, policy: np.ndarray) -> np.ndarray:
        """g(s, pi(s)) on the grid."""
        T = self.T
        g = T.g_state[:, :, None, None, :] + np.zeros(self.shape)
        return g + T.g_act[policy]

    def improve(self, J: np.ndarray, policy: np.ndarray,
                rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Greedy policy for J (eq. 9/14), min_a Q(s, a) and each state's gap to its next best action.

        ``rows`` (a boolean (X, Y, vX, vY) mask) limits the search to those state rows (when they are
        fewer than half); the others keep their action, with Q(s, pi(s)) from one product and a gap of
        +inf.
        """
        pol = policy.copy()
        gap = np.full(self.shape, np.inf)
        q = np.full(self.shape, np.nan)  # touched here: kernels writing fresh pages run markedly slower
        if rows is None or 2 * np.count_nonzero(rows) > rows.size:  # most rows: skip the extra product
            rows = np.ones(self.shape[:-1], np.bool_)
        else:
            self._product(J, policy, 0.0, self.cfg.gamma, q)
            q += self.stage_cost(policy)
        args = (J, *self._tables(), self.T.g_state, self.T.g_act, self.cfg.gamma, policy,
                float(self.cfg.solver.get("tie_tol", 1e-9)), rows, q, pol, gap)
        compiled(_improve, args)
        _improve(*args)
        return pol, q, gap

    def evaluate(self, policy: np.ndarray, J0: np.ndarray | None, rtol: float, maxiter: int,
                 residual: bool = True) -> tuple[np.ndarray, int, float]:
        """Solve (I - gamma P_pi) J = g_pi matrix-free; returns (J, BiCGSTAB iterations, relative residual).
        With ``residual=False`` the true residual (one more product) is not computed and BiCGSTAB's own
        estimate is returned instead."""
        gamma = self.cfg.gamma
        g = self.stage_cost(policy)

        def apply(x: np.ndarray, out: np.ndarray) -> None:
            self._product(x.reshape(self.shape), policy, 1.0, -gamma, out.reshape(self.shape))

        x = g / (1 - gamma) if J0 is None else J0.copy()
        if self._work is None:  # kept between solves: kernels writing fresh pages run markedly slower
            self._work = np.empty((5, g.size))
        iters, res = bicgstab(apply, g.ravel(), x.ravel(), rtol, maxiter, self._work)
        if residual:
            r = self._work[0].reshape(self.shape)
            self._product(x, policy, 1.0, -gamma, r)
            res = float(np.linalg.norm(r - g) / max(np.linalg.norm(g), 1e-300))
        return x, iters, res


def bicgstab(apply: Callable[[np.ndarray, np.ndarray], None], b: np.ndarray, x: np.ndarray, rtol: float,
             maxiter: int, work: np.ndarray | None = None) -> tuple[int, float]:
    """Unpreconditioned BiCGSTAB (van der Vorst 1992) for A x = b, updating ``x`` in place.

    ``apply(y, out)`` writes A y into ``out``.  The five work vectors (rows of ``work``, allocated if
    not given) are updated in place with BLAS, so an iteration costs its two products and a few passes
    over memory.  Stops when the recursive residual is below ``rtol * |b|`` or after ``maxiter``
    iterations; returns (iterations, that relative residual), so a caller sees which it was.
    """
    for name, a, shape in (("x", x, b.shape), ("work", work, (5,) + b.shape)):
        if a is not None and not (a.flags.c_contiguous and a.dtype == np.float64 and a.shape == shape):
            raise ValueError(f"bicgstab updates {name} in place: it must be a contiguous float64 array of shape {shape}")
    bnorm = float(dnrm2(b)) or 1e-300
    r, rt, p, v, t = np.empty((5, b.size)) if work is None else work
    apply(x, v)
    r[:] = b
    daxpy(v, r, a=-1.0)  # r = b - A x
    res = float(dnrm2(r)) / bnorm
    _finite(res, 0)
    if res <= rtol:
        return 0, res
    rt[:] = r
    p[:] = r
    rho = float(ddot(rt, r))
    for it in range(1, maxiter + 1):
        apply(p, v)
        rtv = float(ddot(rt, v))
        if rho == 0.0 or rtv == 0.0:
            raise RuntimeError(f"BiCGSTAB broke down at iteration {it} (rho={rho:.3g}, rt.v={rtv:.3g})")
        alpha = rho / rtv
        daxpy(v, r, a=-alpha)  # r is now s = r - alpha v
        res = float(dnrm2(r)) / bnorm
        if res <= rtol:
            daxpy(p, x, a=alpha)
            return it, res
        apply(r, t)
        tt = float(ddot(t, t))
        omega = float(ddot(t, r)) / tt if tt else 0.0
        if omega == 0.0:
            raise RuntimeError(f"BiCGSTAB broke down at iteration {it} (omega = 0)")
        daxpy(p, x, a=alpha)
        daxpy(r, x, a=omega)
        daxpy(t, r, a=-omega)
        res = float(dnrm2(r)) / bnorm
        _finite(res, it)
        if res <= rtol or it == maxiter:
            return it, res
        rho_new = float(ddot(rt, r))
        beta = (rho_new / rho) * (alpha / omega)
        rho = rho_new
        daxpy(v, p, a=-omega)  # p = r + beta (p - omega v)
        dscal(beta, p)
        daxpy(r, p)
    return maxiter, res


def _finite(res: float, it: int) -> None:
    if not math.isfinite(res):
        raise SolveError(f"policy evaluation diverged at BiCGSTAB iteration {it} (residual {res}): the stage costs "
                         "or values are not finite numbers; check the MDP's weights")


@dataclass
class SolveResult:
    policy: np.ndarray  # action index per state, grid-shaped
    value: np.ndarray  # J_pi per state
    report: dict[str, Any] = field(default_factory=dict)


def initial_policy(cfg: MDPConfig) -> np.ndarray:
    """Start from 'no acceleration' (the action nearest to a_X = a_Y = 0) everywhere."""
    a0 = int(np.argmin(np.abs(cfg.action_values).sum(axis=1)))
    return np.full(cfg.shape, a0, np.int32)


def warm_start(cfg: MDPConfig, policy: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A start for :func:`policy_iteration` from a solved neighbour (another weight set or TPM on the same grid
    and actions): its action table and value function, checked against ``cfg``."""
    if policy.shape != cfg.shape or value.shape != cfg.shape:
        raise ValueError(f"warm start: action table {policy.shape} and value {value.shape} must both have the "
                         f"grid's shape {cfg.shape}")
    n = len(cfg.action_values)
    if policy.size and not (0 <= int(policy.min()) and int(policy.max()) < n):
        raise ValueError(f"warm start: action indices {int(policy.min())}..{int(policy.max())} outside the "
                         f"{n} actions of {cfg.name or cfg.role}")
    if not np.isfinite(value).all():
        raise ValueError("warm start: the value function holds non-finite numbers")
    return np.ascontiguousarray(policy, np.int32), np.ascontiguousarray(value, float)


def policy_iteration(cfg: MDPConfig, tpm: TPM, progress: bool = True, max_iter: int | None = None,
                     on_iteration: Callable[[dict[str, Any]], None] | None = None,
                     start: tuple[np.ndarray, np.ndarray] | None = None) -> SolveResult:
    """Solve the MDP; the report lists per-iteration policy changes, residuals and timings.  ``on_iteration``, if
    given, gets each iteration's record as it ends (``max_iter`` and the elapsed ``wall_s`` added).  ``start``
    (from :func:`warm_start`): the first policy and the first evaluation's starting values, instead of 'no
    acceleration' and g / (1 - gamma); policy iteration ends at the same optimum from any start (an exact tie,
    within ``tie_tol``, may keep another of its equal actions), in fewer products from a near one.

    BLAS runs single-threaded meanwhile: BiCGSTAB's vector operations are tiny next to the compiled
    products, and OpenBLAS threads spinning after each call slowed the parallel kernels by half.
    """
    from threadpoolctl import threadpool_limits

    check_memory(cfg, tpm)
    with threadpool_limits(limits=1, user_api="blas"):
        return _policy_iteration(cfg, tpm, progress, max_iter, on_iteration, start)


def _policy_iteration(cfg: MDPConfig, tpm: TPM, progress: bool, max_iter: int | None,
                      on_iteration: Callable[[dict[str, Any]], None] | None,
                      start: tuple[np.ndarray, np.ndarray] | None) -> SolveResult:
    s = cfg.solver
    max_iter = int(max_iter or s.get("max_iter", 50))
    rtol = float(s.get("eval_rtol", 1e-8))
    eval_maxiter = int(s.get("eval_maxiter", 1000))
    # inexact policy iteration: evaluations only as accurate as the Bellman residual warrants
    inexact = float(s.get("inexact_factor", 0.1))
    t0 = time.perf_counter()
    op = Operator(cfg, tpm)
    t_setup = time.perf_counter() - t0
    pol, J0 = (initial_policy(cfg), None) if start is None else (start[0].copy(), start[1])
    J, n_ev, res = op.evaluate(pol, J0, max(rtol, float(s.get("init_eval_rtol", 0.1))), eval_maxiter, residual=False)
    exact = False  # is J the value of pol to the full tolerance?
    # Action elimination: when J moves by dJ, every Q(s, a) moves by at most gamma times the largest
    # |dJ| over the nodes s can reach (op.local_max; weights and probabilities are >= 0 and sum to 1), so
    # a state whose next best action is worse by more than twice that (summed since its last search)
    # cannot change its action; only rows holding other states are searched again.
    slack = None
    iterations = []
    converged = False
    bar = tqdm(range(1, max_iter + 1), desc=f"policy iteration ({cfg.role}, {cfg.n_states:,} states)",
               disable=not progress, unit="it", leave=False)
    for it in bar:
        ti = time.perf_counter()
        new_pol, q, gap = op.improve(J, pol, None if slack is None else (slack <= 0.0).any(axis=-1))
        searched = np.isfinite(gap)  # improve may search more rows than asked
        slack = gap if slack is None else np.where(searched, gap, slack)
        changes = int(np.count_nonzero(new_pol != pol))
        bellman_res = float(np.max(np.abs(J - q)))
        rec = {"iteration": it, "policy_changes": changes, "bellman_residual": bellman_res,
               "searched_rows": int(np.count_nonzero(searched.any(axis=-1))),
               "improve_s": round(time.perf_counter() - ti, 4)}
        bar.set_postfix(changes=changes, residual=f"{bellman_res:.2e}")
        te = time.perf_counter()
        J_prev = J
        if changes == 0:
            if exact:
                converged = True
                rec.update(eval_iterations=0, eval_residual=res, eval_s=0.0)
                iterations.append(rec)
                _tell(on_iteration, rec, max_iter, t0)
                break
            # stable under a loose evaluation: evaluate it to the full tolerance (true residual), check again
            J, n_ev, res = op.evaluate(pol, J, rtol, eval_maxiter, residual=True)
            exact = res <= rtol * 1.01
            if exact and n_ev == 0:  # J did not move: this improvement already was the check
                converged = True
                rec.update(eval_iterations=0, eval_residual=res, eval_s=round(time.perf_counter() - te, 4))
                iterations.append(rec)
                _tell(on_iteration, rec, max_iter, t0)
                break
        else:
            scale = float(np.max(np.abs(J))) or 1.0
            tol_k = min(1e-2, max(rtol, inexact * bellman_res / scale))
            pol = new_pol
            J = q  # T J, one value-iteration step ahead of J: a closer start for the new policy's value
            J, n_ev, res = op.evaluate(pol, J, tol_k, eval_maxiter, residual=False)
            exact = False
        slack -= 2.0 * cfg.gamma * op.local_max(np.abs(J - J_prev)) + 1e-12 * (float(np.max(np.abs(J))) + 1.0)
        rec.update(eval_iterations=n_ev, eval_residual=res, eval_s=round(time.perf_counter() - te, 4))
        iterations.append(rec)
        _tell(on_iteration, rec, max_iter, t0)
    bar.close()
    summary = {
        "method": "policy iteration (matrix-free BiCGSTAB evaluation)",
        "start": "cold" if start is None else "warm",
        "converged": converged,
        "iterations": iterations,
        "n_states": cfg.n_states,
        "n_actions": len(cfg.action_values),
        "n_outcomes": int(tpm.n_outcomes),
        "mean_support": float(op.T.sup_n.mean()),
        "setup_s": round(t_setup, 4),
        "wall_s": round(time.perf_counter() - t0, 4),
    }
    return SolveResult(pol, J, summary)


def _tell(on_iteration: Callable[[dict[str, Any]], None] | None, rec: dict[str, Any], max_iter: int, t0: float) -> None:
    if on_iteration is not None:
        on_iteration({**rec, "max_iter": max_iter, "wall_s": round(time.perf_counter() - t0, 2)})
