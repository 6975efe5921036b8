"""From driving-data files to TPM samples, with the provenance that goes into a TPM file."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from .data.bag import bag_files, read_bag_scene
from .data.commonroad import read_commonroad
from .data.interactions import ExtractSettings, Interaction, extract_interactions
from .data.ngsim import read_ngsim
from .data.tracks import DataError
from .npzfile import sha256_of

log = logging.getLogger(__name__)


def expand_commonroad(paths: list[str]) -> list[Path]:
    """Files as given, and the ``*.xml`` files of directories (sorted)."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(p.glob("*.xml"))
            if not files:
                raise DataError(f"{p}: directory holds no CommonRoad *.xml file")
            out += files
        else:
            out.append(p)
    return out


def collect(ngsim: list[str], commonroad: list[str], settings: ExtractSettings = ExtractSettings(),
            root: Path | None = None, bags: list[str] = ()) -> tuple[list[Interaction], list[dict[str, Any]]]:
    """Read every source, extract interactions; returns them and one provenance record per file
    (per bag: the bag folder, with the sha256 of its .mcap files)."""
    interactions: list[Interaction] = []
    records = []
    jobs = ([("ngsim", Path(p)) for p in ngsim] + [("commonroad", p) for p in expand_commonroad(commonroad)]
            + [("bag", Path(p)) for p in bags])
    for kind, path in jobs:
        if kind == "bag":
            scene, report = read_bag_scene(path)
            fmt, digest = "rosbag2/mcap", ",".join(sha256_of(f) for f in bag_files(path))
        else:
            scene, report = read_ngsim(path) if kind == "ngsim" else read_commonroad(path)
            fmt, digest = (kind if kind == "commonroad" else f"ngsim/{scene.layout}"), sha256_of(path)
        found, counts = extract_interactions(scene, settings)
        interactions += found
        name = str(path.relative_to(root)) if root and path.is_relative_to(root) else path.name
        records.append({"file": name, "format": fmt, "sha256": digest, "rows": report.rows, "rows_used": report.used,
                        "skipped": dict(report.skipped), **counts})
        log.info("%s: %s", name, counts)
    return interactions, records
