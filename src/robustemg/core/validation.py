"""Small value checks that name the key and what was allowed (MNE's ``_check_option`` style).

Each helper returns the value when it is good and raises :class:`ValidationError`
otherwise, with one line of the form ``'train.seed' = -1: expected an integer in
0..4,294,967,295``. Callers that know the file prefix it (the grid loader turns
the error into a ``ConfigError`` naming the file).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

__all__ = ["ValidationError", "check_option", "check_int", "check_range", "check_unique"]


class ValidationError(ValueError):
    """A value outside what a key allows; the message is one line naming the key."""


def _fmt(value: float | int) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}"
    return f"{value:g}"


def check_option(key: str, value: Any, allowed: Iterable[Any]) -> Any:
    """``value`` if it is one of ``allowed``, else :class:`ValidationError`.

    >>> check_option("train.mode", "span", ("sequence", "windows", "span"))
    'span'
    """
    allowed = list(allowed)
    # bool == int in Python (True == 1): refuse True where 1 is allowed, unless True is.
    if value in allowed and (not isinstance(value, bool) or any(a is value for a in allowed)):
        return value
    raise ValidationError(f"'{key}' = {value!r}: expected one of {allowed}")


def check_int(key: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """``value`` if it is an integer (not a bool, not a float) in ``low..high`` (inclusive)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValidationError(f"'{key}' = {value!r}: expected an integer{_int_span(low, high)}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValidationError(f"'{key}' = {value!r}: expected an integer{_int_span(low, high)}")
    return value


def _int_span(low: int | None, high: int | None) -> str:
    if low is not None and high is not None:
        return f" in {_fmt(low)}..{_fmt(high)}"
    if low is not None:
        return f" >= {_fmt(low)}"
    if high is not None:
        return f" <= {_fmt(high)}"
    return ""


def check_range(
    key: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    unit: str = "",
) -> float:
    """``value`` if it is a finite number (not a bool) in the interval, else :class:`ValidationError`.

    Parameters
    ----------
    key : str
        The dotted key, named in the message.
    value : object
    low, high : float, optional
        Interval ends (None: unbounded on that side).
    low_inclusive, high_inclusive : bool
        Whether each end is allowed itself.
    unit : str
        Appended to the interval in the message (``" Hz"``, ``" s"``).
    """
    opening = "[" if low_inclusive and low is not None else "("
    closing = "]" if high_inclusive and high is not None else ")"
    span = (f"{opening}{'-inf' if low is None else _fmt(low)}, "
            f"{'inf' if high is None else _fmt(high)}{closing}{unit}")
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value >= low if low_inclusive else value > low
    if ok and high is not None:
        ok = value <= high if high_inclusive else value < high
    if not ok:
        raise ValidationError(f"'{key}' = {value!r}: expected a number in {span}")
    return value


def check_unique(key: str, values: Any) -> Any:
    """``values`` (a list) if no item repeats, else :class:`ValidationError` naming the repeats."""
    if isinstance(values, list | tuple):
        seen = [repr(v) for v in values]
        repeats = sorted({v for v in seen if seen.count(v) > 1})
        if repeats:
            raise ValidationError(f"'{key}' = {list(values)!r}: lists {', '.join(repeats)} more than "
                                  "once; list each value once")
    return values
