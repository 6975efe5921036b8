"""Driving-data readers: NGSIM layouts with every quirk, CommonRoad, and lane-change extraction."""
from __future__ import annotations

import numpy as np
import pytest

from policy_tools.data.commonroad import read_commonroad
from policy_tools.data.interactions import extract_interactions, lane_changes, tpm_samples
from policy_tools.data.ngsim import FT, read_ngsim
from policy_tools.data.tracks import DataError

EXPORT_HEADER = ("Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,v_Width,"
                 "v_Class,v_Vel,v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,Preceding,"
                 "Following,Space_Headway,Time_Headway,Location")


def scenario_rows(t0_ms: int = 1_113_433_136_600):
    """Two vehicles at 0.1 s for 10 s: vehicle 7 changes from lane 2 to lane 1 at t = 5 s (Local_X 18 -> 6 ft);
    vehicle 9 drives in lane 1, 40 ft behind.  Speeds 40 ft/s.  Returns (vid, frame, t_ms, x_ft, y_ft, lane)."""
    rows = []
    for n in range(101):
        t = n / 10
        frac = np.clip((t - 3.5) / 3.0, 0, 1)  # lateral move over 3.5 .. 6.5 s
        x7 = 18 - 12 * (3 * frac**2 - 2 * frac**3)
        lane7 = 2 if x7 > 12 else 1
        rows.append((7, 500 + n, t0_ms + 100 * n, x7, 100 + 40 * t, lane7))
        rows.append((9, 500 + n, t0_ms + 100 * n, 6.0, 60 + 40 * t, 1))
    return rows


def raw_fields(vid, frame, t_ms, x, y, lane, total=101):
    return [str(vid), str(frame), str(total), str(t_ms), f"{x:.3f}", f"{y:.3f}", "0", "0", "15", "6", "2",
            "40", "0", str(lane), "0", "0", "0", "0"]


def write_export(path, rows, reused_id_rows=()):
    lines = [EXPORT_HEADER]
    for r in list(rows) + list(reused_id_rows):
        vid, frame, t_ms, x, y, lane, *total = r
        tf = total[0] if total else 1156
        f = [str(vid), str(frame), f'"{tf:,}"', str(t_ms), f"{x:.3f}", f"{y:.3f}", "0", "0", "15", "6", "2",
             "40", "0", str(lane), "101", "201", "0", "1", "4", "1", "0", "0", "0", "0", "us-101"]
        lines.append(",".join(f))
    body = lines[:1] + lines[1:][::-1]  # unsorted (reversed) rows
    body.insert(5, body[3])  # an exact duplicate row
    path.write_bytes(("\ufeff" + "\r\n".join(body) + "\r\n").encode("utf-8"))


def test_export_layout_with_every_quirk(tmp_path):
    f = tmp_path / "export.csv"
    # vehicle 7 appears again much later in another period (same ID, other Total_Frames)
    later = [(7, 9000 + n, 1_113_433_136_600 + 3_600_000 + 100 * n, 30.0, 500 + 40 * n / 10, 3, 2000) for n in range(30)]
    write_export(f, scenario_rows(), later)
    scene, rep = read_ngsim(f)
    assert scene.layout == "export"
    assert rep.skipped["duplicate rows"] == 1
    assert len(scene.tracks) == 3  # 7 (period 1), 7 (period 2), 9
    v7 = scene.tracks["us-101/7/1156"]
    assert len(v7) == 101 and np.all(np.diff(v7.t) > 0)
    assert v7.t[1] - v7.t[0] == pytest.approx(0.1)  # from Global_Time
    assert v7.x[0] == pytest.approx(100 * FT) and v7.y[0] == pytest.approx(-18 * FT)  # feet -> m, y left
    assert "us-101/7/2000" in scene.tracks
    inters, counts = extract_interactions(scene)
    assert counts["confirmed"] == 1 and len(inters) == 1
    it = inters[0]
    assert it.lcv_id == "us-101/7/1156" and it.lkv_id == "us-101/9/1156"
    assert it.t_cross == pytest.approx(v7.t[0] + 5.0, abs=0.11)
    # in the target lane's frame the LCV starts 12 ft to the RIGHT (y = -Local_X) and ends at 0
    assert (it.lcv.y[0] - it.lkv.y[0]) == pytest.approx(-12 * FT, abs=0.1)
    assert np.median(it.lcv.vx) == pytest.approx(40 * FT, rel=1e-3)


def test_time_comes_from_global_time_not_frame_id(tmp_path):
    rows = scenario_rows()
    # renumbered frames (like the resampled I-80 file): +1 per sample but starting anywhere
    rows = [(v, 11 + i // 2, t, x, y, l) for i, (v, _, t, x, y, l) in enumerate(rows)]
    f = tmp_path / "renum.csv"
    f.write_text("\r\n".join(",".join(raw_fields(*r)) for r in rows) + "\r\n")
    scene, _ = read_ngsim(f)
    tr = next(iter(scene.tracks.values()))
    assert np.allclose(np.diff(tr.t), 0.1)


def test_csv18_and_whitespace_txt_give_the_same_tracks(tmp_path):
    rows = scenario_rows()
    a, b = tmp_path / "a.csv", tmp_path / "trajectories-0400-0415.txt"
    a.write_text("\n".join(",".join(raw_fields(*r)) for r in rows))
    b.write_text("\n".join("   ".join(raw_fields(*r)) for r in rows))
    sa, _ = read_ngsim(a)
    sb, _ = read_ngsim(b)
    assert sa.layout == "csv18" and sb.layout == "txt"
    assert len(sa.tracks) == len(sb.tracks) == 2
    for ta, tb in zip(sa.tracks.values(), sb.tracks.values()):
        assert np.array_equal(ta.t, tb.t) and np.array_equal(ta.x, tb.x) and np.array_equal(ta.lane, tb.lane)
    assert len(extract_interactions(sa)[0]) == len(extract_interactions(sb)[0]) == 1


def test_bad_rows_are_counted_and_named(tmp_path):
    rows = [raw_fields(*r) for r in scenario_rows()]
    rows[10][12] = "abc"  # v_Acc is not read, so this row stays
    rows[11][5] = "n/a"  # Local_Y
    rows[12] = rows[12][:10]
    f = tmp_path / "bad.csv"
    f.write_text("\n".join(",".join(r) for r in rows))
    _, rep = read_ngsim(f)
    assert rep.skipped["rows with a non-numeric field"] == 1
    assert rep.skipped["rows with a wrong number of columns"] == 1
    assert any("line 12" in e and "local_y" in e and "'n/a'" in e for e in rep.examples)


def test_unusable_files_raise_a_clear_error(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("\n".join(" ".join(["x"] * 18) for _ in range(5)))
    with pytest.raises(DataError, match="notes.txt: 5 of 5 rows unusable"):
        read_ngsim(f)
    g = tmp_path / "short.csv"
    g.write_text("1,2,3\n")
    with pytest.raises(DataError, match="short.csv: line 1 has 3 columns"):
        read_ngsim(g)
    with pytest.raises(DataError, match="no such NGSIM file"):
        read_ngsim(tmp_path / "missing.csv")
    h = tmp_path / "broken.xml"
    h.write_text("<commonRoad><oops")
    with pytest.raises(DataError, match="broken.xml: not a readable CommonRoad scenario"):
        read_commonroad(h)


def test_real_i80_lane_changes(data_dir):
    scene, rep = read_ngsim(data_dir / "ngsim" / "i80_0400-0415_smoothed_0p5s_first-minute_entrants-before-20s.csv")
    assert scene.layout == "csv18" and scene.dt == pytest.approx(0.5) and rep.used == rep.rows == 1867
    got = sorted((lc.vid.split("/")[1], lc.from_lane, lc.to_lane) for lc in lane_changes(scene))
    # the events listed in the data folder's README
    want = sorted([("5", 6, 7), ("5", 7, 6), ("7", 5, 6), ("21", 5, 6), ("41", 6, 5), ("41", 5, 4), ("50", 3, 4), ("54", 3, 2)])
    assert got == want


def test_real_peachtree_export(data_dir):
    scene, rep = read_ngsim(data_dir / "ngsim" / "peachtree_export_first10000rows_vehicles-first-half.csv")
    assert scene.layout == "export" and rep.rows == 4695
    keys = {k.split("#")[0] for k in scene.tracks}
    assert len(keys) == 114 and len({k.split("/")[1] for k in keys}) == 111


def test_real_commonroad_interactions(data_dir):
    total = {}
    found = set()
    for f in sorted((data_dir / "commonroad_ngsim").glob("*.xml")):
        scene, _ = read_commonroad(f)
        inters, counts = extract_interactions(scene)
        for k, v in counts.items():
            total[k] = total.get(k, 0) + v
        found |= {(f.stem, i.lcv_id, i.lkv_id) for i in inters}
    # the data README counts 28 confirmed lane changes per file, 17 of them with a target-lane follower
    assert 26 <= total["confirmed"] <= 32
    assert total["interactions"] == 17
    assert ("USA_US101-22_1_T-1", "645", "648") in found
    assert ("USA_US101-7_1_T-1", "452", "447") in found  # the 2018b file


def test_tpm_samples_are_mirrored_and_physical(data_dir):
    scene, _ = read_commonroad(data_dir / "commonroad_ngsim" / "USA_US101-22_1_T-1.xml")
    inters, _ = extract_interactions(scene)
    s = tpm_samples(inters, "lkv", 0.5)
    assert len(s) > 200
    assert np.median(s.y_rel) > 0.5  # the LCV approaches from +Y after mirroring
    assert np.all(np.abs(s.opp_ax) < 5) and np.all(np.abs(s.opp_ay) < 3)
    assert np.all(s.x_rel > 0)  # the LKV is the follower


def test_parsed_files_come_back_from_the_cache_and_a_broken_entry_is_read_again(tmp_path, data_dir, monkeypatch):
    """The readers' results are kept in the cache's tracks/ (a command then skips commonroad-io's 9 s): the
    second read returns the same interactions and provenance as the first, from the cache, and a broken
    entry (a killed writer, another version's pickle) is read from the file again and replaced."""
    import pickle

    from policy_tools.sources import collect

    monkeypatch.setenv("LANE_CHANGE_CACHE", str(tmp_path / "cache"))
    files = [str(data_dir / "commonroad_ngsim" / "USA_US101-10_1_T-1.xml")]
    first = collect([], files)
    entries = list((tmp_path / "cache" / "tracks").glob("*.pkl"))
    assert len(entries) == 1 and len(first.interactions) > 0
    stamp = entries[0].stat().st_mtime_ns
    again = collect([], files)
    assert entries[0].stat().st_mtime_ns == stamp  # read from the cache, not written again
    entries[0].write_bytes(b"not a pickle")
    repaired = collect([], files)
    for c in (again, repaired):
        assert c.records == first.records and c.groups == first.groups
        assert [(i.lcv_id, i.lkv_id, i.t_cross) for i in c.interactions] == \
            [(i.lcv_id, i.lkv_id, i.t_cross) for i in first.interactions]
    scene, report = pickle.loads(entries[0].read_bytes())  # the entry was written again, whole
    assert report.used == first.records[0]["rows_used"]
