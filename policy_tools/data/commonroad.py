"""CommonRoad scenario XML: 2020a and 2018b through the ``commonroad-io`` library, 2017a and 2018a by
:mod:`.commonroad_legacy`.

Every dynamic obstacle becomes a track; each state is assigned to the lanelet polygon that contains it
(the lane label is the lanelet id).  Lanelets are neighbours when one is the other's same-direction
left/right adjacent, also through a predecessor or successor; the same lane continues through up to
three predecessor/successor hops.  A lane's road frame is the arc length along its chained centreline
(s) and the signed offset to the left of it (d), in metres: positions of the releases that shrink them are scaled back (:func:`position_scale`).
"""
from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .commonroad_legacy import LEGACY_VERSIONS, ObstacleStates, parse_root, read_legacy
from .tracks import DataError, ReadReport, VehicleTrack, split_at_gaps

HOPS = 3
log = logging.getLogger(__name__)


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
    version: str = ""  # the file's commonRoadVersion
    #: file units -> metres (1 except in the releases that shrink positions; see :func:`position_scale`)
    scale: float = 1.0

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
        project, k = polyline_frame(v[keep]), self.scale
        if k == 1.0:
            return project
        return lambda x, y: tuple(c * k for c in project(x, y))


def _header_version(path: Path) -> str:
    """The ``commonRoadVersion`` attribute of the root element (from the file's first bytes)."""
    head = path.read_bytes()[:4096].decode("utf-8", "replace")
    m = re.search(r'commonRoadVersion="([^"]*)"', head)
    return m.group(1) if m else ""


def _check_layout(path: Path, version: str) -> None:
    """Refuse a file whose header names another release than its elements are laid out in (2020a files
    hold ``<dynamicObstacle>`` elements, the older releases ``<obstacle>`` with a ``<role>``): each reader
    then fails deep inside, or finds nothing."""
    data = path.read_bytes()
    layout = "2020a" if b"<dynamicObstacle" in data else "2018b or older" if b"<role>" in data else ""
    if layout and (layout == "2020a") != (version == "2020a"):
        raise DataError(f"{path}: its header says commonRoadVersion=\"{version}\", but its obstacles are laid out as in "
                        f"the {layout} format ({'<dynamicObstacle>' if layout == '2020a' else '<obstacle> with <role>'} "
                        "elements); correct the header's version (or convert the file)")


#: a step whose displacement exceeds the recorded speed's by this factor and margin is a jump of position
JUMP_FACTOR, JUMP_MARGIN_M = 2.0, 5.0


def _jump(o: ObstacleStates, dt: float) -> str:
    """The first jump of position in a track that its recorded speeds cannot explain (units mixed within the
    file, such as feet among metres, make jumps of about 3.28x), described; '' when there is none."""
    if len(o.t) < 2 or not np.all(np.isfinite(o.v)):
        return ""
    step = np.linalg.norm(np.diff(o.xy, axis=0), axis=1)
    allowed = (np.abs(o.v[1:]) + np.abs(o.v[:-1])) / 2 * np.diff(o.t)
    bad = np.flatnonzero(step > JUMP_FACTOR * allowed + JUMP_MARGIN_M)
    if not len(bad):
        return ""
    i = int(bad[0])
    r = float(np.linalg.norm(o.xy[i + 1]) / max(np.linalg.norm(o.xy[i]), 1e-9))
    units = f"; positions change by {r:.2f}x there" + (" (metres and feet mixed?)" if abs(r - 3.28) < 0.1 or
                                                         abs(1 / r - 3.28) < 0.1 else "") if r > 0 else ""
    return (f"positions jump by {step[i]:.1f} m in one step at t = {o.t[i]:.1f} s where the recorded speed allows "
            f"{allowed[i]:.1f} m{units}")


def _read_with_commonroad_io(path: Path):
    """(lanelet network, dt, dynamic obstacles) of a 2018b / 2020a file."""
    from commonroad.common.file_reader import CommonRoadFileReader

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            logging.getLogger("commonroad").setLevel(logging.ERROR)
            scenario, _ = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # commonroad-io raises many types for malformed XML
        raise DataError(f"{path}: not a readable CommonRoad scenario ({type(exc).__name__}: {exc})") from None
    dt = float(scenario.dt)
    obstacles = []
    for ob in scenario.dynamic_obstacles:
        states = [ob.initial_state]
        if ob.prediction is not None and hasattr(ob.prediction, "trajectory"):
            states += list(ob.prediction.trajectory.state_list)
        shape = ob.obstacle_shape
        obstacles.append(ObstacleStates(
            ob.obstacle_id, np.array([s.time_step * dt for s in states], float),
            np.array([s.position for s in states], float).reshape(-1, 2),
            np.array([getattr(s, "velocity", np.nan) for s in states], float),
            float(getattr(shape, "length", 4.5)), float(getattr(shape, "width", 1.8))))
    return scenario.lanelet_network, dt, obstacles


def position_scale(obstacles: list[ObstacleStates], dt: float) -> float:
    """Factor that turns the file's positions into metres: the median, over moving tracks, of the integral
    of the recorded speed over the path length.  1 unless that differs from 1 by more than 1 % (the older
    CommonRoad releases shrink positions by about 2.5 %, not speeds)."""
    ratios = []
    for o in obstacles:
        if len(o.t) < 20 or not np.all(np.isfinite(o.v)) or np.mean(o.v) < 2.0 or np.any(np.diff(o.t) > 1.5 * dt):
            continue
        path = np.linalg.norm(np.diff(o.xy, axis=0), axis=1).sum()
        travelled = np.sum((o.v[1:] + o.v[:-1]) / 2 * np.diff(o.t))
        ratios.append(travelled / path)
    k = float(np.median(ratios)) if ratios else 1.0
    return k if abs(k - 1.0) > 0.01 else 1.0


def read_commonroad(path: str | Path) -> tuple[CommonRoadScene, ReadReport]:
    """Read a CommonRoad scenario's recorded vehicles with their lanelets (2017a and 2018a by this
    project's reader, 2018b and 2020a through ``commonroad-io``)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such CommonRoad file")
    version = _header_version(path)
    _check_layout(path, version)
    if version in LEGACY_VERSIONS:
        net, dt, obstacles = read_legacy(path, parse_root(path))
    else:
        net, dt, obstacles = _read_with_commonroad_io(path)
    report = ReadReport(str(path))
    scale = position_scale(obstacles, dt)
    tracks: dict[str, VehicleTrack] = {}
    for ob in obstacles:
        report.rows += len(ob.t)
        jump = _jump(ob, dt)
        if jump:  # its positions cannot be trusted: left out whole, and said so
            log.warning("%s: obstacle %s left out: %s", path, ob.obstacle_id, jump)
            for _ in range(len(ob.t)):
                report.skip("states of an obstacle whose positions jump (mixed units?)", f"obstacle {ob.obstacle_id}: {jump}")
            continue
        ok = np.all(np.isfinite(ob.xy), axis=1)
        for _ in range(int((~ok).sum())):
            report.skip("states with a non-finite position", f"obstacle {ob.obstacle_id}")
        order = np.argsort(ob.t[ok], kind="stable")
        t, xy, v = ob.t[ok][order], ob.xy[ok][order], ob.v[ok][order]
        found = net.find_lanelet_by_position(list(xy)) if len(xy) else []
        lane = np.array([ids[0] if ids else -1 for ids in found], int)
        for n, sl in enumerate(split_at_gaps(t, dt)):
            vid = str(ob.obstacle_id) if n == 0 else f"{ob.obstacle_id}#{n}"
            tracks[vid] = VehicleTrack(vid, t[sl], xy[sl, 0], xy[sl, 1], lane[sl], ob.length, ob.width, v[sl])
            report.used += sl.stop - sl.start
    report.log()
    return CommonRoadScene(str(path), dt, tracks, net, version, scale), report
