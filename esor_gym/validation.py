"""Argument checks shared by the plants, disturbances and environments (and the shields).

Each check raises ``ValueError`` (wrong value) or ``TypeError`` (wrong kind of object) with a
message that names the argument, so that a bad configuration fails where it is made.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any


def finite(name: str, value: Any) -> float:
    """Return ``value`` as a finite float or raise."""
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a real number, got a bool ({value!r})")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return v


def positive(name: str, value: Any) -> float:
    """Return ``value`` as a finite float > 0 or raise."""
    v = finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    return v


def nonnegative(name: str, value: Any) -> float:
    """Return ``value`` as a finite float >= 0 or raise."""
    v = finite(name, value)
    if v < 0.0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return v


def interval(name: str, value: Any, *, lower_min: float | None = None) -> tuple[float, float]:
    """Return ``value`` as a ``(lo, hi)`` pair of finite floats with ``lo <= hi``."""
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a (low, high) pair, got {value!r}") from None
    lo, hi = finite(f"{name}[0]", lo), finite(f"{name}[1]", hi)
    if lo > hi:
        raise ValueError(f"{name} must satisfy low <= high, got ({lo!r}, {hi!r})")
    if lower_min is not None and lo < lower_min:
        raise ValueError(f"{name} must have low >= {lower_min!r}, got {lo!r}")
    return lo, hi


def choice(name: str, value: Any, valid: Iterable[str]) -> str:
    """Return ``value`` if it is one of ``valid`` names, else raise listing them."""
    names = sorted(valid)
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {names} (a str), got {value!r}")
    if value not in names:
        raise ValueError(f"unknown {name} {value!r}; valid names are {names}")
    return value
