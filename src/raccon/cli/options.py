"""Numeric command-line options whose errors name the option, the value and the range.

typer's own checks (``min=``, its number parsing) say ``Input should be greater than or equal
to 2`` or ``unable to parse string as a number`` without the value, and call a NaN "not
greater than 0.01". Each option here takes a ``parser`` that reads the text itself and checks
it against a :class:`~raccon.validation_errors.Range`, so a bad value is one usage line::

    raccon simulate: error: Invalid value for '--platoon': got 1; out of range: must be
    within [2, 16] (see 'raccon simulate --help')

(``Invalid value for '--platoon'`` is typer's prefix.) NaN and infinities are "not a finite
number", text that is no number says so with the text, and an integer of any size is compared
exactly (never converted to a float that overflows).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import typer

from raccon.validation_errors import Range, short_repr
from raccon.world.config import MAX_PLATOON
from raccon.world.leader import MAX_DURATION_S

Parser = Callable[[Any], Any]

_INT_TEXT = re.compile(r"\s*[+-]?\d[\d_]*\s*")

MAX_MINUTES = MAX_DURATION_S / 60.0
"""Longest drive of any command's ``--minutes``: 1440 min (24 h)."""

SEED_RANGE = Range(0, 2**63, lo_open=False, hi_open=True,
                   note="a non-negative integer below 2^63")
"""Seeds of every command: numpy's seeding takes non-negative integers, and results store a
seed as a 64-bit integer."""


def minutes_range(lo: float) -> Range:
    """``[lo, 1440] min (at most 24 h)``: the drive length of a command."""
    return Range(lo, MAX_MINUTES, "min", note="at most 24 h")


def _bad(value: Any, why: str) -> typer.BadParameter:
    return typer.BadParameter(f"got {short_repr(value)}; {why}")


def _parse(value: Any, integer: bool, rng: Range | None) -> Any:
    if not isinstance(value, str):
        return value  # a default, already a number
    text = value.strip()
    within = f": must be within {rng.text}" if rng is not None else ""
    try:
        number = int(text) if integer else float(text)
    except ValueError:
        if integer and _INT_TEXT.fullmatch(text):  # more digits than int() converts
            raise _bad(value, f"out of range{within}" if within else "too many digits"
                       ) from None
        raise _bad(value, f"not {'an integer' if integer else 'a number'}{within}") from None
    if isinstance(number, float) and math.isinf(number) and "inf" not in text.lower():
        # digits beyond 1.8e308 read as infinity: a finite number, too large
        raise _bad(value, f"out of range{within}" if within else "too large")
    return number


def number(*, integer: bool = False, rng: Range | None = None) -> Parser:
    """A ``parser=`` for ``typer.Option``: ``int``/``float`` text, checked against ``rng``."""

    def parse(value: Any) -> Any:
        parsed = _parse(value, integer, rng)
        if rng is not None and parsed is not None:
            why = rng.problem(parsed)
            if why is not None:
                raise _bad(parsed, why)
        return parsed

    return parse


def int_in(lo: int, hi: int, unit: str = "", note: str = "") -> Parser:
    """An integer option within ``[lo, hi]``."""
    return number(integer=True, rng=Range(lo, hi, unit, note=note))


def float_in(lo: float, hi: float, unit: str = "", *, lo_open: bool = False,
             note: str = "") -> Parser:
    """A number option within ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    return number(rng=Range(lo, hi, unit, lo_open=lo_open, note=note))


def minutes(lo: float) -> Parser:
    """``--minutes``: within ``[lo, 1440]`` min."""
    return number(rng=minutes_range(lo))


def one_of(*choices: str) -> Parser:
    """A ``parser=`` for a text option that takes one of ``choices``."""

    def parse(value: Any) -> Any:
        if value not in choices:
            raise _bad(value, f"expected one of {', '.join(map(repr, choices))}")
        return value

    return parse


DRIVE = one_of("ego", "all")
"""``--drive``: the strategy drives the ego alone, or every follower."""
OBJECTIVE = one_of("safety", "efficiency")
"""``raccon redteam --objective``: the harm the search maximises."""
BUDGET = int_in(1, 1_000_000, note="drives per environment and method")
POPULATION = int_in(1, 10_000, note="attacks per generation")
WORKERS = int_in(1, 1024, note="worker processes")
SEED = number(integer=True, rng=SEED_RANGE)
"""``--seed``: ``0 <= seed < 2^63``."""
ANY_FLOAT = number()
"""A number left to the library to bound (``--lag-s``: the vehicle spec states its range)."""
PLATOON = int_in(2, MAX_PLATOON, note="vehicles in the string, leader included")
EGO_INDEX = int_in(1, MAX_PLATOON - 1, note="0 is the leader")
REPLICATES = int_in(1, 1000)
WORLDS = int_in(1, 64, note="worlds per environment")
EPOCHS = int_in(1, 10_000)
EXPIRY_DAYS = float_in(0.001, 3650, "days")


def check_seeds(seed: int, replicates: int) -> range:
    """``range(seed, seed + replicates)``; ``ValueError`` naming both options unless every
    seed lies within :data:`SEED_RANGE`."""
    last = seed + replicates - 1
    why = SEED_RANGE.problem(last)
    if why is not None:
        raise ValueError(f"--seed: got {seed} with --replicates {replicates}; the last seed, "
                         f"{last}, is {why}")
    return range(seed, seed + replicates)
