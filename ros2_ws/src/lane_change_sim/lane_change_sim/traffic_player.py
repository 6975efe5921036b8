"""traffic_player: the other vehicles of a real scene (``policy-tools scenes``), one nav_msgs/Odometry topic each.

Each recorded vehicle of the scene is published on ``/traffic/<name>/odom`` (``name``: ``v`` and its id) at
every step it is on the road, replayed from the log (``background`` log) or reactive (idm: the IDM along its
recorded path, answering the modelled vehicles' ``/lkv/odom`` and ``/lcv/odom``), by the core's
:class:`sim_bridge.core.traffic.Background`, so the run equals the batch run of the scene.  ``/traffic/vehicles``
(latched JSON) lists them with their sizes; ``/traffic/status`` (DiagnosticArray) closes each step, naming the
vehicles on the road; the lockstep clock waits for it.
"""
from __future__ import annotations

import json

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from policy_tools.defaults import data_dir
from policy_tools.scenes import load_scene
from sim_bridge.core.scene_run import SceneConfig, bodies, scene_dt
from sim_bridge.core.traffic import BACKGROUNDS, Background
from sim_bridge.recording.cdr import leading_time_ns

from .common import (
    LATCHED,
    RELIABLE,
    ROLES,
    StartupError,
    declare,
    dt_to_ns,
    from_odometry,
    run,
    status_msg,
    step_at,
    step_of,
    stop_on_run_end,
    to_odometry,
    traffic_name,
    without_sim_clock,
)


class TrafficPlayer(Node):
    def __init__(self) -> None:
        super().__init__("traffic_player", parameter_overrides=without_sim_clock())
        key = declare(self, "scene", "", "the scene, as policy-tools scenes prints it (FILE:LCV_ID@Ts)")
        data = declare(self, "data", "", "the data folder scene files are relative to ('' = $LANE_CHANGE_DATA or "
                       "../shared/data)")
        self.mode = declare(self, "background", "log", "the others replayed from the log, or reactive (idm)",
                            choices=BACKGROUNDS)
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        extend = declare(self, "extend_s", SceneConfig.extend_s, "s the run goes on after the recording", 0.0, 60.0)
        self.dt_ns = dt_to_ns(self.dt)
        try:
            self.scene = load_scene(key, data or data_dir())
        except (ValueError, OSError) as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'scene': {exc}") from None
        self.bg = Background(self.scene.others, scene_dt(self.scene), self.dt, self.mode, self.scene.lane_width,
                             window_samples=len(self.scene.t), extend_s=extend)
        self.pubs = {tr.vid: self.create_publisher(Odometry, f"/traffic/{traffic_name(tr.vid)}/odom", RELIABLE)
                     for tr in self.scene.others}
        listing = [{"id": tr.vid, "topic": f"/traffic/{traffic_name(tr.vid)}/odom", "length": tr.length,
                    "width": tr.width} for tr in self.scene.others]
        self.create_publisher(String, "/traffic/vehicles", LATCHED).publish(String(data=json.dumps(listing)))
        self.status_pub = self.create_publisher(DiagnosticArray, "/traffic/status", RELIABLE)
        self.modelled: dict[str, dict[int, Odometry]] = {r: {} for r in ROLES}
        self.sent: dict[int, list] = {}  # step -> the messages of that step (repeated when the clock repeats it)
        self.clock_k = -1
        self.exit_code = None
        self.create_subscription(Clock, "/clock", self._on_clock, RELIABLE, raw=True)  # its time read off the bytes
        if self.mode == "idm":
            for r in ROLES:
                self.create_subscription(Odometry, f"/{r}/odom", lambda m, r=r: self._on_modelled(r, m), RELIABLE)
        self.run_end = stop_on_run_end(self, fed={"/clock"})  # its /clock reader feeds the clock watchdog too

    def _on_modelled(self, role: str, m: Odometry) -> None:
        self.modelled[role][step_of(m.header.stamp, self.dt_ns)] = m
        self._publish()

    def _on_clock(self, data: bytes) -> None:
        self.run_end["/clock"](data)
        k = step_at(leading_time_ns(data), self.dt_ns)
        if k in self.sent:  # the clock repeats a step while it waits: repeat the answer
            for pub, m in self.sent[k]:
                pub.publish(m)
            return
        self.clock_k = max(self.clock_k, k)
        self._publish()

    def _publish(self) -> None:
        """Publish every step up to the clock's: in idm mode step k + 1 needs the modelled vehicles' step k."""
        while self.bg.k <= self.clock_k:
            k = self.bg.k
            if k not in self.sent:
                now = self.bg.bodies()
                out = [(self.pubs[b.vid], to_odometry(b.state, k, self.dt_ns, f"traffic/{traffic_name(b.vid)}"))
                       for b in now]
                out.append((self.status_pub, status_msg("traffic_player", "running", "running", k, self.dt_ns,
                                                        {"present": ",".join(b.vid for b in now)})))
                for pub, m in out:
                    pub.publish(m)
                self.sent = {j: v for j, v in self.sent.items() if j >= k - 2}
                self.sent[k] = out
            if k == self.clock_k:
                break
            if self.mode == "idm" and not all(k in self.modelled[r] for r in ROLES):
                break
            mine = bodies(self.scene, {r: from_odometry(self.modelled[r].pop(k)) for r in ROLES}) if self.mode == "idm" else {}
            self.bg.step(list(mine.values()))


def main(argv: list[str] | None = None) -> int:
    return run(TrafficPlayer, argv)


if __name__ == "__main__":
    raise SystemExit(main())
