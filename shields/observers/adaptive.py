"""Piecewise-constant adaptive estimation of aR-QP (Zhao, Mao, Tao, Hovakimyan, Wang, CDC 2020).

Plant with full state measured and an uncertainty ``d`` in every state equation::

    x' = f(x) + g(x) u + d(t, x),        x, d in R^n.

State predictor and piecewise-constant adaptive law of the paper, adaptation gain ``a`` [1/s],
estimation sampling time ``T_s`` [s]::

    xhat' = f(x) + g(x) u + dhat - a (xhat - x),                                           (A1)
    dhat(t) = -a / (exp(a T_s) - 1) (xhat - x)(i T_s),   t in [i T_s, (i+1) T_s).          (A2)

Here ``T_s`` is the shield's control period: one update per step. Write ``mu = exp(-a T_s)``,
``Phi = (1 - mu) / a`` and ``rho = a / (exp(a T_s) - 1)``, so that ``rho Phi = mu``.

Sampled implementation. Only the samples ``x(k) = x(k T_s)`` are measured and the caller supplies
``F(k) = f(x(k)) + g(x(k)) u(k)``. Over one period (A1) is linear in ``xhat`` with the inputs
``F(k) + dhat(k)`` (held) and ``x(t)``, which is replaced by the straight line between ``x(k)`` and
``x(k+1)``; the closed-form solution is::

    xhat(k+1) = mu xhat(k) + (1 - mu) x(k) + (1 - Phi / T_s)(x(k+1) - x(k)) + Phi (F(k) + dhat(k)).

Holding ``x`` at ``x(k)`` instead would bias the estimate by ``(a T_s / (exp(a T_s) - 1) - mu)
F(k) ~ (a T_s / 2) F(k)``; the straight line removes that. With (A2), ``Phi dhat(k) = -mu
(xhat - x)(k)`` cancels the memory of the predictor, and the prediction error after one period,
hence the next estimate, depends on that period only::

    dhat(k+1) = mu ((x(k+1) - x(k)) / T_s - F(k)) = mu (dbar(k) + Fbar(k) - F(k)),          (A3)

with ``dbar``, ``Fbar`` the averages of ``d(t, x(t))`` and ``F`` over ``[t_k, t_{k+1}]``. The
paper's continuous predictor gives the same with an exponentially weighted average of ``d`` and
no ``Fbar - F`` term. (A3) shows the law's two biases: the factor ``mu`` (a constant ``d`` is
recovered as ``mu d``) and the delay of one period.

Error bounds. Assume ``||d(t, x)|| <= b_d``, ``|d(t, x) - d(s, x)| <= l_t |t - s|``,
``||d(t, x) - d(t, y)|| <= l_x ||x - y||`` and ``||x'|| <= phi``, so that ``d(t, x(t))`` is
``l = l_t + l_x phi`` Lipschitz in t. The paper's estimation error bound ``gamma(T_s)`` (its lemma
on the piecewise-constant law; equation numbers of the paper are not quoted here, and the
argument below re-proves the bound for this implementation), valid for ``t >= T_s``::

    gamma(T_s) = 2 sqrt(n) eta(T_s) + sqrt(n) (1 - exp(-a T_s)) b_d,   eta(T_s) = l T_s.      (A4)

(The ``sqrt(n)`` comes from bounding each component by the mean value theorem.) From (A3), for
``t`` in ``[t_{k+1}, t_{k+2})``: ``d(t) - dhat(k+1) = (1 - mu) d(t) + mu (d(t) - dbar(k)) - mu
(Fbar(k) - F(k))``, and ``|t - s|`` averages to at most ``3 T_s / 2`` over ``s`` in the previous
period (``T_s / 2`` at the sample ``t = t_{k+1}``). With ``F`` Lipschitz in x with constant
``l_known`` (at fixed u), ``||Fbar - F(k)|| <= l_known phi T_s / 2``. Hence the sampled estimator
satisfies, for ``t >= T_s``::

    ||d(t) - dhat|| <= (1 - mu) b_d + mu (3/2 l T_s + l_known phi T_s / 2)    (whole period),
    ||d(t_k) - dhat(k)|| <= (1 - mu) b_d + mu (1/2 l T_s + l_known phi T_s / 2)  (at samples).  (A5)

(A5) without the hold term is below (A4); the hold term, absent from the paper whose predictor uses
``f(x(t)) + g(x(t)) u`` continuously, is added to (A4) by :func:`ar_error_bound` when
``l_known > 0`` (as ``sqrt(n) mu l_known phi T_s / 2``), so that (A4) stays a valid bound for this
implementation. :func:`ar_sampled_error_bound` returns the tighter (A5).

Timing convention (one call per control period, before the QP):

1. at ``t_0``: measure ``x(0)``, call :meth:`PiecewiseConstantEstimator.reset` ``(x(0), dhat0)``;
   ``dhat(0) = dhat0`` (default 0) is used during the first period, where no bound holds;
2. at every ``t_k``, ``k >= 1``: measure ``x(k)``, call ``update(x(k), F(k-1))`` with
   ``F(k-1) = f(x(k-1)) + g(x(k-1)) u(k-1)`` of the period that just ended;
3. read :attr:`PiecewiseConstantEstimator.dhat` (uses data up to ``t_k`` only; applies over
   ``[t_k, t_{k+1})``), solve the QP for ``u(k)`` and keep ``F(k)`` for the next call.
"""

from __future__ import annotations

from math import exp, expm1, sqrt

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shields import _validation as check

__all__ = ["PiecewiseConstantEstimator", "ar_error_bound", "ar_sampled_error_bound"]


def _state_dim(n: object) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"state dimension n must be an integer >= 1, got {n!r}")
    return int(n)


def _bound_terms(
    a: float, T_s: float, b_d: float, l_t: float, l_x: float, phi: float, l_known: float
) -> tuple[float, float, float, float, float]:
    """Validated ``(mu, 1 - mu, b_d, l T_s, l_known phi T_s / 2)`` with ``l = l_t + l_x phi``."""
    a = check.positive("a", a)
    T = check.positive("T_s", T_s)
    bd = check.nonnegative("b_d", b_d)
    ph = check.nonnegative("phi", phi)
    l = check.nonnegative("l_t", l_t) + check.nonnegative("l_x", l_x) * ph
    hold = check.nonnegative("l_known", l_known) * ph * T / 2.0
    return exp(-a * T), -expm1(-a * T), bd, l * T, hold


def ar_error_bound(
    n: int,
    a: float,
    T_s: float,
    *,
    b_d: float,
    l_t: float,
    l_x: float,
    phi: float,
    l_known: float = 0.0,
) -> float:
    """Zhao et al. 2020 bound ``gamma(T_s)`` of ``||d(t, x(t)) - dhat(t)||`` for ``t >= T_s`` (A4).

    ``gamma = 2 sqrt(n) (l_t + l_x phi) T_s + sqrt(n) (1 - exp(-a T_s)) b_d``, plus
    ``sqrt(n) exp(-a T_s) l_known phi T_s / 2`` for the sampled predictor's hold of
    ``f(x) + g(x) u`` (zero by default, which is the paper's form). Tends to 0 as ``T_s -> 0``.

    Args:
        n: state dimension (>= 1).
        a: adaptation gain [1/s] (> 0).
        T_s: estimation sampling time [s] (> 0), the control period here.
        b_d: bound of ``||d(t, x)||`` [unit of x per s].
        l_t: Lipschitz constant of ``d`` in t [unit of x per s^2].
        l_x: Lipschitz constant of ``d`` in x [1/s].
        phi: bound of ``||x'||`` [unit of x per s].
        l_known: Lipschitz constant in x of ``f(x) + g(x) u`` at fixed u [1/s] (>= 0).

    Returns:
        The bound in the unit of ``d`` (2-norm).
    """
    n = _state_dim(n)
    mu, one_minus_mu, bd, lT, hold = _bound_terms(a, T_s, b_d, l_t, l_x, phi, l_known)
    return sqrt(n) * (2.0 * lT + one_minus_mu * bd + mu * hold)


def ar_sampled_error_bound(
    a: float,
    T_s: float,
    *,
    b_d: float,
    l_t: float,
    l_x: float,
    phi: float,
    l_known: float = 0.0,
    at_samples: bool = False,
) -> float:
    """Bound (A5) of ``||d(t, x(t)) - dhat||`` for the sampled estimator, ``t >= T_s``.

    ``(1 - mu) b_d + mu (c l T_s + l_known phi T_s / 2)`` with ``mu = exp(-a T_s)``,
    ``l = l_t + l_x phi`` and ``c = 3/2`` over the whole period in which an estimate is applied
    (``c = 1/2`` at the sample instants only). Below :func:`ar_error_bound` for every ``n``.

    Args:
        a: adaptation gain [1/s] (> 0).
        T_s: sampling time [s] (> 0).
        b_d: bound of ``||d(t, x)||`` [unit of x per s].
        l_t: Lipschitz constant of ``d`` in t [unit of x per s^2].
        l_x: Lipschitz constant of ``d`` in x [1/s].
        phi: bound of ``||x'||`` [unit of x per s].
        l_known: Lipschitz constant in x of ``f(x) + g(x) u`` at fixed u [1/s] (>= 0).
        at_samples: bound at ``t = t_k`` only instead of over ``[t_k, t_{k+1})``.

    Returns:
        The bound in the unit of ``d`` (2-norm).
    """
    mu, one_minus_mu, bd, lT, hold = _bound_terms(a, T_s, b_d, l_t, l_x, phi, l_known)
    c = 0.5 if at_samples else 1.5
    return one_minus_mu * bd + mu * (c * lT + hold)


class PiecewiseConstantEstimator:
    """State predictor (A1) with the piecewise-constant adaptive law (A2), one update per period.

    See the module docstring for the closed-form period update, the identity (A3), the bounds
    :func:`ar_error_bound` (A4) and :func:`ar_sampled_error_bound` (A5) and the timing
    convention. Needs the full state. A batch of ``batch_size`` estimators with the same gains is
    updated in one numpy call into preallocated buffers.

    Args:
        n: state dimension (>= 1).
        a: adaptation gain [1/s] (> 0).
        T_s: sampling time [s] (> 0), equal to the shield's control period.
        batch_size: ``None`` for one estimator (arrays of shape (n,)); an int N for a batch
            (arrays of shape (N, n)).

    Attributes:
        mu: ``exp(-a T_s)``, the factor by which a constant ``d`` is recovered.
        Phi: ``(1 - mu) / a`` [s], the predictor's input weight over one period.
        rho: ``a / (exp(a T_s) - 1)`` [1/s], the gain of (A2).
    """

    def __init__(self, n: int, a: float, T_s: float, *, batch_size: int | None = None) -> None:
        self.n = _state_dim(n)
        self.a = check.positive("a", a)
        self.T_s = check.positive("T_s", T_s)
        self.mu = exp(-self.a * self.T_s)
        one_minus_mu = -expm1(-self.a * self.T_s)
        self.Phi = one_minus_mu / self.a
        # a mu / (1 - mu) equals a / (exp(a T_s) - 1) and cannot overflow for large a T_s.
        self.rho = self.a * self.mu / one_minus_mu
        self._one_minus_mu = one_minus_mu
        self._c_slope = 1.0 - self.Phi / self.T_s
        batch_size = check.batch_size(batch_size)
        self.batched = batch_size is not None
        N = int(batch_size) if batch_size is not None else 1
        self.batch_size = N
        shape = (N, self.n)
        self._xhat = np.zeros(shape)
        self._dhat = np.zeros(shape)
        self._x = np.zeros(shape)  # last measured state x(k)
        self._xin = np.empty(shape)
        self._F = np.empty(shape)
        self._buf = np.empty(shape)
        self._tmp = np.empty(shape)
        self._ready = False

    @property
    def dhat(self) -> NDArray[np.float64]:
        """Estimate of ``d`` over the current period: a copy of shape (n,) or (N, n)."""
        return self._dhat.copy() if self.batched else self._dhat[0].copy()

    @property
    def xhat(self) -> NDArray[np.float64]:
        """Predictor state at the current sample: a copy of shape (n,) or (N, n)."""
        return self._xhat.copy() if self.batched else self._xhat[0].copy()

    def reset(
        self, x0: ArrayLike, dhat0: ArrayLike | None = None, *, mask: ArrayLike | None = None
    ) -> None:
        """Start at ``t_0`` from the measured state ``x0`` with estimate ``dhat0`` (default 0).

        The predictor starts at ``xhat = x0 - dhat0 / rho`` so that (A2) holds at ``t_0``.
        ``mask`` (a batch only, shape (N,) of bools): restart only those estimators; the others
        keep their state.
        """
        x = self._as_states("x0", x0)
        d = np.zeros_like(x) if dhat0 is None else self._as_states("dhat0", dhat0)
        if mask is None:
            self._x[:] = x
            self._dhat[:] = d
            np.subtract(x, d / self.rho, out=self._xhat)
        else:
            rows = check.batch_mask(mask, self.batch_size, self._ready)
            self._x[rows] = x[rows]
            self._dhat[rows] = d[rows]
            self._xhat[rows] = x[rows] - d[rows] / self.rho
        self._ready = True

    def update(self, x: ArrayLike, fx_gu: ArrayLike) -> None:
        """Absorb ``x(k+1)`` and ``F(k) = f(x(k)) + g(x(k)) u(k)`` of the period just ended.

        Advances the predictor over the period in closed form and sets ``dhat(k+1)`` by (A2).
        Non-finite or wrongly shaped input raises ``ValueError`` and leaves the state untouched.
        """
        if not self._ready:
            raise RuntimeError("PiecewiseConstantEstimator.update called before reset(x0)")
        xin, F = self._xin, self._F
        try:
            xa, Fa = np.asarray(x, dtype=float), np.asarray(fx_gu, dtype=float)
            if self.n > 1 and (xa.ndim == 0 or Fa.ndim == 0):
                raise ValueError  # a scalar for a vector state is a caller's bug, not a broadcast
            np.copyto(xin, np.broadcast_to(xa, xin.shape))
            np.copyto(F, np.broadcast_to(Fa, F.shape))
        except (ValueError, TypeError):
            raise ValueError(f"update: x and fx_gu must have shape {self._shape_text()}") from None
        if not (np.isfinite(xin).all() and np.isfinite(F).all()):
            raise ValueError(f"update: x and fx_gu must be finite, got x={x!r}, fx_gu={fx_gu!r}")
        buf, tmp = self._buf, self._tmp
        # xhat(k+1) = mu xhat + (1 - mu) x(k) + (1 - Phi/T_s)(x(k+1) - x(k)) + Phi (F + dhat)
        np.multiply(self._xhat, self.mu, out=buf)
        np.multiply(self._x, self._one_minus_mu, out=tmp)
        buf += tmp
        np.subtract(xin, self._x, out=tmp)
        tmp *= self._c_slope
        buf += tmp
        np.add(F, self._dhat, out=tmp)
        tmp *= self.Phi
        buf += tmp
        self._xhat[...] = buf
        np.subtract(buf, xin, out=tmp)
        np.multiply(tmp, -self.rho, out=self._dhat)
        self._x[...] = xin

    def _shape_text(self) -> str:
        if not self.batched:
            return f"({self.n},)"
        return f"({self.n},) or ({self.batch_size}, {self.n})"

    def _as_states(self, name: str, value: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(value, dtype=float)
        try:
            out = np.broadcast_to(arr, (self.batch_size, self.n))
        except ValueError:
            raise ValueError(
                f"reset: {name} must have shape {self._shape_text()}, got {arr.shape}"
            ) from None
        if arr.ndim == 0 and self.n > 1:
            raise ValueError(f"reset: {name} must have shape {self._shape_text()}, got a scalar")
        if not np.isfinite(out).all():
            raise ValueError(f"reset: {name} must be finite, got {value!r}")
        return out
