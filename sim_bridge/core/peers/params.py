"""What every peer shares: its name's ``@key=value`` parameters, the missing-library error, the lane geometry
it is put in, and the command it returns (the velocity change its library made over one decision)."""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from types import ModuleType

from ..drivers import Command, Observation


class PeerUnavailable(RuntimeError):
    """A peer's library is not installed (the peers are optional extras)."""


def parse_params(name: str) -> tuple[str, dict[str, str]]:
    """``sumo:lc2013@tau=1.2@sigma=0`` -> ("sumo:lc2013", {"tau": "1.2", "sigma": "0"}); each key once."""
    base, *items = name.split("@")
    params: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key or not value:
            raise ValueError(f"driver {name!r}: parameter {item!r} is not key=value")
        if key in params:
            raise ValueError(f"driver {name!r}: parameter {key!r} is given twice")
        params[key] = value
    return base.lower(), params


def library(module: str, package: str, driver: str) -> ModuleType:
    """Import a peer's library, or one line naming the pip package to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise PeerUnavailable(f"the {driver} driver needs {package}: pip install {package} "
                              f"(or pip install 'lane-change-sim[peers]')") from None


@dataclass(frozen=True)
class Lanes:
    """The two lanes of a run in this simulator's frame: the target lane (the LKV's) and the origin lane (the
    LCV's, to its left or right), numbered from the right as SUMO and HighwayEnv do."""

    right_y: float  # centre of the right-hand lane (index 0)
    width: float
    target: int  # index of the target lane

    @classmethod
    def of(cls, role: str, obs: Observation) -> "Lanes":
        lcv_y = obs.ego.y if role == "lcv" else obs.other.y
        left = lcv_y >= obs.target_y  # the LCV starts to the left of its target lane (Table I) or to its right
        return cls(obs.target_y if left else obs.target_y - obs.lane_width, obs.lane_width, 0 if left else 1)

    def index(self, y: float) -> int:
        """The lane a lateral position is in (0 or 1; beyond the two lanes, the nearer one)."""
        return min(max(int(math.floor((y - self.right_y) / self.width + 0.5)), 0), 1)

    def centre(self, index: int) -> float:
        return self.right_y + index * self.width


def command(obs: Observation, vx: float, vy: float, dt: float) -> Command:
    """The constant command that brings the ego from its velocity now to (vx, vy) in ``dt``."""
    return Command((vx - obs.ego.vx) / dt, (vy - obs.ego.vy) / dt)
