"""sdp_driver, idm_driver, gt_driver, peer_driver: a decision-maker of the simulation core as a node.

Each subscribes to both vehicles' odometry and, for every step k once both states at t_k are in,
publishes ``cmd`` (geometry_msgs/AccelStamped, a_X and a_Y in the road frame) stamped t_k: a new
decision every ``decision_dt``, the held command in between.  Harsh runs add the core's seeded sensing
noise to the opponent's state, exactly as the in-process simulation does.  On a real scene (the initial
conditions name one) the driver also waits for the other vehicles of the step (``/traffic/...``) and bounds
its longitudinal command to keep a safe distance to the vehicle ahead in its lane, as the batch run does
(:func:`sim_bridge.core.scene_run.bounded`).
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from std_msgs.msg import String

from sim_bridge.core.drivers import (
    Command,
    GtDriver,
    GtParams,
    IdmDriver,
    IdmParams,
    Observation,
    SdpDriver,
    load_gt_kernels,
)
from sim_bridge.core.scenario import ScenarioConfig, Sensor, check_steps
from sim_bridge.core.scene_run import SceneConfig, bounded
from sim_bridge.core.traffic import Body
from sim_bridge.recording.cdr import OdometryView, odometry_view

from .common import (
    LATCHED,
    RELIABLE,
    ROLES,
    GettingReady,
    StartupError,
    TrafficView,
    accel_msg,
    declare,
    dt_to_ns,
    from_odometry,
    perceived_odometry,
    run,
    step_at,
    stop_on_run_end,
    without_sim_clock,
)


class DriverNode(Node):
    kind = ""

    def __init__(self) -> None:
        super().__init__(f"{self.kind}_driver", parameter_overrides=without_sim_clock())
        ns = self.get_namespace().strip("/")
        self.role = declare(self, "role", ns if ns in ROLES else "lkv", "which vehicle this driver drives", choices=ROLES)
        self.dt = declare(self, "dt", 0.05, "simulation step, s", 0.01, 0.05)
        self.decision_dt = declare(self, "decision_dt", 0.1, "decision period, s (a multiple of dt)", 0.01, 1.0)
        try:
            check_steps(self.dt, self.decision_dt, ("parameter 'dt'", "parameter 'decision_dt'"))
        except ValueError as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: {exc}") from None
        self.every = round(self.decision_dt / self.dt)
        self.dt_ns = dt_to_ns(self.dt)
        self.info: dict = {"kind": self.kind, "role": self.role, "decision_dt": self.decision_dt, "dt": self.dt}
        self.driver = self.make_driver()
        self.driver.reset()
        # what drives this vehicle, latched: the recorder stores it in the bag's metadata
        self.create_publisher(String, "driver_info", LATCHED).publish(String(data=json.dumps(self.info, sort_keys=True)))
        self.other = "lcv" if self.role == "lkv" else "lkv"
        self.initial = None
        self.sensor = None
        self.states: dict[str, dict[int, OdometryView]] = {"lkv": {}, "lcv": {}}
        self.sent: dict[int, Command] = {}
        self.cmd = Command(0.0)
        self.exit_code = None
        self.pub = self.create_publisher(AccelStamped, "cmd", RELIABLE)
        # what this driver perceives of its opponent (the tracker's estimate under noisy sensing), for the
        # recorder and the viewer; nothing waits for it
        self.perceived_pub = self.create_publisher(Odometry, "perceived", RELIABLE)
        self.perceived: tuple[int, Odometry] | None = None  # the last one, with its step
        self.create_subscription(String, "/run/initial_conditions", self._on_initial, LATCHED)
        for r in ROLES:
            self.create_subscription(Odometry, f"/{r}/odom", lambda b, r=r: self._on_odom(r, b), RELIABLE,
                                     raw=True)  # read off the CDR bytes: see odometry_view
        self.traffic: TrafficView | None = None
        stop_on_run_end(self)

    def make_driver(self):
        raise NotImplementedError

    def _on_initial(self, msg: String) -> None:
        if self.initial is None:
            self.initial = json.loads(msg.data)
            cfg = ScenarioConfig(dt=self.dt, decision_dt=self.decision_dt, condition=self.initial["condition"])
            self.sensor = Sensor(int(self.initial["seed"]), self.role, cfg)
            if "scene" in self.initial:
                self.scene_cfg = SceneConfig(dt=self.dt, decision_dt=self.decision_dt,
                                             safe_distance=bool(self.initial["safe_distance"]))
                self.traffic = TrafficView(self, self._retry)
            self._retry()

    def _retry(self) -> None:
        """Answer the steps whose states are all in now (not again the ones answered: the traffic calls this on
        each of its messages)."""
        for k in sorted(set(self.states["lkv"]) & set(self.states["lcv"]) - set(self.sent)):
            self._step(k)

    def _on_odom(self, role: str, data: bytes) -> None:
        o = odometry_view(data)
        k = step_at(o.stamp_ns, self.dt_ns)
        self.states[role][k] = o
        if k in self.states[self.other if role == self.role else self.role]:
            self._step(k)

    def _step(self, k: int) -> None:
        if self.initial is None or (self.traffic is not None and k not in self.sent and not self.traffic.ready(k)):
            return
        if k in self.sent:  # a repeated state: repeat the answer (and what it perceived, for late observers)
            self.pub.publish(accel_msg(self.sent[k].ax, self.sent[k].ay, k, self.dt_ns))
            if self.perceived is not None and self.perceived[0] == k:
                self.perceived_pub.publish(self.perceived[1])
            return
        if self.sent and k != max(self.sent) + 1:
            return
        if k % self.every == 0:
            ego = from_odometry(self.states[self.role][k])
            other = self.sensor.observe(from_odometry(self.states[self.other][k]))
            v0 = self.initial["v0"][self.role] if "v0" in self.initial else self.initial["initial"][f"v_{self.role}"]
            obs = Observation(k * self.dt, ego, other, v0, self.initial["lane_width"], 0.0)
            self.cmd = self.driver.decide(obs)
            if self.traffic is not None:
                mine = {r: Body(self.initial["ids"][r], from_odometry(self.states[r][k]), *self.initial["sizes"][r], True)
                        for r in ROLES}
                self.cmd = bounded(self.cmd, self.role, mine, self.traffic.bodies(k), self.initial["lane_width"],
                                   self.scene_cfg)
        self.sent[k] = self.cmd
        self.pub.publish(accel_msg(self.cmd.ax, self.cmd.ay, k, self.dt_ns))
        if k % self.every == 0:
            self.perceived = (k, perceived_odometry(other, self.sensor.covariance(), k, self.dt_ns, self.other))
            self.perceived_pub.publish(self.perceived[1])
        for r in ROLES:  # keep memory flat over long runs
            self.states[r].pop(k - 2, None)
        self.sent.pop(k - 5, None)


class SdpDriverNode(DriverNode):
    kind = "sdp"

    def make_driver(self):
        from policy_tools import load_policy
        from policy_tools.policies import unsolved_policy
        from policy_tools.npzfile import ModelFileError, sha256_of
        from policy_tools.zoo import ZooError

        spec = declare(self, "policy", "", "policy file (.npz), a default character: '' (neutral), "
                                           "'aggressive', 'conservative', 'calibrated', or a zoo selector ZOO@alpha_agg=0.01")
        lookup = declare(self, "lookup", "linear", "policy look-up", choices=("nearest", "linear"))
        try:
            pending = unsolved_policy(self.role, spec)
            path = self._solve_first(spec, pending) if pending else self._resolve(spec)
            policy = load_policy(path, lookup, compiled=False)  # one query a step: the interpreter's, without numba
        except (ModelFileError, FileNotFoundError, ZooError) as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'policy': {exc}") from None
        if policy.role != self.role:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'policy': {path} is an "
                               f"{policy.role.upper()} policy, but this driver drives the {self.role.upper()}")
        self.info.update(policy=str(path), policy_sha256=sha256_of(path), tpm_sha256=policy.meta.get("tpm_sha256", ""),
                         lookup=lookup, character=spec if not spec.endswith(".npz") else "")
        return SdpDriver(policy, self.role)

    def _resolve(self, spec: str, on_iteration=None) -> Path:
        from policy_tools.policies import resolve_policy

        return resolve_policy(self.role, spec, on_iteration=on_iteration)

    def _solve_first(self, spec: str, file: Path) -> Path:
        """Solve a default policy that is not cached yet, saying so on the terminal (each iteration) and on
        ``driver_status`` (the clock holds step 0 meanwhile)."""
        what = f"the default {self.role.upper()} policy" + (f" '{spec}'" if spec else "")
        log = self.get_logger()
        log.warning(f"{what} is not solved yet (first use): solving it now (about 10-30 s on 2 cores) into "
                    f"{file.parent}; `policy-tools prepare` solves the defaults beforehand")
        ready = GettingReady(self, f"solving {what} (first use)")

        def progress(rec: dict) -> None:
            ready.update(f"iteration {rec['iteration']} (of at most {rec['max_iter']}), {rec['policy_changes']:,} "
                         f"policy changes, {rec['wall_s']:.0f} s")
            log.info(f"solving {what}: {ready.progress}")
        try:
            path = self._resolve(spec, progress)
        except BaseException:  # failed, or stopped (a signal while the node is being made): not 'ready'
            ready.stop()
            raise
        ready.done()
        log.warning(f"solved {what}: {path}")
        return path


class IdmDriverNode(DriverNode):
    kind = "idm"

    def make_driver(self):
        if self.role != "lkv":
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'role': the IDM drives the LKV")
        p = IdmParams()
        vals = {f: declare(self, f, float(getattr(p, f)), f"IDM {f} (Treiber et al. 2000 unless set)", lo, hi)
                for f, lo, hi in (("a_max", 0.1, 10.0), ("b", 0.1, 10.0), ("T", 0.1, 5.0), ("s0", 0.0, 20.0),
                                  ("delta", 1.0, 10.0), ("a_min", -10.0, 0.0))}
        self.info.update(vals)
        return IdmDriver(replace(p, **vals))


class GtDriverNode(DriverNode):
    kind = "gt"

    def make_driver(self):
        if self.role != "lcv":
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'role': the GT controller drives the LCV")
        p = GtParams()
        vals = {f: declare(self, f, float(getattr(p, f)), f"GT {f} (see sim_bridge.core.drivers.GtParams)", lo, hi)
                for f, lo, hi in (("q", 0.0, 1.0), ("t_c", 0.5, 10.0), ("sigma_h", 0.1, 5.0), ("sigma_space", 0.1, 5.0),
                                  ("w", 0.0, 10.0), ("h_go", 0.0, 5.0), ("k_yaw", 0.0, 10.0), ("kp", 0.0, 10.0),
                                  ("ki", 0.0, 10.0))}
        self.info.update(vals)
        return GtDriver(replace(p, **vals))


class PeerDriverNode(DriverNode):
    """A peer run by its own library (``model``: sumo:lc2013, sumo:sl2015, highway:idm, highway:mobil, with
    @key=value parameters).  Each node runs its own library world, where the opponent is a vehicle put at its
    perceived state every step: two SUMO drivers over DDS do not see each other's blinker, as they do in the
    batch core's shared world (mixed pairs are the same in both)."""

    kind = "peer"

    def make_driver(self):
        from sim_bridge.core.peers import PeerUnavailable, make_peer

        model = declare(self, "model", "sumo:lc2013", "the peer: sumo:lc2013, sumo:sl2015 (either role), highway:idm "
                                                      "(LKV), highway:mobil (LCV), with @key=value parameters")
        try:
            driver = make_peer(self.role, model, self.decision_dt)
        except (ValueError, PeerUnavailable) as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'model': {exc}") from None
        self.info.update(model=model)
        return driver


def _load_sdp_code() -> None:
    """What every SDP driver loads before it knows its policy: policy_tools' reading of policies and zoos (its
    look-up runs in the interpreter: no numba, 0.8 s of CPU a driver)."""
    from policy_tools import policies, zoo  # noqa: F401  (make_driver's imports)


def sdp_main(argv: list[str] | None = None) -> int:
    return run(SdpDriverNode, argv, before_joining=_load_sdp_code)


def idm_main(argv: list[str] | None = None) -> int:
    return run(IdmDriverNode, argv)


def gt_main(argv: list[str] | None = None) -> int:
    return run(GtDriverNode, argv, before_joining=load_gt_kernels)


def peer_main(argv: list[str] | None = None) -> int:
    return run(PeerDriverNode, argv)
