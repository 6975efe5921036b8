"""From driving-data files to unique lane-change interactions, with the provenance that goes into a TPM
file and the file groups that cross-validation splits on."""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .data.bag import bag_files, read_bag_scene
from .data.commonroad import read_commonroad
from .data.dedup import Candidate, deduplicate, file_groups, fingerprint
from .data.interactions import ExtractSettings, Interaction, stage_counts, survey
from .data.ngsim import read_ngsim
from .data.parsed import read_cached
from .data.tracks import DataError
from .npzfile import sha256_of

log = logging.getLogger(__name__)


def expand_commonroad(paths: list[str], exclude: frozenset[str] = frozenset()) -> list[Path]:
    """Files as given, and the ``*.xml`` files of directories (sorted, recursively; names in ``exclude``
    left out)."""
    out = []
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(f for f in p.rglob("*.xml") if f.name not in exclude)
            if not files:
                raise DataError(f"{p}: directory holds no CommonRoad *.xml file")
            out += files
        else:
            out.append(p)
    return out


@dataclass
class Collection:
    """Unique interactions of a set of files, each with the group (shared traffic) of its file."""

    interactions: list[Interaction]
    groups: list[int]  # group of each interaction's file
    records: list[dict[str, Any]]  # one provenance record per file
    verdicts: list[dict[str, Any]] = field(default_factory=list)  # every lane-line crossing: kept, or why not
    scenes: list[Any] = field(default_factory=list)  # with keep_tracks: the read file of each interaction

    def per_folder(self) -> dict[str, dict[str, int]]:
        """Interactions found and duplicates dropped, per folder of the files."""
        out: dict[str, Counter] = {}
        for r in self.records:
            c = out.setdefault(str(Path(r["file"]).parent), Counter())
            c["files"] += 1
            c["found"] += r["interactions"]
            c["duplicates"] += r["duplicates"]
            c["unique"] += r["interactions"] - r["duplicates"]
        return {k: dict(v) for k, v in out.items()}


def collect(ngsim: list[str], commonroad: list[str], settings: ExtractSettings = ExtractSettings(),
            root: Path | None = None, bags: list[str] = (), exclude: frozenset[str] = frozenset(),
            keep_tracks: bool = False) -> Collection:
    """Read every source, extract interactions and drop the copies of one real lane change seen in
    several files (see :mod:`policy_tools.data.dedup`); ``keep_tracks`` keeps each interaction's read file (the
    traffic around it, for :mod:`policy_tools.scenes`)."""
    jobs = ([("ngsim", Path(p)) for p in ngsim] + [("commonroad", p) for p in expand_commonroad(commonroad, exclude)]
            + [("bag", Path(p)) for p in bags])
    cands: list[Candidate] = []
    records: list[dict[str, Any]] = []
    file_prints = []
    file_verdicts: list[list[dict[str, Any]]] = []
    read_files = []
    for i, (kind, path) in enumerate(jobs):
        if kind == "bag":
            scene, report = read_bag_scene(path)
            fmt, digest = "rosbag2/mcap", ",".join(sha256_of(f) for f in bag_files(path))
        else:
            read = read_ngsim if kind == "ngsim" else read_commonroad
            digest = sha256_of(path) if Path(path).is_file() else ""  # a missing file: the reader says so
            scene, report = read_cached(path, digest, read) if digest else read(path)
            fmt = f"commonroad/{scene.version}" if kind == "commonroad" else f"ngsim/{scene.layout}"
        read_files.append(scene if keep_tracks else None)
        prints = {vid: fingerprint(tr, scene.dt) for vid, tr in scene.tracks.items()}
        file_prints.append(prints)
        found, verdicts = survey(scene, settings)
        counts = stage_counts(found, verdicts)
        cands += [Candidate(it, i, prints[it.lcv_id], digest) for it in found]
        name = str(path.relative_to(root)) if root and path.is_relative_to(root) else str(path)
        file_verdicts.append([{"file": name, **asdict(v)} for v in verdicts])
        rec = {"file": name, "format": fmt, "sha256": digest, "rows": report.rows, "rows_used": report.used,
               "skipped": dict(report.skipped), **counts}
        if getattr(scene, "scale", 1.0) != 1.0:
            rec["position_scale"] = round(scene.scale, 6)
        records.append(rec)
        log.info("%s: %s", name, counts)
    groups = file_groups(file_prints, [r["sha256"] for r in records])
    kept, copy_of = deduplicate(cands)
    for r, g in zip(records, groups):
        r["group"] = g
        r["duplicates"] = 0
    for i, j in copy_of.items():
        rec = records[cands[i].file_index]
        rec["duplicates"] += 1
        rec.setdefault("duplicate_of", []).append(
            f"{cands[i].interaction.lcv_id}@{cands[i].interaction.t_cross:.1f}s = "
            f"{records[cands[j].file_index]['file']} {cands[j].interaction.lcv_id}@{cands[j].interaction.t_cross:.1f}s")
    for i, j in copy_of.items():  # the copies' verdicts name the interaction they repeat
        c, o = cands[i], cands[j]
        for v in file_verdicts[c.file_index]:
            if v["vid"] == c.interaction.lcv_id and v["t_cross"] == c.interaction.t_cross and not v["reason"]:
                v["reason"] = (f"duplicate of {records[o.file_index]['file']} {o.interaction.lcv_id}@"
                               f"{o.interaction.t_cross:.1f}s (the same vehicles in another file)")
    flat = [dict(v, group=g) for vs, g in zip(file_verdicts, groups) for v in vs]
    return Collection([cands[i].interaction for i in kept], [groups[cands[i].file_index] for i in kept], records, flat,
                      [read_files[cands[i].file_index] for i in kept] if keep_tracks else [])
