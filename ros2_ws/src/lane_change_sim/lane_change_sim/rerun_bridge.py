"""rerun_bridge: shows a run live in Rerun, with the same layout as ``bag_tools to-rrd``.

``sink``: ``spawn`` starts the native viewer, ``serve`` serves the web viewer on ``web_port`` (and the
gRPC stream it reads on ``grpc_port``), ``connect`` streams to a running viewer at ``url``, ``save``
writes ``out`` (an ``.rrd`` file).  Subscribes to both vehicles' ``odom``, ``accel`` and ``cmd``, the
run status and the initial conditions, and on a real scene every other vehicle of ``/traffic/vehicles``;
stamps are simulation time (the ``sim_time`` timeline), read off the messages: the node keeps no
``use_sim_time`` clock, and the run's end comes off its own readers of the statuses (one reader per topic).
"""
from __future__ import annotations

import json

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import String

from sim_bridge.recording.rerun_view import TOPICS, TRAFFIC_LIST, RunView, blueprint

from .common import (
    LATCHED, RELIABLE, RUN_END_TOPICS, StartupError, declare, report_ready, run, stop_on_run_end, without_sim_clock,
)

CLASSES = {"nav_msgs/msg/Odometry": Odometry, "geometry_msgs/msg/AccelStamped": AccelStamped,
           "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray, "std_msgs/msg/String": String}


class RerunBridge(Node):
    def __init__(self) -> None:
        super().__init__("rerun_bridge", parameter_overrides=without_sim_clock())
        import rerun as rr

        sink = declare(self, "sink", "save", "where the recording goes", choices=("spawn", "serve", "connect", "save"))
        out = declare(self, "out", "live.rrd", "sink 'save': the .rrd file to write")
        url = declare(self, "url", "rerun+http://127.0.0.1:9876/proxy", "sink 'connect': the viewer's gRPC address")
        web_port = declare(self, "web_port", 9090, "sink 'serve': web viewer port", 1024, 65535)
        grpc_port = declare(self, "grpc_port", 9876, "sink 'serve': gRPC port", 1024, 65535)
        recording_id = declare(self, "recording_id", "", "Rerun recording id ('' = a new one)")
        self.rec = rr.RecordingStream("lane_change_sim", recording_id=recording_id or None)
        bp = blueprint()
        try:
            if sink == "save":
                self.rec.save(out, default_blueprint=bp)
            elif sink == "spawn":
                self.rec.spawn(default_blueprint=bp)
            elif sink == "connect":
                self.rec.connect_grpc(url, default_blueprint=bp)
            else:
                server = self.rec.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
                rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=server)
                self.get_logger().info(f"Rerun web viewer on http://127.0.0.1:{web_port} (stream {server})")
        except Exception as exc:  # the viewer binary missing, a port in use, a path not writable
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'sink' ({sink}): {exc}") from None
        self.view = RunView(self.rec)
        self.exit_code = None
        self.seen: set[str] = set()
        statuses = {t for t, m in TOPICS.items() if RUN_END_TOPICS.get(t) == m}
        self.run_end = stop_on_run_end(self, fed=statuses)
        for topic, msgtype in TOPICS.items():
            qos = LATCHED if topic == "/run/initial_conditions" else RELIABLE
            if topic in statuses:  # its bytes to the run's end, the message to the view
                cls = CLASSES[msgtype]
                self.create_subscription(cls, topic, lambda d, t=topic, c=cls: self._on_raw(t, c, d), qos, raw=True)
            else:
                self.create_subscription(CLASSES[msgtype], topic, lambda m, t=topic: self._on(t, m), qos)
        self.scene = False  # a real scene: its traffic list is awaited, then each vehicle's odometry followed
        self.create_subscription(String, TRAFFIC_LIST, self._on_traffic, LATCHED)
        report_ready(self, lambda: self.seen >= set(TOPICS) - {"/sim_clock/status"}
                     and (not self.scene or TRAFFIC_LIST in self.seen))

    def _on_raw(self, topic: str, cls: type, data: bytes) -> None:
        self._on(topic, deserialize_message(data, cls))
        self.run_end[topic](data)

    def _on(self, topic: str, msg) -> None:
        self.seen.add(topic)
        if topic == "/run/initial_conditions":
            self.scene = "scene" in json.loads(msg.data)
        self.view.on_message(topic, msg)

    def _on_traffic(self, msg: String) -> None:
        if TRAFFIC_LIST in self.seen:
            return
        self._on(TRAFFIC_LIST, msg)
        for v in json.loads(msg.data):
            self.create_subscription(Odometry, v["topic"], lambda m, t=v["topic"]: self._on(t, m), RELIABLE)

    def destroy_node(self) -> None:
        self.rec.flush()
        super().destroy_node()


def _load_rerun() -> None:
    """The Rerun SDK (1-3 s of imports on this machine), loaded before the bridge joins the domain."""
    import rerun  # noqa: F401
    import rerun.blueprint  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    # a made bridge closes its recording
    return run(RerunBridge, argv, stop_while_making=False, before_joining=_load_rerun)


if __name__ == "__main__":
    raise SystemExit(main())
