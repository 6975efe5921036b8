"""The peers: SUMO's and HighwayEnv's drivers, run by their own libraries, as drivers of this simulator.

Driver names (parameters as ``@key=value`` suffixes, e.g. ``sumo:lc2013@tau=1.2@carFollowModel=Krauss``):

* ``sumo:lc2013``, ``sumo:sl2015`` (either role): a SUMO vehicle (libsumo) with the LC2013 or SL2015
  lane-change model and IDM car following (Krauss etc. by ``carFollowModel``), see :mod:`.sumo`;
* ``highway:idm`` (LKV), ``highway:mobil`` (LCV): HighwayEnv's ``IDMVehicle`` without and with MOBIL lane
  changes, see :mod:`.highway`.

How a peer drives here: at every decision the library's world is put in this simulator's state (its own
vehicle and the opponent, as the peer perceives it), the library steps its vehicle over one decision period
with its own models, and the command is the velocity change the library made over that period.  The point-mass
vehicle then reaches the library's speed exactly at every decision (a test holds SUMO's reported speed and
lane to the trace); the library's positions are put back to this simulator's at each decision (SUMO's lateral
one is followed instead: its lane change owns it).
"""
from __future__ import annotations

from .params import PeerUnavailable, parse_params

#: peer driver names -> the roles each may drive
PEERS = {"sumo:lc2013": ("lkv", "lcv"), "sumo:sl2015": ("lkv", "lcv"), "highway:idm": ("lkv",),
         "highway:mobil": ("lcv",)}
LIBRARIES = ("sumo", "highway")


def is_peer(name: str) -> bool:
    """Whether a driver name names a peer (``sumo:...`` or ``highway:...``)."""
    return name.partition(":")[0] in LIBRARIES


def make_peer(role: str, name: str, decision_dt: float):
    """A peer driver from its name (see the module docstring); the library is imported here."""
    base, params = parse_params(name)
    if base not in PEERS:
        raise ValueError(f"unknown peer driver {base!r}: choose one of {', '.join(PEERS)}")
    if role not in PEERS[base]:
        raise ValueError(f"{base} drives the {' or '.join(r.upper() for r in PEERS[base])}, not the {role.upper()}")
    library, _, model = base.partition(":")
    if library == "sumo":
        from .sumo import SumoDriver

        return SumoDriver(role, model, params, decision_dt, name)
    from .highway import HighwayDriver

    return HighwayDriver(role, model, params, decision_dt, name)


def pair(lkv, lcv) -> None:
    """Let two drivers of one run that are SUMO vehicles share one SUMO world, so that each sees the other as
    SUMO does (its blinker included: SUMO's lane keeper brakes for a neighbour's announced lane change)."""
    from .sumo import SumoDriver, SumoWorld

    if isinstance(lkv, SumoDriver) and isinstance(lcv, SumoDriver):
        if lkv.world_key() != lcv.world_key():
            raise ValueError(f"{lkv.name} and {lcv.name} cannot share one SUMO world (its lane-change model, step and "
                             "world options are per simulation, and libsumo runs one per process): give both the "
                             "same model and world options")
        SumoWorld.shared(lkv, lcv)


__all__ = ["PEERS", "PeerUnavailable", "is_peer", "make_peer", "pair"]
