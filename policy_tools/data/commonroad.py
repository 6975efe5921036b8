"""CommonRoad scenario XML (2020a and 2018b) through the ``commonroad-io`` library.

Every dynamic obstacle becomes a track; each state is assigned to the lanelet polygon that contains it
(the lane label is the lanelet id).  Lanelets are neighbours when one is the other's same-direction
left/right adjacent, also through a predecessor or successor; the same lane continues through up to
three predecessor/successor hops.  A lane's road frame is the arc length along its chained centreline
(s) and the signed offset to the left of it (d).
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .tracks import DataError, ReadReport, VehicleTrack, split_at_gaps

HOPS = 3


def polyline_frame(vertices: np.ndarray):
    """Projection onto a polyline: (x, y) -> (s arc length, d signed offset to the left)."""
    p0 = vertices[:-1]
    seg = vertices[1:] - p0
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-9
    p0, seg, seg_len = p0[keep], seg[keep], seg_len[keep]
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])

    def project(x, y):
        q = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), axis=-1)
        rel = q[..., None, :] - p0
        u = np.einsum("...ki,ki->...k", rel, seg) / seg_len**2
        u_c = np.clip(u, 0.0, 1.0)
        # the first and last segments extend beyond the polyline's ends
        u_c[..., 0] = np.minimum(u[..., 0], 1.0)
        u_c[..., -1] = np.maximum(u[..., -1], 0.0)
        foot = p0 + u_c[..., None] * seg
        dist = np.linalg.norm(q[..., None, :] - foot, axis=-1)
        k = np.argmin(dist, axis=-1)
        kk = k[..., None]
        s = np.take_along_axis(s0 + u_c * seg_len, kk, -1)[..., 0]
        r = np.take_along_axis(rel, kk[..., None].repeat(2, -1), -2)[..., 0, :]
        sk = seg[k]
        d = (sk[..., 0] * r[..., 1] - sk[..., 1] * r[..., 0]) / seg_len[k]
        return s, d

    return project


@dataclass
class CommonRoadScene:
    source: str
    dt: float
    tracks: dict[str, VehicleTrack]
    network: object = field(repr=False)

    def _lanelet(self, lid: int):
        return self.network.find_lanelet_by_id(lid)

    def _chain(self, lid: int) -> list[int]:
        """The lanelet and its first predecessors / successors, up to HOPS each way, in driving order."""
        back, fwd = [], []
        cur = self._lanelet(lid)
        for _ in range(HOPS):
            if not cur.predecessor:
                break
            cur = self._lanelet(cur.predecessor[0])
            back.append(cur.lanelet_id)
        cur = self._lanelet(lid)
        for _ in range(HOPS):
            if not cur.successor:
                break
            cur = self._lanelet(cur.successor[0])
            fwd.append(cur.lanelet_id)
        return back[::-1] + [lid] + fwd

    def _links(self, lid: int) -> set[int]:
        l = self._lanelet(lid)
        return {lid, *l.predecessor, *l.successor}

    def same_lane(self, a: int, b: int) -> bool:
        if a < 0 or b < 0:
            return False
        if a == b:
            return True
        return b in self._reach(a)

    def _reach(self, lid: int) -> set[int]:
        seen, frontier = {lid}, {lid}
        for _ in range(HOPS):
            nxt = set()
            for x in frontier:
                l = self._lanelet(x)
                nxt |= set(l.predecessor) | set(l.successor)
            frontier = nxt - seen
            seen |= nxt
        return seen

    def _neighbours(self, lid: int) -> set[int]:
        l = self._lanelet(lid)
        out = set()
        if l.adj_left is not None and l.adj_left_same_direction:
            out.add(l.adj_left)
        if l.adj_right is not None and l.adj_right_same_direction:
            out.add(l.adj_right)
        return out

    def adjacent(self, a: int, b: int) -> bool:
        if a < 0 or b < 0 or a == b:
            return False
        for x in self._links(a):
            if self._neighbours(x) & self._links(b):
                return True
        return False

    def frame(self, lane: int):
        verts = [self._lanelet(lid).center_vertices for lid in self._chain(lane)]
        v = np.concatenate(verts)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(v, axis=0), axis=1) > 1e-6])
        return polyline_frame(v[keep])


def read_commonroad(path: str | Path) -> tuple[CommonRoadScene, ReadReport]:
    """Read a CommonRoad scenario's recorded vehicles with their lanelets."""
    from commonroad.common.file_reader import CommonRoadFileReader

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such CommonRoad file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            logging.getLogger("commonroad").setLevel(logging.ERROR)
            scenario, _ = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad-io raises many types for malformed XML
        raise DataError(f"{path}: not a readable CommonRoad scenario ({type(exc).__name__}: {exc})") from None
    dt = float(scenario.dt)
    report = ReadReport(str(path))
    net = scenario.lanelet_network
    tracks: dict[str, VehicleTrack] = {}
    for ob in scenario.dynamic_obstacles:
        states = [ob.initial_state]
        if ob.prediction is not None and hasattr(ob.prediction, "trajectory"):
            states += list(ob.prediction.trajectory.state_list)
        report.rows += len(states)
        t = np.array([s.time_step * dt for s in states], float)
        xy = np.array([s.position for s in states], float)
        ok = np.all(np.isfinite(xy), axis=1)
        for _ in range(int((~ok).sum())):
            report.skip("states with a non-finite position", f"obstacle {ob.obstacle_id}")
        t, xy = t[ok], xy[ok]
        order = np.argsort(t, kind="stable")
        t, xy = t[order], xy[order]
        found = net.find_lanelet_by_position(list(xy)) if len(xy) else []
        lane = np.array([ids[0] if ids else -1 for ids in found], int)
        shape = ob.obstacle_shape
        for n, sl in enumerate(split_at_gaps(t, dt)):
            vid = str(ob.obstacle_id) if n == 0 else f"{ob.obstacle_id}#{n}"
            tracks[vid] = VehicleTrack(vid, t[sl], xy[sl, 0], xy[sl, 1], lane[sl],
                                       float(getattr(shape, "length", 4.5)), float(getattr(shape, "width", 1.8)))
            report.used += sl.stop - sl.start
    report.log()
    return CommonRoadScene(str(path), dt, tracks, net), report
