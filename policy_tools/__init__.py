"""The paper's SDP decision-making pipeline: driving data -> TPMs -> interaction MDP -> policy tables.

Woo & Ahn, "Cooperative and Interaction-aware Driver Model for Lane Change Maneuver" (eq. 1-15).
"""
from __future__ import annotations

from typing import Any

from .cache import configure_numba
from .version import __version__
__all__ = ["Policy", "load_policy", "__version__"]

configure_numba()  # before any compiled kernel is defined: one cache of them, however this process started


def __getattr__(name: str) -> Any:
    """``Policy`` and ``load_policy`` on first use: importing numba costs 0.3-0.9 s, which commands that never
    touch a policy (and every node's start) should not pay."""
    if name in ("Policy", "load_policy"):
        from . import policy

        return getattr(policy, name)
    raise AttributeError(f"module 'policy_tools' has no attribute {name!r}")
