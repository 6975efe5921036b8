"""The NGSIM humans' merges that the evaluation's human-likeness is measured against (the shipped
``human_reference.json``): derived from the shipped TPMs' sources, and checked against them."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from policy_tools.data.interactions import ExtractSettings
from policy_tools.defaults import EXCLUDED, HUMAN_REFERENCE, collection, data_dir, default_sources, same_numbers
from policy_tools.version import __version__

from .replay import cases_from


def derive_human_reference(data: Path | None = None) -> dict[str, Any]:
    """The gap at the lane-line crossing and the smallest time headway after it, over every unique interaction of
    the shipped TPMs' sources."""
    data = data or data_dir()
    ngsim, commonroad = default_sources(data)
    col = collection(tuple(ngsim), tuple(commonroad), ExtractSettings(), data, (), frozenset(EXCLUDED))
    cases = cases_from(col.interactions, col.groups, data)
    return {"built_by": f"policy_tools {__version__}",
            "definition": "gap: bumper gap along the target lane (front vehicle's rear to the follower's front) at the "
                          "LCV's first sample in the target lane; thw: the smallest gap / follower speed from then to "
                          "the end of the recorded window (at most 4 s)",
            "sources": [{"file": r["file"], "sha256": r["sha256"]} for r in col.records],
            "interactions": [{"interaction": c.key, **c.human()} for c in cases]}


def write_human_reference(data: Path | None = None) -> Path:
    HUMAN_REFERENCE.write_text(json.dumps(derive_human_reference(data), indent=1) + "\n")
    return HUMAN_REFERENCE


def check_human_reference(data: Path | None = None) -> list[str]:
    """The differences between the shipped human reference and the one re-derived from ``data`` (empty: equal)."""
    shipped = json.loads(HUMAN_REFERENCE.read_text())["interactions"]
    if same_numbers(shipped, derive_human_reference(data)["interactions"]):
        return []
    return [f"{HUMAN_REFERENCE.name}: differs from the re-derived human reference"]
