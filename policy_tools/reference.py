"""A straightforward reference solver: explicit sparse transition matrices and textbook policy iteration.

It enumerates, for every action, every opponent outcome and all 32 multilinear corners of the next state
(eq. 5), builds P_a as a scipy sparse matrix, and evaluates each policy exactly with a sparse direct
solve.  It is slow and memory-hungry by design (what one writes first); tests and benchmarks use it to
check the fast solver, and :func:`mdptoolbox_inputs` hands the same matrices to ``pymdptoolbox``.
"""
from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from .grid import linear_weights
from .mdp import MDPConfig, next_state, stage_cost
from .tpm import TPM


def grid_states(cfg: MDPConfig) -> np.ndarray:
    """(N, 5) states of the grid in C order (v_int varies fastest)."""
    g = np.meshgrid(*(a.values for a in cfg.state_axes), indexing="ij")
    return np.stack([x.ravel() for x in g], axis=1)


def transition_matrices(cfg: MDPConfig, tpm: TPM) -> list[sp.csr_matrix]:
    """P_a[s, s'] for every action a (rows sum to 1)."""
    S = grid_states(cfg)
    N = len(S)
    probs = tpm.on_grid(*(a.values for a in cfg.state_axes[:3])).reshape(N // np.prod(cfg.shape[3:]), -1)
    probs = np.repeat(probs, int(np.prod(cfg.shape[3:])), axis=0)  # (N, n_out)
    outcomes = tpm.outcome_values()
    strides = np.array([int(np.prod(cfg.shape[d + 1:])) for d in range(5)])
    mats = []
    for a in cfg.action_values:
        own_x = a[0]
        own_y = a[1] if len(a) > 1 else 0.0
        rows, cols, vals = [], [], []
        for w, (opp_x, opp_y) in enumerate(outcomes):
            if cfg.role == "lkv":
                nxt = next_state(*S.T, opp_x, opp_y, own_x, own_x, cfg.dt)
            else:
                nxt = next_state(*S.T, own_x, own_y, opp_x, own_x, cfg.dt)
            lw = [linear_weights(ax, v)[:2] for ax, v in zip(cfg.state_axes, nxt)]
            for corner in itertools.product((0, 1), repeat=5):
                idx = np.zeros(N, np.int64)
                wt = probs[:, w].copy()
                for d, c in enumerate(corner):
                    i0, w1 = lw[d]
                    idx += np.minimum(i0 + c, cfg.state_axes[d].n - 1) * strides[d]
                    wt *= w1 if c else 1.0 - w1
                keep = wt > 0
                rows.append(np.flatnonzero(keep))
                cols.append(idx[keep])
                vals.append(wt[keep])
        P = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
        mats.append(P)
    return mats


def cost_matrix(cfg: MDPConfig) -> np.ndarray:
    """g(s, a) as an (N, n_actions) array."""
    S = grid_states(cfg)
    av = cfg.action_values
    return np.stack([stage_cost(cfg, S[:, 0], S[:, 1], S[:, 4], a[0], a[1] if len(a) > 1 else 0.0) for a in av], 1)


def policy_iteration(cfg: MDPConfig, tpm: TPM, max_iter: int = 100) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Textbook policy iteration; returns (policy (N,), value (N,), policy changes per iteration)."""
    P = transition_matrices(cfg, tpm)
    G = cost_matrix(cfg)
    N, A = G.shape
    a0 = int(np.argmin(np.abs(cfg.action_values).sum(axis=1)))
    pol = np.full(N, a0)
    changes = []
    eye = sp.identity(N, format="csr")
    for _ in range(max_iter):
        P_pi = _rows(P, pol)
        J = spsolve((eye - cfg.gamma * P_pi).tocsc(), G[np.arange(N), pol])
        Q = G + cfg.gamma * np.stack([Pa @ J for Pa in P], axis=1)
        best = Q.min(axis=1)
        cur = Q[np.arange(N), pol]
        new = np.where(best < cur - 1e-9 * (np.abs(cur) + 1), Q.argmin(axis=1), pol)
        changes.append(int((new != pol).sum()))
        if changes[-1] == 0:
            return pol, J, changes
        pol = new
    return pol, J, changes


def _rows(P: list[sp.csr_matrix], pol: np.ndarray) -> sp.csr_matrix:
    """The matrix whose row s is row s of P[pol[s]]."""
    out = sp.csr_matrix(P[0].shape)
    for a in np.unique(pol):
        mask = sp.diags((pol == a).astype(float))
        out = out + mask @ P[a]
    return out.tocsr()


def mdptoolbox_inputs(cfg: MDPConfig, tpm: TPM) -> tuple[list[sp.csr_matrix], np.ndarray]:
    """(P, R) for ``mdptoolbox.mdp.PolicyIteration``: it maximises reward, so R = -g."""
    return transition_matrices(cfg, tpm), -cost_matrix(cfg)
