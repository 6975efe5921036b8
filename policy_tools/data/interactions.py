"""Lane-change interactions (a lane changer and the target-lane vehicle behind it) and TPM samples.

Extraction, as in the paper's Sec. III-A, from any :class:`~policy_tools.data.tracks.Scene`:

1. split each vehicle's lane labels into runs; drop runs shorter than ``min_dwell_s`` and merge
   neighbouring runs of the same lane (a successor lanelet is the same lane);
2. a lane change is a run boundary between two adjacent lanes; it is *confirmed* (the vehicle crossed
   into the adjacent lane and stayed) when its lateral offset in the target lane's frame moves by at
   least ``confirm_shift_m`` within +-``confirm_window_s`` of the crossing;
3. its LKV is the nearest vehicle behind the changer in the target lane at the crossing (within
   ``max_gap_m``, centre to centre);
4. both vehicles are expressed in the target lane's road frame (x along it, y to its left) and their
   speeds and accelerations come from a Savitzky-Golay fit of the positions (NGSIM's own accelerations are
   clipped at +-3.41 m/s^2 and differenced speeds spike, so they are not used).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Iterable

import numpy as np

from ..tpm import Samples
from .tracks import Scene, VehicleTrack


@dataclass(frozen=True)
class ExtractSettings:
    min_dwell_s: float = 1.0
    confirm_shift_m: float = 2.0
    confirm_window_s: float = 3.0
    before_s: float = 4.0
    after_s: float = 4.0
    min_overlap_s: float = 2.0
    max_gap_m: float = 80.0
    smooth_window_s: float = 1.5
    smooth_polyorder: int = 2

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Kinematics:
    """Smoothed motion in the target lane's road frame (SI units)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray


@dataclass(frozen=True)
class Interaction:
    source: str
    lcv_id: str
    lkv_id: str
    from_lane: int
    to_lane: int
    t_cross: float
    lcv: Kinematics
    lkv: Kinematics
    lengths: tuple[float, float] = (4.5, 4.5)  # m, (LCV, LKV)

    @property
    def side(self) -> int:
        """+1 when the LCV came from the LKV's left (+y), -1 from its right."""
        return 1 if self.lcv.y[0] - self.lkv.y[0] >= 0 else -1


@dataclass(frozen=True)
class LaneChange:
    vid: str
    from_lane: int
    to_lane: int
    i_cross: int
    t_cross: float
    shift_m: float
    confirmed: bool


def smooth(t: np.ndarray, p: np.ndarray, window_s: float, polyorder: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Savitzky-Golay position, speed and acceleration of an evenly sampled position series."""
    dt = float(np.median(np.diff(t)))
    n = int(round(window_s / dt)) | 1
    n = max(n, polyorder + 2 + (polyorder % 2 == 1))
    n = n if n % 2 else n + 1
    if len(p) < n:
        n = len(p) if len(p) % 2 else len(p) - 1
    if n <= polyorder:
        raise ValueError(f"track of {len(p)} samples is too short to smooth")
    kw = dict(window_length=n, polyorder=polyorder, delta=dt, mode="interp")
    from scipy.signal import savgol_filter  # here: scipy.signal takes 0.7 s to import, and most commands never fit

    return savgol_filter(p, deriv=0, **kw), savgol_filter(p, deriv=1, **kw), savgol_filter(p, deriv=2, **kw)


def _runs(scene: Scene, tr: VehicleTrack, min_dwell_s: float) -> list[list[int]]:
    """[first_label, last_label, start, stop] of each lane run, short runs dropped, same lane merged."""
    runs = []
    lab = tr.lane
    start = 0
    for i in range(1, len(lab) + 1):
        if i == len(lab) or lab[i] != lab[start]:
            if lab[start] >= 0 and tr.t[i - 1] - tr.t[start] + scene.dt >= min_dwell_s - 1e-9:
                runs.append([int(lab[start]), int(lab[start]), start, i])
            start = i
    merged: list[list[int]] = []
    for r in runs:
        if merged and scene.same_lane(merged[-1][1], r[0]):
            merged[-1][1], merged[-1][3] = r[1], r[3]
        else:
            merged.append(r)
    return merged


def lane_changes(scene: Scene, s: ExtractSettings = ExtractSettings()) -> list[LaneChange]:
    """Every lane change of every track, confirmed or not."""
    out = []
    for tr in scene.tracks.values():
        runs = _runs(scene, tr, s.min_dwell_s)
        for a, b in zip(runs[:-1], runs[1:]):
            if not scene.adjacent(a[1], b[0]):
                continue
            ic = b[2]
            _, d = scene.frame(b[0])(tr.x, tr.y)
            lo = int(np.searchsorted(tr.t, tr.t[ic] - s.confirm_window_s - 1e-9))
            hi = int(np.searchsorted(tr.t, tr.t[ic] + s.confirm_window_s + 1e-9)) - 1
            shift = float(d[hi] - d[lo])
            out.append(LaneChange(tr.vid, a[1], b[0], ic, float(tr.t[ic]), shift, abs(shift) >= s.confirm_shift_m))
    return out


def _follower(scene: Scene, lc: LaneChange, s: ExtractSettings) -> str | None:
    lcv = scene.tracks[lc.vid]
    proj = scene.frame(lc.to_lane)
    s_lcv = proj(lcv.x[lc.i_cross], lcv.y[lc.i_cross])[0]
    best, best_gap = None, s.max_gap_m
    for tr in scene.tracks.values():
        if tr.vid == lc.vid:
            continue
        i = tr.at(lc.t_cross)
        if i is None or not scene.same_lane(lc.to_lane, int(tr.lane[i])):
            continue
        gap = float(s_lcv - proj(tr.x[i], tr.y[i])[0])
        if 0.0 < gap < best_gap:
            best, best_gap = tr.vid, gap
    return best


@dataclass(frozen=True)
class Verdict:
    """What became of one lane-line crossing of a vehicle: kept as an interaction (``reason`` empty) or why not."""

    vid: str
    from_lane: int
    to_lane: int
    t_cross: float
    lead_in_s: float  # s of the changer's track before the crossing
    after_s: float  # s of it after the crossing
    lkv_id: str = ""
    reason: str = ""


def _short_runs(scene: Scene, tr: VehicleTrack, changes: list[LaneChange], s: ExtractSettings) -> list[Verdict]:
    """Label changes between adjacent lanes that no lane change accounts for: a lane held for less than
    ``min_dwell_s`` on one side (the track starts or ends there, or the label flickers on the line)."""
    out = []
    lab = tr.lane
    edges = [0, *(i for i in range(1, len(lab)) if lab[i] != lab[i - 1]), len(lab)]
    for k in range(1, len(edges) - 1):
        i = edges[k]
        a, b = int(lab[i - 1]), int(lab[i])
        if a < 0 or b < 0 or not scene.adjacent(a, b) or any(abs(c.t_cross - tr.t[i]) < s.min_dwell_s for c in changes):
            continue
        before = tr.t[i - 1] - tr.t[edges[k - 1]] + scene.dt
        after = tr.t[edges[k + 1] - 1] - tr.t[i] + scene.dt
        where = ("the track starts" if edges[k - 1] == 0 and before < s.min_dwell_s
                 else "the track ends" if edges[k + 1] == len(lab) and after < s.min_dwell_s else "the label flickers")
        out.append(Verdict(tr.vid, a, b, float(tr.t[i]), float(tr.t[i] - tr.t[0]), float(tr.t[-1] - tr.t[i]), "",
                           f"lane held {before:.1f} s before and {after:.1f} s after the crossing (< {s.min_dwell_s:g} s: "
                           f"{where})"))
    return out


def survey(scene: Scene, s: ExtractSettings = ExtractSettings()) -> tuple[list[Interaction], list[Verdict]]:
    """Every lane-line crossing of the scene with its verdict, and the interactions kept (confirmed lane changes
    with their target-lane follower over at least ``min_overlap_s``)."""
    out: list[Interaction] = []
    verdicts: list[Verdict] = []
    changes = lane_changes(scene, s)
    for tr in scene.tracks.values():
        verdicts += _short_runs(scene, tr, [c for c in changes if c.vid == tr.vid], s)
    for lc in changes:
        lcv = scene.tracks[lc.vid]
        v = Verdict(lc.vid, lc.from_lane, lc.to_lane, lc.t_cross, float(lc.t_cross - lcv.t[0]),
                    float(lcv.t[-1] - lc.t_cross))
        if not lc.confirmed:
            verdicts.append(replace(v, reason=f"not confirmed: the lateral offset moved {abs(lc.shift_m):.1f} m within "
                                              f"+-{s.confirm_window_s:g} s (< {s.confirm_shift_m:g} m)"))
            continue
        fid = _follower(scene, lc, s)
        if fid is None:
            verdicts.append(replace(v, reason=f"no vehicle behind in the target lane within {s.max_gap_m:g} m at the "
                                              "crossing"))
            continue
        v = replace(v, lkv_id=fid)
        lkv = scene.tracks[fid]
        t0 = max(lc.t_cross - s.before_s, lcv.t[0], lkv.t[0])
        t1 = min(lc.t_cross + s.after_s, lcv.t[-1], lkv.t[-1])
        if t1 - t0 < s.min_overlap_s - 1e-9:
            verdicts.append(replace(v, reason=f"both vehicles recorded together for {max(t1 - t0, 0.0):.1f} s around the "
                                              f"crossing (< {s.min_overlap_s:g} s)"))
            continue
        proj = scene.frame(lc.to_lane)
        kin = []
        for tr in (lcv, lkv):
            x, y = proj(tr.x, tr.y)
            px, vx, ax = smooth(tr.t, x, s.smooth_window_s, s.smooth_polyorder)
            py, vy, ay = smooth(tr.t, y, s.smooth_window_s, s.smooth_polyorder)
            sel = (tr.t >= t0 - 1e-6) & (tr.t <= t1 + 1e-6)
            kin.append(Kinematics(tr.t[sel], px[sel], py[sel], vx[sel], vy[sel], ax[sel], ay[sel]))
        if len(kin[0].t) != len(kin[1].t) or not np.allclose(kin[0].t, kin[1].t, atol=1e-6):
            verdicts.append(replace(v, reason="the two tracks have missing samples in the window"))
            continue
        out.append(Interaction(scene.source, lc.vid, fid, lc.from_lane, lc.to_lane, lc.t_cross, kin[0], kin[1],
                               (lcv.length, lkv.length)))
        verdicts.append(v)
    return out, sorted(verdicts, key=lambda v: (v.t_cross, v.vid))


def extract_interactions(scene: Scene, s: ExtractSettings = ExtractSettings()) -> tuple[list[Interaction], dict[str, int]]:
    """Confirmed lane changes with their target-lane follower, as interaction records, and the counts of each
    stage (lane changes, confirmed, with a follower, kept) for a file's provenance."""
    found, verdicts = survey(scene, s)
    return found, stage_counts(found, verdicts)


def stage_counts(found: list[Interaction], verdicts: list[Verdict]) -> dict[str, int]:
    """Lane changes (a lane held on both sides), confirmed ones, those with a follower, and the interactions kept."""
    lcs = [v for v in verdicts if not v.reason.startswith("lane held")]
    confirmed = [v for v in lcs if not v.reason.startswith("not confirmed")]
    return {"lane_changes": len(lcs), "confirmed": len(confirmed),
            "with_follower": sum(1 for v in confirmed if v.lkv_id), "interactions": len(found)}


def tpm_samples(interactions: Iterable[Interaction], role: str, step_s: float) -> Samples:
    """TPM samples: relative state (eq. 2, mirrored so the LCV comes from +Y) and the opponent's mean
    acceleration over the next ``step_s`` seconds (the MDP's step), from the smoothed speeds."""
    parts = []
    for it in interactions:
        dt = float(np.median(np.diff(it.lcv.t)))
        h = int(round(step_s / dt))
        if h < 1 or abs(h * dt - step_s) > 1e-6 or len(it.lcv.t) <= h:
            continue
        m = it.side
        a, b = it.lcv, it.lkv
        now = slice(0, len(a.t) - h)
        nxt = slice(h, None)
        opp = a if role == "lkv" else b
        parts.append(Samples(
            x_rel=(a.x - b.x)[now],
            y_rel=m * (a.y - b.y)[now],
            vx_rel=(a.vx - b.vx)[now],
            opp_ax=(opp.vx[nxt] - opp.vx[now]) / step_s,
            opp_ay=m * (opp.vy[nxt] - opp.vy[now]) / step_s if role == "lkv" else np.zeros(len(a.t) - h),
        ))
    return Samples.concat(parts)
