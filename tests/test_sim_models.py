"""Simulation-core models against hand-worked numbers (IDM, GT payoff, collisions, jerk, eq. 5)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from policy_tools.mdp import next_state
from sim_bridge.core import metrics
from sim_bridge.core.drivers import (
    GtDriver,
    GtParams,
    IdmDriver,
    IdmParams,
    Observation,
    ScriptedDriver,
    follower_payoff,
    gt_payoff,
    stackelberg,
    idm_acceleration,
    relative_state,
)
from sim_bridge.core.scenario import ScenarioConfig, Simulation, initial_conditions
from sim_bridge.core.vehicle import PointMass, SingleTrack, VehicleState


def test_idm_by_hand():
    # v 10, v0 12, gap 20 m, closing 2 m/s; a 4, b 1.67, T 1.6 s, s0 2 m, delta 4
    # s* = 2 + 16 + 10*2 / (2 sqrt(6.68)) = 21.86913; a = 4 (1 - 0.482253 - (21.86913/20)^2) = -2.71160
    assert idm_acceleration(10.0, 12.0, 20.0, 2.0, IdmParams()) == pytest.approx(-2.71160, abs=1e-4)
    assert idm_acceleration(10.0, 12.0, None, 0.0, IdmParams()) == pytest.approx(4 * (1 - (10 / 12) ** 4))


def test_idm_sees_the_lcv_only_once_it_enters_the_lane():
    d = IdmDriver()
    me = VehicleState(0.0, 0.0, 10.0)
    beside_far = Observation(0.0, me, VehicleState(8.0, 3.5, 10.0), 10.0, 3.5, 0.0)
    entering = Observation(0.0, me, VehicleState(8.0, 2.0, 10.0), 10.0, 3.5, 0.0)
    assert d.decide(beside_far).ax == pytest.approx(0.0)  # at its target speed, free road
    assert d.decide(entering).ax < -1.0  # 3.5 m gap: brakes


def test_gt_payoff_by_hand():
    lcv, lkv = VehicleState(10.0, 3.5, 12.0), VehicleState(0.0, 0.0, 10.0)
    # after 3 s: LCV x 50.5 v 15, LKV x 30 v 10; headway 16/10 = 1.6 s -> SF 0.177779; now 5.5/10 -> -0.800576
    # space: t 2.05 -> 0.959636, now 1.0 -> 0.682689; beta(0.5) = 0.5; f_w = exp(-0.1)
    u_safety = 0.5 * (0.177779 + 0.800576)
    u_space = 0.5 * (0.959636 - 0.682689)
    expected = math.exp(-0.1) * (0.5 * u_safety + 0.5 * u_space + 1) - 1
    assert float(gt_payoff(1.0, 0.0, lcv, lkv, 3.0, 0.0, GtParams())) == pytest.approx(expected, abs=1e-5)
    assert expected == pytest.approx(0.18880, abs=1e-4)


@pytest.mark.parametrize("lcv, lkv, t_lc, a_prev", [
    (VehicleState(10.0, 3.5, 12.0), VehicleState(0.0, 0.0, 10.0), 3.0, 0.0),
    (VehicleState(-3.0, 2.1, 9.0), VehicleState(0.0, 0.0, 11.5), 1.8, -1.5),  # alongside, LCV behind
    (VehicleState(2.0, 0.4, 0.3), VehicleState(0.0, 0.0, 0.0), 0.5, 2.0),  # near standstill: no reversing
])
def test_stackelberg_equals_the_game_played_out_by_its_payoffs(lcv, lkv, t_lc, a_prev):
    """stackelberg shares the predictions of both payoffs in one array: its (a*, a_f*) and headway are exactly
    those of the game played out with follower_payoff and gt_payoff, candidate by candidate."""
    p = GtParams()
    a, a_f = np.asarray(p.accels), np.asarray(p.follower_accels)
    resp = a_f[np.argmax(follower_payoff(a_f[None, :], a[:, None], lcv, lkv, t_lc, p), axis=1)]
    u = [float(gt_payoff(a[i], resp[i], lcv, lkv, t_lc, a_prev, p)) for i in range(len(a))]
    best = int(np.argmax(u))
    a_star, af_star, headway = stackelberg(lcv, lkv, t_lc, a_prev, p)
    assert (a_star, af_star) == (a[best], resp[best])
    xl = lcv.x + 0.5 * (lcv.vx + max(lcv.vx + a_star * t_lc, 0.0)) * t_lc
    xk = lkv.x + 0.5 * (lkv.vx + max(lkv.vx + af_star * t_lc, 0.0)) * t_lc
    v_behind = max(lkv.vx + af_star * t_lc, 0.0) if xl >= xk else max(lcv.vx + a_star * t_lc, 0.0)
    assert headway == pytest.approx(max(abs(xl - xk) - 4.5, 0.0) / max(v_behind, 0.1), rel=1e-12)


def _numpy_game(lcv, lkv, t_lc, a_prev, p):
    """The Stackelberg game as numpy computed it before the compiled kernels (the oracle): the headways of every
    candidate pair with 'now' last, the follower's responses, the time gaps and the leader's payoffs."""
    from sim_bridge.core import drivers

    a, a_f = np.append(p.accels, 0.0)[:, None], np.append(p.follower_accels, 0.0)[None, :]
    pred_l, pred_f = np.ones(a.shape), np.ones(a_f.shape)
    pred_l[-1, 0] = pred_f[0, -1] = 0.0
    xl, vl = drivers._predict(lcv.x, lcv.vx, a, pred_l * t_lc)
    xk, vk = drivers._predict(lkv.x, lkv.vx, a_f, pred_f * t_lc)
    ahead = xl >= xk
    h = np.maximum(np.where(ahead, xl - xk, xk - xl) - 4.5, 0.0) / np.maximum(np.where(ahead, vk, vl), 0.1)
    sf = drivers.safety_factor(h, p.sigma_h)
    resp = np.argmax(sf[:-1, :-1] - 0.05 * np.square(np.asarray(p.follower_accels)), axis=1)
    pick = np.append(resp, a_f.shape[1] - 1)
    z = (xl[:, 0] - xk[0, pick]) / np.maximum(vk[0, pick], 0.1) / p.sigma_space
    u = drivers._leader_payoff(drivers.switch_weight(np.asarray(p.accels), a_prev, p.w), xl[:, 0], xk[0, pick],
                               vk[0, pick], sf[:-1][np.arange(len(resp)), resp], sf[-1, -1], p)
    return h, resp, z, u


@pytest.mark.parametrize("params", [GtParams(), GtParams(q=0.8, sigma_h=0.7, sigma_space=1.6, w=0.4),
                                    GtParams(accels=(-2.0, 0.0, 2.0), follower_accels=(-1.0, 1.0))])
def test_gt_kernels_compute_the_numpy_games_numbers_bit_for_bit(params):
    """The compiled Stackelberg kernels give, bit for bit, the numbers of the game as numpy computed it (headways
    with the 'now' row and column, the safety factors' exponents, the follower's responses, the time gaps, the
    leader's payoffs, the decision) over 300 random states: stopped vehicles, equal positions (ties of 'ahead')
    and both signs of the gap included."""
    from scipy.special import ndtr

    from sim_bridge.core import drivers

    rng = np.random.default_rng(11)
    p = params
    k = drivers._kernels()
    a, a_f, effort = drivers._game(tuple(p.accels), tuple(p.follower_accels))
    den = 2 * p.sigma_h * p.sigma_h
    for n in range(300):
        x_lkv = rng.uniform(-5.0, 5.0)
        x_lcv = x_lkv if n % 10 == 0 else rng.uniform(-30.0, 30.0)  # equal positions now and then
        lcv = VehicleState(x_lcv, 3.5 * rng.random(), 0.0 if n % 7 == 0 else rng.uniform(0.0, 30.0))
        lkv = VehicleState(x_lkv, 0.0, 0.0 if n % 5 == 0 else rng.uniform(0.0, 30.0))
        t_lc, a_prev = rng.uniform(0.5, 3.0), rng.choice(a)
        H, RESP, Z, U = _numpy_game(lcv, lkv, t_lc, a_prev, p)
        xl, vl, xk, vk, h, q = k.predict(lcv.x, lcv.vx, lkv.x, lkv.vx, a, a_f, t_lc, 4.5, den)
        assert np.array_equal(h, H) and np.array_equal(q, -np.square(H) / den)
        resp, sf_pred, sf_now, z = k.follow(np.exp(q), effort, xl, xk, vk, p.sigma_space)
        assert np.array_equal(resp, RESP) and np.array_equal(z, Z)
        u = k.leader_payoffs(ndtr(z), sf_pred, sf_now, drivers._switch_weights(tuple(p.accels), a_prev, p.w),
                             drivers._beta(p.q, p.mu_q, p.sigma_q))
        assert np.array_equal(u, U)
        best = int(np.argmax(U))
        assert stackelberg(lcv, lkv, t_lc, a_prev, p) == (a[best], a_f[RESP[best]], H[best, RESP[best]])


def test_gt_lcv_changes_lanes_on_an_empty_road():
    sim = Simulation(ScriptedDriver("lkv"), GtDriver(), initial_conditions(0), ScenarioConfig(), 0)
    sim.vehicles["lkv"].state = VehicleState(-200.0, 0.0, 10.0)  # far behind: no interaction
    assert sim.run() == "completed"
    y = sim.trace.arrays("lcv")["y"]
    assert y.min() > -0.35  # no large overshoot into the next lane


@pytest.mark.parametrize("dx,dy,yaw,hit", [
    (4.5, 0.0, 0.0, True),  # touching end to end counts
    (4.501, 0.0, 0.0, False),
    (0.0, 1.8, 0.0, True),  # touching side by side
    (3.0, 1.0, 0.0, True),
    (3.2, 0.0, math.pi / 2, False),  # rotated 90 degrees: x extent 0.9, gap 0.05
    (3.1, 0.0, math.pi / 2, True),
    (4.40, 0.0, math.pi / 4, True),  # 45 degrees: a corner reaches 2.25 + 3.15 cos 45 = 4.477
    (4.55, 0.0, math.pi / 4, False),
])
def test_collision_separating_axes(dx, dy, yaw, hit):
    a = metrics.footprint(0.0, 0.0, 0.0)
    b = metrics.footprint(dx, dy, yaw)
    assert metrics.overlap(a, b) is hit
    assert metrics.collide(0.0, 0.0, 0.0, dx, dy, yaw) is hit


def test_collision_shortcuts_agree_with_the_separating_axes():
    """collide()'s shortcuts (bounding circles, then the lateral extents with a 1e-6 m margin) give the full
    separating-axis test's answer, also for footprints whose lateral extents just touch or just miss (by less
    than the test's own 1e-9 m tolerance too), either vehicle above, far down the road."""
    rng = np.random.default_rng(3)
    n_hit = n_near = 0
    for _ in range(6000):
        yawa, yawb = rng.uniform(-0.6, 0.6, 2) if rng.random() < 0.7 else (0.0, 0.0)  # straight: side by side
        reach = metrics.lateral_half_extent(yawa) + metrics.lateral_half_extent(yawb)
        xa, ya = rng.uniform(-1e3, 1e3), rng.uniform(-3.0, 6.0)
        dx = rng.uniform(-5.0, 5.0)
        dy = (reach + rng.choice([-1e-5, -1e-7, 0.0, 5e-10, 1e-9, 1.5e-9, 1e-7, 2e-6, 1e-3, rng.uniform(-1.0, 1.0)]))
        dy *= rng.choice([-1.0, 1.0])
        full = metrics.overlap(metrics.footprint(xa, ya, yawa), metrics.footprint(xa + dx, ya + dy, yawb))
        assert metrics.collide(xa, ya, yawa, xa + dx, ya + dy, yawb) is full, (xa, ya, dx, dy, yawa, yawb)
        n_hit += full
        n_near += abs(abs(dy) - reach) < 1e-3
    assert 500 < n_hit < 5000 and n_near > 1500  # both answers, and many cases at the margin


def test_min_distance_prunes_to_the_exhaustive_minimum():
    """min_distance, which skips steps whose bounding boxes are farther apart than the best distance found, gives
    the minimum over every step's footprint distance (to rounding: the bound and the distance round differently)."""
    rng = np.random.default_rng(8)
    for _ in range(200):
        n = 40
        xa, xb = np.cumsum(rng.uniform(0.0, 1.5, n)), rng.uniform(-8.0, 8.0) + np.cumsum(rng.uniform(0.0, 1.5, n))
        ya, yb = rng.uniform(-0.3, 0.3, n), rng.uniform(0.5, 3.8, n)
        yawa, yawb = (rng.uniform(-0.3, 0.3, n) * (rng.random() < 0.5) for _ in range(2))  # straight half the time
        exhaustive = min(metrics.distance(metrics.footprint(xa[i], ya[i], yawa[i]), metrics.footprint(xb[i], yb[i], yawb[i]))
                         for i in range(n))
        assert metrics.min_distance(xa, ya, yawa, xb, yb, yawb) == pytest.approx(exhaustive, rel=1e-12, abs=1e-12)


def test_distance_and_time_to_collision():
    a = metrics.footprint(0.0, 0.0, 0.0)
    assert metrics.distance(a, metrics.footprint(5.5, 0.0, 0.0)) == pytest.approx(1.0)
    assert metrics.distance(a, metrics.footprint(0.0, 3.8, 0.0)) == pytest.approx(2.0)
    assert metrics.distance(a, metrics.footprint(5.5, 3.8, 0.0)) == pytest.approx(math.hypot(1.0, 2.0))
    # 10 m gap (14.5 m centres), closing at 2 m/s -> 5 s; not closing -> inf; other lane -> inf
    assert metrics.time_to_collision(0, 0, 12, 14.5, 0, 10) == pytest.approx(5.0)
    assert metrics.time_to_collision(0, 0, 10, 14.5, 0, 12) == math.inf
    assert metrics.time_to_collision(0, 0, 12, 14.5, 3.5, 10) == math.inf
    xs = np.array([20.0, 8.0, 5.5, 9.0])
    z = np.zeros(4)
    assert metrics.min_distance(z, z, z, xs, z, z) == pytest.approx(1.0)


def test_jerk_of_a_known_profile():
    assert metrics.jerk([0.0, 1.0, 2.0, 2.0, 0.0], 0.05) == pytest.approx([20.0, 20.0, 0.0, -40.0])


def test_wilson_interval():
    lo, hi = metrics.wilson_interval(0, 1000)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.00383, abs=1e-5)
    lo, hi = metrics.wilson_interval(500, 1000)
    assert lo == pytest.approx(0.4691, abs=1e-4) and hi == pytest.approx(0.5309, abs=1e-4)


def test_point_mass_reproduces_eq5_to_machine_precision():
    rng = np.random.default_rng(3)
    dt = 0.5
    lkv, lcv = PointMass(VehicleState(0.0, 0.0, 10.0)), PointMass(VehicleState(3.0, 3.5, 11.0))
    v0 = 10.0
    s = relative_state("lkv", Observation(0, lkv.state, lcv.state, v0, 3.5, 0.0))
    for _ in range(20):
        a_lkv, a_lcv_x, a_lcv_y = rng.uniform(-2, 2, 3)
        lkv.step(a_lkv, 0.0, dt)
        lcv.step(a_lcv_x, a_lcv_y, dt)
        s = np.array(next_state(*s, a_lcv_x, a_lcv_y, a_lkv, a_lkv, dt))
        sim_s = relative_state("lkv", Observation(0, lkv.state, lcv.state, v0, 3.5, 0.0))
        assert np.max(np.abs(sim_s - s)) < 1e-12


def test_single_track_follows_commands_within_limits():
    v = SingleTrack(VehicleState(0.0, 3.5, 12.0), "st")
    states = []
    for k in range(200):  # 10 s at 0.05: accelerate 1 m/s^2 for 2 s, then a lateral manoeuvre to y = 0
        t = k * 0.05
        ay = -0.8 if 2.0 <= t < 3.5 else (0.8 if 3.5 <= t < 5.0 else 0.0)
        states.append(v.step(1.0 if t < 2.0 else 0.0, ay, 0.05))
    assert states[39].vx == pytest.approx(12.0 + 2.0 - 0.2, abs=0.15)  # lagged by tau = 0.2 s
    # the lateral command integrates to a 1.8 m shift (0.8 m/s^2 for 1.5 s each way) and no lateral speed
    assert states[-1].y == pytest.approx(3.5 - 1.8, abs=0.15) and abs(states[-1].vy) < 0.1
    assert abs(v.x[2]) <= v.p.steering.max + 1e-9


def test_leaving_the_road_ends_the_run_off_road():
    """Two 3.5 m lanes centred on y = 0 and 3.5 plus a 1 m shoulder: edges at -2.75 and 6.25 m.  An LCV
    steering left at 1 m/s^2 ends the run at the first step its footprint's left corner passes 6.25 m
    (y = 3.5 + t^2 / 2, its yawed corner reaches 6.25 m at t = 1.8 s); a person holding the steering the same way ends
    the run the same way."""
    from sim_bridge.core.drivers import Command
    from sim_bridge.core.human import HumanDriver, HumanInput
    from sim_bridge.core.scenario import InitialConditions, ScenarioConfig, Simulation, summarize

    class Left:
        role, name = "lcv", "left"

        def reset(self):
            pass

        def decide(self, obs):
            return Command(0.0, 1.0)

    from conftest import ConstantLkv as Keep

    cfg = ScenarioConfig()
    assert cfg.road_edges == (-2.75, 6.25)
    sim = Simulation(Keep(), Left(), InitialConditions(0.0, 12.0, 30.0, 12.0), cfg, 0)
    assert sim.run() == "off_road"
    s = summarize(sim.trace, {})
    assert s["end_reason"] == "off_road" and s["off_road"] == "lcv" and not s["collision"]
    from sim_bridge.core.metrics import footprint

    A = sim.trace.arrays("lcv")
    left = [max(c[1] for c in footprint(A["x"][i], A["y"][i], A["yaw"][i])) for i in (-2, -1)]
    assert left[0] <= 6.25 < left[1]
    assert 1.6 < s["duration"] < 2.0  # the yawed footprint (atan(1.8 / 12) rad) reaches out 0.3 m sooner

    class Person(HumanDriver):
        def decide(self, obs):
            self.feed(HumanInput(obs.t, ux=0.0, uy=1.0))  # holds 'steer left' the whole time
            return super().decide(obs, obs.t)

    sim = Simulation(Keep(), Person("lcv"), InitialConditions(0.0, 12.0, 30.0, 12.0), cfg, 0)
    assert sim.run() == "off_road" and sim.trace.off_road == "lcv"
