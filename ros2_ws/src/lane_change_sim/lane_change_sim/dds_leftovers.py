"""Fast DDS shared-memory segments that no process holds any more, and their removal.

A Fast DDS participant (one per node process) keeps a shared-memory segment (``/dev/shm/fastrtps_<16 hex>``, about
550 KB, with its ``_el`` lock file) and deletes it when it is deleted.  A process killed with SIGKILL (the fault
matrix kills a dozen nodes a run, the launcher kills a node that does not stop) or ended by the teardown bound in the
middle of Fast DDS's own teardown leaves both behind: they stay in RAM until the machine restarts (2,574 files,
701 MB, after a week of test runs here).  Fast DDS holds an exclusive ``flock`` on the lock file while the owner lives, which is what
``fastdds shm clean`` checks; this does the same, and leaves alone any segment younger than ``min_age_s`` (a
participant being made has created its segment, not yet locked it).  Segment names are random, never reused; ports
(``fastrtps_port<n>``, 52 KB each) are reused by number, and a new participant may be taking a dead one over as it is
looked at, so they are left to Fast DDS, which does that itself.  Standard library only: the launcher runs it with
any ``python3``.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import re
import sys
import time
from pathlib import Path

SHM_DIR = Path("/dev/shm")
#: a segment's lock file: ``fastrtps_<16 hex>_el`` (``_sl`` in older releases)
_LOCK_FILE = re.compile(r"^fastrtps_[0-9a-z]{16}_(?:el|sl)$")


def _held(lock: Path) -> bool:
    """Whether a live process holds ``lock`` (its flock); a file gone meanwhile counts as held (nothing to do)."""
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)  # no O_CREAT: a lock file removed meanwhile stays removed
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)  # releases the test lock


def remove_leftovers(shm_dir: Path = SHM_DIR, min_age_s: float = 2.0) -> list[str]:
    """Remove every Fast DDS segment whose lock file no process holds and is older than ``min_age_s``; returns the
    names of the segments removed."""
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return []
    removed = []
    now = time.time()
    for name in names:
        if not _LOCK_FILE.match(name):
            continue
        lock = shm_dir / name
        try:
            if now - lock.stat().st_mtime < min_age_s:
                continue
        except OSError:
            continue
        if _held(lock):
            continue
        try:
            for f in (name[:-3], name):  # the segment, then its lock
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(shm_dir / f)
        except PermissionError:  # another user's: not ours to remove
            continue
        except OSError as exc:
            print(f"dds_leftovers: {shm_dir / name[:-3]}: {exc.strerror}", file=sys.stderr)
            continue
        removed.append(name[:-3])
    return removed


def main(argv: list[str] | None = None) -> int:
    """``python3 dds_leftovers.py [--quiet]``: remove the leftovers, say how many (unless quiet)."""
    removed = remove_leftovers()
    if "--quiet" not in (sys.argv[1:] if argv is None else argv):
        print(f"dds_leftovers: removed {len(removed)} Fast DDS segments no process held from {SHM_DIR}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
