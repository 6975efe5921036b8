"""Decision-makers behind one interface: observe both vehicles, return a road-frame command (a_X, a_Y).

* :class:`SdpDriver` - the paper's SDP policy look-up (eq. 10 / 15) for either role;
* :class:`IdmDriver` - the Intelligent Driver Model (eq. 16) for the LKV;
* :class:`GtDriver` - the Stackelberg lane-change controller (eq. 17) with a PI yaw-rate lateral
  controller, for the LCV;
* :class:`ScriptedDriver` - fixed acceleration profiles (constant, conservative, aggressive) for
  either role, for the paper's Figs. 6-9 style experiments.

Every driver is called at its decision rate with the (possibly noisy) observation of the opponent and
its own true state; ``Observation`` carries both plus the run's constants.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Protocol

import numpy as np

from .vehicle import LENGTH, WIDTH, VehicleState


@dataclass(frozen=True, slots=True)
class Observation:
    t: float
    ego: VehicleState
    other: VehicleState
    v0: float  # the ego's target speed
    lane_width: float
    target_y: float  # the centre of the lane the LCV changes into (the LKV's lane)


@dataclass(frozen=True, slots=True)
class Command:
    ax: float
    ay: float = 0.0


class Driver(Protocol):
    role: str
    name: str

    def reset(self) -> None: ...

    def decide(self, obs: Observation) -> Command: ...


def relative_state(role: str, obs: Observation) -> np.ndarray:
    """The MDP state of eq. (3)-(4) for the deciding vehicle: [X_rel, Y_rel, vX_rel, vY_rel, v_int]."""
    lcv, lkv = (obs.ego, obs.other) if role == "lcv" else (obs.other, obs.ego)
    return np.array([lcv.x - lkv.x, lcv.y - lkv.y, lcv.vx - lkv.vx, lcv.vy - lkv.vy, obs.ego.vx - obs.v0])


class SdpDriver:
    """Look-up of a solved SDP policy; the driver character is the policy's (alpha_agg / beta_agg)."""

    name = "sdp"

    def __init__(self, policy, role: str) -> None:
        if policy.role != role:
            raise ValueError(f"an {policy.role.upper()} policy cannot drive the {role.upper()}")
        self.policy, self.role = policy, role
        self.clamped = 0

    def reset(self) -> None:
        self.clamped = 0

    def decide(self, obs: Observation) -> Command:
        a = self.policy.action(relative_state(self.role, obs))
        self.clamped += self.policy.last_clamped
        return Command(float(a[0]), float(a[1]) if self.role == "lcv" else 0.0)


@dataclass
class IdmParams:
    """Treiber, Hennecke & Helbing, Phys. Rev. E 62, 1805 (2000): T 1.6 s, s0 2 m, b 1.67 m/s^2, delta 4;
    a_max is set to the SDP policy's maximum acceleration (4 m/s^2), as in the paper."""

    a_max: float = 4.0
    b: float = 1.67
    T: float = 1.6
    s0: float = 2.0
    delta: float = 4.0
    a_min: float = -4.0  # the same braking bound as the SDP's action set


def idm_acceleration(v: float, v0: float, gap: float | None, dv: float, p: IdmParams) -> float:
    """Eq. (16): a_max [1 - (v/v0)^delta - (s*/s)^2], s* = s0 + v T + v dv / (2 sqrt(a b)); dv = v - v_leader."""
    free = 1.0 - (max(v, 0.0) / v0) ** p.delta
    if gap is None:
        return p.a_max * free
    s_star = p.s0 + max(0.0, v * p.T + v * dv / (2.0 * math.sqrt(p.a_max * p.b)))
    return p.a_max * (free - (s_star / max(gap, 0.1)) ** 2)


class IdmDriver:
    """IDM for the LKV.  Its leader is the LCV only once the LCV is ahead and its footprint reaches into
    the LKV's lane (in or entering it); before that the road ahead is free."""

    name = "idm"

    def __init__(self, params: IdmParams | None = None, role: str = "lkv") -> None:
        if role != "lkv":
            raise ValueError("the IDM drives the lane-keeping vehicle (role 'lkv')")
        self.p, self.role = params or IdmParams(), role

    def reset(self) -> None:
        pass

    def decide(self, obs: Observation) -> Command:
        me, other = obs.ego, obs.other
        entering = abs(other.y - me.y) < (obs.lane_width + WIDTH) / 2
        if other.x > me.x and entering:
            a = idm_acceleration(me.vx, obs.v0, other.x - me.x - LENGTH, me.vx - other.vx, self.p)
        else:
            a = idm_acceleration(me.vx, obs.v0, None, 0.0, self.p)
        return Command(min(max(a, self.p.a_min), self.p.a_max))


@dataclass
class GtParams:
    """Forms after Yoo & Langari (ASME DSCC 2012/2013) as collected in ``../shared/notes/baselines.md``."""

    q: float = 0.5  # the LCV's aggressiveness in [0, 1]
    mu_q: float = 0.5
    sigma_q: float = 0.2  # beta(q) = Phi((q - mu_q) / sigma_q)
    t_c: float = 3.0  # s, lane-change duration over one lane width
    sigma_h: float = 1.2  # s, safety factor width on the time headway
    sigma_space: float = 1.0  # s, space factor width on the signed time gap
    w: float = 0.1  # f_w = exp(-w (a - a_prev)^2)
    accels: tuple[float, ...] = tuple(np.arange(-4.0, 4.01, 0.5))  # the leader's candidates
    follower_accels: tuple[float, ...] = tuple(np.arange(-4.0, 4.01, 1.0))
    h_go: float = 0.6  # s, predicted headway needed to start the lateral move
    k_yaw: float = 2.0  # 1/s, heading correction of the yaw-rate reference
    kp: float = 0.2
    ki: float = 0.5  # PI gains on the yaw-rate error

    def __post_init__(self) -> None:
        for name in ("accels", "follower_accels"):
            if len(getattr(self, name)) < 1:
                raise ValueError(f"GtParams.{name} needs at least one candidate acceleration, got {getattr(self, name)!r}")


def safety_factor(h, sigma: float):
    """SF(h) = 2 (1 - exp(-h^2 / (2 sigma^2))) - 1: -1 at zero headway, about +1 beyond 3 s."""
    return 2.0 * (1.0 - np.exp(-np.square(h) / (2 * sigma * sigma))) - 1.0


@lru_cache(maxsize=1)
def _scipy_ndtr():
    from scipy.special import ndtr

    return ndtr


def _ndtr(x):
    """The standard normal CDF (scipy.special, imported on the first GT decision: its import costs every node
    0.3 s at start)."""
    return _scipy_ndtr()(x)


@lru_cache(maxsize=16)
def _beta(q: float, mu_q: float, sigma_q: float) -> float:
    """beta(q) = Phi((q - mu_q) / sigma_q), the weight of the space term (a constant of the parameters)."""
    return float(_ndtr((q - mu_q) / sigma_q))


def space_factor(t_gap, sigma: float):
    """2 Phi(t / sigma) - 1 on the signed time gap (LCV ahead > 0): grows with the longitudinal margin."""
    return 2.0 * _ndtr(np.asarray(t_gap) / sigma) - 1.0


def _headway(x_lcv, v_lcv, x_lkv, v_lkv):
    """Time headway of whichever vehicle is behind (bumper-to-bumper gap over its speed)."""
    gap = np.maximum(np.abs(x_lcv - x_lkv) - LENGTH, 0.0)  # |a - b| is exactly a - b or b - a, whichever is >= 0
    return gap / np.maximum(np.where(x_lcv >= x_lkv, v_lkv, v_lcv), 0.1)


def _predict(x: float, v: float, a, t: float):
    """Position and speed after t s of constant acceleration a (no reversing)."""
    vt = np.maximum(v + a * t, 0.0)
    return x + 0.5 * (v + vt) * t, vt


def gt_payoff(a, a_f, lcv: VehicleState, lkv: VehicleState, t_lc: float, a_prev: float, p: GtParams):
    """Eq. (17): U_total = f_w(a) ((1 - beta(q)) U_safety + beta(q) U_space + 1) - 1, predicting both
    vehicles over the lane-change horizon ``t_lc`` with constant accelerations (LCV a, LKV a_f).
    ``a`` and ``a_f`` may be arrays (broadcast).  This and :func:`follower_payoff` are the equations' numpy form,
    the reference :func:`stackelberg`'s compiled kernels are tested against (same numbers, bit for bit)."""
    xl, vl = _predict(lcv.x, lcv.vx, a, t_lc)
    xk, vk = _predict(lkv.x, lkv.vx, a_f, t_lc)
    sf = safety_factor(_headway(xl, vl, xk, vk), p.sigma_h)
    f_w, xl, xk, vk, sf = np.broadcast_arrays(switch_weight(a, a_prev, p.w), xl, xk, vk, sf)
    u = _leader_payoff(f_w.ravel(), np.append(xl, lcv.x), np.append(xk, lkv.x), np.append(vk, lkv.vx), sf.ravel(),
                       safety_factor(_headway(lcv.x, lcv.vx, lkv.x, lkv.vx), p.sigma_h), p)  # the current state last
    return u.reshape(xl.shape)


def _leader_payoff(f_w, xl, xk, vk, sf_predicted, sf_now, p: GtParams):
    """Eq. (17) from the switching weights, the predicted positions and LKV speeds of the candidates with the
    current state's as the last element (the time gaps then go through one call of the normal CDF), and the
    predicted and current safety factors."""
    u_safety = 0.5 * (sf_predicted - sf_now)
    sp = space_factor((xl - xk) / np.maximum(vk, 0.1), p.sigma_space)
    u_space = 0.5 * (sp[:-1] - sp[-1])
    beta = _beta(p.q, p.mu_q, p.sigma_q)
    return f_w * ((1 - beta) * u_safety + beta * u_space + 1.0) - 1.0


def switch_weight(a, a_prev: float, w: float):
    """f_w(a) = exp(-w (a - a_prev)^2): the leader's reluctance to change its acceleration."""
    return np.exp(-w * np.square(np.asarray(a) - a_prev))


#: f_w of a tuple of candidates: a_prev is one of them (or 0 at the start), so each is computed once
_switch_weights = lru_cache(maxsize=64)(switch_weight)


def follower_payoff(a_f, a, lcv: VehicleState, lkv: VehicleState, t_lc: float, p: GtParams):
    """The LKV's rational reaction, as the leader models it: keep the headway safe, gently."""
    xl, vl = _predict(lcv.x, lcv.vx, a, t_lc)
    xk, vk = _predict(lkv.x, lkv.vx, a_f, t_lc)
    return safety_factor(_headway(xl, vl, xk, vk), p.sigma_h) - _effort(a_f)


def _effort(a_f):
    """The follower's effort term 0.05 a_f^2."""
    return 0.05 * np.square(a_f)


@lru_cache(maxsize=1)
def _kernels():
    """:mod:`.gt_kernels`, imported when the first :class:`GtDriver` is made, not with this module (numba's import
    would cost every node 0.3-0.9 s at start), compiled or loaded from numba's cache under the compile lock."""
    from policy_tools.cache import compile_lock  # policy_tools sets numba's cache folder first

    with compile_lock():
        from . import gt_kernels
    return gt_kernels


def load_gt_kernels() -> None:
    """Load the game's compiled kernels now rather than with the first :class:`GtDriver` (a node does this before
    it joins the ROS domain)."""
    _kernels()


@lru_cache(maxsize=16)
def _game(accels: tuple[float, ...], follower: tuple[float, ...]) -> tuple[np.ndarray, ...]:
    """The leader's and the follower's candidates, each with one more entry for 'now', and the follower's effort
    terms (made once per parameter set)."""
    return np.append(accels, 0.0), np.append(follower, 0.0), _effort(np.asarray(follower))


def stackelberg(lcv: VehicleState, lkv: VehicleState, t_lc: float, a_prev: float,
                p: GtParams) -> tuple[float, float, float]:
    """The leader's (LCV's) best a_X over the follower's (LKV's) best responses: (a*, a_f*, the time headway
    predicted for that pair).  Every candidate pair's prediction and safety factor is computed once, in a table
    whose last row and column are the current state, by the compiled kernels of :mod:`.gt_kernels` with numpy's
    exp and scipy's normal CDF between them: the same numbers :func:`follower_payoff` and :func:`gt_payoff` give."""
    accels = tuple(p.accels)
    a, a_f, effort = _game(accels, tuple(p.follower_accels))
    k = _kernels()
    xl, _, xk, vk, h, q = k.predict(lcv.x, lcv.vx, lkv.x, lkv.vx, a, a_f, t_lc, LENGTH, 2 * p.sigma_h * p.sigma_h)
    resp, sf_pred, sf_now, z = k.follow(np.exp(q), effort, xl, xk, vk, p.sigma_space)
    u = k.leader_payoffs(_ndtr(z), sf_pred, sf_now, _switch_weights(accels, a_prev, p.w), _beta(p.q, p.mu_q, p.sigma_q))
    i = int(u.argmax())
    return float(a[i]), float(a_f[resp[i]]), float(h[i, resp[i]])


@dataclass
class GtDriver:
    """Stackelberg LCV (leader) against the LKV (follower) for a_X, and a PI yaw-rate lateral controller
    tracking a smooth lane-change profile once the predicted headway allows it (then it commits)."""

    params: GtParams = field(default_factory=GtParams)
    role: str = "lcv"
    name: str = "gt"

    def __post_init__(self) -> None:
        if self.role != "lcv":
            raise ValueError("the game-theory controller drives the lane-changing vehicle (role 'lcv')")
        _kernels()  # compiled (or loaded) now, not at the first decision (a forked worker inherits them)
        self.reset()

    def reset(self) -> None:
        self.a_prev = 0.0
        self.started: float | None = None
        self.y_start = 0.0
        self.integral = 0.0
        self.t_prev: float | None = None
        self.yaw_prev: float | None = None

    def decide(self, obs: Observation) -> Command:
        p = self.params
        lcv, lkv = obs.ego, obs.other
        y_rem = abs(lcv.y - obs.target_y)
        t_lc = max(y_rem * p.t_c / obs.lane_width, 0.5)
        best_a, _, headway = stackelberg(lcv, lkv, t_lc, self.a_prev, p)
        self.a_prev = best_a
        if self.started is None:
            alongside = abs(lcv.x - lkv.x) < LENGTH
            if not alongside and headway >= p.h_go:
                self.started, self.y_start = obs.t, lcv.y
        return Command(best_a, self._lateral(obs))

    def _lateral(self, obs: Observation) -> float:
        """PI control of the yaw rate towards the reference of a quintic lane-change profile.

        r_cmd = r_ref + k_yaw (yaw_ref - yaw), yaw_ref from the profile's lateral speed (plus a weak
        pull to the profile's position against drift); a_Y = v (r_cmd + Kp e + Ki int e), e = r_cmd - r,
        r the measured yaw rate (finite difference of the heading between decisions).
        """
        me, p = obs.ego, self.params
        v = max(me.vx, 1.0)
        yaw = math.atan2(me.vy, v)
        dt = 0.0 if self.t_prev is None else obs.t - self.t_prev
        r = (yaw - self.yaw_prev) / dt if dt > 0 and self.yaw_prev is not None else 0.0
        self.t_prev, self.yaw_prev = obs.t, yaw
        if self.started is None:
            return 0.0
        dy = obs.target_y - self.y_start
        T = max(p.t_c * abs(dy) / obs.lane_width, 1e-3)
        s = min(max((obs.t - self.started) / T, 0.0), 1.0)
        y_ref = self.y_start + dy * (10 * s**3 - 15 * s**4 + 6 * s**5)
        vy_ref = dy * (30 * s**2 - 60 * s**3 + 30 * s**4) / T
        r_ref = dy * (60 * s - 180 * s**2 + 120 * s**3) / T**2 / v
        yaw_ref = math.atan2(vy_ref + 0.5 * (y_ref - me.y), v)
        # yaw-rate command: the profile's reference plus a heading correction; PI on the yaw-rate error
        r_cmd = r_ref + p.k_yaw * (yaw_ref - yaw)
        err = r_cmd - r
        self.integral += err * dt
        return v * (r_cmd + p.kp * err + p.ki * self.integral)


PROFILES = {
    # (a_X before the lane change, duration s); then 0
    "conservative": (-1.5, 3.0),
    "aggressive": (1.5, 3.0),
    "constant": (0.0, 0.0),
}


@dataclass
class ScriptedDriver:
    """A fixed profile: a_X = accel for ``duration`` s, then 0.  As the LCV it changes lanes with a quintic
    lateral profile of ``t_lc`` s starting at ``lc_start`` s (after its speed change)."""

    role: str
    accel: float = 0.0
    duration: float = 0.0
    lc_start: float = 1.0
    t_lc: float = 4.0
    name: str = "scripted"

    @classmethod
    def profile(cls, role: str, kind: str) -> "ScriptedDriver":
        if kind not in PROFILES:
            raise ValueError(f"scripted profile must be one of {sorted(PROFILES)}, got {kind!r}")
        a, d = PROFILES[kind]
        return cls(role, a, d, lc_start=min(d, 1.5))

    def reset(self) -> None:
        self.y0: float | None = None

    def decide(self, obs: Observation) -> Command:
        ax = self.accel if obs.t < self.duration else 0.0
        if self.role == "lkv":
            return Command(ax)
        if self.y0 is None:
            self.y0 = obs.ego.y
        s = min(max((obs.t - self.lc_start) / self.t_lc, 0.0), 1.0)
        dy = obs.target_y - self.y0
        ay_ref = dy * (60 * s - 180 * s**2 + 120 * s**3) / self.t_lc**2 if 0 < s < 1 else 0.0
        vy_ref = dy * (30 * s**2 - 60 * s**3 + 30 * s**4) / self.t_lc
        return Command(ax, ay_ref + 2.0 * (vy_ref - obs.ego.vy))
