"""The tracker between the noisy sensor and the planner: Kalman numbers worked by hand, its steady state
against scipy's Riccati solver, its consistency on a constant-velocity target, and what it does to
SDP/SDP under harsh conditions."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from sim_bridge.core.scenario import ScenarioConfig, Sensor
from sim_bridge.core.tracker import AxisFilter, Tracker, TrackerSpec
from sim_bridge.core.vehicle import VehicleState


def test_first_two_updates_by_hand():
    f = AxisFilter(q=0.0, sigma_p=0.5, sigma_v=0.5)
    assert list(f.step(10.0, 2.0, 0.1)) == [10.0, 2.0]
    assert f.P == pytest.approx(np.diag([0.25, 0.25]))
    # q = 0: predicted P = F R F' = [[0.25 + 0.01 * 0.25, 0.025], [0.025, 0.25]]; the update adds the
    # information of R: P2 = (P_pred^-1 + R^-1)^-1
    x = f.step(10.3, 2.2, 0.1)
    P_pred = np.array([[0.2525, 0.025], [0.025, 0.25]])
    P2 = np.linalg.inv(np.linalg.inv(P_pred) + np.linalg.inv(np.diag([0.25, 0.25])))
    assert f.P == pytest.approx(P2, rel=1e-12)
    # the estimate: the information-weighted mean of the prediction (10.2, 2.0) and the measurement
    x_pred = np.array([10.2, 2.0])
    expect = P2 @ (np.linalg.inv(P_pred) @ x_pred + np.linalg.inv(np.diag([0.25, 0.25])) @ np.array([10.3, 2.2]))
    assert x == pytest.approx(expect, rel=1e-12)


def test_covariance_shrinks_to_the_riccati_steady_state():
    q, dt, sp, sv = 0.1, 0.1, 0.5, 0.5
    f = AxisFilter(q, sp, sv)
    traces = []
    for k in range(400):
        f.step(k * dt * 10.0, 10.0, dt)
        traces.append(np.trace(f.P))
    assert all(b <= a + 1e-12 for a, b in zip(traces, traces[1:]))  # monotone from P = R
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    R = np.diag([sp**2, sv**2])
    P_pred = solve_discrete_are(F.T, np.eye(2), Q, R)  # the predicted covariance's fixed point
    P_inf = P_pred - P_pred @ np.linalg.inv(P_pred + R) @ P_pred
    assert f.P == pytest.approx(P_inf, rel=1e-6)
    assert f.P[1, 1] < 0.25 * sv**2  # the velocity is known to better than half the sensor's sigma


def test_estimate_error_matches_its_covariance():
    """A target that moves as the filter's model says (white-noise acceleration of density q): the error
    of the estimate has exactly the filter's covariance; on a constant-velocity target it is smaller (the
    model allows manoeuvres that do not happen); both beat the raw measurement."""
    rng = np.random.default_rng(5)
    n = np.array([0.5, 0.2, 0.5, 0.2])
    spec, dt = TrackerSpec(), 0.1
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Qx, Qy = (q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) for q in (spec.q_x, spec.q_y))
    errs = {"model": [], "constant": []}
    for kind in errs:
        for run in range(60):
            tr = Tracker(spec, *n)
            sx, sy = np.array([5.0, 12.0]), np.array([3.5, -0.1])
            for k in range(200):
                truth = np.array([sx[0], sy[0], sx[1], sy[1]])
                est = np.array(tr.step(*(truth + rng.normal(0, 1, 4) * n), dt))
                if k >= 100:
                    errs[kind].append(est - truth)
                sx, sy = F @ sx, F @ sy
                if kind == "model":
                    sx = sx + rng.multivariate_normal([0, 0], Qx)
                    sy = sy + rng.multivariate_normal([0, 0], Qy)
    sd = np.sqrt(np.diag(tr.covariance()))
    rms = {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in errs.items()}
    assert rms["model"] == pytest.approx(sd, rel=0.12)
    assert np.all(rms["constant"] < sd) and np.all(rms["model"] < 0.6 * n)


def test_sensor_uses_the_tracker_in_harsh_runs_only():
    s = VehicleState(10.0, 3.5, 12.0, 0.0)
    assert Sensor(1, "lkv", ScenarioConfig()).observe(s) is s
    harsh, raw = Sensor(1, "lkv", ScenarioConfig(condition="harsh")), Sensor(1, "lkv", ScenarioConfig(condition="harsh", tracker=False))
    a, b = harsh.observe(s), raw.observe(s)
    assert (a.x, a.vx) == (b.x, b.vx)  # the first estimate is the first measurement
    for _ in range(50):
        a, b = harsh.observe(s), raw.observe(s)
    assert harsh.covariance()[0, 0] < raw.covariance()[0, 0] == 0.25


@pytest.mark.slow
def test_harsh_sdp_sdp_with_the_tracker():
    from sim_bridge.evaluation.batch import aggregate, run_batch

    def row(cfg, cond):
        return aggregate("sdp", "sdp", cond, run_batch([("sdp", "sdp")], [cond], 300, 0, cfg, progress=False)["sdp", "sdp", cond])

    nominal = row(ScenarioConfig(), "nominal")
    tracked = row(ScenarioConfig(), "harsh")
    raw = row(ScenarioConfig(tracker=False), "harsh")
    assert tracked["collisions"] == raw["collisions"] == 0
    for role in ("lkv", "lcv"):
        assert tracked[f"{role}_jerk_rms"] < 0.6 * raw[f"{role}_jerk_rms"]
    assert tracked["lkv_jerk_rms"] < 1.5 * nominal["lkv_jerk_rms"]
