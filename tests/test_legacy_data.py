"""The 2017a / 2018a CommonRoad reader on the real files, the position scale of the older releases,
de-duplication of interactions across files and releases, and malformed legacy files."""
from __future__ import annotations

import numpy as np
import pytest

from policy_tools.data.commonroad import read_commonroad
from policy_tools.data.dedup import fingerprint, file_groups
from policy_tools.data.interactions import extract_interactions
from policy_tools.data.tracks import DataError
from policy_tools.sources import collect


@pytest.fixture(scope="module")
def extra(data_dir):
    d = data_dir / "commonroad_ngsim_extra"
    if not d.is_dir():
        pytest.skip(f"{d} is missing")
    return d


def test_2017a_file_read_by_hand(extra):
    scene, rep = read_commonroad(extra / "2017a/NGSIM_US101_1.xml")
    assert scene.version == "2017a" and scene.dt == pytest.approx(0.1)
    assert len(scene.tracks) == 55  # the data README's vehicle count; 55 <obstacle> elements, all dynamic
    v = scene.tracks["724"]  # the XML's first obstacle: three states, times in seconds
    assert v.t == pytest.approx([0.0, 0.1, 0.2])
    assert v.x == pytest.approx([207.3871, 209.3163, 211.2454])
    assert v.y == pytest.approx([-2.3348, -2.2799, -2.2248])
    assert v.v == pytest.approx([19.9431] * 3)
    assert (v.length, v.width) == (pytest.approx(5.4864), pytest.approx(1.6459))
    assert rep.rows == rep.used > 0


def test_2018a_point_positions_and_same_scene_as_2018b(extra):
    """2018a/USA_US101-7_1 (this reader) and 2018b/USA_US101-7_1 (commonroad-io) are the same traffic in
    the same frame: the same tracks, lanes and interaction."""
    a, _ = read_commonroad(extra / "2018a/USA_US101-7_1_T-1.xml")
    b, _ = read_commonroad(extra / "2018b/USA_US101-7_1_T-1.xml")
    assert a.version == "2018a" and b.version == "2018b" and len(a.tracks) == len(b.tracks) == 33
    assert a.scale == b.scale == 1.0
    for vid, ta in a.tracks.items():
        tb = b.tracks[vid]
        np.testing.assert_allclose(ta.t, tb.t)
        np.testing.assert_allclose(np.c_[ta.x, ta.y], np.c_[tb.x, tb.y], atol=1e-9)
        np.testing.assert_array_equal(ta.lane, tb.lane)
    (ia,), _ = extract_interactions(a)
    (ib,), _ = extract_interactions(b)
    assert (ia.lcv_id, ia.lkv_id, ia.t_cross) == (ib.lcv_id, ib.lkv_id, ib.t_cross)
    np.testing.assert_allclose(ia.lcv.x - ia.lkv.x, ib.lcv.x - ib.lkv.x, atol=1e-9)


def test_older_releases_scaled_back_to_metres(extra, data_dir):
    """The 2017a files shrink positions by about 2.5 % (README: path / speed integral 0.974-0.982)."""
    s17, _ = read_commonroad(extra / "2017a/NGSIM_US101_21.xml")
    s20, _ = read_commonroad(data_dir / "commonroad_ngsim/USA_US101-22_1_T-1.xml")
    assert 1.018 <= s17.scale <= 1.027 and s20.scale == 1.0
    # the same lane change (vehicle 830 in 2017a, 645 in 2020a): the same gap at the crossing once scaled
    i17 = {it.lcv_id: it for it in extract_interactions(s17)[0]}["830"]
    i20 = {it.lcv_id: it for it in extract_interactions(s20)[0]}["645"]
    k17 = int(np.argmin(abs(i17.lcv.t - i17.t_cross)))
    k20 = int(np.argmin(abs(i20.lcv.t - i20.t_cross)))
    gap17 = i17.lcv.x[k17] - i17.lkv.x[k17]
    gap20 = i20.lcv.x[k20] - i20.lkv.x[k20]
    assert gap17 == pytest.approx(gap20, abs=0.15)  # unscaled it would be about 2.5 % (0.5 m) short


def test_the_same_traffic_in_two_files_is_one_interaction(extra, data_dir):
    files = [str(data_dir / "commonroad_ngsim/USA_US101-22_1_T-1.xml"), str(extra / "2017a/NGSIM_US101_21.xml")]
    col = collect([], files)
    found = [r["interactions"] for r in col.records]
    assert found == [5, 7]
    # NGSIM_US101_21 holds the five lane changes of USA_US101-22_1 (other ids, frame and scale) and two more
    assert [r["duplicates"] for r in col.records] == [0, 5]
    assert len(col.interactions) == 7 and col.groups == [0] * 7
    # the same file given twice counts once
    twice = collect([], [files[0], files[0]])
    assert len(twice.interactions) == 5 and [r["duplicates"] for r in twice.records] == [0, 5]


def test_file_groups_of_the_dev_folder_match_its_readme(data_dir):
    """The data README's 10 independent groups (found there by matching positions); files 10_1 and 12_1
    share a 1.5 s stretch of speeds between vehicles of other lengths, which must not join them."""
    files = sorted((data_dir / "commonroad_ngsim").glob("*.xml"))
    prints = []
    for f in files:
        sc, _ = read_commonroad(f)
        prints.append({v: fingerprint(t, sc.dt) for v, t in sc.tracks.items()})
    g = dict(zip((f.name.split("_T-")[0].removeprefix("USA_US101-") for f in files),
                 file_groups(prints, [str(f) for f in files])))
    parts = {}
    for name, gi in g.items():
        parts.setdefault(gi, set()).add(name)
    assert sorted(map(sorted, parts.values())) == sorted(map(sorted, [
        {"27_1", "18_1", "4_1"}, {"5_1", "15_1", "9_1", "28_1", "25_1", "20_1", "6_1", "7_1"}, {"17_1", "12_1"},
        {"21_1", "22_1"}, {"1_1"}, {"2_1"}, {"3_1"}, {"10_1"}, {"16_1"}, {"29_1"}]))


LEGACY = """<?xml version="1.0" encoding="utf-8"?>
<commonRoad commonRoadVersion="2017a" timeStepSize="0.1">
  <lanelet id="1">
    <leftBound><point><x>0</x><y>3.5</y></point><point><x>200</x><y>3.5</y></point></leftBound>
    <rightBound><point><x>0</x><y>0</y></point><point><x>200</x><y>0</y></point></rightBound>
    <adjacentLeft ref="{adj}" drivingDir="same"/>
  </lanelet>
  <lanelet id="2">
    <leftBound><point><x>0</x><y>7</y></point><point><x>200</x><y>7</y></point></leftBound>
    <rightBound><point><x>0</x><y>3.5</y></point><point><x>200</x><y>3.5</y></point></rightBound>
    <adjacentRight ref="1" drivingDir="same"/>
  </lanelet>
  <obstacle id="7">
    <role>dynamic</role><type>car</type>
    <shape><rectangle><length>4.5</length><width>1.8</width></rectangle></shape>
    <trajectory>
      <state><position><x>10</x><y>1.7</y></position><orientation><exact>0</exact></orientation>
             <time><exact>0</exact></time><velocity><exact>20</exact></velocity><acceleration><exact>0</exact></acceleration></state>
      <state><position><x>12</x><y>1.7</y></position><orientation><exact>0</exact></orientation>
             <time><exact>{t1}</exact></time><velocity><exact>{v1}</exact></velocity><acceleration><exact>0</exact></acceleration></state>
    </trajectory>
  </obstacle>
</commonRoad>
"""


def test_synthetic_legacy_file_reads(tmp_path):
    f = tmp_path / "ok.xml"
    f.write_text(LEGACY.format(adj=2, t1=0.1, v1=20))
    scene, _ = read_commonroad(f)
    tr = scene.tracks["7"]
    assert tr.t == pytest.approx([0.0, 0.1]) and tr.x == pytest.approx([10, 12]) and list(tr.lane) == [1, 1]
    assert scene.adjacent(1, 2) and not scene.same_lane(1, 2)


@pytest.mark.parametrize("text, message", [
    (LEGACY.format(adj=2, t1=0.1, v1="fast"), r"<obstacle id=7> state 1: <velocity/exact> is not a number: 'fast'"),
    (LEGACY.format(adj=2, t1=0.15, v1=20), r"<obstacle id=7> state 1: <time> 0.15 s is not a multiple of timeStepSize 0.1"),
    (LEGACY.format(adj=9, t1=0.1, v1=20), r"<lanelet id=1>: refers to lanelet 9, which is not in the file"),
    (LEGACY.format(adj=2, t1=0.1, v1=20).replace(' timeStepSize="0.1"', ""), r"<commonRoad>: attribute 'timeStepSize'"),
    (LEGACY.format(adj=2, t1=0.1, v1=20).replace("<shape><rectangle><length>4.5</length>", "<shape><rectangle>"),
     r"<obstacle id=7>: element <shape/rectangle/length> is missing"),
    (LEGACY.format(adj=2, t1=0.1, v1=20)[:900], r"not well-formed XML"),
])
def test_malformed_legacy_files_name_file_and_element(tmp_path, text, message):
    f = tmp_path / "bad.xml"
    f.write_text(text)
    with pytest.raises(DataError, match=str(f).replace(".", r"\.") + ".*" + message.replace("(", r"\(").replace(")", r"\)")):
        read_commonroad(f)
