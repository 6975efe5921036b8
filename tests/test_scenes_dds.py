"""A real scene over DDS: the networked run equals its batch run step for step, the other vehicles are in the
bag and in Rerun (live and from the bag, and on screen in the web viewer), and a person drives a real scene."""
from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="ROS 2 (rclpy) is not installed: pip install -e '.[ros]'")
from ros_helpers import SCRIPT, node_processes, ros_env, run_script  # noqa: E402

#: 14 other vehicles, a merge into a 9 m gap; reactive traffic: every vehicle answers the models
SCENE = "commonroad_ngsim/USA_US101-22_1_T-1.xml:675@9.5s"
SHORT_SCENE = "commonroad_ngsim_extra/2018b/USA_US101-31_1_T-1.xml:140@1.3s"  # 3 s recorded, 7 s run


@pytest.fixture(scope="module")
def scene_run(tmp_path_factory, data_dir) -> Path:
    bag = tmp_path_factory.mktemp("scene") / "run"
    r = run_script(["--scene", SCENE, "--background", "idm", "--rerun", "save", "--out", str(bag)], ros_env())
    assert r.returncode in (0, 11), r.stderr
    return bag


def _steps(bag: Path, topics) -> dict[str, dict[int, object]]:
    from policy_tools.data.bag import decode, read_bag

    out: dict[str, dict[int, object]] = {}
    for m in read_bag(bag):
        if m.topic in topics or (topics == "traffic" and m.topic.startswith("/traffic/") and m.topic.endswith("/odom")):
            o = decode(m)
            out.setdefault(m.topic, {})[round((o.header.stamp.sec * 1e9 + o.header.stamp.nanosec) / 5e7)] = o
    return out


def test_scene_over_dds_equals_its_batch_run(scene_run, data_dir):
    from policy_tools.scenes import load_scene
    from sim_bridge.evaluation import scenes as sc
    from sim_bridge.evaluation.batch import make_driver

    scene = load_scene(SCENE, data_dir)
    run = sc.run_scene(scene, make_driver("lkv", "sdp"), make_driver("lcv", "sdp"), sc.SceneConfig(background="idm"))
    odom = _steps(scene_run, {"/lkv/odom", "/lcv/odom"})
    n = len(run.steps["lkv"]["x"])
    for r in ("lkv", "lcv"):
        got = odom[f"/{r}/odom"]
        assert sorted(got) == list(range(n))  # every step, and no more
        for f, path in (("x", "pose.pose.position.x"), ("y", "pose.pose.position.y")):
            dds = np.array([getattr(got[k].pose.pose.position, f) for k in range(n)])
            np.testing.assert_allclose(dds, run.steps[r][f], rtol=0, atol=1e-9, err_msg=f"{r} {f}")
    row = json.loads((scene_run / "summary.json").read_text())["scene"]
    expected = sc.score(scene, run, "sdp", "sdp")
    for k in ("end_reason", "collided_with", "at_fault", "lane_change", "lcv_ahead", "human_gap", "human_thw"):
        assert row[k] == expected[k], k
    for k in ("gap", "thw", "speed_rmse_lkv", "speed_rmse_lcv"):
        assert row[k] == pytest.approx(expected[k], abs=1e-9), k
    # the other vehicles: one topic each, every step they were on the road, where the batch run had them
    traffic = _steps(scene_run, "traffic")
    assert len(traffic) == len(scene.others) == 14
    dt = 0.05
    for vid, o in run.others.items():
        from lane_change_sim.common import traffic_name

        got = traffic[f"/traffic/{traffic_name(vid)}/odom"]
        for t, x in zip(o["t"], o["x"]):
            assert got[round(t / dt)].pose.pose.position.x == pytest.approx(x, abs=1e-9)
    assert not node_processes()


def _traffic_rows(rrd: Path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).stream():
        p = str(chunk.entity_path)
        if p.startswith("/world/traffic/") and p.endswith("/position"):
            rows[p.split("/")[3]] = rows.get(p.split("/")[3], 0) + chunk.num_rows
    return rows


def test_the_other_vehicles_are_in_rerun_live_and_from_the_bag(scene_run):
    counts = {topic.split("/")[2]: len(steps) for topic, steps in _steps(scene_run, "traffic").items()}
    assert _traffic_rows(scene_run / "run.rrd") == counts  # each vehicle, each step it was on the road
    assert _traffic_rows(scene_run / "live.rrd") == counts


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_viewer_shows_the_scene(scene_run, tmp_path):
    """The web viewer in headless Chromium draws both vehicles and the scene's traffic (its colour on screen)."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it): no real-browser check here")
    from PIL import Image
    from rerun_screenshot import colour_pixels, screenshot, shows_both_vehicles

    from sim_bridge.recording.rerun_view import TRAFFIC_COLOR

    def drawn(data: bytes) -> bool:
        return shows_both_vehicles(data) and colour_pixels(data, TRAFFIC_COLOR) >= 50

    png = screenshot(scene_run / "run.rrd", chromium, _free_port(), _free_port(), _free_port(), tmp_path, ready=drawn)
    artifacts = Path(os.environ.get("TEST_ARTIFACTS", Path(__file__).resolve().parent.parent / "test-artifacts"))
    artifacts.mkdir(parents=True, exist_ok=True)
    shutil.copy(png, artifacts / "rerun_web_viewer_scene.png")
    img = np.asarray(Image.open(png).convert("RGB"), float)
    assert img.shape[0] >= 500 and img.shape[1] >= 900 and img.std() > 10  # a rendered viewer, not a blank page
    data = png.read_bytes()
    assert shows_both_vehicles(data), "the viewer never drew the two vehicles"
    # a Table I run shows none of this colour (measured: 0 pixels), this scene about 175
    assert colour_pixels(data, TRAFFIC_COLOR) >= 50, "the scene's other vehicles are not on screen"


def test_a_person_drives_a_real_scene(tmp_path, data_dir):
    """The LCV on teleop_keyboard in tmux, among the recorded traffic of a real scene: the person steers it right,
    the run is judged as a scene, and the bag holds the traffic."""
    from test_teleop import Tmux

    if not shutil.which("tmux"):
        pytest.skip("tmux is not installed (apt-get install tmux)")
    env, out = ros_env(), tmp_path / "human_scene"
    tm = Tmux(env, f"bash {SCRIPT} --lkv sdp --lcv human --scene {SHORT_SCENE} --start-delay 1 --out {out}; "
                   f"echo $? > {tmp_path}/rc; sleep 120")
    try:
        deadline = time.monotonic() + 60
        while "you drive the LCV" not in tm.screen() or "run: running" not in tm.screen():
            assert time.monotonic() < deadline, tm.screen()
            time.sleep(0.2)
        tm.keys("d", 0.6)  # steer right, towards the target lane
        deadline = time.monotonic() + 40
        while not (tmp_path / "rc").exists():
            assert time.monotonic() < deadline, tm.screen()
            time.sleep(0.3)
    finally:
        tm.close()
    rc = int((tmp_path / "rc").read_text())
    summary = json.loads((out / "summary.json").read_text())
    assert rc in (0, 10, 11), (out / "logs" / "lcv-teleop_keyboard.log").read_text()
    assert summary["models"]["lcv"] == "human" and summary["scene"]["scene"] == SHORT_SCENE
    assert summary["end_reason"] == {0: "completed", 10: "collision", 11: "timeout"}[rc]
    assert (summary["end_reason"] == "completed") == summary["scene"]["lane_change"]
    cmds = [o.accel.linear.y for o in _steps(out, {"/lcv/cmd"})["/lcv/cmd"].values()]
    assert min(cmds) < -0.3  # the person's steering ('d': right)
    assert _steps(out, "traffic")  # the other vehicles were played and recorded
    assert not node_processes()
