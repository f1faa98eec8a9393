"""Prediction horizons: whole numbers of the data's time step.

A method predicts ``k`` steps of ``h`` seconds ahead; a horizon ``H`` (s) is scored at
``k = H / h``, which must be a whole number (within :data:`HORIZON_TOL` steps): a horizon
between two steps is refused with the nearest valid ones, never rounded and scored under the
requested label. The default horizons follow the data set's step (:func:`default_horizons`).
"""

from __future__ import annotations

import math

__all__ = ["DEFAULT_HORIZONS", "HORIZON_TOL", "default_horizons", "horizon_steps", "horizon_label", "parse_horizons"]

DEFAULT_HORIZONS = (0.2, 0.6, 1.2, 2.4, 4.8)
"""Default horizons (s) at the 0.2 s step of SFU-Store-Nav and the synthetic people (1, 3, 6, 12
and 24 steps); for another step, see :func:`default_horizons`."""

HORIZON_TOL = 1e-6
"""How far (in steps) ``H / h`` may lie from a whole number (float rounding of decimal inputs)."""


def default_horizons(h: float) -> tuple[float, ...]:
    """The default horizons (s) for the step ``h`` (s): each of :data:`DEFAULT_HORIZONS` moved to
    the nearest whole number of steps (halves up, at least one), repeats removed: ``(0.2, 0.6, 1.2, 2.4, 4.8)``
    at 0.2 s, ``(0.4, 0.8, 1.2, 2.4, 4.8)`` at 0.4 s (ETH/UCY)."""
    h = _check_step(h)
    ks = sorted({max(1, math.floor(H / h + 0.5 + 1e-9)) for H in DEFAULT_HORIZONS})  # halves round up
    return tuple(round(k * h, 9) for k in ks)


def _check_step(h) -> float:
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not (math.isfinite(h) and h > 0):
        raise ValueError(f"the time step h must be a positive number of seconds, got {h!r}")
    return float(h)


def horizon_label(H: float) -> str:
    """The label of a horizon (s) in tables and ``results.json``: ``"0.6"``, ``"1.2"``..."""
    return f"{round(float(H), 6):g}"


def horizon_steps(horizons, h: float) -> dict[float, int]:
    """``{H: k}``: the number of steps ``k = H / h`` of each horizon (s).

    Args:
        horizons: positive, finite horizons (s), without repeats.
        h: the data's time step (s).

    Returns:
        The steps, in the order given.

    Raises:
        ValueError: an empty list, a horizon that is not a positive finite number, a repeat, or
            one that is not a whole number of steps (the message gives the nearest valid ones).
    """
    h = _check_step(h)
    hs = list(horizons)
    if not hs:
        raise ValueError("no horizons given")
    out: dict[float, int] = {}
    for H in hs:
        if isinstance(H, bool) or not isinstance(H, (int, float)) or not math.isfinite(H) or H <= 0:
            raise ValueError(f"horizons must be positive, finite numbers of seconds, got {H!r}")
        r = H / h
        k = round(r)
        if k < 1 or abs(r - k) > HORIZON_TOL:
            lo, hi = max(1, math.floor(r)), max(1, math.ceil(r))
            near = sorted({horizon_label(lo * h), horizon_label(hi * h)}, key=float)
            raise ValueError(
                f"horizon {H:g} s is not a whole number of steps of the data (h = {h:g} s, "
                f"{r:.3g} steps); the nearest valid horizons are {' and '.join(s + ' s' for s in near)}"
            )
        if any(v == k for v in out.values()):
            raise ValueError(f"horizon {H:g} s is listed twice ({k} steps of {h:g} s)")
        out[float(H)] = int(k)
    return out


def parse_horizons(text: str | None) -> tuple[float, ...] | None:
    """Horizons (s) from a comma-separated string (``"0.2,0.6"``); None or blank: None (the defaults).

    Raises:
        ValueError: an empty item, a non-number, a non-positive or non-finite value, or a repeat.
    """
    if text is None or not str(text).strip():
        return None
    out = []
    for item in str(text).split(","):
        item = item.strip()
        try:
            v = float(item)
        except ValueError:
            raise ValueError(f"--horizons: {item!r} is not a number of seconds (expected e.g. 0.2,0.6,1.2)") from None
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"--horizons: {item!r} is not a positive, finite number of seconds")
        if v in out:
            raise ValueError(f"--horizons: {item} is listed twice")
        out.append(v)
    return tuple(out)
