"""Shape handling shared by the plant models.

Every model method takes one state of shape ``(n,)`` or a batch of shape ``(N, n)`` and returns the
matching shape; these helpers do the conversion once so the equations are written on columns.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
#: A float or an array of floats: the plant equations are plain arithmetic valid for both.
Num = TypeVar("Num", float, NDArray[np.float64])


@runtime_checkable
class PlantModel(Protocol):
    """What an environment integrates: the one description of a plant's equations.

    The built-in :class:`~esor_gym.plants.ACCModel` and :class:`~esor_gym.plants.SegwayModel`
    and any :class:`esor_gym.model.ControlAffineModel` satisfy it. ``rhs_function(batched)``
    returns ``rhs(*x, u, d) -> x'`` in the convention of :func:`esor_gym.integrate.rk4` (floats,
    or ``(N,)`` columns with ``batched=True``); ``rhs_unread`` lists the state indices it never
    reads (the compiled RK4 skips their stage offsets).
    """

    @property
    def rhs_unread(self) -> tuple[int, ...]: ...

    def rhs_function(self, batched: bool = False) -> Callable[..., tuple[Any, ...]]: ...


def as_states(x: ArrayLike, n: int, name: str = "x") -> FloatArray:
    """Return ``x`` as a float array of shape ``(n,)`` or ``(N, n)``, or raise ``ValueError``."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim not in (1, 2) or arr.shape[-1] != n:
        raise ValueError(f"{name} must have shape ({n},) or (N, {n}), got {arr.shape}")
    return arr


def as_inputs(u: ArrayLike, batch_shape: tuple[int, ...]) -> FloatArray:
    """Return the scalar input ``u`` per state, shape ``batch_shape``.

    Accepts a scalar or shape ``(1,)`` for one state, and ``(N,)`` or ``(N, 1)`` for a batch.
    """
    arr = np.asarray(u, dtype=np.float64)
    if arr.shape == (*batch_shape, 1) or (batch_shape == () and arr.shape == (1,)):
        arr = arr.reshape(batch_shape)
    if arr.shape != batch_shape:
        raise ValueError(
            f"u must be one input per state: shape {batch_shape} or {(*batch_shape, 1)}, "
            f"got {arr.shape}"
        )
    return arr


def scalar_or_array(value: FloatArray) -> Any:
    """Return a Python float for a 0-d result (one state), else the array (a batch)."""
    return float(value) if value.ndim == 0 else value
