"""teleop_joystick: drive one vehicle from a gamepad, through sensor_msgs/Joy on ``/joy``.

``/joy`` comes from the standard ROS ``joy`` driver (``ros2 run joy joy_node``) or, where that is not
installed, from this package's ``joy_publisher``.  The mapping (axes, scales, dead-zone, the enable
button) is a YAML file, ``mapping`` (default ``config/gamepad.yaml``: Xbox-style pads).  Commands follow
the stick only while the enable (dead-man) button is held; released, or with no Joy message for
``input_timeout_s`` (0.5 s; the joy driver repeats its state at 20 Hz), the vehicle falls back to
decelerating gently in its lane, and ``driver_status`` and the run status say so.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import yaml
from sensor_msgs.msg import Joy

from sim_bridge.core.human import HumanInput

from .common import StartupError, declare, run
from .teleop import TeleopNode



def default_mapping() -> Path:
    """config/gamepad.yaml: from the installed package's share folder (colcon), else the source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        share = Path(get_package_share_directory("lane_change_sim")) / "config" / "gamepad.yaml"
        if share.is_file():
            return share
    except (ImportError, OSError, PackageNotFoundError):  # no ament index (the pip install)
        pass
    return Path(__file__).resolve().parent.parent / "config" / "gamepad.yaml"


@dataclass(frozen=True)
class Mapping:
    throttle_axis: int = 1
    throttle_scale: float = 1.0
    steer_axis: int = 0
    steer_scale: float = 1.0
    deadzone: float = 0.1
    enable_button: int = 4  # -1: no dead-man button

    @classmethod
    def load(cls, path: str | Path) -> "Mapping":
        try:
            d = yaml.safe_load(Path(path).read_text()) or {}
            m = cls(int(d["throttle"]["axis"]), float(d["throttle"].get("scale", 1.0)), int(d["steer"]["axis"]),
                    float(d["steer"].get("scale", 1.0)), float(d.get("deadzone", 0.1)), int(d.get("enable_button", -1)))
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f"{path}: {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: field {exc} missing or not a number (need throttle.axis, steer.axis)") from None
        if not 0.0 <= m.deadzone < 1.0:
            raise ValueError(f"{path}: field deadzone is {m.deadzone}, expected 0 <= deadzone < 1")
        return m

    def axis(self, joy: Joy, index: int, scale: float) -> float:
        v = joy.axes[index] * scale if 0 <= index < len(joy.axes) else 0.0
        if abs(v) < self.deadzone:
            return 0.0
        return max(-1.0, min(1.0, (abs(v) - self.deadzone) / (1.0 - self.deadzone) * (1 if v > 0 else -1)))

    def enabled(self, joy: Joy) -> bool:
        return self.enable_button < 0 or (self.enable_button < len(joy.buttons) and joy.buttons[self.enable_button] == 1)


class TeleopJoystick(TeleopNode):
    device = "joystick"
    default_timeout = 0.5
    steer_input = "angle"  # the stick is the steering wheel: its axis is the steering angle
    default_lane_assist = False

    def __init__(self) -> None:
        super().__init__("teleop_joystick")
        path = declare(self, "mapping", str(default_mapping()), "YAML file mapping Joy axes and buttons to commands")
        try:
            self.mapping = Mapping.load(path)
        except ValueError as exc:
            raise StartupError(f"{self.get_fully_qualified_name()}: parameter 'mapping': {exc}") from None
        self.create_subscription(Joy, "/joy", self._on_joy, 10)

    def _on_joy(self, joy: Joy) -> None:
        now = time.monotonic()
        m = self.mapping
        self.human.deadman_released = not m.enabled(joy)
        ux = m.axis(joy, m.throttle_axis, m.throttle_scale)
        uy = m.axis(joy, m.steer_axis, m.steer_scale)
        # a centred stick is "no input" on that axis: coast, and the wheel is centred (the optional
        # lane-keeping assist steers then)
        self.human.feed(HumanInput(now, ux if ux != 0.0 else None, uy if uy != 0.0 else None))


def main(argv: list[str] | None = None) -> int:
    return run(TeleopJoystick, argv)


if __name__ == "__main__":
    raise SystemExit(main())
