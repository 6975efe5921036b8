"""Solved policies as look-up tables, queried in real time (eq. 10 and 15).

``Policy.action(state)`` takes the state in eq. (3) order [X_rel, Y_rel, vX_rel, vY_rel, v_intention]
and returns the action as a numpy array (a_X for the LKV; a_X, a_Y for the LCV).  Two look-ups:

* ``nearest`` (default): the action of the nearest grid node, exactly one of the MDP's actions;
* ``linear``: the multilinear interpolation of the actions of the 32 surrounding nodes (smoother
  commands between nodes; still within the action bounds).

States outside the grid are clamped onto it; ``last_clamped`` (and the mask returned by
``actions``) says so.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import npzfile
from .lookup import query as interpreted_query
from .mdp import STATE_NAMES, MDPConfig

FORMAT = "lane-change-policy"
VERSION = 1
LOOKUPS = ("nearest", "linear")


_compiled = None


def compiled_query():
    """The look-up compiled by numba (loaded from its cache, or compiled on first use); numba is imported here, so a
    process that queries only through the interpreter (``Policy(..., compiled=False)``) never loads it."""
    global _compiled
    if _compiled is None:
        import numba as nb

        _compiled = nb.njit(cache=True)(interpreted_query)
    return _compiled


class Policy:
    """A solved SDP policy: the action table on the MDP grid, its value function and settings."""

    def __init__(self, cfg: MDPConfig, table: np.ndarray, value: np.ndarray, meta: dict[str, Any] | None = None,
                 lookup: str = "nearest", compiled: bool = True) -> None:
        """``compiled``: query through numba (fast for many queries) or the interpreter (no numba import; tens of us
        a query, what a driver node taking one a step needs); the same function, the same actions."""
        if table.shape != cfg.shape:
            raise ValueError(f"action table shape {table.shape} does not match the grid {cfg.shape}")
        self.cfg = cfg
        self.role = cfg.role
        self.table = np.ascontiguousarray(table, dtype=np.int32)
        self.value = value
        self.meta = meta or {}
        self.action_values = np.ascontiguousarray(cfg.action_values, float)
        self.compiled = compiled
        axes = cfg.state_axes
        grid = [[float(a.lo) for a in axes], [float(a.step) for a in axes]]
        shape = [[int(a.n) for a in axes], [st // self.table.itemsize for st in self.table.strides]]
        actions = self.action_values.reshape(-1)
        if compiled:
            self._query = compiled_query()
            self._grid = (np.array(grid), np.array(shape, np.int64))
            self._actions, self._work = actions, (np.zeros(32, np.int64), np.zeros(32))
        else:
            self._query, self._grid = interpreted_query, (grid, shape)
            self._actions, self._work = actions.tolist(), ([0] * 32, [0.0] * 32)
        self._flat = self.table.reshape(-1)
        self.lookup = lookup
        self.last_clamped = False

    @property
    def lookup(self) -> str:
        return "linear" if self._linear else "nearest"

    @lookup.setter
    def lookup(self, mode: str) -> None:
        if mode not in LOOKUPS:
            raise ValueError(f"lookup must be one of {LOOKUPS}, got {mode!r}")
        self._linear = mode == "linear"

    def action(self, state) -> np.ndarray:
        """The action for a continuous state [X_rel, Y_rel, vX_rel, vY_rel, v_intention]."""
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (5,):
            raise ValueError(f"state must have 5 components [X_rel, Y_rel, vX_rel, vY_rel, v_int], got shape {s.shape}")
        status, out = self._lookup(s)
        if status == 2:
            bad = [f"{n}={v}" for n, v in zip(STATE_NAMES, s) if not np.isfinite(v)]
            raise ValueError(f"state has non-finite components ({', '.join(bad)}): no action for it")
        self.last_clamped = status == 1
        return out

    def _lookup(self, s: np.ndarray) -> tuple[int, np.ndarray]:
        k = self.action_values.shape[1]
        if self.compiled:
            out = np.empty(k)
            return self._query(*self._grid, s, self._flat, self._actions, self._linear, out, *self._work), out
        values = [0.0] * k
        status = self._query(*self._grid, s.tolist(), self._flat, self._actions, self._linear, values, *self._work)
        return status, np.array(values)

    def actions(self, states) -> tuple[np.ndarray, np.ndarray]:
        """Batch look-up: (actions (N, k), clamped mask (N,))."""
        S = np.asarray(states, dtype=np.float64).reshape(-1, 5)
        if not np.all(np.isfinite(S)):
            raise ValueError(f"states hold non-finite values (rows {np.flatnonzero(~np.isfinite(S).all(axis=1))[:5].tolist()})")
        out = np.empty((len(S), self.action_values.shape[1]))
        clamped = np.empty(len(S), bool)
        for i in range(len(S)):
            status, out[i] = self._lookup(S[i])
            clamped[i] = status == 1
        return out, clamped

    def save(self, path: str | Path) -> None:
        meta = {"role": self.role, "mdp": self.cfg.to_dict(), **{k: v for k, v in self.meta.items() if k not in ("role", "mdp")}}
        npzfile.save(path, FORMAT, VERSION, meta, {"action_index": self.table.astype(np.int16),
                                                   "value": self.value.astype(np.float64),
                                                   "action_values": self.action_values})

    @classmethod
    def load(cls, path: str | Path, lookup: str = "nearest", compiled: bool = True) -> "Policy":
        meta, arr = npzfile.load(path, FORMAT, VERSION, {"action_index": "iu", "value": "f", "action_values": "f"})
        try:
            cfg = MDPConfig.from_dict(meta["mdp"], f"{path}: field 'mdp'")
        except KeyError:
            raise npzfile.ModelFileError(f"{path}: missing field 'mdp'") from None
        except ValueError as exc:
            raise npzfile.ModelFileError(str(exc)) from None
        if meta.get("role") != cfg.role:
            raise npzfile.ModelFileError(f"{path}: field 'role' is {meta.get('role')!r} but its MDP is {cfg.role!r}")
        npzfile.require_shape(path, "action_index", arr["action_index"], cfg.shape)
        npzfile.require_shape(path, "value", arr["value"], cfg.shape)
        av = cfg.action_values
        npzfile.require_shape(path, "action_values", arr["action_values"], av.shape)
        if not np.allclose(arr["action_values"], av):
            raise npzfile.ModelFileError(f"{path}: array 'action_values' does not match the MDP's action axes")
        a = arr["action_index"]
        if a.size and (a.min() < 0 or a.max() >= len(av)):
            raise npzfile.ModelFileError(f"{path}: array 'action_index' holds {int(a.min())}..{int(a.max())}, "
                                         f"outside the {len(av)} actions")
        if not np.all(np.isfinite(arr["value"])):
            raise npzfile.ModelFileError(f"{path}: array 'value' has non-finite entries")
        return cls(cfg, a.astype(np.int32), arr["value"], meta, lookup, compiled)


def load_policy(path: str | Path, lookup: str = "nearest", allow_unconverged: bool = False,
                compiled: bool = True) -> Policy:
    """Load a policy file written by ``policy-tools solve`` to drive with it: a policy whose solve report
    says it did not converge is refused (:class:`~policy_tools.npzfile.ModelFileError`) unless
    ``allow_unconverged`` (``Policy.load`` reads any policy, for inspection).  ``compiled``: see :class:`Policy`."""
    p = Policy.load(path, lookup, compiled)
    report = p.meta.get("solver") or {}
    if report.get("converged") is False and not allow_unconverged:
        raise npzfile.ModelFileError(
            f"{path}: field 'solver.converged' is false (policy iteration stopped after "
            f"{len(report.get('iterations', []))} iterations): not a policy to drive with; solve it again with a "
            f"larger --max-iter (or load it with allow_unconverged=True)")
    return p
