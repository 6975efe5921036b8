"""Real scenes: one per unique lane-change interaction, with the road and the traffic around it, ready to run
closed loop (``policy-tools evaluate --scenes``) or to list (``policy-tools scenes``).

Frame (the one ``replay`` uses): x along the target lane, y to its left with the target lane's centre at
y = 0, mirrored so that the LCV comes from +y, x shifted so that the LKV starts at x = 0; t from the window's
start (the interaction's window: up to 4 s before the crossing, up to 4 s after).  Speeds come from the same
Savitzky-Golay fit of the positions as the TPM samples.  The origin lane's centre is where the other vehicles
labelled in it drive (their median offset), else where the LCV drove before the crossing; the road's edges
are those of the lanes the two people drove in (:attr:`TrafficScene.road_edges`).  The others are
every vehicle labelled in the origin or the target lane at some sample of the window, each over the samples
it was recorded in the window, with its length and width.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data.interactions import ExtractSettings, Interaction, smooth
from .sources import Collection

MIN_SAMPLES = 4  # an other vehicle seen for fewer samples in the window has no speed to fit (left out, counted)


@dataclass(frozen=True)
class Track:
    """One vehicle's recorded motion in the scene's frame, at the scene's times ``t[i0:i0 + len(x)]``."""

    vid: str
    i0: int  # index of its first sample on the scene's time axis
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: float
    width: float

    @property
    def i1(self) -> int:
        """One past its last sample on the scene's time axis."""
        return self.i0 + len(self.x)


@dataclass(frozen=True)
class TrafficScene:
    key: str  # "<file>:<LCV id>@<crossing time>s", the run argument of run_scenario.sh --scene
    file: str
    group: int  # the file group (files sharing traffic: the folds)
    lcv_id: str
    lkv_id: str
    t_cross: float  # s, in the file's time
    t: np.ndarray  # s from the window's start, evenly sampled
    lcv: Track
    lkv: Track
    origin_y: float  # m, the origin lane's centre (the target lane's is 0)
    others: tuple[Track, ...] = ()
    dropped_others: int = 0  # vehicles in the lanes seen for fewer than MIN_SAMPLES samples

    i_cross: int = 0  # the human LCV's first sample in the target lane (its label change)

    @property
    def lead_in_s(self) -> float:
        """s of the window before the human's crossing."""
        return float(self.t[self.i_cross])

    @property
    def lane_width(self) -> float:
        return abs(self.origin_y)

    @property
    def road_edges(self) -> tuple[float, float]:
        """(right, left) edges of the lanes the two people drove in during the window: the target and origin lanes,
        and any lane beyond either that a footprint of theirs reached into (an LCV that changed twice)."""
        w = self.lane_width
        top = max(float(np.max(v.y)) + v.width / 2 for v in (self.lcv, self.lkv))
        bottom = min(float(np.min(v.y)) - v.width / 2 for v in (self.lcv, self.lkv))
        left = max(1, math.ceil((top - w / 2) / w - 1e-9))
        right = max(0, math.ceil((-bottom - w / 2) / w - 1e-9))
        return -(right + 0.5) * w, (left + 0.5) * w

    def run_arg(self) -> str:
        return self.key


def _target_centre(read, it: Interaction, proj, t0: float, t1: float) -> float:
    """The target lane's centre in its own frame: the median offset of every sample labelled in it during the
    window (about 0 where the frame is the lane's centre line; NGSIM's frame is the road's own)."""
    d = []
    for tr in read.tracks.values():
        sel = (tr.t >= t0 - 1e-6) & (tr.t <= t1 + 1e-6)
        sel &= np.array([read.same_lane(it.to_lane, int(v)) for v in tr.lane], bool)
        if sel.any():
            d.append(proj(tr.x[sel], tr.y[sel])[1])
    return float(np.median(np.concatenate(d)))


def _track(vid: str, tr, proj, t0: float, n: int, dt: float, mirror: int, x0: float, y0: float,
           s: ExtractSettings) -> Track | None:
    """A vehicle's samples within the window [t0, t0 + (n - 1) dt] in the scene's frame, or None (too few)."""
    sel = (tr.t >= t0 - 1e-6) & (tr.t <= t0 + (n - 1) * dt + 1e-6)
    if sel.sum() < MIN_SAMPLES:
        return None
    x, y = proj(tr.x, tr.y)
    px, vx, _ = smooth(tr.t, x, s.smooth_window_s, s.smooth_polyorder)
    py, vy, _ = smooth(tr.t, y, s.smooth_window_s, s.smooth_polyorder)
    i0 = int(round((tr.t[sel][0] - t0) / dt))
    return Track(vid, i0, px[sel] - x0, mirror * (py[sel] - y0), vx[sel], mirror * vy[sel], float(tr.length),
                 float(tr.width))


def scene_of(it: Interaction, group: int, read, name: str, s: ExtractSettings = ExtractSettings()) -> TrafficScene:
    """The scene of interaction ``it`` of the read file ``read`` (a :class:`~policy_tools.data.tracks.Scene`)."""
    m, t0, n, dt = it.side, float(it.lcv.t[0]), len(it.lcv.t), float(read.dt)
    x0 = float(it.lkv.x[0])
    proj = read.frame(it.to_lane)
    y0 = _target_centre(read, it, proj, t0, t0 + (n - 1) * dt)
    kin = [Track(vid, 0, k.x - x0, m * (k.y - y0), k.vx, m * k.vy, float(length), float(read.tracks[vid].width))
           for vid, k, length in ((it.lcv_id, it.lcv, it.lengths[0]), (it.lkv_id, it.lkv, it.lengths[1]))]
    others, dropped = [], 0
    for vid, tr in read.tracks.items():
        if vid in (it.lcv_id, it.lkv_id):
            continue
        inside = (tr.t >= t0 - 1e-6) & (tr.t <= t0 + (n - 1) * dt + 1e-6)
        lanes = {int(v) for v in tr.lane[inside]}
        if not any(read.same_lane(it.to_lane, v) or read.same_lane(it.from_lane, v) for v in lanes if v >= 0):
            continue
        track = _track(vid, tr, proj, t0, n, dt, m, x0, y0, s)
        if track is None:
            dropped += 1
        else:
            others.append(track)
    in_origin = [float(np.median(o.y)) for o in others
                 if all(read.same_lane(it.from_lane, int(v)) for v in read.tracks[o.vid].lane[
                     (read.tracks[o.vid].t >= t0 - 1e-6) & (read.tracks[o.vid].t <= t0 + (n - 1) * dt + 1e-6)])]
    i_cross = int(np.argmin(np.abs(it.lcv.t - it.t_cross)))
    origin_y = float(np.median(in_origin)) if in_origin else float(np.median(kin[0].y[:max(i_cross, 1)]))
    return TrafficScene(f"{name}:{it.lcv_id}@{it.t_cross:.1f}s", name, int(group), it.lcv_id, it.lkv_id,
                        float(it.t_cross), it.lcv.t - t0, kin[0], kin[1], origin_y, tuple(others), dropped, i_cross)


def scenes_of(col: Collection, root: Path | None = None, s: ExtractSettings = ExtractSettings()) -> list[TrafficScene]:
    """One scene per unique interaction of a collection made with ``keep_tracks=True``."""
    if len(col.scenes) != len(col.interactions):
        raise ValueError("scenes_of needs a collection read with keep_tracks=True")
    out = []
    for it, g, read in zip(col.interactions, col.groups, col.scenes):
        src = Path(it.source)
        name = str(src.relative_to(root)) if root and src.is_relative_to(root) else str(src.resolve())  # runnable anywhere
        out.append(scene_of(it, g, read, name, s))
    return out


def load_scene(key: str, root: Path | None = None, s: ExtractSettings = ExtractSettings()) -> TrafficScene:
    """The scene of ``key`` as ``policy-tools scenes`` prints it (``FILE:LCV_ID@Ts``; FILE relative to ``root``, the
    data folder, or a path), read from that one file (its group is then 0: one file is one group)."""
    from .data.tracks import DataError
    from .sources import collect

    name, sep, rest = key.rpartition(":")
    lcv_id, at, t_text = rest.rpartition("@")
    if not sep or not at or not t_text.endswith("s"):
        raise DataError(f"scene {key!r}: expected FILE:LCV_ID@Ts, as policy-tools scenes prints it")
    path = Path(name) if Path(name).is_absolute() or root is None else Path(root) / name
    if not path.is_file():
        raise DataError(f"scene {key!r}: {path} is not a file")
    xml = path.suffix.lower() == ".xml"
    col = collect([] if xml else [str(path)], [str(path)] if xml else [], s, root, (), frozenset(), keep_tracks=True)
    for scene in scenes_of(col, root, s):
        if scene.lcv_id == lcv_id and f"{scene.t_cross:.1f}s" == t_text:
            return scene
    found = ", ".join(f"{sc.lcv_id}@{sc.t_cross:.1f}s" for sc in scenes_of(col, root, s)) or "none"
    raise DataError(f"scene {key!r}: {path} holds no lane change of vehicle {lcv_id} at {t_text} (its scenes: {found})")
