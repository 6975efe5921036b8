"""Vehicle tracks and scenes: what every driving-data reader produces.

A reader turns one source file into a :class:`Scene`: per-vehicle time series of position in metres,
time in seconds and a lane label per sample, plus the lane topology the lane-change extractor needs
(which lanes are neighbours, which lane labels are the same lane further along, and a road frame).
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

log = logging.getLogger(__name__)


class DataError(ValueError):
    """A driving-data file that cannot be read, with the file, line, field and value at fault."""


@dataclass
class ReadReport:
    """What a reader did with a file: rows read and used, and every skip counted by reason."""

    path: str
    rows: int = 0
    used: int = 0
    skipped: Counter = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)

    def skip(self, reason: str, example: str) -> None:
        self.skipped[reason] += 1
        if self.skipped[reason] <= 3:
            self.examples.append(f"{reason}: {example}")

    def summary(self) -> str:
        s = f"{self.path}: {self.rows} rows, {self.used} used"
        if self.skipped:
            s += ", skipped " + ", ".join(f"{n} {r}" for r, n in sorted(self.skipped.items()))
        return s

    def log(self) -> None:
        (log.warning if self.skipped else log.info)(self.summary())
        for e in self.examples:
            log.warning("  e.g. %s", e)


@dataclass
class VehicleTrack:
    """One vehicle's samples, sorted by time, without gaps."""

    vid: str
    t: np.ndarray  # s
    x: np.ndarray  # m, scene frame
    y: np.ndarray  # m, scene frame
    lane: np.ndarray  # integer lane label per sample (-1: none)
    length: float = 4.5
    width: float = 1.8
    v: np.ndarray | None = None  # m/s, the recorded speed where the source has one (identifies a vehicle across files)

    def __len__(self) -> int:
        return len(self.t)

    def at(self, t: float) -> int | None:
        """Index of the sample at time ``t`` (within half a step), or None."""
        i = int(np.searchsorted(self.t, t - 1e-6))
        return i if i < len(self.t) and abs(self.t[i] - t) < 1e-6 else None


#: maps scene (x, y) arrays to road-frame (s along the lane, d to its left) arrays
Projection = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


class Scene(Protocol):
    source: str
    dt: float
    tracks: dict[str, VehicleTrack]

    def adjacent(self, a: int, b: int) -> bool:
        """True when lane ``b`` is a same-direction neighbour of lane ``a``."""

    def same_lane(self, a: int, b: int) -> bool:
        """True when ``b`` is lane ``a`` itself or the same lane further up or down the road."""

    def frame(self, lane: int) -> Projection:
        """The road frame of ``lane``: s along its direction of travel, d to its left."""


class NumberedLanes:
    """Lanes numbered 1, 2, ... side by side on a straight road already in road coordinates (NGSIM's
    lane IDs, the simulator's two lanes); 0 or less is not a lane."""

    def adjacent(self, a: int, b: int) -> bool:
        return a > 0 and b > 0 and abs(a - b) == 1

    def same_lane(self, a: int, b: int) -> bool:
        return a == b

    def frame(self, lane: int) -> Projection:
        return lambda x, y: (np.asarray(x, float), np.asarray(y, float))


def split_at_gaps(t: np.ndarray, dt: float) -> list[slice]:
    """Contiguous pieces of a sorted time vector (a gap is more than 1.5 steps)."""
    if len(t) == 0:
        return []
    cut = np.flatnonzero(np.diff(t) > 1.5 * dt) + 1
    edges = np.concatenate([[0], cut, [len(t)]])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
