"""The peers, run by their own libraries: SUMO's own reported speed and lane of its vehicle against our trace,
SUMO's lane keeper braking for its neighbour's blinker at SUMO's decel, HighwayEnv's IDM worked by hand and its
MOBIL waiting for the gap it needs, the names and parameters, and the one-line error of a missing library."""
from __future__ import annotations

import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from lane_change_cli.evaluation import parse_pairs
from lane_change_cli.main import main
from sim_bridge.core.drivers import Observation
from sim_bridge.core.peers import PeerUnavailable, make_peer
from sim_bridge.core.scenario import ScenarioConfig, Simulation, initial_conditions
from sim_bridge.core.vehicle import VehicleState
from sim_bridge.evaluation.batch import make_driver

os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")  # libsumo's import prints a pyarrow version note otherwise
pytest.importorskip("libsumo", reason="the SUMO peer needs libsumo: pip install -e '.[peers]'")
pytest.importorskip("highway_env", reason="the HighwayEnv peer needs highway-env: pip install -e '.[peers]'")


def _run(lkv: str, lcv: str, seed: int, cfg: ScenarioConfig = ScenarioConfig()):
    drivers = make_driver("lkv", lkv, decision_dt=cfg.decision_dt), make_driver("lcv", lcv, decision_dt=cfg.decision_dt)
    sim = Simulation(*drivers, initial_conditions(seed), cfg, seed)
    sim.run()
    return sim, dict(zip(("lkv", "lcv"), drivers))


@pytest.mark.parametrize("lkv,lcv", [("sdp", "sumo:lc2013"), ("sumo:lc2013", "sumo:lc2013"),
                                     ("sumo:sl2015", "sumo:sl2015")])
def test_sumo_reports_the_speed_and_lane_our_trace_records(lkv, lcv):
    """Every step SUMO took: its vehicle's speed (traci getSpeed) is the trace's v_X to rounding, its lane
    (getLaneIndex) the lane the trace's y is in, except within the lateral lag of one decision of the lane line,
    and its lane position the trace's x within that decision's integration difference."""
    cfg = ScenarioConfig()
    for seed in (0, 1):
        sim, drivers = _run(lkv, lcv, seed, cfg)
        assert sim.trace.end_reason == "completed"
        t = np.array(sim.trace.t)
        for role, d in drivers.items():
            if not lkv.startswith("sumo") and role == "lkv":
                continue
            rep = np.array([r for r in d.reported if r[0] <= t[-1] + 1e-9])
            assert len(rep) >= (len(t) - 1) // cfg.decision_every  # one report per decision
            A = sim.trace.arrays(role)
            i = np.round(rep[:, 0] / cfg.dt).astype(int)
            np.testing.assert_allclose(rep[:, 3], A["vx"][i], rtol=0, atol=1e-9)
            vy_max = np.abs(A["vy"]).max()
            lag = vy_max * cfg.decision_dt
            assert np.abs(rep[:, 2] - A["y"][i]).max() <= lag + 1e-9
            ours = (A["y"][i] > cfg.lane_width / 2).astype(int)
            near_line = np.abs(A["y"][i] - cfg.lane_width / 2) <= lag
            assert np.all((ours == rep[:, 4]) | near_line)
            assert np.abs(rep[:, 1] - A["x"][i]).max() < 0.05
            if role == "lcv":
                assert rep[0, 4] == 1 and rep[-1, 4] == 0  # SUMO changed it from the left lane into the target lane


def test_a_sumo_lane_keeper_brakes_for_its_sumo_neighbours_blinker_at_sumos_decel():
    """In one SUMO world the lane keeper sees the LCV's announced change and brakes at SUMO's default decel
    (4.5 m/s^2) before the LCV's centre crosses; against our GT LCV (no blinker) it does not before the crossing."""
    def braking_before_crossing(lkv: str, lcv: str, seed: int) -> float:
        sim, _ = _run(lkv, lcv, seed)
        A, B = sim.trace.arrays("lkv"), sim.trace.arrays("lcv")
        return float(A["ax"][:int(np.argmax(B["y"] < 1.75))].min())

    for seed in (2, 3):  # starts where SUMO's lane keeper yields (6 of seeds 0-11 do)
        assert braking_before_crossing("sumo:lc2013", "sumo:lc2013", seed) == pytest.approx(-4.5, abs=1e-9)
        assert braking_before_crossing("sumo:lc2013", "gt", seed) > -1e-9
    sim, _ = _run("sumo:lc2013@decel=3.0", "sumo:lc2013", 2)  # a documented parameter, exposed
    assert sim.trace.arrays("lkv")["ax"].min() == pytest.approx(-3.0, abs=1e-9)


def test_sumo_car_following_worked_by_hand():
    """SUMO's own car following on a free road below the desired speed (10 of 14 m/s), its default accel 2.6 m/s^2:
    IDM (the default) a = 2.6 [1 - (10/14)^4] = 1.9232 m/s^2, Krauss without dawdling the full 2.6 m/s^2."""
    me, far = VehicleState(0.0, 0.0, 10.0), VehicleState(-60.0, 3.5, 10.0)
    for name, a in (("sumo:lc2013", 2.6 * (1 - (10 / 14) ** 4)), ("sumo:lc2013@carFollowModel=Krauss@sigma=0", 2.6),
                    ("sumo:sl2015@carFollowModel=Krauss@sigma=0", 2.6)):
        drv = make_peer("lkv", name, 0.1)
        drv.reset()
        assert drv.decide(Observation(0.0, me, far, 14.0, 3.5, 0.0)).ax == pytest.approx(a, abs=1e-9), name


def test_highway_env_idm_worked_by_hand():
    """HighwayEnv's IDMVehicle behind a slower car in its lane: a = 3 [1 - (v/v0)^4 - (d*/d)^2] with its defaults
    (comfort acc 3, comfort dec 5, time gap 1.5 s, jam distance 5 m + our 4.5 m length, centre distance d)."""
    drv = make_peer("lkv", "highway:idm", 0.1)
    drv.reset()
    me, ahead = VehicleState(0.0, 0.0, 12.0), VehicleState(25.0, 0.0, 10.0)
    cmd = drv.decide(Observation(0.0, me, ahead, 14.0, 3.5, 0.0))
    d_star = 9.5 + 12.0 * 1.5 + 12.0 * 2.0 / (2 * math.sqrt(15.0))
    a = 3.0 * (1 - (12 / 14) ** 4 - (d_star / 25.0) ** 2)
    assert cmd.ax == pytest.approx(a, abs=1e-9) and cmd.ay == 0.0
    # a car in the other lane is no leader: free road, a = 3 [1 - (v/v0)^4]
    cmd = drv.decide(Observation(0.1, me, VehicleState(25.0, 3.5, 10.0), 14.0, 3.5, 0.0))
    assert cmd.ax == pytest.approx(3.0 * (1 - (12 / 14) ** 4), abs=1e-9)


def test_highway_env_mobil_waits_for_its_gap_then_changes_lanes():
    """MOBIL with a route into the target lane: alongside the LKV it stays in its lane; with the LKV 40 m behind
    (its IDM would brake 3 (26/40)^2 = 1.27 m/s^2 for it, under MOBIL's 2 m/s^2) it steers into the target lane."""
    from sim_bridge.core.scenario import InitialConditions

    for ic, changes in ((InitialConditions(0.0, 11.0, 0.5, 11.0), False), (InitialConditions(-40.0, 11.0, 0.0, 11.0), True)):
        sim = Simulation(make_driver("lkv", "idm"), make_driver("lcv", "highway:mobil"), ic, ScenarioConfig(t_max=8.0), 0)
        sim.run()
        y = sim.trace.arrays("lcv")["y"]
        assert (sim.trace.end_reason == "completed") is changes
        assert bool(y.min() < 0.5) is changes and y.max() <= 3.5 + 1e-9


def test_peers_on_a_scene_from_the_right():
    """A made-up scene whose LCV comes from the right: SUMO and HighwayEnv number the lanes from the right and
    still change it into the target lane at y = 0."""
    from test_scenes import _scene

    from sim_bridge.evaluation import scenes as sc

    scene = _scene([], t_end=8.0, v_lkv=12.0, lcv_y=-3.6)  # the LKV 30 m behind and slower: MOBIL's gap is there
    for lkv, lcv in (("sumo:lc2013", "sumo:lc2013"), ("sdp", "highway:mobil")):
        run = sc.run_scene(scene, make_driver("lkv", lkv), make_driver("lcv", lcv), sc.SceneConfig())
        assert run.lcv["y"][0] == pytest.approx(-3.6) and abs(run.lcv["y"][-1]) < 0.5, (lkv, lcv)
        assert not run.collided_with


def test_a_run_leaves_no_files_behind():
    before = set(Path(tempfile.gettempdir()).glob("lane_change_sumo_*"))
    _run("sumo:sl2015", "sumo:sl2015", 2)
    assert set(Path(tempfile.gettempdir()).glob("lane_change_sumo_*")) == before


def test_peer_names_parameters_and_roles():
    assert parse_pairs("sdp/sumo:lc2013@tau=1.2@lcCooperative=0.5,highway:idm/highway:mobil") == [
        ("sdp", "sumo:lc2013@tau=1.2@lcCooperative=0.5"), ("highway:idm", "highway:mobil")]
    assert parse_pairs("sumo:sl2015/gt") == [("sumo:sl2015", "gt")]
    with pytest.raises(Exception, match="not LKV/LCV"):
        parse_pairs("highway:mobil/sdp")  # MOBIL is HighwayEnv's lane changer
    for name, message in (("sumo:lc2013@taus=1", "unknown SUMO parameter 'taus'"),
                          ("sumo:lc2013@tau=fast", "tau is 'fast': expected a finite number"),
                          ("sumo:lc2013@duration=0", "instantaneous lane change"),
                          ("highway:mobil@politeness=1", "unknown HighwayEnv IDMVehicle parameter 'politeness'"),
                          ("sumo:lc2013@tau", "not key=value")):
        with pytest.raises(ValueError, match=message):
            make_driver("lcv", name)
    with pytest.raises(ValueError, match="drives the LKV, not the LCV"):
        make_driver("lcv", "highway:idm")


def test_two_sumo_drivers_that_cannot_share_a_world_are_refused_before_any_run(tmp_path, capsys):
    """libsumo runs one simulation per process, with one lane-change model: LC2013 against SL2015 cannot be one run."""
    assert main(["evaluate", "--pairs", "sumo:lc2013/sumo:sl2015", "--runs", "1", "--out", str(tmp_path / "x")]) == 2
    assert "cannot share one SUMO world" in capsys.readouterr().err and not (tmp_path / "x").exists()


@pytest.mark.parametrize("module,package,role,name", [("libsumo", "libsumo", "lcv", "sumo:lc2013"),
                                                      ("highway_env.vehicle.behavior", "highway-env", "lkv", "highway:idm")])
def test_a_missing_library_is_one_line_naming_the_pip_package(monkeypatch, tmp_path, capsys, module, package, role, name):
    monkeypatch.setitem(sys.modules, module, None)  # import fails as if it were not installed
    with pytest.raises(PeerUnavailable, match=f"pip install {package}"):
        make_driver(role, name)
    pair = f"sdp/{name}" if role == "lcv" else f"{name}/sdp"
    assert main(["evaluate", "--pairs", pair, "--runs", "1", "--conditions", "nominal", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"pip install {package}" in err
    assert not (tmp_path / "x").exists()


def test_a_peer_is_a_character_of_its_own():
    """The character study takes peers, with their parameters, beside the SDP characters (not as sdp:...)."""
    import argparse

    from lane_change_cli.evaluation import _character_pairs

    a = argparse.Namespace(lkv_characters="neutral,sumo:lc2013@lcCooperative=0", lcv_characters="aggressive,highway:mobil")
    pairs, lkv, lcv = _character_pairs(a)
    assert lkv == ["sdp", "sumo:lc2013@lcCooperative=0"] and lcv == ["sdp:aggressive", "highway:mobil"]
    assert len(pairs) == 4 and ("sumo:lc2013@lcCooperative=0", "highway:mobil") in pairs
