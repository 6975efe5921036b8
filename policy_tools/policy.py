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

import numba as nb
import numpy as np

from . import npzfile
from .mdp import STATE_NAMES, MDPConfig

FORMAT = "lane-change-policy"
VERSION = 1
LOOKUPS = ("nearest", "linear")


@nb.njit(cache=True)
def _query(lo, step, n, state, table, action_values, linear, out):
    """Fill ``out`` with the action for ``state``; returns 1 if the state was clamped, 0 if not, and 2
    (``out`` untouched) if a component is not finite."""
    for d in range(5):
        if not np.isfinite(state[d]):
            return 2
    clamped = 0
    idx = np.empty(5, np.int64)
    frac = np.empty(5)
    for d in range(5):
        q = state[d]
        hi = lo[d] + step[d] * (n[d] - 1)
        if q < lo[d]:
            q = lo[d]
            clamped = 1
        elif q > hi:
            q = hi
            clamped = 1
        if n[d] == 1:
            idx[d] = 0
            frac[d] = 0.0
            continue
        u = (q - lo[d]) / step[d]
        if linear:
            i0 = min(int(np.floor(u)), n[d] - 2)
            idx[d] = i0
            frac[d] = u - i0
        else:
            idx[d] = min(int(np.floor(u + 0.5)), n[d] - 1)
            frac[d] = 0.0
    k = action_values.shape[1]
    if not linear:
        a = table[idx[0], idx[1], idx[2], idx[3], idx[4]]
        for c in range(k):
            out[c] = action_values[a, c]
        return clamped
    for c in range(k):
        out[c] = 0.0
    for corner in range(32):
        w = 1.0
        i = np.empty(5, np.int64)
        for d in range(5):
            bit = (corner >> d) & 1
            f = frac[d]
            if bit:
                w *= f
                i[d] = min(idx[d] + 1, n[d] - 1)
            else:
                w *= 1.0 - f
                i[d] = idx[d]
        if w == 0.0:
            continue
        a = table[i[0], i[1], i[2], i[3], i[4]]
        for c in range(k):
            out[c] += w * action_values[a, c]
    return clamped


def load_lookup() -> None:
    """Load the compiled look-up from numba's cache (compile it, on first use) before any policy is at hand: a
    driver node does this before it joins the ROS domain.  The arguments have the types ``Policy`` passes."""
    _query(np.zeros(5), np.ones(5), np.ones(5, np.int64), np.zeros(5), np.zeros((1,) * 5, np.int32), np.zeros((1, 1)),
           True, np.zeros(1))


class Policy:
    """A solved SDP policy: the action table on the MDP grid, its value function and settings."""

    def __init__(self, cfg: MDPConfig, table: np.ndarray, value: np.ndarray, meta: dict[str, Any] | None = None,
                 lookup: str = "nearest") -> None:
        if table.shape != cfg.shape:
            raise ValueError(f"action table shape {table.shape} does not match the grid {cfg.shape}")
        self.cfg = cfg
        self.role = cfg.role
        self.table = np.ascontiguousarray(table, dtype=np.int32)
        self.value = value
        self.meta = meta or {}
        self.action_values = np.ascontiguousarray(cfg.action_values, float)
        self._lo = np.array([a.lo for a in cfg.state_axes])
        self._step = np.array([a.step for a in cfg.state_axes])
        self._n = np.array([a.n for a in cfg.state_axes], np.int64)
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
        out = np.empty(self.action_values.shape[1])
        status = _query(self._lo, self._step, self._n, s, self.table, self.action_values, self._linear, out)
        if status == 2:
            bad = [f"{n}={v}" for n, v in zip(STATE_NAMES, s) if not np.isfinite(v)]
            raise ValueError(f"state has non-finite components ({', '.join(bad)}): no action for it")
        self.last_clamped = status == 1
        return out

    def actions(self, states) -> tuple[np.ndarray, np.ndarray]:
        """Batch look-up: (actions (N, k), clamped mask (N,))."""
        S = np.asarray(states, dtype=np.float64).reshape(-1, 5)
        if not np.all(np.isfinite(S)):
            raise ValueError(f"states hold non-finite values (rows {np.flatnonzero(~np.isfinite(S).all(axis=1))[:5].tolist()})")
        out = np.empty((len(S), self.action_values.shape[1]))
        clamped = np.empty(len(S), bool)
        for i in range(len(S)):
            clamped[i] = _query(self._lo, self._step, self._n, S[i], self.table, self.action_values, self._linear, out[i])
        return out, clamped

    def save(self, path: str | Path) -> None:
        meta = {"role": self.role, "mdp": self.cfg.to_dict(), **{k: v for k, v in self.meta.items() if k not in ("role", "mdp")}}
        npzfile.save(path, FORMAT, VERSION, meta, {"action_index": self.table.astype(np.int16),
                                                   "value": self.value.astype(np.float64),
                                                   "action_values": self.action_values})

    @classmethod
    def load(cls, path: str | Path, lookup: str = "nearest") -> "Policy":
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
        return cls(cfg, a.astype(np.int32), arr["value"], meta, lookup)


def load_policy(path: str | Path, lookup: str = "nearest", allow_unconverged: bool = False) -> Policy:
    """Load a policy file written by ``policy-tools solve`` to drive with it: a policy whose solve report
    says it did not converge is refused (:class:`~policy_tools.npzfile.ModelFileError`) unless
    ``allow_unconverged`` (``Policy.load`` reads any policy, for inspection)."""
    p = Policy.load(path, lookup)
    report = p.meta.get("solver") or {}
    if report.get("converged") is False and not allow_unconverged:
        raise npzfile.ModelFileError(
            f"{path}: field 'solver.converged' is false (policy iteration stopped after "
            f"{len(report.get('iterations', []))} iterations): not a policy to drive with; solve it again with a "
            f"larger --max-iter (or load it with allow_unconverged=True)")
    return p
