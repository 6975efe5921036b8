"""The one cache of solved policies and compiled kernels, whichever way a process starts.

``make``, ``run_scenario.sh``, ``ros2 run``, a container and plain Python all use the same folder:
``$LANE_CHANGE_CACHE`` if set, else ``$XDG_CACHE_HOME/lane_change_sim``, else
``~/.cache/lane_change_sim``.  It holds ``policies/`` (default policies, solved on first use),
``numba/`` (the solver's and the look-up's compiled kernels: ``NUMBA_CACHE_DIR``, unless already set) and
``tracks/`` (driving-data files as read, so that a command does not parse them again: see ``data/parsed``).
Deleting the folder is always safe: everything in it is made again when needed.
"""
from __future__ import annotations

import fcntl
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path


def cache_root() -> Path:
    """The cache folder (not created here)."""
    if os.environ.get("LANE_CHANGE_CACHE"):
        return Path(os.environ["LANE_CHANGE_CACHE"]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg and Path(xdg).is_absolute() else Path.home() / ".cache") / "lane_change_sim"


def policies_dir() -> Path:
    """Where the default policies (and calibration / held-out solves) are cached."""
    return cache_root() / "policies"


def writable(folder: Path) -> Path:
    """``folder``, created if needed; a clear error naming where the cache comes from when it cannot be (a file
    in the way, no permission), checked before any solve starts."""
    in_cache = folder.resolve().is_relative_to(cache_root().resolve())
    source = (f"LANE_CHANGE_CACHE={os.environ['LANE_CHANGE_CACHE']}" if os.environ.get("LANE_CHANGE_CACHE")
              else "the cache folder") if in_cache else str(folder)
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise NotADirectoryError(f"{source}: {p} is a file, not a folder"
                                     + (" (the cache of solved policies: remove it, or set LANE_CHANGE_CACHE to a "
                                        "folder)" if in_cache else ""))
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"{source}: cannot create {folder} ({exc.strerror})") from None
    if not os.access(folder, os.W_OK):
        raise PermissionError(f"{source}: {folder} is not writable (set LANE_CHANGE_CACHE to a folder of yours)")
    return folder


def numba_dir() -> Path:
    return cache_root() / "numba"


def configure_numba() -> None:
    """Point numba's on-disk cache at :func:`numba_dir` unless ``NUMBA_CACHE_DIR`` is set; call it before the
    first ``@njit(cache=True)`` function is defined.  Where the folder cannot be created numba keeps its own
    default (``__pycache__`` beside the sources), so an unwritable cache only costs compile time."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    folder = numba_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    if not os.access(folder, os.W_OK):
        return
    os.environ["NUMBA_CACHE_DIR"] = str(folder)
    if "numba" in sys.modules:  # imported before us: numba read its configuration already
        sys.modules["numba"].config.reload_config()


@contextmanager
def held(lock_file: Path | None, waiting: Callable[[], None] | None = None) -> Iterator[None]:
    """An advisory lock on ``lock_file`` (created if missing), released when its holder exits however it ends;
    ``waiting()`` is called once if another process holds it.  The wait polls (0.1 s), so a signal ends it as it
    would a sleep.  No lock where the file cannot be made (each process then goes on alone)."""
    try:
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644) if lock_file else -1
    except OSError:
        fd = -1
    try:
        while fd >= 0:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if waiting is not None:
                    waiting()
                    waiting = None
                time.sleep(0.1)
        yield
    finally:
        if fd >= 0:
            os.close(fd)  # closing releases the lock


def compile_lock() -> AbstractContextManager[None]:
    """Held while a process compiles (or loads) the solver's kernels: two processes starting on an empty cache
    (a test beside `policy-tools prepare`, two solves at once) compile them once, the second loads the first's.
    A lock on a file in numba's cache folder (none without one: each process then compiles, as numba does)."""
    folder = os.environ.get("NUMBA_CACHE_DIR")
    return held(Path(folder) / ".compile.lock" if folder else None)


def compiled(kernel: Callable, args: tuple) -> None:
    """Make sure a numba ``kernel`` (``cache=True``) is compiled for ``args``, under :func:`compile_lock`, before
    its first call in this process (one dictionary look-up after that: it is called before every product)."""
    if getattr(kernel, "overloads", None):
        return  # compiled here already (another signature, should one come, compiles on its call, unlocked)
    import numba as nb

    with compile_lock():
        kernel.compile(tuple(nb.typeof(a) for a in args))
