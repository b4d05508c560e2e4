"""Interval arithmetic on numpy arrays: rigorous enclosures of a function over boxes.

An :class:`Interval` holds elementwise lower and upper bounds; every operation returns an
interval that contains the result for every choice of the operands within theirs (floating
point rounding aside, which is far below the margins this serves). Used to bound the Segway's
sampled-data term ``|d^2 psi1/dt^2|`` over cells of the state box (:mod:`shields.plants`),
replacing a sampled maximum by a certificate.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

__all__ = ["Interval", "cells_per_dim", "grid_cells", "has_real_power", "interval_function"]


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

    @staticmethod
    def _of(lo: Any, hi: Any) -> Interval:
        """An interval from bounds already known to be ordered (the arithmetic's results): no
        conversion, no check."""
        obj = object.__new__(Interval)
        obj.lo, obj.hi = lo, hi
        return obj

    # Numbers and plain arrays are degenerate intervals; they take the short paths below.
    def __add__(self, other: Any) -> Interval:
        if isinstance(other, Interval):
            return Interval._of(self.lo + other.lo, self.hi + other.hi)
        return Interval._of(self.lo + other, self.hi + other)

    __radd__ = __add__

    def __abs__(self) -> Interval:
        """``|x|``: 0 at the bottom where the interval holds 0."""
        a, b = np.abs(self.lo), np.abs(self.hi)
        lo = np.where((self.lo <= 0.0) & (self.hi >= 0.0), 0.0, np.minimum(a, b))
        return Interval(lo, np.maximum(a, b))

    def __neg__(self) -> Interval:
        return Interval._of(-self.hi, -self.lo)

    def __sub__(self, other: Any) -> Interval:
        if isinstance(other, Interval):
            return Interval._of(self.lo - other.hi, self.hi - other.lo)
        return Interval._of(self.lo - other, self.hi - other)

    def __rsub__(self, other: Any) -> Interval:
        return Interval._of(other - self.hi, other - self.lo)

    def __mul__(self, other: Any) -> Interval:
        if isinstance(other, Interval):
            a, b = self.lo * other.lo, self.lo * other.hi
            c, d = self.hi * other.lo, self.hi * other.hi
            return Interval._of(
                np.minimum(np.minimum(a, b), np.minimum(c, d)),
                np.maximum(np.maximum(a, b), np.maximum(c, d)),
            )
        a, b = self.lo * other, self.hi * other
        return Interval._of(np.minimum(a, b), np.maximum(a, b))

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> Interval:
        o = self._wrap(other)
        if np.any((o.lo <= 0.0) & (o.hi >= 0.0)):
            raise ZeroDivisionError("Interval division by an interval containing 0")
        return self * Interval(1.0 / o.hi, 1.0 / o.lo)

    def __rtruediv__(self, other: Any) -> Interval:
        return self._wrap(other) / self

    def __pow__(self, k: Any) -> Interval:
        """``x^k`` for an integer ``k`` (even powers are >= 0 and tight at 0; negative powers
        are ``1 / x^-k``, for intervals away from 0), or a real ``k`` on intervals ``>= 0``
        (``> 0`` for ``k < 0``), where ``x^k`` is monotonic (e.g. SymPy's derivatives of
        ``sqrt``)."""
        if float(k) != int(k):
            k = float(k)
            if not (np.all(self.lo > 0.0) or (k > 0.0 and np.all(self.lo >= 0.0))):
                raise ValueError(
                    f"Interval powers with a non-integer exponent ({k!r}) need an interval "
                    f"{'>= 0' if k > 0 else '> 0'}"
                )
            a, b = self.lo**k, self.hi**k
            return Interval(a, b) if k > 0 else Interval(b, a)
        k = int(k)
        if k < 0:
            return 1.0 / (self**-k)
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
        """``sin x``: the values at the ends, widened to 1 (or -1) where the interval holds a
        maximum ``pi/2 + 2 k pi`` (or a minimum ``-pi/2 + 2 k pi``)."""
        a, b = np.sin(self.lo), np.sin(self.hi)
        return self._periodic(np.minimum(a, b), np.maximum(a, b), 0.5 * np.pi, -0.5 * np.pi)

    def cos(self) -> Interval:
        """``cos x``: as :meth:`sin`, with the maxima at ``2 k pi`` and the minima at ``pi + 2 k
        pi``."""
        a, b = np.cos(self.lo), np.cos(self.hi)
        return self._periodic(np.minimum(a, b), np.maximum(a, b), 0.0, np.pi)

    def _periodic(
        self, lower: NDArray[np.float64], upper: NDArray[np.float64], top: float, bottom: float
    ) -> Interval:
        two_pi = 2.0 * np.pi
        has_top = top + two_pi * np.ceil((self.lo - top) / two_pi) <= self.hi
        has_bottom = bottom + two_pi * np.ceil((self.lo - bottom) / two_pi) <= self.hi
        return Interval(np.where(has_bottom, -1.0, lower), np.where(has_top, 1.0, upper))

    def abs_max(self) -> NDArray[np.float64]:
        """``max |x|`` over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))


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
    "Abs": lambda z: abs(z) if isinstance(z, Interval) else np.abs(z),
}


def has_real_power(expr: Any) -> bool:
    """Whether ``expr`` holds a non-integer power of an expression in its symbols."""
    return any(not p.exp.is_Integer for p in expr.atoms(sp.Pow) if p.base.free_symbols)


def _factored_bases(expr: Any) -> Any:
    """``expr`` with the base of every non-integer or negative power of a sum factored: a
    polynomial base as its factored non-constant part plus its constant, any other as
    :func:`sympy.factor` gives it where that pulls out a common factor or power (whose bases
    are then rewritten in turn). Expressions without a non-integer power are returned as they are.
    See :func:`interval_function`."""
    expr = sp.sympify(expr)
    if not has_real_power(expr):
        return expr

    def target(e: Any) -> bool:
        return bool(e.is_Pow and e.base.is_Add and (not e.exp.is_Integer or e.exp < 0))

    def factored(e: Any) -> Any:
        const, rest = e.base.as_coeff_Add()
        if rest.is_Add and rest.is_polynomial(*rest.free_symbols):
            base = sp.factor(rest) + const
        elif not e.base.is_polynomial(*e.base.free_symbols):
            base = sp.factor(e.base)
            if not (base.is_Mul or base.is_Pow):  # no common factor: keep the form it had
                return e
        else:
            return e
        return e if base == e.base else sp.Pow(base, e.exp)

    for _ in range(4):  # a factored base's own factors are powers of sums in turn
        new = expr.replace(target, factored)
        if new == expr:
            break
        expr = new
    return expr


def interval_function(
    args: Sequence[sp.Symbol],
    exprs: Sequence[sp.Expr],
    alternatives: Sequence[Sequence[sp.Expr]] = (),
) -> Callable[..., list[Interval]]:
    """Compile ``exprs`` to a function of :class:`Interval` arguments returning enclosures.

    The arguments may hold arrays (one entry per cell): every expression is evaluated for all
    cells at once. Supported: ``+ - *``, division by intervals away from 0, integer powers,
    ``sin``, ``cos``, ``sqrt`` (of intervals >= 0), ``exp``, ``Abs``, real powers of
    intervals >= 0.

    An interval enclosure depends on how the function is written: each occurrence of a
    variable ranges over its interval independently. ``alternatives`` are other forms of the
    same functions (lists as long as ``exprs``), e.g. a barrier as the user wrote it beside its
    expanded form: ``(v - w)^2`` encloses ``w^2 >= 0`` where ``v^2 - 2 v w + w^2`` reaches
    below 0. Where a form holds real powers, a further form is compiled with the bases of those
    powers (and of negative powers of sums) factored (:func:`_factored_bases`): SymPy's
    ``expand`` turns ``sqrt((v - w)^2 + 1)`` into ``sqrt(v^2 - 2 v w + w^2 + 1)``, whose
    interval reaches below 0 on a cell, where ``(v - w)^2 + 1`` does not. No form is always
    the tightest (``x (x - 1) (x + 1)`` against ``x^3 - x``), so every form is evaluated and
    the enclosures intersected, in order, where they evaluate (the same functions, up to the
    rounding of float coefficients: where two enclosures part, the earlier form's is kept).
    Where a form raises (a division by an interval holding 0, say) the others' enclosures are
    taken; where every form raises, the first form's error is raised.
    """
    # tuples once: the key and the compile read the same expressions (generators too)
    args = tuple(args)
    exprs = tuple(sp.sympify(e) for e in exprs)
    alternatives = tuple(tuple(sp.sympify(e) for e in form) for form in alternatives)
    key = (args, exprs, alternatives)
    cached = _COMPILED.get(key)
    if cached is None:
        cached = _compile(args, exprs, alternatives)
        if len(_COMPILED) >= _COMPILED_MAX:
            _COMPILED.pop(next(iter(_COMPILED)))  # the oldest entry
        _COMPILED[key] = cached
    return cached


#: interval_function's compiled functions by (args, exprs, alternatives): shields of one model
#: compile the same expressions (pure functions of their arguments), and lambdify dominates
#: a shield's construction.
_COMPILED: dict[tuple[Any, ...], Callable[..., list[Interval]]] = {}
_COMPILED_MAX = 1024


def _compile(
    args: Sequence[sp.Symbol],
    exprs: Sequence[sp.Expr],
    alternatives: Sequence[Sequence[sp.Expr]],
) -> Callable[..., list[Interval]]:
    """:func:`interval_function` without the cache."""
    modules = [_INTERVAL_FUNCS, "numpy"]
    forms: list[list[Any]] = []
    for form in (exprs, *alternatives):
        if len(form) != len(exprs):
            raise ValueError(f"an alternative form has {len(form)} expressions, not {len(exprs)}")
        form = [sp.sympify(e) for e in form]
        for candidate in (form, [_factored_bases(e) for e in form]):
            if candidate not in forms:
                forms.append(candidate)
    fns = [sp.lambdify(tuple(args), form, modules=modules, cse=True) for form in forms]

    def enclose(f: Callable[..., Any], vals: Sequence[Interval], shape: Any) -> list[Interval]:
        res = []
        for v in f(*vals):
            if isinstance(v, Interval):
                res.append(Interval(np.broadcast_to(v.lo, shape), np.broadcast_to(v.hi, shape)))
            else:
                c = np.broadcast_to(np.asarray(v, dtype=np.float64), shape)
                res.append(Interval(c, c))
        return res

    def evaluate(*vals: Interval) -> list[Interval]:
        shape = np.broadcast(*(v.lo for v in vals)).shape if vals else ()
        out: list[Interval] | None = None
        error: Exception | None = None
        for f in fns:
            try:
                res = enclose(f, vals, shape)
            except (ValueError, ZeroDivisionError, TypeError) as exc:
                error = error or exc
                continue
            if out is None:
                out = res
                continue
            merged = []
            for a, b in zip(out, res, strict=True):
                lo, hi = np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi)
                apart = lo > hi  # only the coefficients' rounding can part them
                merged.append(Interval(np.where(apart, a.lo, lo), np.where(apart, a.hi, hi)))
            out = merged
        if out is None:
            assert error is not None
            raise error
        return out

    return evaluate


def grid_cells(
    lo: NDArray[np.float64], hi: NDArray[np.float64], per_dim: int | Sequence[int]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Cells of a regular grid over the box (C order of the cell indices): lower and upper
    corners, shape (cells, n)."""
    counts = [per_dim] * len(lo) if isinstance(per_dim, int) else list(per_dim)
    edges = [np.linspace(a, b, c + 1) for a, b, c in zip(lo, hi, counts, strict=True)]
    idx = np.array(list(itertools.product(*(range(c) for c in counts))))
    clo = np.column_stack([e[idx[:, j]] for j, e in enumerate(edges)])
    chi = np.column_stack([e[idx[:, j] + 1] for j, e in enumerate(edges)])
    return clo, chi


def cells_per_dim(n: int, cells: int) -> int:
    """Cells per side of a grid of about ``cells`` cells in ``n`` dimensions (at least 2)."""
    return max(2, math.floor(cells ** (1.0 / n) + 1e-9))
