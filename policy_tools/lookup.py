"""The policy look-up of eq. (10) and (15): the action of the nearest grid node, or the multilinear interpolation
of the actions of the 32 nodes around the state.

One function for both uses: numba compiles it for batch work (:class:`~policy_tools.policy.Policy`, arrays), and
a driver node runs it in the interpreter on Python lists, without numba's import (0.8 s of CPU a process).  Both
do the same IEEE operations in the same order, so they give the same bits (a test compares them).
"""
from __future__ import annotations

import math


def query(grid, axes, state, table, action_values, linear, out, corner, weight) -> int:
    """Fill ``out`` (k action components) with the action for ``state`` (5 components); returns 1 if the state was
    clamped onto the grid, 0 if not, and 2 (``out`` untouched) if a component is not finite.

    ``grid`` holds each axis's first node and step, ``axes`` its number of nodes and its stride in the flat
    ``table`` of action indices; ``action_values`` is the (actions, k) table flattened; ``corner`` (int) and ``weight`` (float)
    are work buffers of 32.  A corner's weight is the product of its axes' weights taken in axis order, and
    corners are summed with axis 0 varying fastest; those of weight 0 (on a node, or on an axis of one node)
    are skipped."""
    for d in range(5):
        if not math.isfinite(state[d]):
            return 2
    lo, step, n, stride = grid[0], grid[1], axes[0], axes[1]
    clamped = 0
    base = 0
    m = 1  # corners so far: a linear look-up doubles them on each axis of more than one node
    corner[0] = 0
    weight[0] = 1.0
    for d in range(5):
        q = state[d]
        hi = lo[d] + step[d] * (n[d] - 1)
        if q < lo[d]:
            q = lo[d]
            clamped = 1
        elif q > hi:
            q = hi
            clamped = 1
        if n[d] == 1:
            continue
        u = (q - lo[d]) / step[d]
        if not linear:
            base += min(int(math.floor(u + 0.5)), n[d] - 1) * stride[d]
            continue
        i0 = min(int(math.floor(u)), n[d] - 2)
        base += i0 * stride[d]
        f = u - i0
        g = 1.0 - f
        for j in range(m):
            corner[m + j] = corner[j] + stride[d]
            weight[m + j] = weight[j] * f
            weight[j] = weight[j] * g
        m *= 2
    k = len(out)
    if not linear:
        a = table[base] * k
        for c in range(k):
            out[c] = action_values[a + c]
        return clamped
    for c in range(k):
        out[c] = 0.0
    for j in range(m):
        w = weight[j]
        if w == 0.0:
            continue
        a = table[base + corner[j]] * k
        for c in range(k):
            out[c] += w * action_values[a + c]
    return clamped
