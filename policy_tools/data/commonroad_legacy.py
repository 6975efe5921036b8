"""CommonRoad 2017a / 2018a scenario XML, which ``commonroad-io`` no longer reads.

The layout (as in the TUM releases of 2017 and early 2018)::

    <commonRoad commonRoadVersion="2017a" timeStepSize="0.1">
      <lanelet id>  <leftBound><point><x/><y/></point>...</leftBound>  <rightBound>...</rightBound>
                    <predecessor ref/> <successor ref/> <adjacentLeft ref drivingDir="same"/> <adjacentRight .../>
      <obstacle id> <role>dynamic</role> <type>car</type> <shape><rectangle><length/><width/></rectangle></shape>
                    <trajectory><state> <position>[<point>]<x/><y/>[</point>]</position> <orientation><exact/></orientation>
                                        <time><exact>0.1</exact></time>  (seconds, not steps)
                                        <velocity><exact/></velocity> <acceleration><exact/></acceleration>

Lanelets become ``commonroad-io`` lanelets, so the scene has exactly the topology and frames of a 2020a
file.  Every malformed element raises :class:`DataError` naming the file and the element.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .tracks import DataError

LEGACY_VERSIONS = ("2017a", "2018a")


@dataclass(frozen=True)
class ObstacleStates:
    """One dynamic obstacle's recorded states, in file order."""

    obstacle_id: int
    t: np.ndarray  # s
    xy: np.ndarray  # (n, 2) m, file frame
    v: np.ndarray  # m/s, recorded
    length: float
    width: float


def _where(el: ET.Element) -> str:
    ident = el.get("id")
    return f"<{el.tag} id={ident}>" if ident is not None else f"<{el.tag}>"


def _number(path: Path, parent: str, el: ET.Element | None, what: str) -> float:
    if el is None or el.text is None:
        raise DataError(f"{path}: {parent}: element <{what}> is missing")
    try:
        val = float(el.text)
    except ValueError:
        raise DataError(f"{path}: {parent}: <{what}> is not a number: {el.text.strip()!r}") from None
    if not np.isfinite(val):
        raise DataError(f"{path}: {parent}: <{what}> is not finite: {el.text.strip()!r}")
    return val


def _points(path: Path, where: str, bound: ET.Element | None, name: str) -> np.ndarray:
    if bound is None:
        raise DataError(f"{path}: {where}: element <{name}> is missing")
    pts = [(_number(path, f"{where} <{name}> point {i}", p.find("x"), "x"),
            _number(path, f"{where} <{name}> point {i}", p.find("y"), "y")) for i, p in enumerate(bound.findall("point"))]
    if len(pts) < 2:
        raise DataError(f"{path}: {where}: <{name}> has {len(pts)} point(s), a bound needs at least 2")
    return np.array(pts, float)


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1])], axis=1)


def _ref(path: Path, where: str, el: ET.Element) -> int:
    try:
        return int(el.get("ref", ""))
    except ValueError:
        raise DataError(f"{path}: {where}: <{el.tag}> has no integer 'ref': {el.get('ref')!r}") from None


def _lanelet(path: Path, el: ET.Element):
    from commonroad.scenario.lanelet import Lanelet

    where = _where(el)
    try:
        lid = int(el.get("id", ""))
    except ValueError:
        raise DataError(f"{path}: <lanelet>: attribute 'id' is not an integer: {el.get('id')!r}") from None
    left = _points(path, where, el.find("leftBound"), "leftBound")
    right = _points(path, where, el.find("rightBound"), "rightBound")
    if len(left) != len(right):
        n = max(len(left), len(right))
        left, right = _resample(left, n), _resample(right, n)
    kw: dict = {"predecessor": [_ref(path, where, e) for e in el.findall("predecessor")],
                "successor": [_ref(path, where, e) for e in el.findall("successor")]}
    for side in ("Left", "Right"):
        adj = el.find(f"adjacent{side}")
        if adj is not None:
            kw[f"adjacent_{side.lower()}"] = _ref(path, where, adj)
            kw[f"adjacent_{side.lower()}_same_direction"] = adj.get("drivingDir", "same") == "same"
    return Lanelet(left, (left + right) / 2, right, lid, **kw)


def _obstacle(path: Path, el: ET.Element, dt: float) -> ObstacleStates | None:
    where = _where(el)
    try:
        oid = int(el.get("id", ""))
    except ValueError:
        raise DataError(f"{path}: <obstacle>: attribute 'id' is not an integer: {el.get('id')!r}") from None
    if (el.findtext("role") or "").strip() != "dynamic":
        return None
    rect = el.find("shape/rectangle")
    length = _number(path, where, rect.find("length") if rect is not None else None, "shape/rectangle/length")
    width = _number(path, where, rect.find("width") if rect is not None else None, "shape/rectangle/width")
    states = el.findall("trajectory/state")
    if not states:
        raise DataError(f"{path}: {where}: no <trajectory><state> element")
    t, xy, v = [], [], []
    for k, st in enumerate(states):
        w = f"{where} state {k}"
        time = _number(path, w, st.find("time/exact"), "time/exact")
        step = round(time / dt)
        if abs(time / dt - step) > 1e-3:
            raise DataError(f"{path}: {w}: <time> {time} s is not a multiple of timeStepSize {dt}")
        t.append(step * dt)
        pos = st.find("position/point")  # <position><point><x/><y/></point></position>, or <x/><y/> directly
        pos = pos if pos is not None else st.find("position")
        if pos is None:
            raise DataError(f"{path}: {w}: element <position> is missing")
        xy.append((_number(path, w, pos.find("x"), "position x"), _number(path, w, pos.find("y"), "position y")))
        v.append(_number(path, w, st.find("velocity/exact"), "velocity/exact"))
    return ObstacleStates(oid, np.array(t), np.array(xy, float), np.array(v), length, width)


def read_legacy(path: Path, root: ET.Element):
    """Parse a 2017a / 2018a file: (lanelet network, time step, dynamic obstacles)."""
    from commonroad.scenario.lanelet import LaneletNetwork

    try:
        dt = float(root.get("timeStepSize", ""))
    except ValueError:
        raise DataError(f"{path}: <commonRoad>: attribute 'timeStepSize' is missing or not a number: "
                        f"{root.get('timeStepSize')!r}") from None
    if not dt > 0:
        raise DataError(f"{path}: <commonRoad>: attribute 'timeStepSize' must be > 0, got {dt}")
    lanelets = [_lanelet(path, el) for el in root.findall("lanelet")]
    if not lanelets:
        raise DataError(f"{path}: no <lanelet> element")
    ids = {l.lanelet_id for l in lanelets}
    for l in lanelets:
        for ref in [*l.predecessor, *l.successor, l.adj_left, l.adj_right]:
            if ref is not None and ref not in ids:
                raise DataError(f"{path}: <lanelet id={l.lanelet_id}>: refers to lanelet {ref}, which is not in the file")
    network = LaneletNetwork.create_from_lanelet_list(lanelets, cleanup_ids=False)
    obstacles = [o for o in (_obstacle(path, el, dt) for el in root.findall("obstacle")) if o is not None]
    return network, dt, obstacles


def parse_root(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise DataError(f"{path}: not well-formed XML ({exc})") from None
