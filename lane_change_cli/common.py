"""What several commands share: the driving-data sources of the options."""
from __future__ import annotations

import argparse
from pathlib import Path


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
