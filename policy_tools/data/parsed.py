"""Driving-data files as read, kept in the cache (``tracks/``): reading the 69 shared CommonRoad files takes
about 9 s (commonroad-io and the lanelet look-up) in every command that uses them, loading them back about
0.1 s.  An entry is found by the file's sha256, its path and the source of the readers, so an edited file
or reader is read again; a broken entry is read again too, and a cache that cannot be written only costs
the time."""
from __future__ import annotations

import hashlib
import logging
import os
import pickle
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

from ..cache import cache_root
from .tracks import ReadReport

log = logging.getLogger(__name__)
#: the modules whose code decides what a reader returns
READERS = ("commonroad.py", "commonroad_legacy.py", "ngsim.py", "tracks.py", "parsed.py")


@lru_cache(maxsize=1)
def readers_version() -> str:
    h = hashlib.sha256()
    for name in READERS:
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:16]


def read_cached(path: Path, sha256: str, read: Callable[[Path], tuple[Any, ReadReport]]) -> tuple[Any, ReadReport]:
    """``read(path)``, or what it returned before for this file (same content, path and readers)."""
    key = hashlib.sha256(f"{sha256}\0{Path(path).resolve()}\0{readers_version()}".encode()).hexdigest()[:32]
    entry = cache_root() / "tracks" / f"{key}.pkl"
    try:
        with open(entry, "rb") as f:
            scene, report = pickle.load(f)
    except FileNotFoundError:
        pass
    except Exception:  # noqa: BLE001 - a truncated or foreign entry: read the file again
        entry.unlink(missing_ok=True)
    else:
        report.log()  # the same summary as a first read
        return scene, report
    scene, report = read(path)
    tmp = entry.with_name(f"{entry.name}.{os.getpid()}.tmp")
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            pickle.dump((scene, report), f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(entry)
    except (OSError, pickle.PicklingError, TypeError, AttributeError) as exc:
        tmp.unlink(missing_ok=True)
        log.debug("%s: not cached (%s)", path, exc)
    return scene, report
