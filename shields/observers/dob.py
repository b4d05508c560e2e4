"""Disturbance observer on a CBF derivative (DOB-CBF-QP of Das & Murray 2022).

The observer estimates the effect ``b_e`` of the disturbance on the time derivative of a known
scalar function ``psi(x)`` (``psi = h`` for a relative-degree-1 CBF, ``psi = dh/dt`` for the
Segway's HOCBF)::

    d psi / dt = a_e(x, u) + b_e(x, d),

where ``a_e`` is known from the model and the (true) state. Das & Murray's continuous law is::

    dhat = k_b psi - xi,    xi' = k_b (a_e + dhat),

so that ``e = b_e - dhat`` obeys ``e' = -k_b e + b_e'`` and ``|e| <= max(|e(0)|, b_h / k_b)`` with
``b_h >= |d b_e / dt|``. It needs the full state (``psi`` and ``a_e`` are functions of x); the
shields give it the true state and say so.

Discretisation (sample time ``dt``, ``lam = exp(-k_b dt)``, ``c = (1 - lam) / dt``)::

    xi(k+1)   = lam xi(k) + (1 - lam) (a_e(k) + c psi(k)),
    dhat(k+1) = c psi(k+1) - xi(k+1).

This is the exact zero-order-hold discretisation of the xi-dynamics, with the gain ``k_b`` in
front of ``psi`` replaced by ``c`` (``c -> k_b`` as ``dt -> 0``). With ``k_b`` there instead, a
constant ``b_e`` would leave a bias; with ``c`` the two lines combine into::

    dhat(k+1) = lam dhat(k) + (1 - lam) w(k),   w(k) = (psi(k+1) - psi(k)) / dt - a_e(k),     (D1)

a first-order low-pass filter (pole ``lam`` in (0, 1) for every ``k_b, dt > 0``: the loop cannot
be made unstable by the choice of ``k_b dt``) of the measured period-average of ``b_e``.

Error recursion for the sampled plant. Integrating the plant over ``[t_k, t_{k+1}]`` gives
``w(k) = bbar(k) + eps(k)`` with ``bbar(k)`` the average of ``b_e`` over the period and
``eps(k)`` the average of ``a_e(t) - a_e(k)`` (zero when ``a_e`` is constant over the period,
e.g. when it depends on the held input only). With ``e(k) = b_e(t_k) - dhat(k)``::

    e(k+1) = lam e(k) + lam (b_e(t_{k+1}) - b_e(t_k))
             + (1 - lam) (b_e(t_{k+1}) - bbar(k)) - (1 - lam) eps(k).                      (D2)

With ``|b_e'| <= b_h``, ``|b_e'| <= r`` inside a period and ``|eps| <= eps_a``, the three forcing
terms are bounded by ``lam b_h dt``, ``(1 - lam) r dt / 2`` and ``(1 - lam) eps_a``, hence
``|e(k)| <= lam**k |e(0)| + (1 - lam**k) B <= max(|e(0)|, B)`` with::

    B = b_h dt / (exp(k_b dt) - 1) + r dt / 2 + eps_a.                                     (D3)

The first (main) term tends to ``b_h / k_b`` as ``dt -> 0``; the second is the intra-sample
term (a period-average of ``b_e`` against its value at the sample). For ``r = b_h`` the sum is
``b_h / k_b (1 + (k_b dt)**2 / 12 + O(dt**4))``. A ramp ``b_e = s t`` attains ``B`` exactly
(with ``b_h = r = s``, ``eps_a = 0``) in steady state, so (D3) cannot be improved.

Timing convention (one call per control period, before the QP):

1. at ``t_0``: measure ``psi(0)``, call :meth:`CBFDisturbanceObserver.reset` ``(psi(0), dhat0)``;
2. at every ``t_k``, ``k >= 1``: measure ``psi(k)`` and call ``update(psi(k), a_e(k-1))``, where
   ``a_e(k-1) = a_e(x(k-1), u(k-1))`` is the known part of the period that just ended;
3. read :attr:`CBFDisturbanceObserver.dhat` (it estimates ``b_e(t_k)`` from data up to ``t_k``),
   solve the QP for ``u(k)``, and keep ``a_e(k) = a_e(x(k), u(k))`` for the next call.
"""

from __future__ import annotations

from math import exp, expm1

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shields import _validation as check

__all__ = ["CBFDisturbanceObserver", "dob_error_bound"]


def dob_error_bound(
    k_b: float,
    dt: float,
    b_h: float,
    *,
    b_e_rate_in_period: float | None = None,
    a_e_hold_error: float = 0.0,
) -> float:
    """Steady-state bound of ``|b_e(t_k) - dhat(k)|`` for :class:`CBFDisturbanceObserver` (D3).

    ``B = b_h dt / (exp(k_b dt) - 1) + r dt / 2 + eps_a``; it holds from ``k = 0`` when
    ``|b_e(0) - dhat0| <= B`` and otherwise after the transient ``lam**k |e(0)|``,
    ``lam = exp(-k_b dt)``. Tends to ``b_h / k_b`` as ``dt -> 0``.

    Args:
        k_b: observer gain [1/s] (> 0).
        dt: sample time [s] (> 0).
        b_h: bound of ``|d b_e / dt|`` [unit of b_e per s] (>= 0).
        b_e_rate_in_period: bound ``r`` of ``|d b_e / dt|`` inside one period, for the
            intra-sample term ``r dt / 2`` (period-average of ``b_e`` against its value at the
            sample); ``None`` uses ``b_h``.
        a_e_hold_error: bound ``eps_a`` of ``|mean of a_e over [t_k, t_k+1] - a_e(t_k)|`` [unit
            of b_e] (0 when ``a_e`` is constant over a period; at most ``L_a phi dt / 2`` for a
            known part Lipschitz in x with constant ``L_a`` and ``|x'| <= phi``).

    Returns:
        The bound ``B`` in the unit of ``b_e``.
    """
    kb = check.positive("k_b", k_b)
    T = check.positive("dt", dt)
    bh = check.nonnegative("b_h", b_h)
    r = (
        bh
        if b_e_rate_in_period is None
        else check.nonnegative("b_e_rate_in_period", b_e_rate_in_period)
    )
    eps = check.nonnegative("a_e_hold_error", a_e_hold_error)
    # dt / expm1(k_b dt) = lam dt / (1 - lam) without cancellation for small k_b dt (and 0
    # to double precision, where expm1 would overflow, for k_b dt beyond 700).
    main = bh * T / expm1(kb * T) if kb * T < 700.0 else 0.0
    return main + r * T / 2.0 + eps


class CBFDisturbanceObserver:
    """Sampled Das & Murray disturbance observer on ``d psi / dt`` (module equations D1-D3).

    ``xi(k+1) = lam xi(k) + (1 - lam)(a_e(k) + c psi(k))``, ``dhat(k) = c psi(k) - xi(k)``
    with ``lam = exp(-k_b dt)`` and ``c = (1 - lam) / dt``. See the module docstring for the
    error recursion, the bound :func:`dob_error_bound` and the timing convention.

    A batch of ``batch_size`` independent observers with the same gain is updated in one numpy
    call into preallocated buffers.

    Args:
        k_b: observer gain [1/s] (> 0); SPEC uses 10.
        dt: sample (control) period [s] (> 0).
        batch_size: ``None`` for a single observer (float estimates); an int N for a batch
            (arrays of shape (N,)).

    Attributes:
        lam: discrete pole ``exp(-k_b dt)`` in [0, 1).
        c: output gain ``(1 - lam) / dt`` [1/s].
    """

    def __init__(self, k_b: float, dt: float, *, batch_size: int | None = None) -> None:
        self.k_b = check.positive("k_b", k_b)
        self.dt = check.positive("dt", dt)
        self.lam = exp(-self.k_b * self.dt)
        # -expm1 keeps 1 - lam accurate when k_b dt is small.
        self._one_minus_lam = -expm1(-self.k_b * self.dt)
        self.c = self._one_minus_lam / self.dt
        batch_size = check.batch_size(batch_size)
        self.batched = batch_size is not None
        N = int(batch_size) if batch_size is not None else 1
        self.batch_size = N
        # The filter form (D1) is stored, not xi: it is the same recursion without the
        # cancellation c psi - xi of two large numbers when psi is large.
        self._dhat = np.zeros(N)
        self._psi = np.zeros(N)
        self._w = np.empty(N)
        self._ae = np.empty(N)
        self._ready = False

    @property
    def dhat(self) -> NDArray[np.float64] | float:
        """Estimate of ``b_e(t_k)`` (float, or a copy of shape (N,) for a batch)."""
        return self._dhat.copy() if self.batched else float(self._dhat[0])

    @property
    def xi(self) -> NDArray[np.float64] | float:
        """Internal state of the Das & Murray form, ``xi(k) = c psi(k) - dhat(k)``."""
        xi = self.c * self._psi - self._dhat
        return xi if self.batched else float(xi[0])

    def reset(
        self, psi0: ArrayLike, dhat0: ArrayLike = 0.0, *, mask: ArrayLike | None = None
    ) -> None:
        """Start at ``t_0`` with ``psi(0) = psi0`` and ``dhat(0) = dhat0`` (sets ``xi`` to match).

        Scalars are broadcast over a batch; arrays must have shape (N,). ``mask`` (a batch
        only, shape (N,) of bools): restart only those observers; the others keep their state.
        """
        psi = self._as_batch("psi0", psi0)
        dh = self._as_batch("dhat0", dhat0)
        if mask is None:
            self._psi[:] = psi
            self._dhat[:] = dh
        else:
            rows = check.batch_mask(mask, self.batch_size, self._ready)
            self._psi[rows] = psi[rows]
            self._dhat[rows] = dh[rows]
        self._ready = True

    def update(self, psi: ArrayLike, a_e: ArrayLike) -> None:
        """Absorb ``psi(k+1)`` and the known part ``a_e(k)`` of the period just ended (D1).

        Advances ``dhat`` from step k to step k+1. Non-finite input raises ``ValueError`` and
        leaves the state untouched.
        """
        if not self._ready:
            raise RuntimeError("CBFDisturbanceObserver.update called before reset(psi0)")
        w = self._w
        ae = self._ae
        try:
            np.subtract(psi, self._psi, out=w)
            np.copyto(ae, np.broadcast_to(np.asarray(a_e, dtype=float), ae.shape))
        except (ValueError, TypeError):
            raise ValueError(
                f"update: psi and a_e must be scalars or arrays of shape ({self.batch_size},)"
            ) from None
        if not (np.isfinite(w).all() and np.isfinite(ae).all()):
            raise ValueError(f"update: psi and a_e must be finite, got psi={psi!r}, a_e={a_e!r}")
        np.copyto(self._psi, psi)  # psi(k+1), written only after the checks
        w /= self.dt
        w -= ae
        w *= self._one_minus_lam
        self._dhat *= self.lam
        self._dhat += w

    def _as_batch(self, name: str, value: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(value, dtype=float)
        try:
            out = np.broadcast_to(arr, (self.batch_size,))
        except ValueError:
            raise ValueError(
                f"reset: {name} must be a scalar or have shape ({self.batch_size},), "
                f"got {arr.shape}"
            ) from None
        if not np.isfinite(out).all():
            raise ValueError(f"reset: {name} must be finite, got {value!r}")
        return out
