"""Regular grids and the 1-D linear interpolation weights that multilinear interpolation is built from.

Every grid in the project (MDP states, actions, TPM bins) is a set of evenly spaced axes.  Multilinear
interpolation on a tensor grid is the product of 1-D linear interpolations, so this module only needs
the 1-D case: for a query value it returns the lower node index and the weight of the upper node.
Queries outside an axis are clamped to its end nodes (and can be reported as such).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Axis:
    """An evenly spaced axis: ``n`` nodes from ``lo`` to ``hi`` inclusive."""

    name: str
    lo: float
    hi: float
    n: int

    def __post_init__(self) -> None:
        if not (np.isfinite(self.lo) and np.isfinite(self.hi)):
            raise ValueError(f"axis {self.name!r}: lo and hi must be finite, got [{self.lo}, {self.hi}]")
        if self.n < 1:
            raise ValueError(f"axis {self.name!r}: n must be >= 1, got {self.n}")
        if self.n > 1 and not self.hi > self.lo:
            raise ValueError(f"axis {self.name!r}: hi ({self.hi}) must be > lo ({self.lo})")
        if self.n == 1 and self.hi != self.lo:
            raise ValueError(f"axis {self.name!r}: a single-node axis needs lo == hi")

    @property
    def values(self) -> np.ndarray:
        return np.linspace(self.lo, self.hi, self.n)

    @property
    def step(self) -> float:
        return (self.hi - self.lo) / (self.n - 1) if self.n > 1 else 0.0

    def to_list(self) -> list:
        return [self.lo, self.hi, self.n]

    @classmethod
    def from_spec(cls, name: str, spec: object) -> "Axis":
        """Build from ``[lo, hi, n]`` (the form used in config files)."""
        if not (isinstance(spec, (list, tuple)) and len(spec) == 3):
            raise ValueError(f"axis {name!r}: expected [lo, hi, n], got {spec!r}")
        from .values import Range, number

        lo, hi, n = spec
        return cls(name, number(lo, f"axis {name!r} lo"), number(hi, f"axis {name!r} hi"),
                   number(n, f"axis {name!r} n", Range(1, 10**7, integer=True)))


def linear_weights(axis: Axis, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-D linear interpolation on ``axis`` for query values ``q``.

    Returns ``(i0, w1, clamped)``: the value at ``q`` is ``(1 - w1) * f[i0] + w1 * f[i0 + 1]``, with
    ``i0 <= n - 2`` (a query on or beyond the last node gives ``i0 = n - 2, w1 = 1``; a one-node axis
    gives ``0, 0``).  ``clamped`` flags queries that were outside ``[lo, hi]`` and were moved onto the
    nearest end node.
    """
    q = np.asarray(q, dtype=float)
    clamped = (q < axis.lo) | (q > axis.hi)
    if axis.n == 1:
        return np.zeros(q.shape, np.int64), np.zeros(q.shape), clamped
    u = (np.clip(q, axis.lo, axis.hi) - axis.lo) / axis.step
    # Snap values within rounding of a node onto it, so grid-aligned transitions are exact.
    u_round = np.round(u)
    u = np.where(np.abs(u - u_round) < 1e-9, u_round, u)
    i0 = np.minimum(np.floor(u).astype(np.int64), axis.n - 2)
    w1 = u - i0
    return i0, w1, clamped


def nearest_index(axis: Axis, q: np.ndarray) -> np.ndarray:
    """Index of the nearest node of ``axis`` for each query (clamped to the axis)."""
    if axis.n == 1:
        return np.zeros(np.shape(q), np.int64)
    u = (np.clip(np.asarray(q, float), axis.lo, axis.hi) - axis.lo) / axis.step
    return np.rint(u).astype(np.int64)
