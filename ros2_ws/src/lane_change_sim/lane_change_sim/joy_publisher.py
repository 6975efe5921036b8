"""joy_publisher: a gamepad as sensor_msgs/Joy on ``/joy``, for machines without the ROS ``joy`` driver.

Reads the gamepad through pygame (SDL, no window: ``SDL_VIDEODRIVER=dummy``) and publishes its state
at ``rate`` Hz with the ROS ``joy`` driver's conventions: axes in [-1, 1] with up and left positive,
buttons 0/1.  With no gamepad at start it refuses to start (exit 2, saying so), unless
``wait_for_gamepad`` is true; it stops publishing when the gamepad is unplugged (the teleop node then falls
back after its input timeout) and goes on when it is plugged in again.
"""
from __future__ import annotations

import os

from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Joy

from .common import StartupError, declare, run

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def joy_message(axes: list[float], buttons: list[int], stamp) -> Joy:
    """The ROS joy driver's convention: SDL reports down/right positive, Joy has up/left positive."""
    m = Joy()
    m.header.stamp = stamp
    m.header.frame_id = "joy"
    m.axes = [max(-1.0, min(1.0, -a)) for a in axes]
    m.buttons = [int(b) for b in buttons]
    return m


class JoyPublisher(Node):
    def __init__(self) -> None:
        super().__init__("joy_publisher")
        self.index = declare(self, "device", 0, "gamepad index (0 = the first one SDL finds)", 0, 15)
        rate = declare(self, "rate", 20.0, "publishing rate, Hz", 1.0, 200.0)
        wait = declare(self, "wait_for_gamepad", False, "with no gamepad at start, wait for one (else refuse to start)")
        try:
            import pygame
        except ImportError:
            raise StartupError("joy_publisher needs pygame (pip install pygame-ce, or pygame)") from None
        self.pg = pygame
        pygame.display.init()
        pygame.joystick.init()
        self.stick = None
        self.exit_code = None
        self.pub = self.create_publisher(Joy, "/joy", 10)
        steady = RclClock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0 / rate, self._tick, clock=steady)
        self.create_timer(1.0, self._connect, clock=steady)
        self._connect()
        if self.stick is None and not wait:
            raise StartupError(f"no gamepad {self.index} found (SDL sees {pygame.joystick.get_count()}): plug one in "
                               "and start again, drive with --input keyboard, or set wait_for_gamepad:=true")

    def _connect(self) -> None:
        if self.stick is not None:
            return
        self.pg.joystick.quit()
        self.pg.joystick.init()
        if self.pg.joystick.get_count() > self.index:
            self.stick = self.pg.joystick.Joystick(self.index)
            self.get_logger().info(f"gamepad {self.index}: {self.stick.get_name()}")
        else:
            self.get_logger().info(f"no gamepad {self.index} yet (found {self.pg.joystick.get_count()}); waiting",
                                   throttle_duration_sec=10.0)

    def _tick(self) -> None:
        for e in self.pg.event.get():
            if e.type == self.pg.JOYDEVICEREMOVED and self.stick is not None:
                self.get_logger().warning("gamepad unplugged")
                self.stick = None
        if self.stick is None:
            return
        s = self.stick
        axes = [s.get_axis(i) for i in range(s.get_numaxes())]
        buttons = [s.get_button(i) for i in range(s.get_numbuttons())]
        self.pub.publish(joy_message(axes, buttons, self.get_clock().now().to_msg()))



def main(argv: list[str] | None = None) -> int:
    return run(JoyPublisher, argv)


if __name__ == "__main__":
    raise SystemExit(main())
