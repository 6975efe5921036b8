"""What several commands share: the driving-data sources of the options, the held-out SDP policies per fold."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_sources(p: argparse.ArgumentParser) -> None:
    """--ngsim and --commonroad, defaulting to the shipped TPMs' sources (see :func:`sources_of`)."""
    p.add_argument("--ngsim", nargs="+", default=[], metavar="FILE", help="NGSIM files (default: the shipped TPMs' sources)")
    p.add_argument("--commonroad", nargs="+", default=[], metavar="FILE_OR_DIR",
                   help="CommonRoad files or folders (default: the shipped TPMs' sources)")


def sources_of(a: argparse.Namespace) -> tuple[list[str], list[str], dict[str, str], Path | None]:
    """(NGSIM files, CommonRoad files or folders, excluded names, root) from the options, or the shipped
    TPMs' sources when none is given."""
    from policy_tools import defaults as d

    if a.ngsim or a.commonroad:
        return a.ngsim, a.commonroad, {}, None
    data = d.data_dir()
    if not data.is_dir():
        raise FileNotFoundError(f"{data}: the NGSIM data folder is missing (give sources or set LANE_CHANGE_DATA)")
    ngsim, commonroad = d.default_sources(data)
    return ngsim, commonroad, d.EXCLUDED, data


def sdp_policies(role: str, arg: str, per, fold, shipped, progress: bool = True) -> dict[int, object]:
    """The SDP policies of a driver option per fold (solved against TPMs of the other folds), or ``{-1: policy}``
    for a policy file."""
    from policy_tools import load_policy
    from policy_tools.cache import policies_dir
    from policy_tools.defaults import config_path
    from policy_tools.mdp import MDPConfig
    from policy_tools.validation import fold_tpms
    from policy_tools.zoo import Job, solve_many

    if arg.endswith(".npz"):
        return {-1: load_policy(arg)}
    cfg = MDPConfig.load(config_path(role, arg))
    tpms = fold_tpms(per, fold, shipped)
    files = solve_many([Job(cfg, tpms[f]) for f in sorted(tpms)], policies_dir(), progress=progress)
    return {f: load_policy(p) for f, p in zip(sorted(tpms), files)}
