"""Checks made before anything is written or allocated: output paths, and sizes against a memory budget.

The memory budget is ``LANE_CHANGE_MEMORY_BUDGET`` (bytes, or a number with a unit: ``16GiB``, ``500MB``)
or, by default, 8 GiB or three quarters of the machine's memory, whichever is smaller.  Every large
allocation of the project (the solver's arrays, a TPM's counts, a model file's arrays, an evaluation's
results) is estimated first and refused over the budget, with the estimate in the message.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Callable

BUDGET_ENV = "LANE_CHANGE_MEMORY_BUDGET"
DEFAULT_BUDGET = 8 * 2**30
_UNITS = {"": 1, "B": 1, "K": 1e3, "KB": 1e3, "M": 1e6, "MB": 1e6, "G": 1e9, "GB": 1e9, "T": 1e12, "TB": 1e12,
          "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


class BudgetError(ValueError):
    """An allocation estimated over the memory budget (the message gives the estimate and the budget)."""


class OutputError(ValueError):
    """An output path that cannot be written as asked (the message names the option and the path)."""


def machine_memory() -> int | None:
    """Physical memory in bytes, or None where the system does not say."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def memory_budget() -> tuple[int, str]:
    """(budget in bytes, where it comes from)."""
    text = os.environ.get(BUDGET_ENV, "").strip()
    if text:
        m = re.fullmatch(r"([0-9.eE+]+)\s*([A-Za-z]*)", text)
        unit = m.group(2).upper() if m else ""
        try:
            value = float(m.group(1)) * _UNITS[unit] if m else math.nan
        except (KeyError, ValueError):
            value = math.nan
        if not value > 0 or not math.isfinite(value):
            raise BudgetError(f"{BUDGET_ENV}={text!r}: expected a size such as 16GiB, 500MB or 2e9 (bytes)")
        return int(value), f"{BUDGET_ENV}={text}"
    phys = machine_memory()
    if phys and phys * 3 // 4 < DEFAULT_BUDGET:
        return phys * 3 // 4, "3/4 of this machine's memory"
    return DEFAULT_BUDGET, "the default"


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units (``1.5 GiB``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024:
            return f"{int(n)} B" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def require_memory(nbytes: float, what: str) -> None:
    """Refuse (:class:`BudgetError`) an allocation of about ``nbytes`` over the budget; ``what`` names it."""
    budget, source = memory_budget()
    if nbytes > budget:
        raise BudgetError(f"{what} would need about {format_bytes(nbytes)}, over the memory budget of "
                          f"{format_bytes(budget)} ({source}; set {BUDGET_ENV}, e.g. =64GiB, to allow more)")


def _no_file_above(p: Path, option: str) -> None:
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{option} {p}: {parent} is a file, not a folder")
            return


def check_out_file(path: str | Path, option: str = "--out") -> Path:
    """``path`` as a file to write: not an existing folder, and no file where one of its folders should be."""
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{option} {p}: is a folder; give a file name")
    if str(path).endswith(("/", os.sep)):  # Path() drops the slash: 'newdir/' would become the file 'newdir'
        raise OutputError(f"{option} {path}: ends with '/', which names a folder; give a file name")
    _no_file_above(p, option)
    return p


def check_out_folder(path: str | Path, option: str = "--out", resumable: Callable[[Path], bool] | None = None) -> Path:
    """``path`` as an output folder: new or empty (or, with ``resumable``, a folder it accepts as the tool's
    own output to resume), not a file, and not under a file."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {p}: is a file, not a folder")
    _no_file_above(p, option)
    if p.is_dir():
        held = sorted(f.name for f in p.iterdir())
        if held and not (resumable and resumable(p)):
            shown = ", ".join(held[:4]) + (f" and {len(held) - 4} more" if len(held) > 4 else "")
            raise OutputError(f"{option} {p}: folder is not empty (holds {shown}); give a new or empty folder")
    return p
