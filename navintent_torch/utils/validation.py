"""Checks of the values that commands and settings take, with messages that name the option.

Each function returns the checked value or raises ``ValueError`` naming ``what`` (the option,
e.g. ``"--split"``) and what was expected; nothing is silently replaced by a default.
"""

from __future__ import annotations

import math
import numbers

__all__ = ["check_fraction", "check_int", "check_seed", "parse_names"]

SEED_MAX = 2**63 - 1
"""Largest seed (torch generators take 64-bit seeds; the package's streams need non-negative int64)."""


def check_fraction(value, what: str) -> float:
    """``value`` as a float strictly between 0 and 1 (e.g. a split)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{what} must be a number between 0 and 1 (exclusive), got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and 0.0 < v < 1.0):
        raise ValueError(f"{what} must lie strictly between 0 and 1, got {value!r}")
    return v


def check_int(value, what: str, minimum: int = 1, allow_none: bool = False):
    """``value`` as an int ``>= minimum`` (None passes through when ``allow_none``)."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, numbers.Real) and float(value).is_integer():
            value = int(value)
        else:
            raise ValueError(f"{what} must be a whole number >= {minimum}, got {value!r}")
    if int(value) < minimum:
        raise ValueError(f"{what} must be >= {minimum}, got {value!r}")
    return int(value)


def check_seed(value, what: str = "seed") -> int:
    """``value`` as a seed in ``[0, 2**63 - 1]``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= int(value) <= SEED_MAX:
        raise ValueError(f"{what} must be a whole number from 0 to 2**63 - 1, got {value!r}")
    return int(value)


def parse_names(text, what: str, allowed=None) -> tuple[str, ...]:
    """A comma-separated list of names (or a list of strings), stripped, as a tuple.

    Raises:
        ValueError: an empty list or item, a name listed twice, or one not in ``allowed``.
    """
    items = str(text).split(",") if isinstance(text, str) else list(text or ())
    names = [str(x).strip() for x in items]
    if not names or all(not n for n in names):
        raise ValueError(f"{what}: no names given" + (f" (choose from {', '.join(allowed)})" if allowed else ""))
    if any(not n for n in names):
        raise ValueError(f"{what}: empty item in {text!r}")
    seen = set()
    for n in names:
        if n in seen:
            raise ValueError(f"{what}: {n!r} is listed twice")
        seen.add(n)
    if allowed is not None:
        bad = [n for n in names if n not in allowed]
        if bad:
            raise ValueError(f"{what}: unknown {', '.join(map(repr, bad))}; choose from {', '.join(allowed)}")
    return tuple(names)
