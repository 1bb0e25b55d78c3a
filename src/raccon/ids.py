"""Ids of vehicles and administrators: one rule for the vehicle side and the fleet service.

A vehicle id appears in paths of the fleet's log store and in the file names of the Data
Collector's batches, so it keeps to a conservative character set. This module has no
dependency beyond the standard library, so the vehicle side (``raccon[vehicle]``) checks an id
without the fleet's database layer (``raccon.fleet.db``, which needs SQLAlchemy, re-exports
it).
"""

from __future__ import annotations

import re

__all__ = ["ID_RE", "InvalidIdError", "check_id"]

#: 1-64 characters of letters, digits, '.', '_' and '-', starting with a letter or digit
ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class InvalidIdError(ValueError):
    """An id that breaks :data:`ID_RE`."""


def check_id(kind: str, value: str, error: type[ValueError] = InvalidIdError) -> str:
    """``value`` if it is a valid id, else ``error`` (default :class:`InvalidIdError`) naming
    ``kind`` (``vehicle``, ``admin``) and the value."""
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise error(f"invalid {kind} id {value!r}: 1-64 characters of letters, digits, "
                    "'.', '_' and '-', starting with a letter or digit")
    return value
