"""Result type, exceptions and input validation shared by the QP backends.

Every backend solves the same problem class::

    minimise    1/2 x^T P x + q^T x
    subject to  l  <= C x <= u      (m general rows, one side may be infinite)
                lb <=  x  <= ub     (box, entries may be infinite)

Sign convention for the multipliers (the one proxsuite uses): ``z`` (m,) and ``z_box`` (n,)
are positive when the upper side is active and negative when the lower side is, so that the
stationarity condition reads ``P x + q + C^T z + z_box = 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

__all__ = [
    "FloatArray",
    "QPError",
    "QPInputError",
    "QPResult",
    "QPStatus",
]


class QPError(ValueError):
    """Base class of the errors raised by :mod:`shields.qp`."""


class QPInputError(QPError):
    """The problem data has a wrong shape, NaN entries or an ill-posed cost matrix."""


class QPStatus:
    """Status strings reported in :attr:`QPResult.status`."""

    SOLVED = "solved"
    #: No x satisfies the constraints; ``x`` is the least-violation point.
    PRIMAL_INFEASIBLE = "primal_infeasible"
    #: The iterative solver stopped without converging on a feasible problem.
    MAX_ITER_REACHED = "max_iter_reached"
    #: proxsuite failed on a feasible problem and the exact active-set solution was returned.
    SOLVED_EXACT_FALLBACK = "solved_exact_fallback"
    #: Any other backend failure (for example a qpsolvers backend returning no solution).
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class QPResult:
    """Outcome of one QP solve.

    Attributes:
        found: True when ``x`` is an optimal solution to the solver's tolerance.
        x: Primal point, shape (n,), always finite. When ``found`` is False it is the
            least-violation point if the problem is infeasible (see
            :func:`shields.qp.solve_small_qp_batch` for the exact definition), otherwise the
            backend's last iterate with non-finite entries replaced by the box-clipped
            unconstrained minimiser. A caller that wants a different fallback (full braking,
            say) checks ``found`` and ignores ``x``.
        obj: Objective 1/2 x^T P x + q^T x at ``x``.
        iterations: Solver iterations (proxsuite inner iterations; 0 for the exact solver).
        solve_time: Wall-clock seconds spent in the backend for this call (data update plus
            solve for :class:`~shields.qp.DenseQP`; the whole enumeration for the exact
            solver; the ``solve_problem`` call for qpsolvers).
        status: One of the :class:`QPStatus` strings.
        z: Multipliers of the general rows, shape (m,), or None if the backend gave none.
        z_box: Multipliers of the box, shape (n,), or None.
    """

    found: bool
    x: FloatArray
    obj: float
    iterations: int
    solve_time: float
    status: str
    z: FloatArray | None = None
    z_box: FloatArray | None = None


def as_float_array(name: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    """Convert ``value`` to a float64 array of the given shape or raise QPInputError."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise QPInputError(f"{name} must be numeric, got {type(value).__name__}") from exc
    if arr.shape != shape:
        # A scalar or flat input for a 1-element shape is a common convenience.
        if arr.size == int(np.prod(shape)) and arr.ndim <= len(shape):
            return arr.reshape(shape)
        raise QPInputError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


def check_problem(
    P: FloatArray,
    q: FloatArray,
    C: FloatArray,
    l: FloatArray,
    u: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
    *,
    require_pd: bool,
) -> None:
    """Check finiteness and sign conventions of already shaped data (batched or not).

    The last axes carry the problem dimensions, so the same checks serve one problem and a
    batch. ``P`` must be symmetric; with ``require_pd`` (exact solver, n <= 2) it must also be
    positive definite, which is what makes the active-set enumeration exact.
    """
    for name, arr in (("P", P), ("q", q), ("C", C)):
        if not np.all(np.isfinite(arr)):
            raise QPInputError(f"{name} contains NaN or infinite entries")
    for name, arr in (("l", l), ("u", u), ("lb", lb), ("ub", ub)):
        if np.any(np.isnan(arr)):
            raise QPInputError(f"{name} contains NaN; use -inf/+inf for a missing bound")
    for name, arr, bad in (
        ("l", l, np.inf),
        ("lb", lb, np.inf),
        ("u", u, -np.inf),
        ("ub", ub, -np.inf),
    ):
        if np.any(arr == bad):
            raise QPInputError(f"{name} contains {bad}: that bound can never be met")
    for lo_name, lo, hi_name, hi in (("l", l, "u", u), ("lb", lb, "ub", ub)):
        if np.any(lo > hi):
            raise QPInputError(f"{lo_name} > {hi_name}: that bound can never be met")
    if not np.allclose(P, np.swapaxes(P, -1, -2), rtol=1e-10, atol=1e-12):
        raise QPInputError("P must be symmetric")
    if require_pd:
        n = P.shape[-1]
        p00 = P[..., 0, 0]
        if n == 1:
            pd = p00 > 0.0
        else:
            det = p00 * P[..., 1, 1] - P[..., 0, 1] * P[..., 1, 0]
            pd = (p00 > 0.0) & (det > 1e-14 * (p00 * P[..., 1, 1]))
        if not np.all(pd):
            raise QPInputError("P must be positive definite for the exact solver")
