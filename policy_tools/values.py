"""One check for every number and list a user gives: command-line options, configuration fields and
environment variables (node parameters go through ``lane_change_sim.common.declare``, which refuses the
same way).  A number must be finite, of its kind (integer or not) and in its documented range; a list
holds no item twice and no unknown item.  Every refusal names the option or field, the file where there
is one, the value and what was expected."""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable


class ValueCheckError(ValueError):
    """A number or list outside what its option or field accepts (the message says which, and why)."""


@dataclass(frozen=True)
class Range:
    """The numbers an option or field accepts: finite, within [lo, hi] (either end open or absent)."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        def fmt(v: float) -> str:  # short, but never rounded: 4294967295 stays itself
            return str(int(v)) if self.integer else (f"{v:g}" if float(f"{v:g}") == v else repr(v))
        if self.lo > -math.inf and self.hi < math.inf:
            return f"{kind} in {'(' if self.lo_open else '['}{fmt(self.lo)}, {fmt(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo > -math.inf:
            return f"{kind} {'>' if self.lo_open else '>='} {fmt(self.lo)}"
        if self.hi < math.inf:
            return f"{kind} {'<' if self.hi_open else '<='} {fmt(self.hi)}"
        return kind

    def accepts(self, v: float) -> bool:
        if not math.isfinite(v) or (self.integer and v != int(v)):
            return False
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return above and below


#: ranges used in several places
POSITIVE = Range(0.0, lo_open=True)
NON_NEGATIVE = Range(0.0)
COUNT = Range(1, integer=True)  # runs, iterations, workers asked for
SEED = Range(0, 2**32 - 1, integer=True)


def number(value: Any, name: str, rng: Range = Range(), where: str = "") -> float | int:
    """``value`` (a number, or its text from a command line, a file or the environment) checked against
    ``rng``; raises :class:`ValueCheckError` naming ``where`` (a file, or ''), ``name`` and the value."""
    prefix = f"{where}: " if where else ""
    if isinstance(value, bool):
        raise ValueCheckError(f"{prefix}{name} is {value!r}: expected {rng.describe()}")
    try:
        v = float(value.strip()) if isinstance(value, str) else float(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueCheckError(f"{prefix}{name} is {value!r}: expected {rng.describe()}") from None
    if not rng.accepts(v):
        raise ValueCheckError(f"{prefix}{name} is {value!r}: expected {rng.describe()}")
    return int(v) if rng.integer else v


def option(rng: Range) -> Callable[[str], float | int]:
    """An argparse ``type`` for one number in ``rng`` (argparse names the option in its message)."""
    def parse(text: str) -> float | int:
        try:
            return number(text, "value", rng)
        except ValueCheckError:
            raise argparse.ArgumentTypeError(f"expected {rng.describe()}, got {text!r}") from None
    parse.__name__ = "number"
    return parse


def unique(items: Iterable[str], name: str, known: Iterable[str] | None = None, where: str = "") -> list[str]:
    """``items`` as a list, refusing an item given twice and, with ``known``, an item not in it."""
    prefix = f"{where}: " if where else ""
    out: list[str] = []
    allowed = list(known) if known is not None else None
    for item in items:
        if allowed is not None and item not in allowed:
            raise ValueCheckError(f"{prefix}{name}: unknown item {item!r} (expected {', '.join(allowed)})")
        if item in out:
            raise ValueCheckError(f"{prefix}{name}: {item!r} is given twice (each item counts once: give it once)")
        out.append(item)
    return out


def option_list(rng: Range | None = None, known: Iterable[str] | None = None) -> Callable[[str], list]:
    """An argparse ``type`` for a comma-separated list: of numbers in ``rng``, or of names (from ``known``
    where given); empty items are dropped, repeats and unknown items refused."""
    def parse(text: str) -> list:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"{text!r}: an empty list")
        values: list = items
        if rng is not None:
            values = []
            for t in items:
                try:
                    values.append(number(t, "item", rng))
                except ValueCheckError:
                    hint = " (a leading minus needs OPTION=-0.01,0)" if t.startswith("-") and t == items[0] else ""
                    raise argparse.ArgumentTypeError(f"{text!r}: item {t!r} is not {rng.describe()}{hint}") from None
        try:
            unique([f"{v:g}" if rng is not None else v for v in values], "list", None if rng is not None else known)
        except ValueCheckError as exc:
            raise argparse.ArgumentTypeError(f"{text!r}: {str(exc).removeprefix('list: ')}") from None
        return values
    parse.__name__ = "list"
    return parse
