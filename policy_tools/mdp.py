"""The cooperative interaction MDP of the paper (eq. 3-7 and 11-12).

State (eq. 3-4), the same order everywhere in the project::

    s = [X_rel, Y_rel, vX_rel, vY_rel, v_intention]
    X_rel = X_LCV - X_LKV,  Y_rel = Y_LCV - Y_LKV,  vX_rel = vX_LCV - vX_LKV,
    vY_rel = vY_LCV (the LKV keeps its lane),  v_intention = vX_ego - v0_ego.

Actions: the LKV chooses a_X; the LCV chooses (a_X, a_Y).  The opponent's accelerations w are the
random input, drawn from the transition probability model (TPM) of eq. 1.

Sign convention for Y: the simulator puts the LCV on the +Y side of the LKV (Y_rel = lane width at the
start, 0 once it is in the LKV's lane).  Lane changes in driving data that go the other way are mirrored
when TPM samples are made, so the MDP only sees the LCV approaching from +Y.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .grid import Axis
from .values import Range, number

ROLES = ("lkv", "lcv")
STATE_NAMES = ("x_rel", "y_rel", "vx_rel", "vy_rel", "v_int")

LKV_WEIGHTS = ("alpha_safe_x", "alpha_safe_y", "alpha_comf", "alpha_int", "alpha_agg")
LCV_WEIGHTS = ("beta_safe_x", "beta_safe_y", "beta_comf_x", "beta_comf_y", "beta_int", "beta_lc", "beta_agg")


#: the weights' ranges (by the part of the name after alpha_ / beta_): a safety weight must be > 0 (it sits
#: under the square root of eq. 6 / 11), comfort, intention and lane-change weights >= 0 (a negative one
#: would reward jerk or speeding), the character weight of either sign; all at most 1e6, so that no stage
#: cost overflows and policy iteration stays well conditioned
WEIGHT_RANGES = {"safe_x": Range(0.0, 1e6, lo_open=True), "safe_y": Range(0.0, 1e6, lo_open=True),
                 "comf": Range(0.0, 1e6), "comf_x": Range(0.0, 1e6), "comf_y": Range(0.0, 1e6), "int": Range(0.0, 1e6),
                 "lc": Range(0.0, 1e6), "agg": Range(-1e6, 1e6)}
#: the config's ``solver:`` options and their ranges (policy_tools.solver)
SOLVER_OPTIONS = {"eval_rtol": Range(0.0, 0.1, lo_open=True), "inexact_factor": Range(0.0, 1.0, lo_open=True),
                  "init_eval_rtol": Range(0.0, 1.0, lo_open=True), "tie_tol": Range(0.0, 1.0),
                  "max_iter": Range(1, 100_000, integer=True), "eval_maxiter": Range(1, 1_000_000, integer=True)}


class ConfigError(ValueError):
    """An MDP configuration with a missing, unknown or out-of-range field."""


class SolveError(RuntimeError):
    """A solve that cannot go on (its numbers stopped being finite): it stops and says why."""


@dataclass(frozen=True)
class MDPConfig:
    """Everything that defines one role's MDP (the opponent outcomes come from its TPM)."""

    role: str
    dt: float
    gamma: float
    state_axes: tuple[Axis, ...]
    ax: Axis
    ay: Axis
    weights: dict[str, float]
    safety_eps: float = 0.05
    name: str = ""
    solver: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(a.n for a in self.state_axes)

    @property
    def n_states(self) -> int:
        return math.prod(self.shape)

    @property
    def action_values(self) -> np.ndarray:
        """(n_actions, k) table: k = 1 (a_X) for the LKV, 2 (a_X, a_Y) for the LCV; a_X varies slowest."""
        ax, ay = self.ax.values, self.ay.values
        if self.role == "lkv":
            return ax[:, None].copy()
        return np.stack(np.meshgrid(ax, ay, indexing="ij"), axis=-1).reshape(-1, 2)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "role": self.role,
            "dt": self.dt,
            "gamma": self.gamma,
            "grid": {a.name: a.to_list() for a in self.state_axes},
            "actions": {"ax": self.ax.to_list(), "ay": self.ay.to_list()} if self.role == "lcv"
            else {"ax": self.ax.to_list()},
            "weights": dict(self.weights),
            "safety_eps": self.safety_eps,
            "solver": dict(self.solver),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "<config>") -> "MDPConfig":
        """Every field checked (kind, finiteness, range) before anything is solved, the message naming
        ``source`` (the file) and the field."""
        def need(key: str, where: dict[str, Any] = d, prefix: str = "") -> Any:
            if not isinstance(where, dict):
                raise ConfigError(f"{source}: field '{prefix.rstrip('.')}' must be a mapping, got {where!r}")
            if key not in where:
                raise ConfigError(f"{source}: missing field '{prefix}{key}'")
            return where[key]

        def num(value: Any, field: str, rng: Range) -> float:
            try:
                return number(value, f"field '{field}'", rng, source)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None

        known = {"name", "role", "dt", "gamma", "grid", "actions", "weights", "safety_eps", "solver"}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"{source}: unknown field(s) {sorted(unknown)}")
        role = need("role")
        if role not in ROLES:
            raise ConfigError(f"{source}: field 'role' must be one of {ROLES}, got {role!r}")
        dt = num(need("dt"), "dt", Range(0.0, 2.0, lo_open=True))
        gamma = num(need("gamma"), "gamma", Range(0.0, 1.0, lo_open=True, hi_open=True))
        grid = need("grid")
        acts = need("actions")
        if role == "lcv" and isinstance(acts, dict) and "ay" not in acts:
            raise ConfigError(f"{source}: missing field 'actions.ay' (the LCV chooses a_Y)")
        try:
            axes = tuple(Axis.from_spec(n, need(n, grid, "grid.")) for n in STATE_NAMES)
            ax = Axis.from_spec("ax", need("ax", acts, "actions."))
            ay = Axis.from_spec("ay", acts["ay"]) if role == "lcv" else Axis("ay", 0.0, 0.0, 1)
        except ValueError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{source}: {exc}") from None
        names = LKV_WEIGHTS if role == "lkv" else LCV_WEIGHTS
        weights_in = need("weights")
        if not isinstance(weights_in, dict):
            raise ConfigError(f"{source}: field 'weights' must be a mapping, got {weights_in!r}")
        extra = set(weights_in) - set(names)
        if extra:
            raise ConfigError(f"{source}: unknown weight(s) {sorted(extra)} for role {role} (expected {names})")
        weights = {n: num(need(n, weights_in, "weights."), f"weights.{n}", WEIGHT_RANGES[n[n.index("_") + 1:]])
                   for n in names}
        eps = num(d.get("safety_eps", 0.05), "safety_eps", Range(0.0, 1e6, lo_open=True))
        solver = d.get("solver") or {}
        if not isinstance(solver, dict):
            raise ConfigError(f"{source}: field 'solver' must be a mapping, got {solver!r}")
        bad = set(solver) - set(SOLVER_OPTIONS)
        if bad:
            raise ConfigError(f"{source}: unknown solver option(s) {sorted(bad)} (expected {sorted(SOLVER_OPTIONS)})")
        solver = {k: num(v, f"solver.{k}", SOLVER_OPTIONS[k]) for k, v in solver.items()}
        return cls(role, dt, gamma, axes, ax, ay, weights, eps, str(d.get("name", "")), solver)

    @classmethod
    def load(cls, path: str | Path) -> "MDPConfig":
        path = Path(path)
        try:
            d = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such MDP config file") from None
        except IsADirectoryError:
            raise ConfigError(f"{path}: is a folder, not an MDP config file") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not a text file (an MDP config is YAML)") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(d, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        return cls.from_dict(d, str(path))

    def with_weights(self, **changes: float) -> "MDPConfig":
        """A copy with some weights changed (e.g. the driver character alpha_agg / beta_agg)."""
        d = self.to_dict()
        d["weights"].update(changes)
        return MDPConfig.from_dict(d, f"{self.name}+{changes}")


def next_state(
    x_rel, y_rel, vx_rel, vy_rel, v_int, a_lcv_x, a_lcv_y, a_lkv_x, a_ego_x, dt: float
) -> tuple[np.ndarray, ...]:
    """Eq. (5): the next relative state after one step of constant accelerations.

    ``a_ego_x`` is the deciding vehicle's own a_X (it drives v_intention).  Works elementwise on
    broadcastable arrays and on floats.
    """
    return (
        x_rel + vx_rel * dt,
        y_rel + vy_rel * dt,
        vx_rel + (a_lcv_x - a_lkv_x) * dt,
        vy_rel + a_lcv_y * dt,
        v_int + a_ego_x * dt,
    )


def safety_cost(cfg: MDPConfig, x_rel, y_rel):
    """Eq. (7)/(12) safety term 1 / sqrt(a_X X^2 + a_Y Y^2), kept finite by ``safety_eps`` (m^2)."""
    w = cfg.weights
    kx, ky = (w["alpha_safe_x"], w["alpha_safe_y"]) if cfg.role == "lkv" else (w["beta_safe_x"], w["beta_safe_y"])
    return 1.0 / np.sqrt(kx * np.square(x_rel) + ky * np.square(y_rel) + cfg.safety_eps)


def state_cost(cfg: MDPConfig, x_rel, y_rel, v_int):
    """The part of g (eq. 6/11) that depends on the state only: safety, intention and character."""
    w = cfg.weights
    g = safety_cost(cfg, x_rel, y_rel)
    if cfg.role == "lkv":
        return g + w["alpha_int"] * np.square(v_int) + w["alpha_agg"] * x_rel
    return g + w["beta_int"] * np.square(v_int) + w["beta_lc"] * np.square(y_rel) + w["beta_agg"] * (-x_rel)


def action_cost(cfg: MDPConfig, ax, ay=0.0):
    """The comfort term of g (eq. 7/12), which depends on the action only."""
    w = cfg.weights
    if cfg.role == "lkv":
        return w["alpha_comf"] * np.square(ax)
    return w["beta_comf_x"] * np.square(ax) + w["beta_comf_y"] * np.square(ay)


def stage_cost(cfg: MDPConfig, x_rel, y_rel, v_int, ax, ay=0.0):
    """Total stage cost g(s, a) of eq. (6) for the LKV or eq. (11) for the LCV."""
    return state_cost(cfg, x_rel, y_rel, v_int) + action_cost(cfg, ax, ay)
