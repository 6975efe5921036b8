"""Processes that end with the one that started them: a killed launcher takes its nodes with it, and a
killed batch command its worker processes (and the forkserver that forks them), instead of leaving them
running, orphaned.  Linux's ``PR_SET_PDEATHSIG`` asks the kernel to signal a process when its parent
dies; a parent that died before the request is checked for by hand.  Elsewhere nothing is done."""
from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
#: the batch command that owns a process pool, for the pool's forkserver and workers (set by ``own_pool``)
POOL_OWNER = "LCS_POOL_OWNER"


def _alive(pid: int) -> bool:
    """``pid`` runs: it exists and is not a zombie (a killed process its parent has not reaped yet)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True  # no /proc (not Linux): it exists


def die_with_parent(sig: int = signal.SIGTERM, parent: int | None = None) -> None:
    """Have the kernel send ``sig`` to this process when its parent dies.  With ``parent``, only when that is
    the parent (a process started by someone else keeps its own life); if that process is gone already (it
    died before this call), ``sig`` comes at once."""
    if not sys.platform.startswith("linux"):
        return
    if parent is not None and os.getppid() != parent:
        if not _alive(parent):
            os.kill(os.getpid(), sig)
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if parent is not None and os.getppid() != parent:  # the parent died between the check and prctl
        os.kill(os.getpid(), sig)


def own_pool() -> None:
    """Mark this process as the owner of the process pools it starts (their processes inherit the mark)."""
    os.environ[POOL_OWNER] = str(os.getpid())


def _pool_owner() -> int | None:
    v = os.environ.get(POOL_OWNER, "")
    return int(v) if v.isdigit() else None


def init_forkserver() -> None:
    """The pool's forkserver ends with the batch command that started it."""
    die_with_parent(signal.SIGKILL, _pool_owner())


def init_worker(initializer=None, *args) -> None:
    """A worker process's initializer: end with the parent (the batch command, or its forkserver), and at once
    if the batch command is gone already; then run the job's own ``initializer``."""
    die_with_parent(signal.SIGKILL)
    owner = _pool_owner()
    if owner is not None and not _alive(owner):  # its forkserver may have died before the request above
        os.kill(os.getpid(), signal.SIGKILL)
    if initializer is not None:
        initializer(*args)
