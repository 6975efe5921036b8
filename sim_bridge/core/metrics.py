"""Safety and comfort metrics (the paper's Sec. IV-C and ``../shared/notes/baselines.md`` conventions).

* collision: oriented 4.5 m x 1.8 m footprints, separating-axis test (touching counts as a collision);
* distance: the minimum distance between the two footprints (0 when they overlap) and the centre
  distance (the paper's "average of distance");
* time to collision: bumper-to-bumper longitudinal gap over the closing speed while the footprints
  overlap laterally; infinite when not closing;
* jerk: finite difference of the applied longitudinal acceleration at the simulation dt (its extremes
  scale with dt, so every jerk figure is reported with its dt);
* human-likeness of a merge (the same function for simulated runs and for recorded NGSIM drivers): the
  bumper gap along the road (front vehicle's rear to the follower's front) when the LCV's centre crosses
  the lane line, and the smallest time headway (that gap over the follower's speed) from then on.
"""
from __future__ import annotations

import math

import numpy as np

from .vehicle import LENGTH, WIDTH

Polygon = list[tuple[float, float]]


def footprint(x: float, y: float, yaw: float, length: float = LENGTH, width: float = WIDTH) -> Polygon:
    """The 4 corners of an oriented rectangle centred at (x, y), counter-clockwise."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2, width / 2
    return [(x + c * px - s * py, y + s * px + c * py) for px, py in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]


def lateral_half_extent(yaw: float, length: float = LENGTH, width: float = WIDTH) -> float:
    """Half the extent across the road (y) of an oriented rectangle: its footprint spans y -+ this."""
    return length / 2 * abs(math.sin(yaw)) + width / 2 * abs(math.cos(yaw))


def _edge_normals(p: Polygon) -> list[tuple[float, float]]:
    """Unit normals of the first two edges (a rectangle's other two are parallel to them)."""
    out = []
    for i in range(2):
        ex, ey = p[i + 1][0] - p[i][0], p[i + 1][1] - p[i][1]
        n = math.hypot(ex, ey)
        out.append((-ey / n, ex / n))
    return out


def overlap(a: Polygon, b: Polygon, eps: float = 1e-9) -> bool:
    """Separating-axis test of two rectangles; touching (zero separation) counts as overlap."""
    for nx, ny in _edge_normals(a) + _edge_normals(b):
        pa = [px * nx + py * ny for px, py in a]
        pb = [px * nx + py * ny for px, py in b]
        if max(pa) < min(pb) - eps or max(pb) < min(pa) - eps:
            return False
    return True


def _point_segment(px: float, py: float, a: tuple[float, float], b: tuple[float, float]) -> float:
    abx, aby = b[0] - a[0], b[1] - a[1]
    u = ((px - a[0]) * abx + (py - a[1]) * aby) / (abx * abx + aby * aby)
    u = min(max(u, 0.0), 1.0)
    return math.hypot(px - a[0] - u * abx, py - a[1] - u * aby)


def distance(a: Polygon, b: Polygon) -> float:
    """Minimum distance between two convex polygons (0 if they overlap)."""
    if overlap(a, b):
        return 0.0
    best = math.inf
    for P, Q in ((a, b), (b, a)):
        edges = list(zip(Q, Q[1:] + Q[:1]))
        for px, py in P:
            for qa, qb in edges:
                best = min(best, _point_segment(px, py, qa, qb))
    return best


def min_distance(xa, ya, yawa, xb, yb, yawb) -> float:
    """Minimum footprint distance over a run.  The distance between the footprints' bounding boxes (axis-aligned)
    is a lower bound of their distance, so steps are tested in the order of that bound and the search stops once
    the bound reaches the best distance found."""
    xa, ya, yawa, xb, yb, yawb = (np.asarray(v, float) for v in (xa, ya, yawa, xb, yb, yawb))
    def extent(yaw):
        c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
        return LENGTH / 2 * c + WIDTH / 2 * s, LENGTH / 2 * s + WIDTH / 2 * c
    ea, eb = extent(yawa), extent(yawb)
    lb = np.hypot(np.maximum(np.abs(xb - xa) - ea[0] - eb[0], 0.0), np.maximum(np.abs(yb - ya) - ea[1] - eb[1], 0.0))
    best = math.inf
    for i in np.argsort(lb, kind="stable"):
        if lb[i] >= best:
            break
        best = min(best, distance(footprint(xa[i], ya[i], yawa[i]), footprint(xb[i], yb[i], yawb[i])))
    return best


#: a margin, m, far above rounding and far below any distance that matters (the collision test's shortcut keeps it)
_MARGIN = 1e-6


def collide(xa: float, ya: float, yawa: float, xb: float, yb: float, yawb: float) -> bool:
    """Footprint collision, with two exact shortcuts: the bounding circles, then the bounding boxes across the road
    (apart by more than a margin: vehicles in adjacent lanes)."""
    if math.hypot(xb - xa, yb - ya) > math.hypot(LENGTH, WIDTH):
        return False
    if abs(yb - ya) > lateral_half_extent(yawa) + lateral_half_extent(yawb) + _MARGIN:
        return False
    return overlap(footprint(xa, ya, yawa), footprint(xb, yb, yawb))


def time_to_collision(x1: float, y1: float, vx1: float, x2: float, y2: float, vx2: float,
                      length: float = LENGTH, width: float = WIDTH) -> float:
    """Longitudinal TTC of two vehicles that overlap laterally; inf otherwise or when not closing."""
    if abs(y1 - y2) >= width:
        return math.inf
    if x1 >= x2:  # 1 ahead of 2
        gap, closing = x1 - x2 - length, vx2 - vx1
    else:
        gap, closing = x2 - x1 - length, vx1 - vx2
    if closing <= 0:
        return math.inf
    return max(gap, 0.0) / closing


def jerk(ax: np.ndarray, dt: float) -> np.ndarray:
    """Finite difference of the applied longitudinal acceleration at the simulation step."""
    return np.diff(np.asarray(ax, float)) / dt


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, c - h), 1.0 if k == n else min(1.0, c + h))


def mean_ci(values: np.ndarray, z: float = 1.959964) -> tuple[float, float, float]:
    """Mean and its 95 % normal confidence interval."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return (math.nan, math.nan, math.nan)
    m = float(v.mean())
    h = z * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else 0.0
    return (m, m - h, m + h)


def bumper_gap(x_lcv, x_lkv, length_lcv: float = LENGTH, length_lkv: float = LENGTH):
    """Gap from the front vehicle's rear to the follower's front along the road, and whether the LCV leads."""
    x_lcv, x_lkv = np.asarray(x_lcv, float), np.asarray(x_lkv, float)
    lead = x_lcv >= x_lkv
    gap = np.abs(x_lcv - x_lkv) - (length_lcv + length_lkv) / 2
    return gap, lead


def merge_headways(x_lcv, vx_lcv, x_lkv, vx_lkv, i_cross: int, length_lcv: float = LENGTH,
                   length_lkv: float = LENGTH) -> tuple[float, float]:
    """(bumper gap at sample ``i_cross``, smallest time headway from ``i_cross`` on): the headway is the gap
    over the follower's speed (whichever vehicle is behind at that sample)."""
    gap, lead = bumper_gap(x_lcv[i_cross:], x_lkv[i_cross:], length_lcv, length_lkv)
    v_follow = np.where(lead, np.asarray(vx_lkv, float)[i_cross:], np.asarray(vx_lcv, float)[i_cross:])
    thw = np.maximum(gap, 0.0) / np.maximum(v_follow, 0.1)
    return float(gap[0]), float(thw.min())


def crossing_index(y_lcv, line_y: float) -> int | None:
    """First sample at which the LCV's centre is on the far side of the lane line (it starts above it)."""
    below = np.flatnonzero(np.asarray(y_lcv, float) <= line_y)
    return int(below[0]) if len(below) else None
