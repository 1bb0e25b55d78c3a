"""Validation errors that name the field and the value it got.

Every spec of raccon (attacks, mechanisms, world options, environments) reports a bad value
as one line per problem, ``field: got VALUE; reason``, for example::

    attacks[0].operation: got 'teleport'; expected one of 'mutation', 'fabrication', ...
    attacks[0].period_s: got 5e-324; out of range: must be within [0.01, 1e6] s

The pieces:

* :func:`format_validation_error` turns a pydantic :class:`~pydantic.ValidationError` into
  those lines (values longer than :data:`MAX_REPR` characters are truncated);
* :class:`Range` is field metadata (``Annotated[float, Range(0.01, 1e6, "s")]``) for a
  closed or open range whose errors state the range (a NaN or infinite value is "not a
  finite number", never a misleading bound);
* :func:`field_error` lets a cross-field check (a model validator) blame one field and its
  value, so the error lands on ``attacks[0].duration_s`` instead of ``attacks[0]``
  (:func:`field_errors`: several at once);
* :class:`NamedErrorsModel` is a base model whose constructor raises
  :class:`NamedValidationError`: still a :class:`~pydantic.ValidationError` (and so a
  ``ValueError``), but ``str(err)`` is the readable lines instead of pydantic's dump.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from pydantic import BaseModel, GetCoreSchemaHandler, GetJsonSchemaHandler, ValidationError
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import InitErrorDetails, PydanticCustomError, core_schema

MAX_REPR = 80
"""Longest value representation (characters) an error message shows; longer ones end in ..."""

NOT_GIVEN: Any = type("_NotGiven", (), {"__repr__": lambda self: "<not given>"})()
"""Pass as ``value`` to :func:`field_error` when the field is missing rather than wrong."""

_NOT_GIVEN_TYPES = frozenset({"missing", "not_given"})


def short_repr(value: Any, limit: int = MAX_REPR) -> str:
    """``repr(value)``, cut to ``limit`` characters (ending in ``...``) when longer."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real error
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: max(limit - 3, 0)] + "..."


def format_loc(loc: Sequence[str | int]) -> str:
    """``('attacks', 0, 'bias', 'b')`` -> ``attacks[0].bias.b``; ``()`` -> ``(top level)``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _reason(e: Any) -> str:
    kind, msg = e["type"], str(e["msg"])
    if kind == "extra_forbidden":
        return f"unknown field {e['loc'][-1]!r}" if e["loc"] else "unknown field"
    if kind == "missing":
        return "a required field"
    expected = (e.get("ctx") or {}).get("expected")
    if kind == "literal_error" and isinstance(expected, str):
        head, sep, last = expected.rpartition(" or ")
        return "expected one of " + (f"{head}, {last}" if sep else expected)
    for prefix in ("Value error, ", "Assertion failed, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    if msg.startswith("Input should be "):
        msg = "expected " + msg[len("Input should be "):]
    return msg


def format_error_lines(err: ValidationError) -> list[str]:
    """One ``field: got VALUE; reason`` line per error of ``err`` (``field: not given; ...``
    for a missing field)."""
    lines = []
    for e in err.errors(include_url=False):
        got = "not given" if e["type"] in _NOT_GIVEN_TYPES else f"got {short_repr(e['input'])}"
        lines.append(f"{format_loc(e['loc'])}: {got}; {_reason(e)}")
    return lines


def format_validation_error(err: ValidationError, header: str | None = None) -> str:
    """``header:`` then one indented ``field: got VALUE; reason`` line per error.

    ``header`` defaults to ``invalid TITLE`` with pydantic's title of the error (the model).
    """
    head = header if header is not None else f"invalid {err.title}"
    return "\n".join([f"{head}:"] + [f"  {line}" for line in format_error_lines(err)])


class NamedValidationError(ValidationError):
    """A :class:`~pydantic.ValidationError` whose text is :func:`format_validation_error`'s.

    ``errors()`` keeps the location, type, input and (formatted) message of every error.
    """

    _text: str

    @classmethod
    def wrap(cls, err: ValidationError, header: str | None = None) -> NamedValidationError:
        details = [
            InitErrorDetails(
                type=PydanticCustomError(e["type"], _escape(_reason(e))),
                loc=tuple(e["loc"]),
                input=e["input"],
            )
            for e in err.errors(include_url=False)
        ]
        new = cls.from_exception_data(err.title, details)
        new._text = format_validation_error(err, header)
        return new

    def __str__(self) -> str:
        return getattr(self, "_text", None) or super().__str__()


class NamedErrorsModel(BaseModel):
    """A model whose constructor raises :class:`NamedValidationError` (readable lines).

    ``model_validate`` raises pydantic's plain :class:`~pydantic.ValidationError`; format it
    with :func:`format_validation_error`.
    """

    error_header: ClassVar[str | None] = None
    """First line of the error text; default ``invalid CLASSNAME``."""

    def __init__(self, /, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as err:
            raise NamedValidationError.wrap(err, type(self).error_header) from None


def _escape(text: str) -> str:
    return text.replace("{", "{{").replace("}", "}}")


def field_error(loc: str | int | Sequence[str | int], value: Any, message: str,
                title: str = "spec") -> ValidationError:
    """A :class:`~pydantic.ValidationError` blaming ``loc`` (relative to the model) and
    ``value``; raise it from a validator and pydantic merges it, location prefixed, into the
    model's error. Pass :data:`NOT_GIVEN` as ``value`` when the field is missing."""
    return field_errors([(loc, value, message)], title)


def field_errors(problems: Sequence[tuple[str | int | Sequence[str | int], Any, str]],
                 title: str = "spec") -> ValidationError:
    """:func:`field_error` for several ``(loc, value, message)`` problems at once (a cross-field
    check that finds more than one fault reports them all, one line each)."""
    details = []
    for loc, value, message in problems:
        path = (loc,) if isinstance(loc, str | int) else tuple(loc)
        missing = value is NOT_GIVEN
        details.append(InitErrorDetails(
            type=PydanticCustomError("not_given" if missing else "invalid_value",
                                     _escape(message)),
            loc=path,
            input=None if missing else value,
        ))
    return ValidationError.from_exception_data(title, details)


def format_number(x: float) -> str:
    """A bound as people write it: ``0.01``, ``1000``, ``1e6``, ``-1e-3``; an ``int`` beyond
    2^53, which ``1e6``-style rounding would misstate, exactly (``9223372036854775808``)."""
    if isinstance(x, int) and abs(x) > 2**53:
        return str(x)
    if not math.isfinite(x):
        return str(x)
    if x == int(x) and abs(x) < 1e5:
        return str(int(x))
    text = f"{x:g}"
    mantissa, sep, exp = text.partition("e")
    if not sep:
        return text
    return f"{mantissa}e{int(exp)}"


def range_text(lo: float, hi: float, unit: str = "", *, lo_open: bool = False,
               hi_open: bool = False) -> str:
    """``[0.01, 1e6] s``, ``(0, 100] Hz``: the interval notation used in messages."""
    text = (f"{'(' if lo_open else '['}{format_number(lo)}, {format_number(hi)}"
            f"{')' if hi_open else ']'}")
    return f"{text} {unit}" if unit else text


def _finite(value: Any) -> bool:
    """``math.isfinite`` that takes an int of any size (ints are finite; converting a
    400-digit one to a float to ask would raise ``OverflowError``)."""
    if isinstance(value, int):
        return True
    try:
        return math.isfinite(value)
    except (TypeError, OverflowError):
        return False


def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise PydanticCustomError("number_type", "expected a number, not a boolean")
    return value


@dataclass(frozen=True)
class Range:
    """Field metadata: a number limited to ``lo .. hi`` (closed unless ``*_open``).

    Use as ``Annotated[float, Range(0.01, 1e6, "s")]`` (or ``int``). A NaN or infinite value
    fails as ``not a finite number``, a value outside as ``out of range``; both messages state
    the range, for example ``must be within [0.01, 1e6] s``. Booleans are refused (YAML reads
    ``yes`` as ``True``). The JSON schema carries the bounds.
    """

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False
    hi_open: bool = False
    note: str = ""
    """Why the range is what it is; appended to the message in parentheses."""

    @property
    def text(self) -> str:
        text = range_text(self.lo, self.hi, self.unit, lo_open=self.lo_open,
                          hi_open=self.hi_open)
        return f"{text} ({self.note})" if self.note else text

    def __contains__(self, value: float) -> bool:
        # an int is compared as an int (exactly, whatever its size): math.isfinite(int) would
        # convert it to a float and overflow beyond 1e308
        return bool(_finite(value) and (self.lo < value if self.lo_open else self.lo <= value)
                    and (value < self.hi if self.hi_open else value <= self.hi))

    def problem(self, value: float) -> str | None:
        """Why ``value`` is refused (``not a finite number: ...``, ``out of range: ...``, both
        stating the range), or None when it lies within."""
        if not _finite(value):
            return f"not a finite number: must be within {self.text}"
        if value not in self:
            return f"out of range: must be within {self.text}"
        return None

    def require(self, value: float, field: str) -> float:
        """``value``, or :class:`ValueError` ``FIELD: got VALUE; REASON`` (see
        :meth:`problem`), for checks outside a pydantic model."""
        why = self.problem(value)
        if why is not None:
            raise ValueError(f"{field}: got {short_repr(value)}; {why}")
        return value

    def check(self, value: float) -> float:
        if not _finite(value):
            raise PydanticCustomError("finite_number", "not a finite number: must be within "
                                      "{range}", {"range": self.text})
        if value not in self:
            raise PydanticCustomError("out_of_range", "out of range: must be within {range}",
                                      {"range": self.text})
        return value

    def __get_pydantic_core_schema__(self, source: Any,
                                     handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        base = (core_schema.int_schema() if source is int
                else core_schema.float_schema(allow_inf_nan=True))
        return core_schema.no_info_before_validator_function(
            self._before, core_schema.no_info_after_validator_function(self.check, base))

    def _before(self, value: Any) -> Any:
        value = _not_bool(value)
        if isinstance(value, int) and value not in self:
            # judged before pydantic converts it (an int beyond 1e308 has no float)
            self.check(value)
        return value

    def __get_pydantic_json_schema__(self, schema: core_schema.CoreSchema,
                                     handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        out = handler(schema)
        out["exclusiveMinimum" if self.lo_open else "minimum"] = self.lo
        out["exclusiveMaximum" if self.hi_open else "maximum"] = self.hi
        return out
