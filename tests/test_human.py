"""The person in the loop: the core's HumanDriver (ramps, limits, lane-keeping assist, fallback), the
keyboard's key-hold logic and the joystick mapping, without ROS."""
from __future__ import annotations

import pytest

from sim_bridge.core.drivers import Observation
from sim_bridge.core.human import HumanDriver, HumanInput, HumanParams
from sim_bridge.core.vehicle import VehicleState

W = 3.5


def obs(y: float = W, vy: float = 0.0, vx: float = 12.0) -> Observation:
    return Observation(0.0, VehicleState(0.0, y, vx, vy), VehicleState(-10.0, 0.0, 12.0), 12.0, W, 0.0)


def test_command_ramps_to_the_limit_and_decays_after_release():
    d = HumanDriver("lcv", HumanParams(ramp=8.0))
    d.decide(obs(), 0.0)
    d.feed(HumanInput(0.0, ux=1.0))
    assert d.decide(obs(), 0.25).ax == pytest.approx(2.0)  # 8 m/s^3 x 0.25 s
    assert d.decide(obs(), 1.0).ax == pytest.approx(4.0)  # clipped at ax_max
    d.feed(HumanInput(1.0, ux=None))  # released
    assert d.decide(obs(), 1.25).ax == pytest.approx(2.0)
    assert d.decide(obs(), 2.0).ax == pytest.approx(0.0)  # coasting, not braking
    d.feed(HumanInput(2.0, ux=-0.5))
    assert d.decide(obs(), 4.0).ax == pytest.approx(-2.0)  # half of ax_min = -4


def test_direct_lateral_command_and_the_lane_keeping_assist():
    d = HumanDriver("lcv", HumanParams(lane_kp=1.0, lane_kd=2.0, steering=False))
    d.feed(HumanInput(0.0, uy=-1.0))
    assert d.decide(obs(), 0.0).ay == pytest.approx(-1.5)  # full right
    d.feed(HumanInput(0.1, uy=None))
    # over the lane line (y < W/2): the assist pulls toward the LKV's lane centre y = 0
    assert d.decide(obs(y=1.0, vy=-0.2), 0.2).ay == pytest.approx(-1.0 * 1.0 + 2.0 * 0.2)
    # still in the left lane: back toward y = W
    assert d.decide(obs(y=3.0, vy=0.0), 0.3).ay == pytest.approx(0.5)
    assert HumanDriver("lkv").decide(obs(y=0.4), 0.0).ay == 0.0  # the LKV does not steer


def test_a_steered_car_by_hand():
    """Keys turn the wheel at 0.015 rad/s up to 0.015 rad and it self-centres at 0.03 rad/s; the angle is
    the single-track's lateral acceleration v^2 tan(delta) / L (L = 2.578 m), within +-1.5 m/s^2."""
    import math

    a = lambda v, d: v * v * math.tan(d) / 2.578  # noqa: E731
    d = HumanDriver("lcv")
    d.feed(HumanInput(0.0, uy=-1.0))  # Right held
    assert d.decide(obs(), 0.0).ay == 0.0  # the wheel has not turned yet
    assert d.decide(obs(), 0.5).ay == pytest.approx(a(12.0, -0.0075))
    assert d.decide(obs(), 2.0).ay == pytest.approx(a(12.0, -0.015))  # full lock: -0.84 m/s^2
    d.feed(HumanInput(2.0, uy=None))  # let go: the wheel returns at 0.03 rad/s
    assert d.decide(obs(), 2.25).ay == pytest.approx(a(12.0, -0.0075))
    assert d.decide(obs(y=1.0, vy=-0.3), 2.75).ay == 0.0  # centred; no assist: the car keeps its heading
    assert d.decide(obs(vx=30.0), 2.8).ay == 0.0
    d.feed(HumanInput(3.0, uy=1.0))
    d.decide(obs(vx=30.0), 3.0)
    assert d.decide(obs(vx=30.0), 4.0).ay == pytest.approx(1.5)  # 30 m/s: 5.2 m/s^2 asked, 1.5 allowed
    # with the assist: once the wheel is centred and untouched, it steers to the nearest lane centre
    e = HumanDriver("lcv", HumanParams(lane_assist=True))
    e.feed(HumanInput(0.0, uy=None))
    e.decide(obs(), 0.0)
    assert e.decide(obs(y=1.0, vy=-0.2), 0.1).ay == pytest.approx(-1.0 * 1.0 + 2.0 * 0.2)
    # a stick is the steering angle: half right asks for -0.0075 rad, reached at 0.03 rad/s
    g = HumanDriver("lcv", HumanParams(steer_input="angle"))
    g.feed(HumanInput(0.0, uy=-0.5))
    g.decide(obs(), 0.0)
    assert g.decide(obs(), 0.1).ay == pytest.approx(a(12.0, -0.003))
    assert g.decide(obs(), 1.0).ay == pytest.approx(a(12.0, -0.0075))


def test_a_person_steers_a_lane_change_on_the_single_track_model():
    """In-process, the kinematic single-track car: Right held until the car's centre is 0.5 m into the
    lane change, then let go; the wheel self-centres and the assist settles the car in the LKV's lane.
    Released later (a slower person, up to 0.6 s) it still completes."""
    from conftest import ConstantLkv as Keep

    from sim_bridge.core.scenario import InitialConditions, ScenarioConfig, Simulation

    for delay in (0.0, 0.3, 0.6):
        class Person(HumanDriver):
            t_release = None

            def decide(self, o):
                if self.t_release is None and o.ego.y < W - 0.5:
                    self.t_release = o.t + delay
                held = self.t_release is None or o.t < self.t_release
                self.feed(HumanInput(o.t, uy=-1.0 if held else None))
                return super().decide(o, o.t)

        sim = Simulation(Keep(), Person("lcv", HumanParams(lane_assist=True)), InitialConditions(-60.0, 12.0, 0.0, 12.0),
                         ScenarioConfig(vehicle_model="ks"), 0)
        assert sim.run() == "completed", delay
        assert abs(sim.trace.arrays("lcv")["ay"]).max() <= 1.5 + 1e-6


def test_fallback_after_the_input_timeout_and_back():
    d = HumanDriver("lcv", HumanParams(input_timeout_s=0.5, fallback_decel=1.0, ramp=8.0))
    d.feed(HumanInput(0.0, ux=1.0))
    d.decide(obs(), 0.0)
    assert d.decide(obs(), 0.4).ax > 0 and not d.fallback_reason
    c = d.decide(obs(y=3.2, vy=0.1), 2.0)
    assert d.fallback_reason == "no input for more than 0.5 s"
    assert c.ax == pytest.approx(-1.0)  # gentle deceleration...
    assert c.ay == pytest.approx(-1.0 * (3.2 - W) * 1.0 - 2.0 * 0.1)  # ...holding the lane
    assert d.decide(obs(vx=0.05), 2.1).ax == pytest.approx(0.0)  # stopped: no reversing
    d.feed(HumanInput(2.2, ux=0.0))
    d.decide(obs(), 2.2)
    assert d.fallback_reason == ""


def test_device_lost_and_deadman_fall_back_at_once():
    d = HumanDriver("lkv")
    d.feed(HumanInput(0.0, ux=1.0))
    d.decide(obs(), 0.0)
    d.lost("terminal closed")
    assert d.decide(obs(), 0.05).ax == pytest.approx(-0.4)  # ramps down (8 m/s^3), no jerk spike
    assert d.decide(obs(), 1.0).ax == pytest.approx(-1.0) and d.fallback_reason == "terminal closed"
    d = HumanDriver("lkv")
    d.decide(obs(), 0.0)
    d.deadman_released = True
    assert d.decide(obs(), 1.0).ax == pytest.approx(-1.0) and "dead-man" in d.fallback_reason


def test_keyboard_key_hold_and_escape_sequences():
    pytest.importorskip("rclpy")
    from lane_change_sim.teleop_keyboard import KeyState, split_keys

    assert split_keys("ww\x1b[Ad ") == ["w", "w", "\x1b[A", "d", " "]
    k = KeyState(hold_s=0.6)
    k.press("w", 0.0)
    k.press("\x1b[C", 0.1)  # right arrow
    assert (k.input(0.5).ux, k.input(0.5).uy) == (1.0, -1.0)
    assert k.input(0.65).ux is None and k.input(0.65).uy == -1.0  # w released first
    k.press(" ", 0.66)
    assert k.input(0.67).ux is None


def test_joystick_mapping_deadzone_and_enable(tmp_path):
    pytest.importorskip("rclpy")
    from sensor_msgs.msg import Joy

    from lane_change_sim.teleop_joystick import Mapping, default_mapping

    m = Mapping.load(default_mapping())
    assert (m.throttle_axis, m.steer_axis, m.enable_button, m.deadzone) == (1, 0, 4, 0.1)
    joy = Joy(axes=[0.05, 0.55, 0.0], buttons=[0, 0, 0, 0, 1])
    assert m.axis(joy, 0, 1.0) == 0.0  # inside the dead-zone
    assert m.axis(joy, 1, 1.0) == pytest.approx((0.55 - 0.1) / 0.9)  # rescaled beyond it
    assert m.enabled(joy) and not m.enabled(Joy(axes=[0.0, 0.0], buttons=[1, 0, 0, 0, 0]))
    bad = tmp_path / "bad.yaml"
    bad.write_text("throttle: {scale: 1}\nsteer: {axis: 0}\n")
    with pytest.raises(ValueError, match="bad.yaml: field 'axis'"):
        Mapping.load(bad)
