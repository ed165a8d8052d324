"""Validators of configuration fields and file records.

Each checks one value and raises a ``ValueError`` whose message starts with
``name`` (the field, e.g. ``"weights[2]"``, or a prefixed key such as
``"tuned weights: 'lam'"``) and states the allowed range and the value got;
on success it returns the value (as a float, int, bool or tuple).  Numbers
are Python ``int`` or ``float`` (a ``bool`` is not a number).
"""
from __future__ import annotations

import math
from typing import Tuple


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _isfinite(value) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond the float range
        return False


def finite(name: str, value, *, lower: float | None = None, strict: bool = False) -> float:
    """A finite number; with ``lower`` also >= lower (> lower if ``strict``).

    Messages: "{name} must be a finite number, got ..." and, with ``lower``,
    "{name} must be a finite number >= {lower}, got ..." ("> " if strict)."""
    ok = _is_number(value) and _isfinite(value)
    bound = ""
    if lower is not None:
        ok = ok and (value > lower if strict else value >= lower)
        bound = f" {'>' if strict else '>='} {lower:g}"
    if not ok:
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return float(value)


def positive(name: str, value, *, strict: bool = True, upper: float = math.inf) -> float:
    """A finite number in (0, upper] (``strict``) or [0, upper]."""
    finite(name, value)
    if not ((value > 0 if strict else value >= 0) and value <= upper):
        lo = "(0" if strict else "[0"
        raise ValueError(f"{name} must be in {lo}, {upper}], got {value!r}")
    return float(value)


def probability(name: str, value) -> float:
    """A probability, a finite number in [0, 1]."""
    return positive(name, value, strict=False, upper=1.0)


def int_in(name: str, value, lo: int, hi: int | None = None) -> int:
    """An ``int`` (not a bool) in [lo, hi], or >= lo when ``hi`` is None."""
    ok = isinstance(value, int) and not isinstance(value, bool) and lo <= value and (hi is None or value <= hi)
    if not ok:
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")
    return value


def tuple_of(name: str, values, n: int | None = None) -> Tuple[float, ...]:
    """A sequence of finite numbers (of length ``n`` if given), as a tuple of floats."""
    try:
        values = tuple(float(v) for v in values)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueError(f"{name} must be a sequence of numbers, got {values!r}") from exc
    if n is not None and len(values) != n:
        raise ValueError(f"{name} must have length {n}, got {len(values)}")
    for i, v in enumerate(values):
        finite(f"{name}[{i}]", v)
    return values


def seq(name: str, values) -> tuple:
    """Any iterable, as a tuple."""
    try:
        return tuple(values)
    except TypeError as exc:
        raise ValueError(f"{name} must be a sequence, got {values!r}") from exc


def one_of(name: str, value, choices: tuple, *, phrase: str = "one of"):
    """One of ``choices``, of its type (a str for str choices): "{name} must be
    {phrase} {choices}, got ..."."""
    if not any(isinstance(value, type(c)) and value == c for c in choices):
        raise ValueError(f"{name} must be {phrase} {choices}, got {value!r}")
    return value


def boolean(name: str, value) -> bool:
    """A ``bool``."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be a bool, got {value!r}")
    return value
