"""Extended state observers (ESO) for one output of relative degree r (paper eq_13 to eq_17).

One measured output y of relative degree r is brought to the chain (normal) form, paper eq_add::

    z_1' = z_2, ..., z_{r-1}' = z_r,   z_r' = b(z) + a(z) u + d,   y = z_1,

and the total disturbance f = b(z) - b(zhat) + (a(z) - a(zhat)) u + d becomes the extended state
z_{r+1}. The observer state is ``xhat = (zhat_1, ..., zhat_r, fhat)`` of length ``n = r + 1``.

Both observers are parametrised by one bandwidth ``omega_c`` [rad/s] (SPEC section 3):

* ``ContinuousESO`` (eq_14): all eigenvalues of ``A - L C`` at ``-omega_c``, which gives
  ``L_j = C(n, j) omega_c**j``.
* ``DiscreteESO`` (eq_17) with sample time ``T``: Euler form ``Phi = I + T A`` of the chain, input
  through ``Gamma = T B``, prediction form, all eigenvalues of ``Phi - L C`` at
  ``omega_o = exp(-omega_c T)`` (the z = e^{sT} map of the paper's remark), which gives
  ``L_j = C(n, j) (1 - omega_o)**j / T**(j - 1)``.

Derivation of the discrete gains: with ``z = 1 + T s`` one has ``zI - Phi + L C = T (sI - A) + L C``
and, because ``(A, C)`` is a chain read at its top, ``det(sI - A + l C) = s^n + l_1 s^{n-1} + ... +
l_n``. Hence ``det(zI - Phi + L C) = sum_j L_j T^{j-1} (z - 1)^{n-j}`` (``L_0 = 1``), and matching
``(z - omega_o)^n = ((z - 1) + (1 - omega_o))^n`` term by term gives the formula above. As
``T -> 0``, ``(1 - omega_o) / T -> omega_c``, so ``L_j / T -> C(n, j) omega_c**j``: the discrete
observer tends to the Euler discretisation of the continuous one.

With exactly this form, the error ``e = x - xhat`` of the Euler-discretised extended plant (eq_16)
obeys ``e(k+1) = (Phi - L C) e(k) + D Delta f(k)``, so ``f - fhat = p * Delta f`` where ``p`` is the
impulse response ``p(k) = D^T (Phi - L C)^{k-1} D``; this is the paper's eq_19 (tested).
"""

from __future__ import annotations

from collections.abc import Callable
from math import comb, exp, factorial, isfinite
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shields import _validation as check

__all__ = [
    "ContinuousESO",
    "DiscreteESO",
    "KnownPart",
    "chain_matrices",
    "continuous_gains",
    "discrete_gains",
    "zoh_gains",
]

Discretization = Literal["euler", "zoh"]

#: The model part the observer knows, ``b(zhat) + a(zhat) u``. For a single observer it is called
#: with ``zhat`` of shape (r,) and ``u`` a float and returns a float; for a batch of N observers
#: with ``zhat`` of shape (N, r) and ``u`` of shape (N,) and returns shape (N,).
KnownPart = Callable[
    [NDArray[np.float64], NDArray[np.float64] | float], NDArray[np.float64] | float
]


def chain_matrices(
    r: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Continuous extended chain of paper eq_13 for relative degree ``r``.

    Returns ``(A, B, C, D)`` with ``A`` the (r+1)x(r+1) shift (ones on the superdiagonal), ``B`` the
    input vector into ``z_r`` (index r-1), ``C = e_1^T`` the output row and ``D = e_{r+1}`` the
    disturbance-rate input into the extended state.
    """
    r = check.relative_degree(r)
    n = r + 1
    A = np.eye(n, k=1)
    B = np.zeros(n)
    B[r - 1] = 1.0
    C = np.zeros(n)
    C[0] = 1.0
    D = np.zeros(n)
    D[r] = 1.0
    return A, B, C, D


def continuous_gains(r: int, omega_c: float) -> NDArray[np.float64]:
    """Gains ``L_j = C(r+1, j) omega_c**j`` placing all eigenvalues of ``A - L C`` at ``-omega_c``.

    ``omega_c`` is the observer bandwidth in rad/s.
    """
    r = check.relative_degree(r)
    w = check.positive("omega_c", omega_c)
    n = r + 1
    return np.array([comb(n, j) * w**j for j in range(1, n + 1)])


def discrete_gains(r: int, omega_o: float, T: float) -> NDArray[np.float64]:
    """Gains placing all eigenvalues of ``Phi - L C`` (``Phi = I + T A``) at ``omega_o``.

    ``L_j = C(r+1, j) (1 - omega_o)**j / T**(j-1)``; ``omega_o`` in [0, 1), ``T`` in seconds.
    """
    r = check.relative_degree(r)
    wo = check.unit_interval_open_right("omega_o", omega_o)
    T = check.positive("T", T)
    n = r + 1
    return np.array([comb(n, j) * (1.0 - wo) ** j / T ** (j - 1) for j in range(1, n + 1)])


def zoh_gains(r: int, omega_o: float, T: float) -> NDArray[np.float64]:
    """Gains placing all eigenvalues of ``Phi - L C`` at ``omega_o`` for ``Phi = exp(A T)``.

    In the scaled coordinates ``x~_i = T^(i-1) x_i`` the zero-order-hold chain is the
    T-independent matrix ``P_ij = 1/(j-i)!``; Ackermann's formula there is well conditioned, and
    ``L_i = L~_i / T^(i-1)``.
    """
    r = check.relative_degree(r)
    wo = check.unit_interval_open_right("omega_o", omega_o)
    T = check.positive("T", T)
    n = r + 1
    P = np.array([[1.0 / factorial(j - i) if j >= i else 0.0 for j in range(n)] for i in range(n)])
    obs = np.array([np.linalg.matrix_power(P, k)[0] for k in range(n)])
    char = np.linalg.matrix_power(P - wo * np.eye(n), n)
    L_scaled = char @ np.linalg.solve(obs, np.eye(n)[-1])
    return L_scaled / T ** np.arange(n)


class ContinuousESO:
    """Continuous-time ESO of paper eq_14 for one output of relative degree ``r``.

    ``xhat' = A xhat + B (b(zhat) + a(zhat) u) + L (y - C xhat)`` with all eigenvalues of
    ``A - L C`` at ``-omega_c``. The class holds the matrices and evaluates the right-hand side;
    integrating it is the caller's business (the shields run the discrete observer).

    Args:
        r: relative degree of the output (>= 1).
        omega_c: observer bandwidth [rad/s] (> 0).

    Attributes:
        A, B, C, D: the extended chain of eq_13 (see :func:`chain_matrices`).
        L: observer gain, shape (r+1,).
        A0, B0, C0, L0: the r-dimensional blocks used by Lemma 2.
    """

    def __init__(self, r: int, omega_c: float) -> None:
        self.r = check.relative_degree(r)
        self.n = self.r + 1
        self.omega_c = check.positive("omega_c", omega_c)
        self.A, self.B, self.C, self.D = chain_matrices(self.r)
        self.L = continuous_gains(self.r, self.omega_c)
        self.A0 = self.A[: self.r, : self.r].copy()
        self.B0 = self.A[: self.r, self.r].copy()
        self.C0 = self.C[: self.r].copy()
        self.L0 = self.L[: self.r].copy()

    @property
    def error_matrix(self) -> NDArray[np.float64]:
        """``A - L C``: the estimation error obeys ``e' = (A - L C) e + D f'``."""
        return self.A - np.outer(self.L, self.C)

    def rhs(self, xhat: ArrayLike, y: ArrayLike, known: ArrayLike = 0.0) -> NDArray[np.float64]:
        """Observer right-hand side ``xhat'`` for state(s) ``xhat`` (shape (n,) or (N, n)).

        ``y`` is the measurement (scalar or (N,)), ``known`` the value of ``b(zhat) + a(zhat) u``.
        """
        xh = np.asarray(xhat, dtype=float)
        innov = np.asarray(y, dtype=float) - xh[..., 0]
        out = np.zeros_like(xh)
        out[..., :-1] = xh[..., 1:]
        out[..., self.r - 1] += known
        out += np.multiply.outer(innov, self.L)
        return out


class DiscreteESO:
    """Discrete ESO of paper eq_17 (prediction form) for one output of relative degree ``r``.

    ``xhat(k+1) = Phi xhat(k) + Gamma (b(zhat(k)) + a(zhat(k)) u(k)) + L (y(k) - C xhat(k))`` with
    ``Phi = I + T A``, ``Gamma = T B`` and all eigenvalues of ``Phi - L C`` at
    ``omega_o = exp(-omega_c T)``.

    ``discretization="zoh"`` uses the exact zero-order-hold chain instead, ``Phi = exp(A T)`` and
    ``Gamma = int_0^T exp(A s) B ds``, with the gains of :func:`zoh_gains`. On a sampled plant
    whose input is held over each period this chain is exact, so a jump of ``u`` between periods
    does not leak into the total disturbance; with the Euler chain and ``r >= 2`` it does (the
    position's second difference straddles two input periods), which breaks Assumption 2 at
    coarse ``T``. Lemma 1's ``p`` of eq_19 belongs to the Euler form; for the ZOH form the
    bounds are computed from its own error dynamics (:func:`shields.bounds.discrete_error_bounds`).

    Timing (SPEC section 3): the estimate available when ``u(k)`` is chosen is the one predicted at
    step k-1 (:attr:`xhat`); :meth:`update` then absorbs ``y(k)`` together with ``u(k)`` and
    predicts step k+1.

    A batch of ``batch_size`` independent observers with the same gains is updated in one numpy
    call; the matrices are built once here and never per step.

    Args:
        r: relative degree of the output (>= 1).
        omega_c: continuous-time bandwidth [rad/s] (> 0), mapped to ``omega_o = exp(-omega_c T)``.
        T: sample time [s] (> 0).
        known: optional callable for ``b(zhat) + a(zhat) u`` (see :data:`KnownPart`). Without
            it, and without a ``known=`` value passed to :meth:`update`, the known part is zero
            (the whole plant is left to the extended state).
        batch_size: ``None`` for a single observer (arrays of shape (n,)); an int N for a batch
            (arrays of shape (N, n)).

    Attributes:
        Phi, Gamma, L, C, D: the observer matrices (read-only by convention; never rebuilt).
        omega_o: the discrete pole location in [0, 1).
    """

    def __init__(
        self,
        r: int,
        omega_c: float,
        T: float,
        *,
        known: KnownPart | None = None,
        batch_size: int | None = None,
        discretization: Discretization = "euler",
    ) -> None:
        self.r = check.relative_degree(r)
        self.n = self.r + 1
        self.omega_c = check.positive("omega_c", omega_c)
        self.T = check.positive("T", T)
        self.omega_o = exp(-self.omega_c * self.T)
        A, B, C, D = chain_matrices(self.r)
        if discretization == "euler":
            self.Phi = np.eye(self.n) + self.T * A
            self.Gamma = self.T * B
            self.L = discrete_gains(self.r, self.omega_o, self.T)
        elif discretization == "zoh":
            powers = np.arange(self.n)
            # exp(A T) of the shift: T^(j-i)/(j-i)! above the diagonal.
            self.Phi = np.array(
                [
                    [self.T ** (j - i) / factorial(j - i) if j >= i else 0.0 for j in powers]
                    for i in powers
                ]
            )
            self.Gamma = np.array(
                [
                    self.T ** (self.r - i) / factorial(self.r - i) if i < self.r else 0.0
                    for i in powers
                ]
            )
            self.L = zoh_gains(self.r, self.omega_o, self.T)
        else:
            raise ValueError(f"unknown discretization {discretization!r}; valid: 'euler', 'zoh'")
        self.discretization = discretization
        self.C = C
        self.D = D
        if known is not None and not callable(known):
            raise TypeError(f"known must be a callable b(zhat) + a(zhat) u, got {known!r}")
        self.known = known
        batch_size = check.batch_size(batch_size)
        self.batched = batch_size is not None
        N = int(batch_size) if batch_size is not None else 1
        self.batch_size = N
        self._x = np.zeros((N, self.n))
        self._buf = np.empty((N, self.n))
        self._tmp = np.empty((N, self.n))
        self._innov = np.empty(N)
        self._known = np.empty(N)
        self._PhiT = np.ascontiguousarray(self.Phi.T)
        # A single observer runs on Python floats: numpy's per-call overhead on arrays of 2-5
        # entries costs more than the arithmetic. Rows of Phi as (column, value) pairs, zeros
        # dropped (Phi is upper triangular).
        self._s: list[float] = [0.0] * self.n
        self._phi_rows = tuple(
            tuple((j, float(self.Phi[i, j])) for j in range(self.n) if self.Phi[i, j] != 0.0)
            for i in range(self.n)
        )
        self._gamma_f = tuple(float(g) for g in self.Gamma)
        self._L_f = tuple(float(v) for v in self.L)
        self._step = _compile_step(self._phi_rows, self._gamma_f, self._L_f)

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        del state["_step"]  # generated code: rebuilt on unpickling
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._step = _compile_step(self._phi_rows, self._gamma_f, self._L_f)

    @property
    def error_matrix(self) -> NDArray[np.float64]:
        """``Phi - L C``: the error obeys ``e(k+1) = (Phi - L C) e(k) + D Delta f(k)``."""
        return self.Phi - np.outer(self.L, self.C)

    @property
    def xhat(self) -> NDArray[np.float64]:
        """Current estimate ``(zhat_1..zhat_r, fhat)``: shape (n,) or (N, n).

        A live view for a batch; a fresh copy for a single observer (whose state is floats).
        """
        return self._x if self.batched else np.array(self._s)

    @property
    def zhat(self) -> NDArray[np.float64]:
        """State estimate ``(zhat_1, ..., zhat_r)`` (view for a batch, copy for a single one)."""
        return self._x[:, : self.r] if self.batched else np.array(self._s[: self.r])

    @property
    def fhat(self) -> NDArray[np.float64] | float:
        """Total-disturbance estimate (float for a single observer, (N,) for a batch)."""
        return self._x[:, self.r].copy() if self.batched else self._s[self.r]

    def value(self, i: int) -> float:
        """Entry ``i`` of a single observer's estimate as a float (no array is made)."""
        return self._s[i]

    def values(self) -> list[float]:
        """A single observer's whole estimate as the internal list of floats (do not modify)."""
        return self._s

    def reset(
        self,
        y0: ArrayLike,
        z0: ArrayLike | None = None,
        f0: ArrayLike = 0.0,
    ) -> None:
        """Initialise from the first measurement: ``zhat = (y0, 0, ..., 0)``, ``fhat = f0``.

        ``z0`` (shape (r,) or (N, r)) overrides the whole chain estimate when the initial
        derivatives are known (Lemma 1 holds from k = 0 only when ``xhat(0) = x(0)``; otherwise
        the initial error decays as ``omega_o**k`` on top of the bound).
        """
        y0a = np.broadcast_to(np.asarray(y0, dtype=float), (self.batch_size,))
        if not np.all(np.isfinite(y0a)):
            raise ValueError(f"reset: y0 must be finite, got {y0!r}")
        self._x[:] = 0.0
        if z0 is None:
            self._x[:, 0] = y0a
        else:
            z0a = np.asarray(z0, dtype=float)
            try:
                self._x[:, : self.r] = np.broadcast_to(z0a, (self.batch_size, self.r))
            except ValueError:
                raise ValueError(
                    f"reset: z0 must have shape ({self.r},) or ({self.batch_size}, {self.r}), "
                    f"got {z0a.shape}"
                ) from None
        f0a = np.broadcast_to(np.asarray(f0, dtype=float), (self.batch_size,))
        self._x[:, self.r] = f0a
        if not np.all(np.isfinite(self._x)):
            raise ValueError("reset: initial estimate must be finite")
        self._s = self._x[0].tolist()

    def update(self, y: ArrayLike, u: ArrayLike = 0.0, *, known: ArrayLike | None = None) -> None:
        """Absorb ``y(k)`` with ``u(k)`` and predict ``xhat(k+1)`` (eq_17).

        ``known`` is the value of ``b(zhat(k)) + a(zhat(k)) u(k)``; when omitted it is evaluated
        with the ``known`` callable given at construction (zero if none). A non-finite measurement
        raises ``ValueError`` and leaves the estimate untouched.
        """
        if not self.batched:
            self._update_single(y, u, known)
            return
        x = self._x
        innov = self._innov
        np.subtract(y, x[:, 0], out=innov)
        if not np.isfinite(innov).all():
            raise ValueError(f"DiscreteESO.update: measurement must be finite, got {y!r}")
        if known is None:
            if self.known is None:
                known_val: ArrayLike = 0.0
            elif self.batched:
                known_val = self.known(x[:, : self.r], np.broadcast_to(u, (self.batch_size,)))
            else:
                known_val = self.known(x[0, : self.r], float(u))
        else:
            known_val = known
        buf = self._buf
        np.matmul(x, self._PhiT, out=buf)
        kv = self._known
        kv[...] = known_val
        if not np.isfinite(kv).all():
            raise ValueError(f"DiscreteESO.update: known part must be finite, got {known_val!r}")
        tmp = self._tmp
        np.multiply(kv[:, None], self.Gamma, out=tmp)
        buf += tmp
        np.multiply(innov[:, None], self.L, out=tmp)
        buf += tmp
        x[...] = buf

    def _update_single(self, y: ArrayLike, u: ArrayLike, known: ArrayLike | None) -> None:
        st = self._s
        innov = float(y) - st[0]  # type: ignore[arg-type]
        if not isfinite(innov):
            raise ValueError(f"DiscreteESO.update: measurement must be finite, got {y!r}")
        if known is None:
            kv = 0.0 if self.known is None else float(self.known(np.array(st[: self.r]), float(u)))  # type: ignore[arg-type]
        else:
            kv = float(known)  # type: ignore[arg-type]
        if not isfinite(kv):
            raise ValueError(f"DiscreteESO.update: known part must be finite, got {known!r}")
        self._s = self._step(*st, kv, innov)


def _compile_step(
    rows: tuple[tuple[tuple[int, float], ...], ...],
    gamma: tuple[float, ...],
    gains: tuple[float, ...],
) -> Callable[..., list[float]]:
    """Straight-line float code for one observer step, with Phi, Gamma and L inlined.

    ``step(s_0, ..., s_r, known, innovation) -> [s_0', ..., s_r']``. Generated once per
    observer; on 2-5 states this runs several times faster than a loop or numpy.
    """
    n = len(rows)
    names = [f"s{i}" for i in range(n)]
    exprs = []
    for i, row in enumerate(rows):
        parts = [names[j] if v == 1.0 else f"{v!r} * {names[j]}" for j, v in row]
        if gamma[i] != 0.0:
            parts.append(f"{gamma[i]!r} * kv")
        if gains[i] != 0.0:
            parts.append(f"{gains[i]!r} * e")
        exprs.append(" + ".join(parts) if parts else "0.0")
    src = f"def step({', '.join(names)}, kv, e):\n    return [{', '.join(exprs)}]\n"
    namespace: dict[str, object] = {}
    exec(src, namespace)  # constants only: no outside input reaches the source
    return namespace["step"]  # type: ignore[return-value]
