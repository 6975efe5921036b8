"""teleop_keyboard: drive one vehicle from a terminal (``--ros-args -r __ns:=/lcv`` or ``/lkv``).

Keys: ``w`` / Up accelerate, ``s`` / Down brake, space coast, ``a`` / Left and ``d`` / Right steer
(LCV: a held key turns the steering wheel; let go, it returns to the centre), ``q`` stop driving (the
fallback takes over until the run ends).  A terminal reports key presses, not releases: a key counts as
held while its presses (the terminal's key repeat) keep coming, and as released ``hold_s`` after the
last one; the command then decays to zero (coast) and, with the wheel centred, the lane-keeping assist
(``lane_assist``, on by default for the keyboard) holds the lane.  The screen shows speed, the
commands, the steering angle, the lateral position in the lane and the distance to the road edge, the
gap to the other vehicle, the run status and a help line.
The terminal is put back as it was on exit, on Ctrl-C, on SIGTERM/SIGHUP and on a crash; a closed
terminal makes the vehicle fall back to decelerating gently in its lane.
"""
from __future__ import annotations

import atexit
import errno
import math
import os
import select
import signal
import sys
import termios
import time
import tty
from typing import Any, Callable, TypeVar

from sim_bridge.core.human import HumanInput

from .common import StartupError, declare, run
from .teleop import TeleopNode

KEYS = {"w": ("x", 1.0), "\x1b[A": ("x", 1.0), "s": ("x", -1.0), "\x1b[B": ("x", -1.0),
        "a": ("y", 1.0), "\x1b[D": ("y", 1.0), "d": ("y", -1.0), "\x1b[C": ("y", -1.0)}
T = TypeVar("T")
HELP = "w/Up accelerate  s/Down brake  space coast  a/Left d/Right steer (LCV)  q stop driving"


def retry_interrupted(call: Callable[..., T], *args: Any) -> T:
    """``call(*args)``, again while a signal interrupts it: termios raises termios.error EINTR instead of
    retrying as os and select do (PEP 475)."""
    for _ in range(100):
        try:
            return call(*args)
        except termios.error as exc:
            if exc.args[0] != errno.EINTR:
                raise
    return call(*args)


def split_keys(data: str) -> list[str]:
    """Key presses in a chunk read from the terminal: characters and the arrow keys' escape sequences."""
    keys, i = [], 0
    while i < len(data):
        if data.startswith("\x1b[", i) and i + 2 < len(data):
            keys.append(data[i:i + 3])
            i += 3
        else:
            keys.append(data[i])
            i += 1
    return keys


class KeyState:
    """Which keys are held, from presses alone: held until ``hold_s`` after the last press."""

    def __init__(self, hold_s: float) -> None:
        self.hold_s = hold_s
        self.last: dict[str, tuple[float, float]] = {}  # axis -> (value, time of the last press)

    def press(self, key: str, t: float) -> None:
        if key == " ":
            self.last.pop("x", None)
        elif key in KEYS:
            axis, value = KEYS[key]
            self.last[axis] = (value, t)

    def input(self, t: float) -> HumanInput:
        held = {a: v for a, (v, t0) in self.last.items() if t - t0 <= self.hold_s}
        return HumanInput(t, held.get("x"), held.get("y"))


class TeleopKeyboard(TeleopNode):
    device = "keyboard"

    def __init__(self) -> None:
        super().__init__("teleop_keyboard")
        self.keys = KeyState(declare(self, "hold_s", 0.6, "a key counts as held this long after its last press "
                                     "(longer than the terminal's key-repeat delay), s", 0.05, 5.0))
        self.fd = sys.stdin.fileno()
        if not os.isatty(self.fd):
            raise StartupError(f"{self.get_fully_qualified_name()}: stdin is not a terminal; run teleop_keyboard in "
                               "a terminal (or use teleop_joystick)")
        if os.tcgetpgrp(self.fd) != os.getpgrp():
            # a background process group (started with &, or under `timeout` without --foreground): the
            # terminal would stop it (SIGTTIN / SIGTTOU) at its first read or mode change
            raise StartupError(f"{self.get_fully_qualified_name()}: not in the terminal's foreground process group, "
                               "so the terminal would stop it at its first key read; run it in the foreground (not "
                               "with &; under timeout use `timeout --foreground`)")
        self.saved = retry_interrupted(termios.tcgetattr, self.fd)
        atexit.register(self.restore)
        signal.signal(signal.SIGHUP, self._on_hangup)
        retry_interrupted(tty.setcbreak, self.fd)
        self.out = sys.stdout
        self.quit_asked = False
        self.create_timer(0.02, self.poll_input)
        self.create_timer(0.1, self.draw)
        self.out.write("\x1b[?25l\x1b[2J")

    def restore(self) -> None:
        """Put the terminal back (idempotent)."""
        if self.saved is not None:
            try:
                retry_interrupted(termios.tcsetattr, self.fd, termios.TCSADRAIN, self.saved)
                self.out.write("\x1b[?25h\n")
                self.out.flush()
            except (termios.error, OSError, ValueError):
                pass
            self.saved = None

    def _on_hangup(self, *_) -> None:
        self.human.lost("terminal closed")
        self.saved = None  # nothing to restore on a terminal that is gone

    def poll_input(self) -> None:
        if self.human.device_lost:
            return
        try:
            ready, _, _ = select.select([self.fd], [], [], 0)
            data = os.read(self.fd, 256).decode(errors="replace") if ready else None
        except OSError:
            data = ""
        if data == "":
            self.human.lost("terminal closed")
            return
        now = time.monotonic()
        for key in split_keys(data or ""):
            if key == "q":
                self.quit_asked = True
                self.human.lost("the driver quit (q)")
            self.keys.press(key, now)
            if data:
                self.human.feed(self.keys.input(now))
        if not data:
            self.human.input = self.keys.input(now)  # releases: held keys time out

    def draw(self) -> None:
        if self.saved is None:
            return
        ego, other = self.state(self.role), self.state(self.other)
        lines = [f"lane_change_sim teleop_keyboard: you drive the {self.role.upper()}   t = {self.t_sim:6.2f} s"]
        if ego is not None:
            lines.append(f"speed {math.hypot(ego.vx, ego.vy) * 3.6:6.1f} km/h   command a_X {self.cmd.ax:+5.2f} m/s2"
                         + (f"   a_Y {self.cmd.ay:+5.2f} m/s2   steering {math.degrees(self.human.steer):+5.2f} deg"
                            if self.role == "lcv" else "")
                         + f"   y {ego.y:+5.2f} m")
            w = float(self.initial["lane_width"]) if self.initial else 3.5
            shoulder = float(self.initial.get("shoulder", 1.0)) if self.initial else 1.0
            lane = max(0, min(1, round(ego.y / w)))
            lo, hi = -w / 2 - shoulder, 1.5 * w + shoulder
            lines.append(f"lane {'LKV lane (right)' if lane == 0 else 'left lane'}: {ego.y - lane * w:+5.2f} m from its "
                         f"centre (+ left)   road edge {min(ego.y - lo, hi - ego.y) - 0.9:5.2f} m away")
        if ego is not None and other is not None:
            gap = other.x - ego.x
            lines.append(f"gap to the {self.other.upper()}: {abs(gap):5.1f} m {'ahead' if gap > 0 else 'behind'}"
                         f"   (its speed {other.vx * 3.6:5.1f} km/h)")
        lines.append(f"run: {self.run_state} {self.run_message}")
        if self.human.fallback_reason:
            lines.append(f"FALLBACK (decelerating, holding the lane): {self.human.fallback_reason}")
        lines.append(HELP)
        self.out.write("\x1b[H" + "".join(f"{ln}\x1b[K\r\n" for ln in lines) + "\x1b[J")
        self.out.flush()

    def destroy_node(self) -> None:
        self.restore()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run(TeleopKeyboard, argv)


if __name__ == "__main__":
    raise SystemExit(main())
