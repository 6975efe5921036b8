"""Real scenes: every lane-line crossing accounted for, the scenes' traffic, the closed loop among log or
reactive traffic, the safe-distance bound worked by hand, at-fault collisions, and the scored CSV."""
from __future__ import annotations

import csv
import importlib.util
import io
import math
from contextlib import redirect_stdout

import numpy as np
import pytest

from lane_change_cli.main import main
from policy_tools.scenes import Track, TrafficScene
from sim_bridge.core.drivers import Command
from sim_bridge.core.traffic import BRAKE_MAX, Body, at_fault, safe_distance_bound
from sim_bridge.core.vehicle import VehicleState
from sim_bridge.evaluation import scenes as sc
from sim_bridge.evaluation.replay import ConstantVelocity


def body(vid, x, y, vx, vy=0.0, length=4.5, width=1.8, modelled=False):
    return Body(vid, VehicleState(x, y, vx, vy, yaw=math.atan2(vy, vx)), length, width, modelled)


def test_safe_distance_bound_is_the_idm_interaction_term():
    me = body("me", 0.0, 0.0, 20.0)
    # leader 30 m bumper to bumper ahead at the same speed: s* = 2 + 20 * 1.0 = 22 m, a = 4 (1 - (22/30)^2)
    ahead = body("a", 34.5, 0.3, 20.0)
    assert safe_distance_bound(me, [ahead], 3.6) == pytest.approx(4 * (1 - (22 / 30) ** 2))
    # closing at 5 m/s: s* = 22 + 20 * 5 / (2 sqrt(4 * 1.5)) = 42.41 m over 30 m: a = -3.99 m/s^2
    s_star = 22 + 20 * 5 / (2 * math.sqrt(6.0))
    assert safe_distance_bound(me, [body("a", 34.5, 0.0, 15.0)], 3.6) == pytest.approx(4 * (1 - (s_star / 30) ** 2))
    assert 4 * (1 - (s_star / 30) ** 2) == pytest.approx(-3.99, abs=0.01)
    # the same 10 m ahead asks -68 m/s^2: held at the emergency limit
    assert safe_distance_bound(me, [body("a", 14.5, 0.0, 15.0)], 3.6) == -BRAKE_MAX
    # in the next lane (3.6 m across), behind, or nobody: no bound
    assert safe_distance_bound(me, [body("b", 34.5, 3.6, 10.0), body("c", -20.0, 0.0, 30.0)], 3.6) == math.inf
    # a car entering the lane (1.5 m across) is a leader
    assert safe_distance_bound(me, [body("d", 34.5, 1.5, 20.0)], 3.6) < 4.0


def test_at_fault_rules():
    dt = 0.05
    # rear-end: the faster one behind ran into the other; the one hit is not at fault
    back, front = body("b", 0.0, 0.0, 20.0), body("f", 4.4, 0.2, 15.0)
    assert at_fault(back, front, dt) and not at_fault(front, back, dt)
    # behind and slower: the other overtook and cut in
    assert not at_fault(body("b", 0.0, 0.0, 8.0), body("f", 4.0, 0.5, 15.0), dt)
    # sideways: the one moving into the other is at fault (an LCV merging into a car beside it)
    lcv, car = body("lcv", 0.0, 1.95, 15.0, -1.2), body("car", 1.0, 0.0, 15.0)
    assert at_fault(lcv, car, dt) and not at_fault(car, lcv, dt)


def _scene(others, t_end=6.0, v_lkv=15.0, lcv_y=3.6):
    """A made-up straight scene: LKV at 0, an LCV 30 m ahead in the origin lane changing nothing, ``others``."""
    t = np.round(np.arange(0.0, t_end + 1e-9, 0.1), 10)
    n = len(t)
    lkv = Track("lkv-id", 0, v_lkv * t, np.zeros(n), np.full(n, v_lkv), np.zeros(n), 4.5, 1.8)
    lcv = Track("lcv-id", 0, 30.0 + 15.0 * t, np.full(n, lcv_y), np.full(n, 15.0), np.zeros(n), 4.5, 1.8)
    return TrafficScene("made-up:lcv-id@1.0s", "made-up", 0, "lcv-id", "lkv-id", 1.0, t, lcv, lkv, 3.6,
                        tuple(others), 0, 10)


def _parked(x: float, n: int) -> Track:
    return Track("parked", 0, np.full(n, x), np.zeros(n), np.zeros(n), np.zeros(n), 4.5, 1.8)


def test_the_bound_keeps_a_model_off_a_stopped_car():
    """A constant-velocity LKV at 15 m/s towards a stopped car 40 m ahead: with the bound it stops behind it, without it
    runs into it (a collision at fault, which ends the run)."""
    scene = _scene([_parked(45.0, 61)])
    safe = sc.run_scene(scene, ConstantVelocity("lkv"), ConstantVelocity("lcv"), sc.SceneConfig(extend_s=0.0))
    assert safe.end_reason == "end" and not safe.collided_with
    gap = 45.0 - safe.lkv["x"][-1] - 4.5
    assert 1.5 < gap < 5.0 and safe.lkv["vx"][-1] < 1.0  # creeping up to about s0 = 2 m behind it
    bare = sc.run_scene(scene, ConstantVelocity("lkv"), ConstantVelocity("lcv"),
                        sc.SceneConfig(extend_s=0.0, safe_distance=False))
    assert bare.end_reason == "collision" and bare.collided_with == "parked" and bare.at_fault
    assert bare.lkv["x"][-1] == pytest.approx(45.0 - 4.5, abs=15 * 0.1)  # ended at the contact (centres a length apart)


def test_log_traffic_passes_through_reactive_traffic_answers():
    """A car 20 m behind the LKV at 20 m/s (the LKV holds 15): replayed, it runs into the LKV (not the LKV's fault,
    the run goes on); reactive (IDM), it brakes behind it."""
    t = np.round(np.arange(0.0, 6.0 + 1e-9, 0.1), 10)
    chaser = Track("chaser", 0, -24.5 + 20.0 * t, np.zeros(len(t)), np.full(len(t), 20.0), np.zeros(len(t)), 4.5, 1.8)
    scene = _scene([chaser])
    log = sc.run_scene(scene, ConstantVelocity("lkv"), ConstantVelocity("lcv"), sc.SceneConfig(extend_s=0.0))
    assert log.collided_with == "chaser" and not log.at_fault and log.end_reason == "end"
    assert len(log.lkv["x"]) == len(t)  # the run went on to the window's end
    np.testing.assert_allclose(log.others["chaser"]["x"], chaser.x, atol=1e-9)  # the log, as recorded
    idm = sc.run_scene(scene, ConstantVelocity("lkv"), ConstantVelocity("lcv"),
                       sc.SceneConfig(extend_s=0.0, background="idm"))
    assert not idm.collided_with
    assert idm.others["chaser"]["vx"][-1] < 16.0  # it slowed to about the LKV's speed


class SteersRight:
    """A made-up LCV model: full right, never straightening."""

    name, role = "right", "lcv"

    def reset(self) -> None:
        pass

    def decide(self, obs):
        return Command(0.0, -2.0)


def test_a_model_beyond_the_lanes_the_people_drove_in_has_left_the_road():
    """An LCV that keeps steering right crosses the target lane and leaves the road: off_road, at the first step its
    footprint (turned by its heading) is beyond the right edge's 1 m shoulder (lane width 3.6 m: -1.8 - 1)."""
    from sim_bridge.core.metrics import lateral_half_extent

    scene = _scene([])
    assert scene.road_edges == pytest.approx((-1.8, 5.4))  # the people kept to the two lanes
    run = sc.run_scene(scene, ConstantVelocity("lkv"), SteersRight(), sc.SceneConfig(extend_s=0.0))
    assert run.end_reason == "off_road" and not run.lane_change
    y, yaw = run.steps["lcv"]["y"], run.steps["lcv"]["yaw"]
    edge = [y[i] - lateral_half_extent(yaw[i], 4.5, 1.8) for i in (-2, -1)]
    assert edge[1] < -2.8 <= edge[0]  # the first step beyond the edge ends it
    # a person who drove a lane further makes the road a lane wider on that side
    t = scene.t
    wide = Track("lkv-id", 0, scene.lkv.x, np.linspace(0.0, -3.6, len(t)), scene.lkv.vx, np.zeros(len(t)), 4.5, 1.8)
    scene = TrafficScene(scene.key, scene.file, 0, "lcv-id", "lkv-id", 1.0, t, scene.lcv, wide, 3.6, (), 0, 10)
    assert scene.road_edges == pytest.approx((-1.8 - 3.6, 5.4))


def _cli(*args: str) -> str:
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(list(args)) == 0
    return buf.getvalue()


def test_scenes_lists_every_crossing_and_why(data_dir):
    out = _cli("scenes", "--why-dropped")
    counts = {}
    block = out.split("every lane-line crossing:\n")[1].split("\n\n")[0]
    for line in block.splitlines():
        n, label = line.strip().split("  ", 1)
        counts[label] = int(n)
    total = counts.pop("lane-line crossings between adjacent lanes")
    assert sum(counts.values()) == total  # every crossing has exactly one verdict
    kept = counts["kept: a unique interaction (a scene)"]
    rows = list(csv.DictReader(io.StringIO(_cli("scenes", "--csv"))))
    assert list(rows[0]) == ["key", "file", "group", "lcv_id", "lkv_id", "t_cross", "lead_in_s", "others", "run_arg"]
    assert len(rows) == kept == 30  # the shipped TPMs' 30 unique interactions (README)
    assert counts["duplicate: the same vehicles in another file"] == 22
    not_kept = out.split("not kept, and why:\n")[1].strip().splitlines()
    assert len(not_kept) == total - kept  # each one named, with its reason
    assert all(float(r["lead_in_s"]) >= 0.6 and int(r["others"]) >= 1 for r in rows)


def test_evaluate_scenes_scores_against_the_people(data_dir, tmp_path):
    """Two files, IDM/GT and constant velocity: the CSV's columns, the people's numbers equal the shipped human
    reference (derived independently by replay's cases), the traces in the replay frame."""
    import json

    from policy_tools.defaults import HUMAN_REFERENCE

    files = [str(data_dir / "commonroad_ngsim" / f) for f in ("USA_US101-22_1_T-1.xml", "USA_US101-3_1_T-1.xml")]
    out = tmp_path / "ev"
    peers = importlib.util.find_spec("libsumo") and importlib.util.find_spec("highway_env")
    pairs = "idm/gt,constant/constant" + (",sumo:lc2013/highway:mobil" if peers else "")  # a peer pair: if installed
    _cli("evaluate", "--scenes", "--commonroad", *files, "--pairs", pairs, "--folds", "2",
         "--keep-traces", "--no-figures", "--out", str(out))
    rows = list(csv.DictReader(open(out / "scenes.csv")))
    assert list(rows[0]) == list(sc.COLUMNS)
    scenes = sorted({r["scene"] for r in rows})
    assert len(rows) == len(pairs.split(",")) * len(scenes) and len(scenes) == 7
    ref = {r["interaction"].rsplit("/", 1)[-1]: r for r in json.loads(HUMAN_REFERENCE.read_text())["interactions"]}
    for r in rows:
        h = ref[r["scene"].rsplit("/", 1)[-1]]
        assert float(r["human_gap"]) == pytest.approx(h["gap"], rel=1e-5)
        assert float(r["human_thw"]) == pytest.approx(h["thw"], rel=1e-5, abs=1e-6)
        assert r["at_fault"] in ("True", "False") and r["end_reason"] in ("end", "collision", "off_road")
    text = (out / "scenes.md").read_text()
    assert "| idm/gt |" in text and "| constant/constant |" in text
    assert not peers or "| sumo:lc2013/highway:mobil |" in text
    # the constant LCV keeps the human's lateral path: its trace's y is the recorded y over the window
    trace = list(csv.DictReader(open(out / "traces" / "constant-constant" / "0.csv")))
    assert list(trace[0]) == list(sc.TRACE_COLUMNS)
    lkv = [r for r in trace if r["vehicle"] == "lkv"]
    lcv = [r for r in trace if r["vehicle"] == "lcv"]
    assert float(lkv[0]["x"]) == pytest.approx(0.0, abs=1e-9)  # x shifted so that the LKV starts at 0
    assert float(lcv[0]["y"]) > 2.0 and abs(float(lcv[-1]["y"])) < 1.0  # from +y into the target lane at y = 0
    assert {r["vehicle"] for r in trace} - {"lkv", "lcv"}  # the other vehicles are in it


@pytest.mark.parametrize("args, message", [
    (["--scenes", "--runs", "5"], "--runs belong to the Table I evaluation"),
    (["--background", "idm"], "options of --scenes"),
    (["--pairs", "constant/constant"], "runs only on real scenes"),
])
def test_scene_options_that_do_not_combine(tmp_path, capsys, args, message):
    assert main(["evaluate", *args, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_scenes_from_files_the_shipped_tpms_never_saw_use_the_shipped_policies():
    """The SDP drivers of a scene evaluation are held out unless the shipped TPMs' provenance lacks every file of the
    scenes (by content): then the shipped policy, and the note says so (the held-out branch: the README's run)."""
    from types import SimpleNamespace

    from lane_change_cli.scenes import _drivers
    from policy_tools.policies import resolve_policy

    unseen = SimpleNamespace(records=[{"file": "new.xml", "sha256": "0" * 64, "interactions": 2, "duplicates": 0}],
                             interactions=[])
    factories, notes = _drivers([("sdp", "gt")], unseen, np.zeros(0, int), 5, progress=False, decision_dt=0.1)
    assert notes == ["LKV sdp: the shipped policy (the shipped TPMs saw none of these files)"]
    driver = factories["sdp", "gt"][0](3)
    assert driver.policy.meta["tpm_digest"]  # a solved policy, the default one
    assert driver.policy.meta == type(driver.policy).load(resolve_policy("lkv", "")).meta  # the shipped default
