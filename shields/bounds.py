"""Provable ESO error bounds (paper Assumption 2, Lemmas 1-3, eq_19, eq_add2, eq_33).

Lemma 1 (disturbance). For the discrete ESO of eq_17 on the Euler-discretised plant eq_16, the
error of the total-disturbance estimate is ``f(k) - fhat(k) = (p * Delta f)(k)`` with ``p`` of
eq_19 (:func:`p_sequence`). Every term of eq_19 is non-negative for ``0 <= omega_o < 1``, so with
``|Delta f| <= l_f T`` (Assumption 2) ``|f - fhat| <= gamma = (sum_k p(k)) l_f T`` (eq_add2), and a
ramp ``f = l_f t`` attains it in steady state. The bound needs a zero initial error (observer
started at the true extended state); otherwise the initial error decays on top of it.

Closed form (used in the tests, not in the code path): ``sum_k p(k) = D^T (I - Phi + L C)^{-1} D``;
solving ``(L e_1^T - T A) w = e_n`` row by row gives ``w_1 = 1/L_n``, ``w_{j+1} = L_j w_1 / T``, so
``sum p = L_{n-1} / (T L_n) = n / (1 - omega_o)`` with ``n = r + 1``. Hence

    gamma = (r + 1) l_f T / (1 - exp(-omega_c T))  ->  (r + 1) l_f / omega_c   as T -> 0,

and ``gamma`` decreases monotonically to that continuous-time limit.

Lemma 2 (state). For the continuous ESO, the chain error ``e = z - zhat`` obeys
``e' = (A0 - L0 C0) e + B0 (f - fhat)``, so component-wise ``|e_i| <= ||(G B0)_i||_L1 gamma`` with
``G(s) = (sI - (A0 - L0 C0))^{-1}``; likewise ``|e_i'| <= ||(H B0)_i||_L1 gamma`` with
``H(s) = (A0 - L0 C0) G(s) + I`` (which has direct feedthrough ``I``), and the output-injection term
``L0 C0 (z - zhat)`` is bounded by ``||(L0 C0 G B0)_i||_L1 gamma``. The L1 norm of a transfer
function is the integral of the absolute value of its impulse response plus the absolute value of
its feedthrough. The eigenvalues of ``A0 - L0 C0`` are ``omega_c (exp(2 pi i k / n) - 1)``,
``k = 1..r``: distinct, so the impulse responses are sums of exponentials and are integrated exactly
between their zero crossings.

Lemma 3 (rate). ``||x'|| <= phi = max_{X x U} ||f(x) + g(x) u|| + b_f``.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import exp, factorial, sqrt
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from shields import _validation as check
from shields.observers.eso import continuous_gains

__all__ = [
    "BoundRow",
    "Channel",
    "ESOErrorBounds",
    "ESOErrorSchedule",
    "ESOGains",
    "StateErrorGains",
    "best_bandwidth",
    "bound_table",
    "cbf_margin",
    "discrete_error_bounds",
    "disturbance_error_bound",
    "disturbance_error_bound_continuous",
    "eq_33_margin",
    "eso_error_bounds",
    "eso_error_schedule",
    "eso_gains",
    "p_sequence",
    "state_derivative_bound",
    "state_error_gains",
    "steady_state_margin",
]

#: Relative size of the neglected tail when summing the series of eq_add2.
SERIES_RTOL = 1e-12


def p_sequence(r: int, omega_o: float, n: int) -> NDArray[np.float64]:
    """``p(1), ..., p(n)`` of paper eq_19 for relative degree ``r`` and discrete pole ``omega_o``.

    ``p(k) = 1`` for ``1 <= k <= r + 1`` and, for ``k >= r + 2``,
    ``p(k) = sum_{i=1}^{r+1} (1 - omega_o)^{i-1} / (i-1)!
    * prod_{j=1}^{i-1} (k - j) * omega_o^{k-i}``.
    """
    r = check.relative_degree(r)
    wo = check.unit_interval_open_right("omega_o", omega_o)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    return _p_terms(r, wo, 1, int(n))


def _p_terms(r: int, wo: float, k_first: int, k_last: int) -> NDArray[np.float64]:
    k = np.arange(k_first, k_last + 1, dtype=float)
    p = np.zeros_like(k)
    falling = np.ones_like(k)  # prod_{j=1}^{i-1} (k - j), built up with i
    for i in range(1, r + 2):
        if i > 1:
            falling *= k - (i - 1)
        with np.errstate(under="ignore"):
            # k <= r + 1 is overwritten below; clipping the exponent keeps 0**negative out.
            p += (1.0 - wo) ** (i - 1) / factorial(i - 1) * falling * wo ** np.maximum(k - i, 0)
    p[k <= r + 1] = 1.0
    return p


def _p_sum(r: int, wo: float) -> float:
    """``sum_{k>=1} p(k)``, summed in doubling chunks until the last chunk is below SERIES_RTOL.

    The terms are eventually geometric with ratio ``omega_o``, so once a whole chunk (as long as
    everything before it) adds less than ``SERIES_RTOL`` of the sum, the rest adds less still.
    """
    length = max(64, int(np.ceil(4.0 * (r + 1) / max(1.0 - wo, 1e-300))))
    total = float(_p_terms(r, wo, 1, length).sum())
    start = length + 1
    while True:
        chunk = float(_p_terms(r, wo, start, 2 * start - 1).sum())
        total += chunk
        if chunk <= SERIES_RTOL * total:
            return total
        start *= 2


def disturbance_error_bound(r: int, omega_c: float, T: float, l_f: float) -> float:
    """``gamma(omega_o, T) = (sum_k p(k)) l_f T`` of eq_add2 with ``omega_o = exp(-omega_c T)``.

    Args:
        r: relative degree of the output (>= 1).
        omega_c: observer bandwidth [rad/s].
        T: estimation sample time [s].
        l_f: bound on ``|df/dt|`` of the total disturbance (units of f per second).

    Returns:
        The bound on ``|f - fhat|`` of Lemma 1 (units of f).
    """
    r = check.relative_degree(r)
    w = check.positive("omega_c", omega_c)
    T = check.positive("T", T)
    l_f = check.nonnegative("l_f", l_f)
    return _p_sum(r, exp(-w * T)) * l_f * T


def disturbance_error_bound_continuous(r: int, omega_c: float, l_f: float) -> float:
    """The ``T -> 0`` limit of :func:`disturbance_error_bound`: ``(r + 1) l_f / omega_c``."""
    r = check.relative_degree(r)
    w = check.positive("omega_c", omega_c)
    return (r + 1) * check.nonnegative("l_f", l_f) / w


def discrete_error_bounds(
    r: int, omega_c: float, T: float, l_f: float, discretization: str = "euler"
) -> NDArray[np.float64]:
    """Component-wise error bounds of the discrete ESO as it runs (prediction form, eq_17).

    On the Euler plant eq_16 the error ``e = (z - zhat, f - fhat)`` is the convolution of
    ``Delta f`` with the impulse responses ``q_i(k) = e_i^T (Phi - L C)^{k-1} D``; with
    ``|Delta f| <= l_f T`` this gives ``|e_i| <= (sum_k |q_i(k)|) l_f T``, summed until the tail
    is below ``SERIES_RTOL``. The last entry equals :func:`disturbance_error_bound` (there all
    ``q`` are non-negative); the others are the sampled-data counterpart of Lemma 2's state
    bounds (for r = 1 they tend to ``||G B0||_L1 gamma = l_f / omega_c**2`` as T -> 0). They need
    a zero initial error, like Lemma 1.

    With ``discretization="zoh"`` the same sums are taken over the zero-order-hold observer's
    error dynamics (the plant model it is exact for has ``f`` held over each period; the
    sub-period variation of ``f`` is the caller's to add, e.g. ``l_f T / 2``).

    Returns:
        Array of shape (r + 1,): bounds on ``|z_1 - zhat_1|, ..., |z_r - zhat_r|, |f - fhat|``.
    """
    from shields.observers.eso import DiscreteESO  # local: the observer module imports nothing here

    r = check.relative_degree(r)
    eso = DiscreteESO(r, omega_c, T, discretization=discretization)  # type: ignore[arg-type]
    l_f = check.nonnegative("l_f", l_f)
    M = eso.error_matrix
    n = r + 1
    # The responses decay like k^r omega_o^k; propagate the n columns in blocks of steps.
    block = max(64, int(np.ceil(4.0 * n / max(1.0 - eso.omega_o, 1e-300))))
    Mb = np.linalg.matrix_power(M, block)
    powers = _matrix_powers(M, block)
    start = eso.D.copy()
    total = np.zeros(n)
    while True:
        chunk = np.abs(_times(powers, start[:, None])[:, :, 0]).sum(axis=0)
        total += chunk
        start = Mb @ start
        if np.all(chunk <= SERIES_RTOL * np.maximum(total, 1e-300)):
            return total * l_f * eso.T


@dataclass(frozen=True)
class ESOGains:
    """L1 gains of a discrete ESO's error ``e = (z - zhat, f - fhat)`` from each of its inputs.

    In prediction form (eq_17) with measurement ``y(k) = z_1(k) + n(k)`` the error obeys

        e(k+1) = M e(k) + D df(k) - L n(k) + w(k),     M = Phi - L C,

    with ``df(k) = f(k+1) - f(k)`` (``|df| <= l_f T`` by Assumption 2), the measurement noise
    ``n`` and ``w`` the error of the known part ``b + a u`` over the period, ``|w_i| <= |Gamma_i|
    delta`` (the known part evaluated at estimates or at noisy outputs, and the variation of
    ``f`` within the period, which the held-``f`` chain does not model). By superposition

        |e_i(k)| <= rate_i l_f T + noise_i nu + known_i delta + (|M^k| |e(0)|)_i

    with the L1 gains below (sums of absolute impulse responses, summed until the tail is below
    ``SERIES_RTOL``) and the decaying initial-error term (``|M^k|`` entry-wise; the poles sit at
    ``omega_o``, so it decays like ``k^r omega_o^k``). ``rate[-1]`` is Lemma 1's ``sum p``
    (the Euler form) or its zero-order-hold counterpart. ``noise`` grows with ``omega_c`` while
    ``rate l_f T`` falls (:func:`best_bandwidth`).

    Attributes:
        r, omega_c, T, discretization: the observer.
        rate, noise, known: gains, shape (r + 1,).
        transient: ``|M^k|`` for ``k = 0 .. K-1``, shape (K, r + 1, r + 1); beyond ``K`` every
            entry is below ``SERIES_RTOL`` of the largest and is treated as 0.
    """

    r: int
    omega_c: float
    T: float
    discretization: str
    rate: NDArray[np.float64]
    noise: NDArray[np.float64]
    known: NDArray[np.float64]
    transient: NDArray[np.float64]


def _matrix_powers(M: NDArray[np.float64], count: int) -> NDArray[np.float64]:
    """``M^k`` for ``k = 0 .. count - 1``, shape (count, n, n), by doubling: ``M^j M^f =
    M^(j + f)`` fills the next ``f`` entries at once."""
    n = M.shape[0]
    powers = np.empty((count, n, n))
    powers[0] = np.eye(n)
    filled, Mf = 1, M
    while filled < count:
        m = min(filled, count - filled)
        powers[filled : filled + m] = _times(powers[:m], Mf)
        Mf = Mf @ Mf
        filled += m
    return powers


def _times(stack: NDArray[np.float64], B: NDArray[np.float64]) -> NDArray[np.float64]:
    """``stack @ B`` for a stack of matrices (K, n, n) and one (n, q) as a single matrix
    product: numpy's batched matmul of tiny matrices is an order of magnitude slower."""
    K, n, _ = stack.shape
    return (stack.reshape(K * n, n) @ B).reshape(K, n, B.shape[1])


def eso_gains(r: int, omega_c: float, T: float, discretization: str = "zoh") -> ESOGains:
    """The :class:`ESOGains` of :class:`~shields.observers.eso.DiscreteESO` ``(r, omega_c, T)``."""
    from shields.observers.eso import DiscreteESO

    r = check.relative_degree(r)
    eso = DiscreteESO(r, omega_c, T, discretization=discretization)  # type: ignore[arg-type]
    M = eso.error_matrix
    n = r + 1
    block = max(64, int(np.ceil(4.0 * n / max(1.0 - eso.omega_o, 1e-300))))
    powers = _matrix_powers(M, block)
    Mb = powers[-1] @ M
    inputs = np.column_stack([eso.D, eso.L])
    total = np.zeros((n, 2))
    abs_total = np.zeros((n, n))
    first = np.abs(powers).copy()
    start = inputs.copy()
    start_abs = np.eye(n)
    chunks = [first]
    while True:
        chunk = np.abs(_times(powers, start)).sum(axis=0)
        chunk_abs = np.abs(_times(powers, start_abs)).sum(axis=0)
        total += chunk
        abs_total += chunk_abs
        start = Mb @ start
        start_abs = Mb @ start_abs
        done = np.all(chunk <= SERIES_RTOL * np.maximum(total, 1e-300)) and np.all(
            chunk_abs <= SERIES_RTOL * np.maximum(abs_total, 1e-300)
        )
        if done:
            break
        chunks.append(np.abs(_times(powers, start_abs)))
    transient = np.concatenate(chunks)
    peak = transient.max()
    alive = np.flatnonzero(transient.reshape(len(transient), -1).max(axis=1) > SERIES_RTOL * peak)
    transient = transient[: alive[-1] + 1]
    return ESOGains(
        r=r,
        omega_c=float(eso.omega_c),
        T=float(eso.T),
        discretization=str(discretization),
        rate=total[:, 0],
        noise=total[:, 1],
        known=abs_total @ np.abs(eso.Gamma),
        transient=transient,
    )


@dataclass(frozen=True)
class ESOErrorSchedule:
    """Component bounds of one ESO's error at every step: ``steady + transient[k]``.

    Attributes:
        steady: bound once the initial error has decayed, shape (r + 1,).
        transient: the initial-error term at ``k = 0 .. K-1``, shape (K, r + 1); 0 beyond.
        total: ``steady + transient`` as nested lists (fast scalar look-up per step).
    """

    steady: NDArray[np.float64]
    transient: NDArray[np.float64]

    @property
    def steps(self) -> int:
        """Number of steps with a transient term (``K``)."""
        return len(self.transient)

    def at(self, k: int) -> NDArray[np.float64]:
        """Bounds at step ``k`` (k >= 0), shape (r + 1,)."""
        if k < len(self.transient):
            return self.steady + self.transient[k]
        return self.steady.copy()

    def table(self) -> list[list[float]]:
        """``[steady + transient[k] for k < K] + [steady]`` as lists of floats."""
        rows = (self.steady[None, :] + self.transient).tolist()
        rows.append(self.steady.tolist())
        return rows


def eso_error_schedule(
    gains: ESOGains,
    *,
    rate: float,
    noise: float = 0.0,
    known: float = 0.0,
    initial: ArrayLike | None = None,
) -> ESOErrorSchedule:
    """Bounds of ``|z_i - zhat_i|`` and ``|f - fhat|`` at every step (see :class:`ESOGains`).

    Args:
        gains: the observer's gains.
        rate: ``l_f``, bound of ``|df/dt|`` [units of f per s].
        noise: bound of the measurement noise ``|n|`` [units of y].
        known: ``delta``, bound of the known part's error over a period [units of f].
        initial: bounds of ``|e(0)|`` component-wise, shape (r + 1,) (default 0: Lemma 1's
            setting, the observer started at the true extended state).
    """
    n = gains.r + 1
    rate = check.nonnegative("rate", rate)
    noise = check.nonnegative("noise", noise)
    known = check.nonnegative("known", known)
    e0 = np.zeros(n) if initial is None else np.asarray(initial, dtype=float).reshape(-1)
    if e0.shape != (n,) or not np.all(np.isfinite(e0)) or np.any(e0 < 0.0):
        raise ValueError(f"initial must be {n} finite non-negative bounds, got {initial!r}")
    steady = gains.rate * rate * gains.T + gains.noise * noise + gains.known * known
    if np.any(e0 > 0.0):
        transient = gains.transient @ e0
    else:
        transient = np.zeros((0, n))
    return ESOErrorSchedule(steady=steady, transient=transient)


def best_bandwidth(
    r: int,
    l_f: float,
    noise_bound: float,
    T: float,
    *,
    known: float = 0.0,
    omega_range: tuple[float, float] = (0.1, 20.0),
    discretization: str = "zoh",
    target: str = "disturbance",
) -> float:
    """The ``omega_c`` [rad/s] in ``omega_range`` that minimises the bound on ``|f - fhat|``
    (``target="disturbance"``) or on the chain states above the first, ``sum_j |z_j - zhat_j|``
    for ``j = 2 .. r`` (``target="state"``: for a chain whose total disturbance is read by
    nobody, such as a truncated one, and whose first level is read from its measurement; with
    ``r = 1`` nothing of its ESO is read, and the upper end is returned, the fastest to settle).

    The bound ``rate l_f T + noise nu + known delta`` (:class:`ESOGains`, steady state) has a
    rate term that falls with ``omega_c`` (like ``(r + 1) l_f / omega_c``) and a noise term that
    grows (like ``omega_c^(r+1)``-weighted differences of the noise); their sum is minimised by
    a bounded scalar search on ``log omega_c``. Without noise the bound falls monotonically and
    the upper end of ``omega_range`` is returned (the paper's 20 rad/s by default).
    """
    r = check.relative_degree(r)
    l_f = check.nonnegative("l_f", l_f)
    nu = check.nonnegative("noise_bound", noise_bound)
    T = check.positive("T", T)
    lo, hi = (
        check.positive("omega_range[0]", omega_range[0]),
        check.positive("omega_range[1]", omega_range[1]),
    )
    if lo > hi:
        raise ValueError(f"omega_range must be (low, high) with low <= high, got {omega_range!r}")

    if target not in ("disturbance", "state"):
        raise ValueError(f"target must be 'disturbance' or 'state', got {target!r}")
    if target == "state" and r == 1:
        return hi
    levels = slice(r, r + 1) if target == "disturbance" else slice(1, r)

    def total(log_w: float) -> float:
        g = eso_gains(r, float(np.exp(log_w)), T, discretization)
        return float(
            np.sum(g.rate[levels] * l_f * T + g.noise[levels] * nu + g.known[levels] * known)
        )

    if nu == 0.0 or lo == hi:
        return hi
    res = optimize.minimize_scalar(
        total, bounds=(np.log(lo), np.log(hi)), method="bounded", options={"xatol": 1e-3}
    )
    best = float(np.exp(res.x))
    # The bounded search does not evaluate the ends: keep an end if it is better.
    return min((lo, best, hi), key=lambda w: total(float(np.log(w))))


@dataclass(frozen=True)
class StateErrorGains:
    """Component-wise L1 norms of Lemma 2 (dimensionless multipliers of gamma).

    Attributes:
        G: ``||(G(s) B0)_i||_L1`` [s^(r-i+1) for component i = 1..r]:
            ``|z_i - zhat_i| <= G[i] gamma``.
        H: ``||(H(s) B0)_i||_L1`` including the feedthrough: ``|z_i' - zhat_i'| <= H[i] gamma``.
        LCG: ``||(L0 C0 G(s) B0)_i||_L1``: bound of the output-injection term per gamma.
    """

    G: NDArray[np.float64]
    H: NDArray[np.float64]
    LCG: NDArray[np.float64]


def _exp_sum_l1(lam: NDArray[np.complex128], c: NDArray[np.complex128]) -> float:
    """Exact ``int_0^inf |sum_i c_i exp(lam_i t)| dt`` for a real signal, Re(lam) < 0.

    The signal is split at its zero crossings (found on a fine grid and refined with brentq);
    on each piece the integral of the sum of exponentials is known in closed form.
    """
    if np.all(np.abs(c) == 0.0):
        return 0.0
    decay = float(-np.max(lam.real))

    def sig(t: float | NDArray[np.float64]) -> NDArray[np.float64]:
        return np.real(np.exp(np.multiply.outer(t, lam)) @ c)

    def integral(a: float, b: float) -> float:
        eb = 0.0 if np.isinf(b) else np.exp(lam * b)
        return float(np.real(np.sum(c * (eb - np.exp(lam * a)) / lam)))

    # Beyond t_end the envelope is below 1e-18 of its start: further crossings change nothing.
    t_end = 42.0 / decay
    grid = np.linspace(0.0, t_end, 20001)
    vals = sig(grid)
    edges = [0.0]
    for j in np.nonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0)[0]:
        edges.append(optimize.brentq(sig, grid[j], grid[j + 1], xtol=1e-15, rtol=1e-15))
    edges.append(np.inf)
    return float(sum(abs(integral(a, b)) for a, b in itertools.pairwise(edges)))


def state_error_gains(r: int, omega_c: float) -> StateErrorGains:
    """L1 norms of ``G(s) B0``, ``H(s) B0`` and ``L0 C0 G(s) B0`` of Lemma 2, component-wise.

    Computed from the impulse responses of the continuous ESO's chain error dynamics
    ``A0 - L0 C0`` (``L0`` = the first r gains of :func:`continuous_gains`), including the direct
    feedthrough ``B0`` of ``H``. For ``r = 1``: ``G = 1/(2 omega_c)``, ``H = 2``, ``LCG = 1``.
    """
    r = check.relative_degree(r)
    w = check.positive("omega_c", omega_c)
    L0 = continuous_gains(r, w)[:r]
    A0L = np.eye(r, k=1)
    A0L[:, 0] -= L0
    B0 = np.zeros(r)
    B0[-1] = 1.0
    lam, V = np.linalg.eig(A0L)
    coeff = np.linalg.solve(V, B0.astype(complex))  # e^{At} B0 = V diag(e^{lam t}) coeff
    G = np.array([_exp_sum_l1(lam, V[i] * coeff) for i in range(r)])
    AV = A0L @ V
    H = np.array([_exp_sum_l1(lam, AV[i] * coeff) for i in range(r)]) + np.abs(B0)
    LCG = np.abs(L0) * G[0]
    return StateErrorGains(G=G, H=H, LCG=LCG)


@dataclass(frozen=True)
class ESOErrorBounds:
    """All bounds of one ESO channel (Lemmas 1-2) in physical units.

    Attributes:
        r, omega_c, T, l_f: the settings they were computed for.
        gamma: ``|f - fhat| <= gamma`` (Lemma 1).
        gains: the dimensionless :class:`StateErrorGains`.
        state: ``|z_i - zhat_i| <= state[i]``.
        state_rate: ``|z_i' - zhat_i'| <= state_rate[i]``.
        injection: ``|(L0 C0 (z - zhat))_i| <= injection[i]``.
    """

    r: int
    omega_c: float
    T: float
    l_f: float
    gamma: float
    gains: StateErrorGains
    state: NDArray[np.float64]
    state_rate: NDArray[np.float64]
    injection: NDArray[np.float64]


def eso_error_bounds(r: int, omega_c: float, T: float, l_f: float) -> ESOErrorBounds:
    """Lemma 1 and Lemma 2 bounds of one ESO channel; see :class:`ESOErrorBounds`."""
    gamma = disturbance_error_bound(r, omega_c, T, l_f)
    gains = state_error_gains(r, omega_c)
    return ESOErrorBounds(
        r=int(r),
        omega_c=float(omega_c),
        T=float(T),
        l_f=float(l_f),
        gamma=gamma,
        gains=gains,
        state=gains.G * gamma,
        state_rate=gains.H * gamma,
        injection=gains.LCG * gamma,
    )


MarginMode = Literal["rigorous", "steady_state"]


def eq_33_margin(
    grads: Sequence[Sequence[Any]], norm_sums: Sequence[float], gammas: Sequence[float]
) -> Any:
    """The ESO part of eq_33's margin, ``sum_k ||grad_k|| (||H B0|| + ||L0 C0 G B0||)_k gamma_k``.

    The one implementation of eq_33's first term: the shield, the batch shield and
    :func:`cbf_margin` call it. Floats or arrays (one column per sub-env of a batch).

    Args:
        grads: per ESO channel, the gradient of the barrier (or HOCBF function) with respect to
            the channel's chain state at the estimate (entries: floats or arrays).
        norm_sums: per channel, ``||H B0||_L1 + ||L0 C0 G B0||_L1`` (Euclidean over the chain's
            components, :class:`StateErrorGains`); dimensionless.
        gammas: per channel, Lemma 1's bound of ``|f - fhat|``.

    The gradient-mismatch term ``||h_x(x) - h_x(xhat)|| phi`` is the plant's (it depends on
    the barrier); see ``rigorous_extra`` of the adapters and ``grad_lipschitz`` of
    :func:`cbf_margin`.
    """
    total: Any = 0.0
    for g, s, gamma in zip(grads, norm_sums, gammas, strict=False):
        sq = sum(v * v for v in g)
        total = total + (np.sqrt(sq) if isinstance(sq, np.ndarray) else sqrt(sq)) * s * gamma
    return total


def steady_state_margin(coeffs: Sequence[Any], channels: Sequence[tuple[int, float]]) -> Any:
    """The paper's remark on eq_33: norm sum 1, no gradient mismatch, ``sum_k |bd_k| gamma_k``.

    Args:
        coeffs: the row's coefficient of each disturbance channel (``bd = h_x B0`` per channel;
            floats or arrays).
        channels: per ESO, ``(index into coeffs of its disturbance channel, gamma)``.
    """
    total: Any = 0.0
    for channel, gamma in channels:
        total = total + abs(coeffs[channel]) * gamma
    return total


def cbf_margin(
    grad: ArrayLike,
    bounds: ESOErrorBounds,
    mode: MarginMode = "rigorous",
    *,
    grad_lipschitz: float = 0.0,
    phi: float = 0.0,
) -> float:
    """The amount eq_33 subtracts from the CBF condition for one ESO channel.

    Args:
        grad: gradient of the barrier (or of the HOCBF function) with respect to this channel's
            chain state ``(z_1, ..., z_r)`` at the estimate; its last entry multiplies ``B0 f``.
        bounds: the channel's :class:`ESOErrorBounds`.
        mode: ``"rigorous"``: ``||grad|| (||H B0|| + ||L0 C0 G B0||) gamma
            + grad_lipschitz ||G B0|| gamma phi`` (the last term bounds
            ``||h_x(x) - h_x(xhat)|| phi`` through Lemma 2); ``"steady_state"``: the paper's
            remark, norm sum set to one and the gradient mismatch to zero: ``|grad_r| gamma``.
        grad_lipschitz: Lipschitz constant of the gradient in the chain state (0 for linear h).
        phi: the Lemma 3 rate bound (only used with a nonzero ``grad_lipschitz``).

    Vector norms over the r components are Euclidean (Cauchy-Schwarz on the component bounds).
    The first term is :func:`eq_33_margin`'s, the steady-state one :func:`steady_state_margin`'s
    (the functions the shields use).
    """
    g = np.asarray(grad, dtype=float).reshape(-1)
    if g.shape != (bounds.r,):
        raise ValueError(f"grad must have {bounds.r} entries (the chain state), got {g.shape}")
    if not np.all(np.isfinite(g)):
        raise ValueError("grad must be finite")
    if mode == "steady_state":
        return float(steady_state_margin((float(g[-1]),), ((0, bounds.gamma),)))
    if mode != "rigorous":
        raise ValueError(f"unknown margin mode {mode!r}; valid: 'rigorous', 'steady_state'")
    gains = bounds.gains
    norm_sum = float(np.linalg.norm(gains.H) + np.linalg.norm(gains.LCG))
    total = float(eq_33_margin((g.tolist(),), (norm_sum,), (bounds.gamma,)))
    lip = check.nonnegative("grad_lipschitz", grad_lipschitz)
    if lip > 0.0:
        total += lip * float(np.linalg.norm(bounds.state)) * check.nonnegative("phi", phi)
    return float(total)


def state_derivative_bound(
    f: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    g: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    x_low: ArrayLike,
    x_high: ArrayLike,
    u_low: ArrayLike,
    u_high: ArrayLike,
    b_f: float,
    *,
    points_per_axis: int = 21,
    refine: int = 8,
) -> float:
    """``phi = max_{x in X, u in U} ||f(x) + g(x) u|| + b_f`` of Lemma 3 over boxes X and U.

    ``f`` maps a batch of states (N, n) to (N, n); ``g`` maps (N, n) to (N, n, m) (or (N, n) for
    one input). The norm is convex in u, so its maximum over the box U is at a vertex of U; over X
    it is found on a grid of ``points_per_axis`` per state axis and refined by bounded local search
    from the ``refine`` best grid points. This is a numerical maximum (exact for the affine and
    polynomial plants of the examples; for a general f it is as good as the search).
    """
    xl = np.atleast_1d(np.asarray(x_low, dtype=float))
    xh = np.atleast_1d(np.asarray(x_high, dtype=float))
    ul = np.atleast_1d(np.asarray(u_low, dtype=float))
    uh = np.atleast_1d(np.asarray(u_high, dtype=float))
    if xl.shape != xh.shape or ul.shape != uh.shape:
        raise ValueError("box bounds must have matching shapes (x_low/x_high, u_low/u_high)")
    for name, arr in (("x_low", xl), ("x_high", xh), ("u_low", ul), ("u_high", uh)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite")
    if np.any(xl > xh) or np.any(ul > uh):
        raise ValueError("box lower bounds must not exceed upper bounds")
    b_f = check.nonnegative("b_f", b_f)
    m = ul.size
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(ul, uh, strict=True)])).reshape(m, -1).T

    def norms(X: NDArray[np.float64]) -> NDArray[np.float64]:
        F = np.asarray(f(X), dtype=float).reshape(X.shape[0], -1)
        Gm = np.asarray(g(X), dtype=float).reshape(X.shape[0], F.shape[1], m)
        vals = F[:, None, :] + np.einsum("nim,cm->nci", Gm, corners)
        return np.linalg.norm(vals, axis=2).max(axis=1)

    axes = [np.linspace(a, b, points_per_axis if b > a else 1) for a, b in zip(xl, xh, strict=True)]
    X = np.array(np.meshgrid(*axes, indexing="ij")).reshape(xl.size, -1).T
    vals = norms(X)
    best = float(vals.max())
    for j in np.argsort(vals)[::-1][:refine]:
        res = optimize.minimize(
            lambda z: -norms(z[None, :])[0],
            X[j],
            method="L-BFGS-B",
            bounds=list(zip(xl, xh, strict=True)),
        )
        best = max(best, float(-res.fun))
    return best + b_f


@dataclass(frozen=True)
class Channel:
    """One ESO channel for a bound table: a name, its relative degree, l_f and barrier gradient.

    ``grad`` is the gradient of the barrier (or HOCBF function) with respect to the channel's
    chain state at the point where the margin is reported.
    """

    name: str
    r: int
    l_f: float
    grad: tuple[float, ...]
    omega_c: float = 20.0


@dataclass(frozen=True)
class BoundRow:
    """One row of :func:`bound_table`."""

    channel: Channel
    T: float
    omega_o: float
    bounds: ESOErrorBounds
    margin_steady_state: float
    margin_rigorous: float


def bound_table(channels: list[Channel], sample_times: list[float]) -> list[BoundRow]:
    """Lemma 1-2 bounds and the eq_33 CBF margins (both modes) for each channel and T."""
    rows = []
    for T in sample_times:
        for ch in channels:
            b = eso_error_bounds(ch.r, ch.omega_c, T, ch.l_f)
            rows.append(
                BoundRow(
                    channel=ch,
                    T=float(T),
                    omega_o=exp(-ch.omega_c * T),
                    bounds=b,
                    margin_steady_state=cbf_margin(ch.grad, b, "steady_state"),
                    margin_rigorous=cbf_margin(ch.grad, b, "rigorous"),
                )
            )
    return rows
