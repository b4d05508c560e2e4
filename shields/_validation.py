"""Argument checks shared by the observers, the bounds and the shields.

Each check raises ``ValueError`` (``TypeError`` for a value that is no number) with a
message that names the argument and what it must be, so that a wrong setting fails where it
is made instead of as a NaN many steps later.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# Real-number checks are shared with the environments (a non-number raises TypeError, a NaN,
# inf or out-of-range value ValueError).
from esor_gym.validation import finite as finite
from esor_gym.validation import nonnegative as nonnegative
from esor_gym.validation import positive as positive


def relative_degree(r: Any) -> int:
    """Return ``r`` as an int >= 1 or raise ``ValueError``."""
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)):
        raise ValueError(f"relative degree r must be an integer >= 1, got {r!r}")
    if r < 1:
        raise ValueError(f"relative degree r must be >= 1, got {r}")
    return int(r)


def unit_interval_open_right(name: str, value: Any) -> float:
    """Return ``value`` as a float in [0, 1) or raise ``ValueError``."""
    v = finite(name, value)
    if not 0.0 <= v < 1.0:
        raise ValueError(f"{name} must lie in [0, 1) for a stable discrete observer, got {v!r}")
    return v


def batch_size(value: Any) -> int | None:
    """Return ``value`` as ``None`` (a single observer) or an int >= 1, or raise ``ValueError``."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"batch_size must be None or an integer >= 1, got {value!r}")
    return int(value)


def batch_mask(mask: Any, batch_size: int, ready: bool) -> Any:
    """A restart mask of a batch of observers, checked: shape (N,) of bools; before the first
    start it must cover the whole batch (the other rows would have no state)."""
    rows = np.asarray(mask)
    if rows.dtype != np.bool_ or rows.shape != (batch_size,):
        raise ValueError(f"reset: mask must be {batch_size} bools, got {rows.dtype} {rows.shape}")
    if not ready and not rows.all():
        raise ValueError("reset: the first reset of a batch must start every observer (no mask)")
    return rows


def per_entry(name: str, value: Any, n: int, what: str = "output") -> Any:
    """``value`` (one number, or ``n`` of them: one per ``what``) as a float array of shape
    ``(n,)``, or ``ValueError`` naming the expected length (numpy's broadcast message names
    neither the argument nor the fix)."""
    expected = "one number" if n == 1 else f"a number or {n} numbers (one per {what})"
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {expected}, got {value!r}") from None
    if arr.ndim > 1 or (arr.ndim == 1 and arr.shape != (n,)):
        raise ValueError(f"{name} must be {expected}, got shape {arr.shape}")
    return np.broadcast_to(arr, (n,)).copy()


def flag(name: str, value: Any) -> bool:
    """``value`` as a bool; anything but a bool (``"no"`` is truthy) raises ``TypeError``."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def count(name: str, value: Any, low: int) -> int:
    """``value`` as an int >= ``low``, or ``ValueError`` (``TypeError`` for a non-integer)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an integer >= {low}, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value}")
    return int(value)
