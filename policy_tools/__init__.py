"""The paper's SDP decision-making pipeline: driving data -> TPMs -> interaction MDP -> policy tables.

Woo & Ahn, "Cooperative and Interaction-aware Driver Model for Lane Change Maneuver" (eq. 1-15).
"""
__version__ = "0.1.0"

from .policy import Policy, load_policy  # noqa: E402

__all__ = ["Policy", "load_policy", "__version__"]
