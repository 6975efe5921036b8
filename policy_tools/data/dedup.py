"""The same real vehicles in several files: groups of files that share traffic, and duplicate interactions.

CommonRoad releases cut overlapping windows from one NGSIM recording, each in its own local frame (and
the older ones with shrunk positions), but the recorded speed values are identical across releases.
So a run of :data:`WINDOW` consecutive recorded speeds (with the time step) finds a vehicle in another
file; windows with fewer than :data:`MIN_DISTINCT` distinct values (constant speed) are ignored.  NGSIM
US-101 also repeats short stretches of speeds in other vehicles (measured: vehicles 524, 546 and 549 of
``USA_US101-10_1`` share a 1-1.5 s stretch with vehicle 328 of ``USA_US101-12_1``, files with no common
traffic; all of them of other lengths), so a match counts only for vehicles of the same length whose
speeds agree over the tracks' whole common time span.  On ``../shared/data/commonroad_ngsim`` this gives
exactly the 10 groups its README found by matching positions.

* Files that share a vehicle are in the same *group* (connected components); cross-validation keeps a
  group on one side of every split.  Byte-identical files are one group too.
* Two interactions are the same real lane change when their lane changers are the same vehicle and
  their crossing times agree within :data:`SAME_EVENT_S` once the files' clocks are aligned by that
  vehicle's shared speeds.  Of each set of copies the one with the most samples is kept (ties: the
  first source given).
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .interactions import Interaction
from .tracks import VehicleTrack

WINDOW = 10
MIN_DISTINCT = 4
SAME_EVENT_S = 1.0


@dataclass(frozen=True)
class VehiclePrint:
    """A track's recorded speeds (0.1 mm/s integers) and its informative windows (key -> first index)."""

    t: np.ndarray
    q: np.ndarray
    dt: float
    length: float  # m (not scaled in any release)
    windows: dict[bytes, int]


def fingerprint(track: VehicleTrack, dt: float) -> VehiclePrint | None:
    """The track's speed windows; None where the source has no recorded speeds."""
    if track.v is None or len(track.v) < WINDOW or not np.all(np.isfinite(track.v)):
        return None
    q = np.round(np.asarray(track.v) * 1e4).astype(np.int64)
    w = sliding_window_view(q, WINDOW)
    distinct = 1 + (np.diff(np.sort(w, axis=1), axis=1) != 0).sum(axis=1)
    step = np.int64(round(dt * 1e4)).tobytes()
    return VehiclePrint(track.t, q, dt, track.length, {step + w[i].tobytes(): int(i) for i in np.flatnonzero(distinct >= MIN_DISTINCT)})


def same_vehicle(a: VehiclePrint | None, b: VehiclePrint | None) -> float | None:
    """Clock offset t_a - t_b when ``a`` and ``b`` are one vehicle, else None.

    They are when they have the same length and a shared window aligns them so that every recorded speed
    over their whole common time span is identical (at least :data:`WINDOW` samples): a shared stretch
    that then diverges, or a vehicle of another length, is another vehicle."""
    if a is None or b is None or abs(a.dt - b.dt) > 1e-9 or abs(a.length - b.length) > 0.01:
        return None
    tried = set()
    for k in a.windows.keys() & b.windows.keys():
        off = round(float(a.t[a.windows[k]] - b.t[b.windows[k]]), 6)
        if off in tried:
            continue
        tried.add(off)
        lo, hi = max(a.t[0], b.t[0] + off), min(a.t[-1], b.t[-1] + off)
        ia = np.flatnonzero((a.t >= lo - 1e-6) & (a.t <= hi + 1e-6))
        ib = np.flatnonzero((b.t + off >= lo - 1e-6) & (b.t + off <= hi + 1e-6))
        if len(ia) >= WINDOW and len(ia) == len(ib) and np.array_equal(a.q[ia], b.q[ib]):
            return off
    return None


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, i: int, j: int) -> None:
        a, b = self.find(i), self.find(j)
        if a != b:
            self.parent[max(a, b)] = min(a, b)


def file_groups(prints: list[dict[str, VehiclePrint | None]], digests: list[str]) -> list[int]:
    """Group number of each file (``prints``: per file, each track's print): files that share a vehicle
    (:func:`same_vehicle`), or have identical bytes, are in one group.  Groups are numbered in the order
    of their first file."""
    seen: dict[bytes, list[tuple[int, str]]] = {}
    for i, tracks in enumerate(prints):
        for vid, fp in tracks.items():
            for k in (fp.windows if fp else ()):
                seen.setdefault(k, []).append((i, vid))
    pairs = {(a, b) for holders in seen.values() for a, b in combinations(holders, 2) if a[0] != b[0]}
    uf = _UnionFind(len(prints))
    for a, b in sorted(pairs):
        if uf.find(a[0]) != uf.find(b[0]) and same_vehicle(prints[a[0]][a[1]], prints[b[0]][b[1]]) is not None:
            uf.union(a[0], b[0])
    first_of_digest: dict[str, int] = {}
    for i, d in enumerate(digests):
        uf.union(i, first_of_digest.setdefault(d, i))
    roots: dict[int, int] = {}
    return [roots.setdefault(uf.find(i), len(roots)) for i in range(len(prints))]


@dataclass(frozen=True)
class Candidate:
    """An extracted interaction with what identifies it across files."""

    interaction: Interaction
    file_index: int
    lcv_print: VehiclePrint | None
    digest: str  # the file's sha256: copies of one file are duplicates even without recorded speeds


def same_event(a: Candidate, b: Candidate) -> bool:
    ia, ib = a.interaction, b.interaction
    if a.digest == b.digest:
        return ia.lcv_id == ib.lcv_id and abs(ia.t_cross - ib.t_cross) <= SAME_EVENT_S
    off = same_vehicle(a.lcv_print, b.lcv_print)
    return off is not None and abs(ia.t_cross - ib.t_cross - off) <= SAME_EVENT_S


def deduplicate(cands: list[Candidate]) -> tuple[list[int], dict[int, int]]:
    """Indices of the interactions kept (in input order) and, for each dropped one, the index it copies."""
    order = sorted(range(len(cands)), key=lambda i: (-len(cands[i].interaction.lcv.t), i))
    kept: list[int] = []
    copy_of: dict[int, int] = {}
    for i in order:
        match = next((k for k in kept if same_event(cands[i], cands[k])), None)
        if match is None:
            kept.append(i)
        else:
            copy_of[i] = match
    return sorted(kept), copy_of
