"""Compiled pieces of the Stackelberg decision (:func:`sim_bridge.core.drivers.stackelberg`).

The decision is a few dozen elementwise operations on a 18 x 10 table of candidate pairs; in numpy each is a
call costing more than its arithmetic.  These kernels do the same operations, element by element and in the
same order (so the same IEEE results), in three calls.  The two transcendental functions stay outside, in the
libraries the payoffs of :mod:`sim_bridge.core.drivers` use, because their results are not the C library's to
the last bit (numpy's exp has its own SIMD implementation, the normal CDF is scipy's): numpy's ``exp`` of the
exponents of :func:`predict`, then scipy's ``ndtr`` of the time gaps of :func:`follow`, then
:func:`leader_payoffs`.  ``error_model="numpy"``: a division by zero gives inf or NaN, as in numpy, instead of
raising.

Entries of the leader's (``a``, n) and the follower's (``a_f``, m) candidates: the last of each is 'now' (t = 0,
the current state), as in :func:`sim_bridge.core.drivers.stackelberg`.  The kernels are typed, so importing
this module compiles them (or loads them from numba's cache): import it under
:func:`policy_tools.cache.compile_lock`, as :func:`sim_bridge.core.drivers._kernels` does.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(inline="always")
def _maximum(x: float, floor: float) -> float:
    """np.maximum(x, floor): NaN propagates, and -0.0 against a floor of 0.0 gives 0.0."""
    return x if x > floor or x != x else floor


@nb.njit(inline="always")
def _argmax(x) -> int:
    """np.argmax: the first maximum, or the first NaN."""
    best, top = 0, x[0]
    if top != top:
        return 0
    for j in range(1, len(x)):
        if x[j] != x[j]:
            return j
        if x[j] > top:
            best, top = j, x[j]
    return best


F8, V8, M8 = nb.float64, nb.float64[::1], nb.float64[:, ::1]


@nb.njit((F8, F8, F8, F8, V8, V8, F8, F8, F8), cache=True, error_model="numpy")
def predict(x_lcv: float, v_lcv: float, x_lkv: float, v_lkv: float, a: np.ndarray, a_f: np.ndarray, t_lc: float,
            length: float, denominator: float):
    """Both vehicles after t_lc s of each candidate (constant acceleration, no reversing), the time headway of
    each pair (bumper to bumper: centres less ``length``) and the safety factor's exponent -h^2 / ``denominator``
    (2 sigma_h^2, computed by the caller).
    Returns (x_lcv, v_lcv per leader candidate, x_lkv, v_lkv per follower candidate, h, exponent)."""
    n, m = len(a), len(a_f)
    xl, vl, xk, vk = np.empty(n), np.empty(n), np.empty(m), np.empty(m)
    for i in range(n):
        t = t_lc if i < n - 1 else 0.0
        vl[i] = _maximum(v_lcv + a[i] * t, 0.0)
        xl[i] = x_lcv + 0.5 * (v_lcv + vl[i]) * t
    for j in range(m):
        t = t_lc if j < m - 1 else 0.0
        vk[j] = _maximum(v_lkv + a_f[j] * t, 0.0)
        xk[j] = x_lkv + 0.5 * (v_lkv + vk[j]) * t
    h, q = np.empty((n, m)), np.empty((n, m))
    for i in range(n):
        for j in range(m):
            gap = _maximum(abs(xl[i] - xk[j]) - length, 0.0)
            h[i, j] = gap / _maximum(vk[j] if xl[i] >= xk[j] else vl[i], 0.1)
            q[i, j] = -(h[i, j] * h[i, j]) / denominator
    return xl, vl, xk, vk, h, q


@nb.njit((M8, V8, V8, V8, V8, F8), cache=True, error_model="numpy")
def follow(e: np.ndarray, effort: np.ndarray, xl: np.ndarray, xk: np.ndarray, vk: np.ndarray, sigma_space: float):
    """From e = exp(exponent): the safety factors 2 (1 - e) - 1, the follower's best response to each leader
    candidate (max of safety factor - effort), the safety factor of each such pair and of 'now', and the
    normalised time gaps (x_lcv - x_lkv) / max(v_lkv, 0.1) / sigma_space of each pair, 'now' last."""
    n, m = e.shape
    resp = np.empty(n - 1, np.int64)
    sf_pred, z = np.empty(n - 1), np.empty(n)
    row = np.empty(m - 1)
    for i in range(n - 1):
        for j in range(m - 1):
            row[j] = (2.0 * (1.0 - e[i, j]) - 1.0) - effort[j]
        r = _argmax(row)
        resp[i] = r
        sf_pred[i] = 2.0 * (1.0 - e[i, r]) - 1.0
        z[i] = (xl[i] - xk[r]) / _maximum(vk[r], 0.1) / sigma_space
    z[n - 1] = (xl[n - 1] - xk[m - 1]) / _maximum(vk[m - 1], 0.1) / sigma_space
    return resp, sf_pred, 2.0 * (1.0 - e[n - 1, m - 1]) - 1.0, z


@nb.njit((V8, V8, F8, V8, F8), cache=True, error_model="numpy")
def leader_payoffs(phi: np.ndarray, sf_pred: np.ndarray, sf_now: float, f_w: np.ndarray, beta: float) -> np.ndarray:
    """Eq. (17) for each leader candidate against its follower's response, from phi = Phi(z) of :func:`follow`'s
    time gaps."""
    n = len(sf_pred)
    u = np.empty(n)
    sp_now = 2.0 * phi[n] - 1.0
    for i in range(n):
        u_safety = 0.5 * (sf_pred[i] - sf_now)
        u_space = 0.5 * ((2.0 * phi[i] - 1.0) - sp_now)
        u[i] = f_w[i] * ((1 - beta) * u_safety + beta * u_space + 1.0) - 1.0
    return u
