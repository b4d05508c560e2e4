"""Interval arithmetic on numpy arrays: rigorous enclosures of a function over boxes.

An :class:`Interval` holds elementwise lower and upper bounds; every operation returns an
interval that contains the result for every choice of the operands within theirs (floating
point rounding aside, which is far below the margins this serves). Used to bound the Segway's
sampled-data term ``|d^2 psi1/dt^2|`` over cells of the state box (:mod:`shields.plants`),
replacing a sampled maximum by a certificate.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

__all__ = ["Interval", "interval_function"]


class Interval:
    """Elementwise intervals ``[lo, hi]`` (arrays of one shape, ``lo <= hi``)."""

    __slots__ = ("hi", "lo")

    def __init__(self, lo: ArrayLike, hi: ArrayLike | None = None) -> None:
        self.lo: NDArray[np.float64] = np.asarray(lo, dtype=np.float64)
        self.hi: NDArray[np.float64] = self.lo if hi is None else np.asarray(hi, dtype=np.float64)
        if np.any(self.lo > self.hi):
            raise ValueError("Interval needs lo <= hi")

    def __repr__(self) -> str:
        return f"Interval({self.lo!r}, {self.hi!r})"

    @staticmethod
    def _wrap(x: Any) -> Interval:
        return x if isinstance(x, Interval) else Interval(x, x)

    def __add__(self, other: Any) -> Interval:
        o = self._wrap(other)
        return Interval(self.lo + o.lo, self.hi + o.hi)

    __radd__ = __add__

    def __neg__(self) -> Interval:
        return Interval(-self.hi, -self.lo)

    def __sub__(self, other: Any) -> Interval:
        o = self._wrap(other)
        return Interval(self.lo - o.hi, self.hi - o.lo)

    def __rsub__(self, other: Any) -> Interval:
        return self._wrap(other) - self

    def __mul__(self, other: Any) -> Interval:
        o = self._wrap(other)
        c = np.stack([self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi])
        return Interval(c.min(axis=0), c.max(axis=0))

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> Interval:
        o = self._wrap(other)
        if np.any((o.lo <= 0.0) & (o.hi >= 0.0)):
            raise ZeroDivisionError("Interval division by an interval containing 0")
        return self * Interval(1.0 / o.hi, 1.0 / o.lo)

    def __pow__(self, k: Any) -> Interval:
        """``x^k`` for an integer ``k >= 0`` (even powers are >= 0 and tight at 0)."""
        if float(k) != int(k) or int(k) < 0:
            raise ValueError(f"Interval powers are implemented for integers >= 0, got {k!r}")
        k = int(k)
        if k == 0:
            return Interval(np.ones_like(self.lo), np.ones_like(self.hi))
        if k == 1:
            return self
        a, b = self.lo**k, self.hi**k
        if k % 2:
            return Interval(a, b)
        lo = np.where((self.lo <= 0.0) & (self.hi >= 0.0), 0.0, np.minimum(a, b))
        return Interval(lo, np.maximum(a, b))

    def sqr(self) -> Interval:
        """``x^2`` (tighter than ``x * x``: the two factors are the same number)."""
        a, b = self.lo * self.lo, self.hi * self.hi
        lo = np.where((self.lo <= 0.0) & (self.hi >= 0.0), 0.0, np.minimum(a, b))
        return Interval(lo, np.maximum(a, b))

    def sin(self) -> Interval:
        """``sin x`` for ``x`` within ``[-pi/2, pi/2]`` (where it is increasing)."""
        self._check_half_period()
        return Interval(np.sin(self.lo), np.sin(self.hi))

    def cos(self) -> Interval:
        """``cos x`` for ``x`` within ``[-pi/2, pi/2]`` (largest at 0, smallest at an end)."""
        self._check_half_period()
        ends = np.minimum(np.cos(self.lo), np.cos(self.hi))
        top = np.where(
            (self.lo <= 0.0) & (self.hi >= 0.0), 1.0, np.maximum(np.cos(self.lo), np.cos(self.hi))
        )
        return Interval(ends, top)

    def abs_max(self) -> NDArray[np.float64]:
        """``max |x|`` over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def _check_half_period(self) -> None:
        if np.any(self.lo < -np.pi / 2) or np.any(self.hi > np.pi / 2):
            raise ValueError("sin/cos enclosures are implemented on [-pi/2, pi/2]")


def _isqrt(z: Interval) -> Interval:
    if np.any(z.lo < 0.0):
        raise ValueError("sqrt of an interval reaching below 0")
    return Interval(np.sqrt(z.lo), np.sqrt(z.hi))


def _iexp(z: Interval) -> Interval:
    return Interval(np.exp(z.lo), np.exp(z.hi))


_INTERVAL_FUNCS = {
    "sin": lambda z: z.sin() if isinstance(z, Interval) else np.sin(z),
    "cos": lambda z: z.cos() if isinstance(z, Interval) else np.cos(z),
    "sqrt": lambda z: _isqrt(z) if isinstance(z, Interval) else np.sqrt(z),
    "exp": lambda z: _iexp(z) if isinstance(z, Interval) else np.exp(z),
}


def interval_function(
    args: Sequence[sp.Symbol], exprs: Sequence[sp.Expr]
) -> Callable[..., list[Interval]]:
    """Compile ``exprs`` to a function of :class:`Interval` arguments returning enclosures.

    The arguments may hold arrays (one entry per cell): every expression is evaluated for all
    cells at once. Supported: ``+ - *``, division by intervals away from 0, integer powers,
    ``sin``/``cos`` on ``[-pi/2, pi/2]``, ``sqrt``, ``exp``.
    """
    fn = sp.lambdify(tuple(args), list(exprs), modules=[_INTERVAL_FUNCS, "numpy"])

    def evaluate(*vals: Interval) -> list[Interval]:
        shape = np.broadcast(*(v.lo for v in vals)).shape if vals else ()
        out = fn(*vals)
        res = []
        for v in out:
            if isinstance(v, Interval):
                res.append(Interval(np.broadcast_to(v.lo, shape), np.broadcast_to(v.hi, shape)))
            else:
                c = np.broadcast_to(np.asarray(v, dtype=np.float64), shape)
                res.append(Interval(c, c))
        return res

    return evaluate
