"""sim_clock: owns simulation time and publishes /clock (rosgraph_msgs/Clock).

Lockstep (default): /clock moves from t_k to t_{k+1} only after every participant has answered step
k: each vehicle's state (``/<v>/odom``), each driver's command (``/<v>/cmd``) and the supervisor's
status (``/run/status``), on a real scene also the other vehicles' (``/traffic/status``); results then do
not depend on CPU speed or network delay.  Real-time mode
paces the same protocol to the wall clock (``speed`` x real time) for human drivers, and does not wait
for the drivers of vehicles listed in ``human``.

A participant that does not answer within ``answer_timeout_s`` (``startup_timeout_s`` for the first
step) ends the run: the clock publishes a ``fault`` status naming it on ``/sim_clock/status`` and exits
with code 20.  A driver that says it is getting ready (``preparing`` on ``/<v>/driver_status``: solving its
policy on first use) is not silent: step 0 waits for it up to ``prepare_timeout_s``, and the clock logs
what it waits for.  When the supervisor reports the end of the run, the clock forwards it on
``/sim_clock/status`` (where the other nodes read the run's end) and exits with its code.
"""
from __future__ import annotations

import json
import os
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from sim_bridge.recording.cdr import leading_time_ns

from .common import (
    EXIT_CODES,
    OBSERVERS,
    RELIABLE,
    ROLES,
    declare,
    dt_to_ns,
    publisher_nodes,
    refuse_a_second_run,
    run,
    run_end,
    stamp,
    stamp_ns,
    status_msg,
    status_state,
    step_at,
    step_of,
    without_sim_clock,
    write_file,
)

OWNERS = {"lkv/odom": "/lkv/vehicle_dynamics", "lcv/odom": "/lcv/vehicle_dynamics", "lkv/cmd": "the LKV's driver",
          "lcv/cmd": "the LCV's driver", "run/status": "/scenario_supervisor", "traffic/status": "/traffic_player"}


def to_blame(k: int, seen: dict[str, int], waiting_for_cmd: dict[str, int], quiet_s: dict[str, float]) -> list[str]:
    """The topics (``lkv/odom``, ``lcv/cmd``, ``run/status`` ...) whose publishers stopped answering step ``k``,
    from the latest step heard on each (``seen``), the step each vehicle said it still waits for its driver's
    command of (``waiting_for_cmd``) and how long each vehicle has been silent (``quiet_s``, wall s: a live one
    answers each repeat of the step).  Every answer of a step needs both vehicles' states, so a vehicle that did
    not move holds up the others and is named alone, unless it waits for its driver's command of step k - 1 (the
    driver stopped while publishing it: it reached this clock, not the vehicle), and then that driver is; the
    supervisor or a driver is named only when no vehicle has fallen silent: every vehicle's state of step k reached
    this clock, yet a vehicle stopped while it published reaches some readers, not others, and one stopped before
    its acceleration holds up the supervisor; a live vehicle answers each repeat of the step, a stopped one does not."""
    missing = [t for t, s in seen.items() if s < k]
    waited_on = [f"{t.split('/')[0]}/cmd" for t in missing
                 if t.endswith("/odom") and waiting_for_cmd.get(t.split("/")[0]) == k - 1]
    stalled = [t for t in missing if t.endswith("/odom") and f"{t.split('/')[0]}/cmd" not in waited_on]
    missing = list(dict.fromkeys(waited_on + stalled or missing))
    if not any(t.endswith("/odom") for t in missing):
        # this clock has both vehicles' states of step k, but the drivers or the supervisor may lack one (a vehicle
        # stopped while it published) or its acceleration.  A vehicle silent through this clock's repeats of the
        # step (every 0.5 s) is the one that stopped.
        missing = [f"{r}/odom" for r in ROLES if quiet_s[r] > 1.5] or missing
    return missing


#: how long the clock waits, at the run's end, for its readers to acknowledge the end it forwards (a lost
#: sample is resent on the next heartbeat: 50 ms with config/fastdds_network.xml)
END_ACK_S = 1.0


class SimClock(Node):
    def __init__(self) -> None:
        super().__init__("sim_clock", parameter_overrides=without_sim_clock())
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        self.mode = declare(self, "mode", "lockstep", "lockstep or realtime", choices=("lockstep", "realtime"))
        self.speed = declare(self, "speed", 1.0, "real-time mode: simulated seconds per wall second", 0.05, 20.0)
        human = declare(self, "human", "", "comma-separated vehicles driven by a person (realtime: not awaited)")
        self.answer_timeout = declare(self, "answer_timeout_s", 3.0, "wall time a participant may take per step", 0.1, 600.0)
        self.startup_timeout = declare(self, "startup_timeout_s", 60.0, "wall time to wait for the first step", 1.0, 3600.0)
        self.prepare_timeout = declare(self, "prepare_timeout_s", 900.0, "wall time step 0 waits for a driver that "
                                       "says it is getting ready (solving its policy on first use)", 1.0, 86400.0)
        self.hold_start = declare(self, "hold_start_s", 1.0, "wall time step 0 is held so that observers "
                                  "(recorders, viewers, tests) are discovered before the run moves", 0.0, 60.0)
        self.t_max = declare(self, "t_max", 20.0, "simulated time limit, s (a safety net: the supervisor ends runs)", 0.1, 3600.0)
        observers = declare(self, "await_observers", "", "comma-separated observer nodes (mcap_recorder, "
                            "rerun_bridge) that step 0 is held for until they report on /observers/ready")
        self.stats_file = declare(self, "stats_file", "", "write steps, wall time and steps/s here at the end ('' = no)")
        self.fault_file = declare(self, "fault_file", "", "on a fault, write it (JSON: fault, node) here, for a launcher "
                                  "whose supervisor may be the node that stopped ('' = no)")
        self.moving_file = declare(self, "moving_file", "", "a file created when step 0 ends (the run moves) ('' = none)")
        self.owner_names: dict[str, str] = {}  # topic -> the nodes publishing it, looked up once all have answered
        self.dt_ns = dt_to_ns(self.dt)
        humans = {h.strip() for h in human.split(",") if h.strip()}
        traffic = declare(self, "traffic", False, "a real scene: wait each step for traffic_player's /traffic/status too")
        self.topics = ([f"{r}/odom" for r in ROLES] + [f"{r}/cmd" for r in ROLES if r not in humans] + ["run/status"]
                       + (["traffic/status"] if traffic else []))
        self.seen = {t: -1 for t in self.topics}
        self.answer_s = {t: 0.0 for t in self.topics}  # wall time from each tick to each topic's answer, summed
        self.answer_n = {t: 0 for t in self.topics}
        # the current step's answers (topic -> s after its tick), summed in once the clock moves past the step: the
        # last step's answers, after the run's last tick, would not be in the steps' wall time
        self.step_answers: dict[str, float] = {}
        # when each vehicle's state last came (repeats included): a live vehicle repeats its answer on each repeated
        # step, a stopped one does not (its accelerations are not read here: the blame does not need them)
        self.heard = {f"{r}/odom": 0.0 for r in ROLES}
        self.k = 0
        self.exit_code = None
        self.started = self.waiting_since = self.last_repeat = time.monotonic()
        self.created = self.started
        self.all_answered = False
        self.answered_at = 0.0  # when every participant had answered step 0 (the start hold counts from then)
        self.last_tick = self.last_check = self.last_graph_check = time.monotonic()
        ready_file = declare(self, "ready_file", "", "a file created once the clock has made sure that no other run "
                                                    "uses this ROS domain ('' = none)")
        joined_file = declare(self, "joined_file", "", "a file created once the clock has joined the ROS domain, as "
                              "its check of the domain begins: a launcher starts the other nodes then, so that their "
                              "imports overlap the check, not the clock's own ('' = none)")
        if joined_file:
            write_file(self, joined_file)
        refuse_a_second_run(self, "/clock", "sim_clock")
        if ready_file:
            write_file(self, ready_file)
        self.pub = self.create_publisher(Clock, "/clock", RELIABLE)
        self.status_pub = self.create_publisher(DiagnosticArray, "/sim_clock/status", RELIABLE)
        # the answers' stamps are read off their CDR bytes (raw=True): deserialising an Odometry costs 0.1-0.2 ms,
        # six a step, on the path of every step
        for r in ROLES:
            self.create_subscription(Odometry, f"/{r}/odom", lambda b, t=f"{r}/odom": self._answer(t, leading_time_ns(b)),
                                     RELIABLE, raw=True)
            self.create_subscription(AccelStamped, f"/{r}/cmd", lambda b, t=f"{r}/cmd": self._answer(t, leading_time_ns(b)),
                                     RELIABLE, raw=True)
        self.create_subscription(DiagnosticArray, "/run/status", self._on_status, RELIABLE, raw=True)
        if traffic:
            self.create_subscription(DiagnosticArray, "/traffic/status",
                                     lambda d: self._answer("traffic/status", stamp_ns(d.header.stamp)), RELIABLE)
        # node -> (what it is doing, progress, when it last said so, when it first did)
        self.preparing: dict[str, tuple[str, str, float, float]] = {}
        self.waiting_for_cmd: dict[str, int] = {}  # role -> the step its vehicle still waits for a command of
        self.last_prepare_log = 0.0
        for r in ROLES:
            self.create_subscription(DiagnosticArray, f"/{r}/driver_status", self._on_driver_status, RELIABLE)
        self.awaited = {o.strip() for o in observers.split(",") if o.strip()}
        self.create_subscription(String, "/observers/ready", self._on_observer_ready, OBSERVERS)
        # a wall-clock timer: this node owns simulation time, so it must not wait on it
        steady = RclClock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.05, self._watchdog, clock=steady)
        if self.mode == "realtime":  # tick on time, not up to a watchdog period late
            self.create_timer(0.002, self._try_advance, clock=steady)
        self._publish()

    def _publish(self) -> None:
        self.pub.publish(Clock(clock=stamp(self.k, self.dt_ns)))

    def _on_observer_ready(self, msg: String) -> None:
        if msg.data in self.awaited:
            self.awaited.discard(msg.data)
            # hold step 0 at least 1 s more (and never less than hold_start_s in all), repeating it: the
            # observer then sees step 0 from every participant (its subscriptions are matched, but each
            # publisher may match it a little later), and subscribers that are not awaited get the whole delay
            self.started = max(self.started, time.monotonic() - self.hold_start + 1.0)
            self._publish()
            self._publish()

    def _on_driver_status(self, d: DiagnosticArray) -> None:
        state = status_state(d)
        if d.status and state == "waiting":  # a vehicle never got its command of that step (see vehicle_dynamics)
            role = d.status[0].name.strip("/").split("/")[0]
            self.waiting_for_cmd[role] = step_of(d.header.stamp, self.dt_ns)
            return
        if not d.status or state not in ("preparing", "ready"):
            return  # a person's driver reporting its fallback: not this clock's business
        st, now = d.status[0], time.monotonic()
        if state == "preparing":
            progress = next((kv.value for kv in st.values if kv.key == "progress"), "")
            first = self.preparing.get(st.name, (None, None, None, now))[3]
            self.preparing[st.name] = (st.message, progress, now, first)
        elif self.preparing.pop(st.name, None) is not None:
            self.get_logger().info(f"{st.name} is ready")
            self.waiting_since = max(self.waiting_since, now)  # a full startup_timeout_s from now to answer

    def _hold_for_preparing(self, now: float) -> None:
        """At step 0, keep waiting while a driver says it is getting ready (up to prepare_timeout_s), and say for
        whom now and then; a driver that stopped saying so gets the ordinary startup_timeout_s from then."""
        busy = {n: v for n, v in self.preparing.items() if now - v[2] < 5.0}
        if not busy:
            return
        name, (message, progress, _, first) = min(busy.items(), key=lambda kv: kv[1][3])
        if now - first > self.prepare_timeout:
            self._fault(f"{name} was still getting ready after {now - first:.0f} s (prepare_timeout_s "
                        f"{self.prepare_timeout:g}): {message}, {progress}", [name], {"missing": "ready"})
            return
        self.waiting_since = max(self.waiting_since, now)  # busy, not silent
        if now - self.last_prepare_log > 5.0:
            self.last_prepare_log = now
            self.get_logger().warning(f"step 0 waits for {name}, which is getting ready: {message}: {progress}")

    def _answer(self, topic: str, t_ns: int | None) -> None:
        if topic in self.heard:
            self.heard[topic] = time.monotonic()
        if topic in self.seen and t_ns is not None:
            step = step_at(t_ns, self.dt_ns)
            if step == self.k > self.seen[topic] and self.k > 0:  # this step's first answer on the topic
                self.step_answers[topic] = time.monotonic() - self.last_tick
            self.seen[topic] = max(self.seen[topic], step)
        self._try_advance()

    def _on_status(self, data: bytes) -> None:
        state = run_end(data)
        if state and self.exit_code is None:
            message = deserialize_message(data, DiagnosticArray).status[0].message
            self.get_logger().info(f"run ended by the supervisor: {message}")
            # the run's other nodes read its end here: none of them reads the supervisor's every-step status
            self.status_pub.publish(status_msg("sim_clock", state, f"run ended by the supervisor: {message}", self.k,
                                               self.dt_ns, {"forwarded": "/run/status"}))
            # before this writer goes: a sample lost on a network link is resent only while it exists
            if not self.status_pub.wait_for_all_acked(Duration(seconds=END_ACK_S)):
                self.get_logger().warning(f"not every reader acknowledged the run's end within {END_ACK_S:g} s")
            self.exit_code = EXIT_CODES[state]
            return
        self._answer("run/status", leading_time_ns(data))

    def _try_advance(self) -> None:
        if self.exit_code is not None or min(self.seen.values()) < self.k:
            return
        if self.mode == "realtime" and self.k > 0 and time.monotonic() < self.first_tick + self.k * self.dt / self.speed:
            return  # an absolute schedule: t_k is due k dt / speed after step 0 left, so pacing does not drift
        if self.k == 0 and not self.all_answered:
            # the start hold counts from the moment every participant has answered step 0 (they start after
            # this clock has checked the domain), so each of their subscribers gets the whole hold to match
            self.all_answered = True
            self.answered_at = time.monotonic()
            self.started = max(self.started, self.answered_at)
            for t in self.topics:
                names = publisher_nodes(self, "/" + t)
                if names:
                    self.owner_names[t] = ",".join(names)
        if self.k == 0 and (self.awaited or time.monotonic() - self.started < self.hold_start):
            return
        if (self.k + 1) * self.dt > self.t_max + 1e-9:
            return
        if self.k == 0:
            self.first_tick = time.monotonic()
            if self.moving_file:
                write_file(self, self.moving_file)
        for t, s in self.step_answers.items():
            self.answer_s[t] += s
            self.answer_n[t] += 1
        self.step_answers = {}
        self.k += 1
        self.last_tick = time.monotonic()
        self.waiting_since = self.last_tick
        self._publish()

    def destroy_node(self) -> None:
        if self.stats_file and self.k > 0:
            wall = self.last_tick - self.first_tick
            # where a step's time goes: the mean wall time from the tick to each participant's answer (the last
            # of them is the step; the rest of the step is this clock's own handling)
            answer_ms = {"/" + t: round(1e3 * s / max(self.answer_n[t], 1), 3) for t, s in self.answer_s.items()}
            write_file(self, self.stats_file, json.dumps({"steps": self.k, "wall_s": wall, "steps_per_s": self.k / wall,
                                                    "real_time_factor": self.k * self.dt / wall, "mode": self.mode,
                                                    "hold_s": self.first_tick - self.created,
                                                    "held_after_answered_s": self.first_tick - self.answered_at,
                                                    "answer_ms": answer_ms}))
        super().destroy_node()

    def _watchdog(self) -> None:
        if self.exit_code is not None:
            return
        now = time.monotonic()
        if now - self.last_check > 1.0:  # the clock itself was stopped or starved: answers may be queued
            self.waiting_since = max(self.waiting_since, now)
        self.last_check = now
        self._try_advance()
        if self.k == 0:
            self._hold_for_preparing(now)
            if self.exit_code is not None:
                return
        waited = time.monotonic() - self.waiting_since
        limit = self.startup_timeout if self.k == 0 else self.answer_timeout
        if self.k == 0 and self.count_publishers("/clock") > 1:  # started together with another run
            domain = os.environ.get("ROS_DOMAIN_ID", "0")
            self.get_logger().error(f"another run's sim_clock publishes /clock on ROS_DOMAIN_ID={domain} too (two runs "
                                    "started together): stopping before the run moves; give each run its own "
                                    "ROS_DOMAIN_ID")
            self.exit_code = EXIT_CODES["error"]
            return
        if self.k > 0 and now - self.last_graph_check > 1.0:
            self.last_graph_check = now
            self._check_single_publishers()
            if self.exit_code is not None:
                return
        if waited > limit:
            quiet = {r: now - self.heard[f"{r}/odom"] for r in ROLES}
            missing = to_blame(self.k, self.seen, self.waiting_for_cmd, quiet)
            nodes = [self._owner(t) for t in missing] + [f"/{o}" for o in sorted(self.awaited)]
            names = ", ".join([f"{n} ({'/' + t})" for n, t in zip(nodes, missing)]
                              + [f"/{o} (/observers/ready)" for o in sorted(self.awaited)])
            self._fault(f"{names} stopped answering at t = {self.k * self.dt:.2f} s (no reply for {waited:.1f} s)",
                        nodes, {"missing": ",".join(missing)})
        elif time.monotonic() - max(self.last_tick, self.last_repeat) > (0.5 if self.all_answered else 0.1):
            # repeat the step while waiting (late joiners, lost best-effort subscribers); every 0.1 s until every
            # participant has answered step 0: each one gets step 0 only from a repeat (the first /clock went
            # out before they joined), and its answer is lost while its writer has not matched this clock yet
            self.last_repeat = time.monotonic()
            self._publish()

    def _owner(self, topic: str) -> str:
        """Who publishes ``topic``, to name in a fault: the graph's answer now if it names the nodes (at step 0 a
        node's name may not have been discovered yet, and a stopped node is still in the graph), else the names
        looked up at step 0, else the topic's usual owner."""
        known = [n for n in publisher_nodes(self, "/" + topic) if n.startswith("/")]
        return ",".join(known) if known else self.owner_names.get(topic, OWNERS[topic])

    def _check_single_publishers(self) -> None:
        """Mid-run, each of the run's topics has one publisher: a second one is another run's node on this
        domain (the standard messages carry no run id to tell them apart), so the run ends rather than mix."""
        for t in ["clock"] + self.topics:
            n = self.count_publishers("/" + t)
            if n > 1:
                names = publisher_nodes(self, "/" + t)
                domain = os.environ.get("ROS_DOMAIN_ID", "0")
                self._fault(f"{n} publishers on /{t} ({', '.join(names)}) at t = {self.k * self.dt:.2f} s: "
                            f"another run's nodes joined ROS_DOMAIN_ID={domain}, and their messages would mix with "
                            "this run's; give each run its own ROS_DOMAIN_ID", [f"another run on ROS_DOMAIN_ID={domain}"],
                            {"topic": "/" + t})
                return

    def _fault(self, msg: str, nodes: list[str], values: dict[str, str]) -> None:
        self.get_logger().error(msg)
        self.status_pub.publish(status_msg("sim_clock", "fault", msg, self.k, self.dt_ns,
                                           {**values, "node": ",".join(nodes)}))
        if self.fault_file:
            write_file(self, self.fault_file, json.dumps({"fault": msg, "node": ",".join(nodes)}))
        self.exit_code = EXIT_CODES["fault"]


def main(argv: list[str] | None = None) -> int:
    return run(SimClock, argv)


if __name__ == "__main__":
    raise SystemExit(main())
