"""Validation at the boundary: numbers, counts and seeds checked where they enter.

Each checker returns the cleaned value or raises `InvalidParameterError` naming the field, the
value and the valid range.  Used by problem overrides, controller options, the belief, the
evaluation and the CLI, so that one wording and one rule hold everywhere.
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import InvalidParameterError

#: the largest seed accepted (numpy's SeedSequence takes any non-negative integer; a bound
#: keeps seeds printable and storable as JSON integers)
MAX_SEED = 2**63 - 1


def _bad(name: str, value, rule: str) -> InvalidParameterError:
    return InvalidParameterError(f"{name} must be {rule}, got {shown(value)}")


def shown(value, limit: int = 80) -> str:
    """``repr(value)``, cut to about ``limit`` characters (a 5000-digit number is named by
    its start and its length, not printed whole)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit - 20]}... ({len(text)} characters)"


def real(name: str, value, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False, hi_open: bool = False) -> float:
    """A finite real number in [lo, hi] (or the open ends asked for)."""
    rule = _range_text(lo, hi, lo_open, hi_open, "a finite number")
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, str, np.ndarray)):
        raise _bad(name, value, rule)
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise _bad(name, value, rule) from None
    if not math.isfinite(v):
        raise _bad(name, value, rule)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _bad(name, value, rule)
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise _bad(name, value, rule)
    return v


def integer(name: str, value, *, lo: int | None = None, hi: int | None = None) -> int:
    """An integer in [lo, hi]; a float is accepted only when it is integral (2.0, not 1.5)."""
    rule = _range_text(lo, hi, False, False, "an integer")
    if isinstance(value, bool):
        raise _bad(name, value, rule)
    if isinstance(value, numbers.Integral):
        v = int(value)
    elif isinstance(value, str) and _exact_int(value) is not None:
        v = _exact_int(value)      # exact: float() would round 2**53 + 1 to 2**53
    else:
        try:
            f = float(value) if not isinstance(value, str) else float(value.strip())
        except (TypeError, ValueError):
            raise _bad(name, value, rule) from None
        if not math.isfinite(f) or f != int(f):
            raise _bad(name, value, rule)
        v = int(f)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _bad(name, value, rule)
    return v


def _exact_int(text: str) -> int | None:
    """The integer a text of digits spells (``int``'s syntax), else None; None too for a
    text of more digits than Python converts (``sys.get_int_max_str_digits``: 4300), which
    `integer` then reads as a float (inf: refused) instead of raising ValueError."""
    try:
        return int(text.strip())
    except ValueError:
        return None


def seed(value, name: str = "seed") -> int:
    """A non-negative integer seed (what ``numpy.random.SeedSequence`` accepts)."""
    return integer(name, value, lo=0, hi=MAX_SEED)


def count(name: str, value, *, lo: int = 1, hi: int | None = None) -> int:
    """A count such as episodes, workers or particles (an integer >= lo)."""
    return integer(name, value, lo=lo, hi=hi)


def finite_array(name: str, value, shape: tuple | None = None) -> np.ndarray:
    """A float array with only finite entries (and the given shape, if any).

    A text (``--set bounds=[[-3,3]]`` on the command line) is read as a JSON list of numbers
    (or one number); before, any text was refused as "not an array of numbers", so no array
    parameter could be set from the command line although ``beliefcert list`` offers them."""
    rule = "an array of numbers (as text: a JSON list such as [[-3, 3]])"
    if isinstance(value, str):
        value = _json_numbers(name, value, rule)
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"{name} must be {rule}, got {shown(value)}") from None
    if shape is not None and a.shape != tuple(shape):
        if a.size == int(np.prod(shape)):
            a = a.reshape(shape)
        else:
            raise InvalidParameterError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    if not np.isfinite(a).all():
        raise InvalidParameterError(f"{name} must hold only finite numbers, got {value!r}")
    return a


def _json_numbers(name: str, text: str, rule: str):
    """The numbers of a JSON text: a number or (nested) lists of numbers; NaN, Infinity,
    booleans, strings and objects are refused with the rule."""
    import json

    def refuse(_):
        raise ValueError

    def numbers_only(v) -> bool:
        if isinstance(v, list):
            return all(numbers_only(x) for x in v)
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    try:
        v = json.loads(text, parse_constant=refuse)
    except (ValueError, RecursionError):
        raise InvalidParameterError(f"{name} must be {rule}, got {shown(text)}") from None
    if not numbers_only(v):
        raise InvalidParameterError(f"{name} must be {rule}, got {shown(text)}")
    return v


def _num(x) -> str:
    return str(x) if isinstance(x, numbers.Integral) else f"{x:g}"


def _range_text(lo, hi, lo_open, hi_open, what: str) -> str:
    if lo is None and hi is None:
        return what
    if lo is not None and hi is not None:
        return f"{what} in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{what} {'>' if lo_open else '>='} {_num(lo)}"
    return f"{what} {'<' if hi_open else '<='} {_num(hi)}"
