"""proxsuite dense QP backend: one solver object per shield, updated and warm-started."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ._common import (
    FloatArray,
    QPInputError,
    QPResult,
    QPStatus,
    as_float_array,
    check_problem,
)
from .exact import _solve_batch

__all__ = ["DenseQP"]

_F64 = np.dtype(np.float64)
_NAMES = ("P", "q", "C", "l", "u", "lb", "ub")
_clock = time.perf_counter


class DenseQP:
    """Warm-started proxsuite ``proxqp.dense.QP`` for a QP of fixed dimensions.

    The proxsuite object is built once here; the first :meth:`solve` calls ``init`` and later
    calls ``update`` with only the data that changed since the previous call (a new P or C
    forces a refactorisation; when nothing changed, ``update`` is skipped), then ``solve``
    from the previous primal-dual point. Changes are detected by value, so the caller may pass
    fresh arrays every step or refill the same arrays in place.

    Settings differ from proxsuite's defaults on purpose:

    * ``eps_abs`` 1e-9 and ``eps_rel`` 0: the shield compares u_safe with u_ref and with other
      methods, so the solution has to be tight, not 1e-5.
    * ``check_duality_gap`` on: without it proxsuite can stop on small primal and dual residuals
      with a wrong active set after a warm start (x off by ~1e-6 on a 2-variable box QP, up to
      ~1e-3 on the shields' recorded QPs).
    * ``max_iter`` 200, ``max_iter_in`` 200: proxsuite rarely detects infeasibility of these
      problems; it runs to the iteration limit (up to seconds with its defaults, 10^4 outer x
      1500 inner). A feasible problem here converges in tens of iterations.

    When proxsuite does not report success, the problem is classified with the exact
    active-set solver (n <= 2): infeasible -> ``found=False``, status ``"primal_infeasible"``,
    ``x`` = the least-violation point (:func:`shields.qp.solve_small_qp_batch`); feasible ->
    ``found=True``, status ``"solved_exact_fallback"`` with the exact solution (set
    ``exact_fallback=False`` to get ``found=False``, status ``"max_iter_reached"`` and proxsuite's
    last iterate instead). The next solve after a failure starts cold, because the diverged
    multipliers are a poor warm start.

    Cost, for n <= 2 (measured on a 2-core x86 machine): proxsuite's ``update`` + ``solve``
    take ~1-2 us per call plus ~2.5-3.5 us per iteration, and the shields' QPs need 3-5 of them
    at ``eps_abs`` 1e-9, warm or cold (its defaults, 1e-5 without the gap test, still take 1-3:
    9-12 us), so ~15-20 us per step; with ``check=False`` this class adds ~2 us of Python (the
    change test of each array passed, the copies of x and z, the result). A step the free check
    answers costs ~6-9 us instead, all of it Python. With ``check=True`` the validation of every
    call dominates (~40 us).

    Args:
        n: Number of variables.
        m: Number of general rows (l <= C x <= u).
        box: Whether the problem has box bounds lb <= x <= ub (handled natively by proxsuite).
        eps_abs: Absolute tolerance on the primal and dual residuals and the duality gap.
        max_iter: Outer (proximal) iterations before giving up.
        max_iter_in: Inner iterations per outer iteration.
        warm_start: Start each solve from the previous result.
        check: Validate the data on every call; when False only the first call is validated
            (later calls still convert non-float64 or wrongly shaped input, without the
            finiteness and sign checks).
        exact_fallback: On a proxsuite failure of a feasible problem, return the exact solution.
        eps_infeasible: proxsuite's ``eps_primal_inf``/``eps_dual_inf``. Its default 1e-4
            declares about 1 % of random feasible 1- and 2-variable problems infeasible.
        free_check: with a diagonal positive P, first try the box-clipped unconstrained
            minimiser ``clip(-q / diag(P), lb, ub)``: if it meets every row it is the exact
            optimum (the rows inactive, the box separable), and proxsuite is not called
            (``iterations`` 0). A safety filter's QP is of this kind on most steps (the
            reference is safe); the other steps go to proxsuite as before.
    """

    def __init__(
        self,
        n: int,
        m: int,
        *,
        box: bool = True,
        eps_abs: float = 1e-9,
        max_iter: int = 200,
        max_iter_in: int = 200,
        warm_start: bool = True,
        check: bool = True,
        exact_fallback: bool = True,
        eps_infeasible: float = 1e-9,
        free_check: bool = True,
    ) -> None:
        from proxsuite import proxqp  # heavy import kept out of `import shields.qp`

        if n < 1 or m < 0:
            raise QPInputError(f"need n >= 1 and m >= 0, got n = {n}, m = {m}")
        self.n, self.m, self.box = n, m, box
        self.check = check
        self.exact_fallback = exact_fallback and n <= 2
        self._proxqp = proxqp
        self._qp: Any = proxqp.dense.QP(n, 0, m, box)
        s = self._qp.settings
        s.eps_abs = eps_abs
        s.eps_rel = 0.0
        s.check_duality_gap = True
        s.eps_duality_gap_abs = eps_abs
        s.eps_duality_gap_rel = 0.0
        s.max_iter = max_iter
        s.max_iter_in = max_iter_in
        s.eps_primal_inf = eps_infeasible
        s.eps_dual_inf = eps_infeasible
        s.verbose = False
        self._warm_guess = (
            proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            if warm_start
            else proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        )
        self._cold_guess = proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        s.initial_guess = self._warm_guess
        self._status_names = {
            proxqp.QPSolverOutput.PROXQP_SOLVED: QPStatus.SOLVED,
            proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
            proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: QPStatus.MAX_ITER_REACHED,
        }
        self._solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        self._shapes = ((n, n), (n,), (m, n), (m,), (m,), (n,), (n,))
        # The current problem data as float64 C-order bytes, in the order of _NAMES: comparing
        # bytes is the cheapest exact change test, and the fallback rebuilds arrays from them.
        self._raw = [
            np.full((n, n), np.nan).tobytes(),
            np.full(n, np.nan).tobytes(),
            np.full((m, n), np.nan).tobytes(),
            np.full(m, -np.inf).tobytes(),
            np.full(m, np.inf).tobytes(),
            np.full(n, -np.inf).tobytes(),
            np.full(n, np.inf).tobytes(),
        ]
        # P and q as Python floats for the objective (n <= 2), refreshed when they change.
        self._P_list: list[list[float]] = []
        self._q_list: list[float] = []
        self._initialised = False
        self._restart_cold = False
        self.n_solves = 0
        #: Solves answered by the free-minimiser check (see ``free_check``).
        self.n_free = 0
        self.free_check = bool(free_check)
        # diag(P) when P is diagonal and positive (the free check applies), else None; and
        # the latest data given, as bytes (refreshed each call, handed to proxsuite or not).
        self._pdiag: FloatArray | None = None
        self._given = list(self._raw)
        # Views of proxsuite's result storage (fixed size, so they stay valid); set by init.
        self._info: Any = None
        self._rx: FloatArray = np.empty(0)
        self._rz: FloatArray = np.empty(0)

    @property
    def solver(self) -> Any:
        """The underlying ``proxsuite.proxqp.dense.QP`` (the same object for every solve)."""
        return self._qp

    def _array(self, k: int) -> FloatArray:
        """A private copy of the current value of field ``k`` (see ``_NAMES``)."""
        return np.frombuffer(self._raw[k], dtype=_F64).reshape(self._shapes[k]).copy()

    def solve(
        self,
        *,
        P: FloatArray | None = None,
        q: FloatArray | None = None,
        C: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        lb: FloatArray | None = None,
        ub: FloatArray | None = None,
    ) -> QPResult:
        """Solve min 1/2 x'Px + q'x s.t. l <= Cx <= u, lb <= x <= ub.

        Arguments left as None keep their value from the previous call (P is typically
        constant). The first call needs P, q and C (when m > 0); bounds default to +-inf.
        The arrays are copied, never kept. Never raises for an infeasible problem; raises
        QPInputError for bad data.
        """
        if not self.box and (lb is not None or ub is not None):
            raise QPInputError("lb/ub given to a DenseQP built with box=False")
        if self.check or not self._initialised:
            return self._solve_checked(P, q, C, l, u, lb, ub)
        # Fast path: find the changed data, hand only that over, build the result directly.
        raw = self._raw
        given = list(self._given)  # stored once every argument has passed
        new: list[Any] = [None, None, None, None, None, None, None]
        changed: list[tuple[int, bytes]] = []
        k = 0
        for v in (P, q, C, l, u, lb, ub):
            if v is not None:
                # Equal float64 bytes mean equal data: the common, unchanged case stops here.
                # (``dtype is`` catches the usual singleton; ``==`` an unpickled float64.)
                b = (
                    v.tobytes()
                    if type(v) is np.ndarray and (v.dtype is _F64 or v.dtype == _F64)
                    else None
                )
                if b is None or (b != raw[k] and v.shape != self._shapes[k]):
                    v = as_float_array(_NAMES[k], v, self._shapes[k])
                    b = v.tobytes()
                given[k] = b
                if b != raw[k]:
                    new[k] = v
                    changed.append((k, b))
            k += 1
        if given[0] != self._given[0]:  # a new P (against the last given, not proxsuite's)
            self._set_pdiag(self._array_from(given[0], 0))
        self._given = given
        if self._pdiag is not None:
            free = self._free(given)
            if free is not None:
                return free
        qp = self._qp
        # proxsuite gets everything given since it last ran (the free check may have kept
        # some of it back): compare with what it holds, not only with this call's arguments.
        for k in range(7):
            b = given[k]
            if new[k] is None and b != raw[k]:
                new[k] = self._array_from(b, k)
                changed.append((k, b))
        t0 = _clock()
        if changed:
            if self.box:
                qp.update(new[0], new[1], None, None, new[2], new[3], new[4], new[5], new[6])
            else:
                qp.update(new[0], new[1], None, None, new[2], new[3], new[4])
            # Stored only now: a bad argument above raised before anything was changed.
            for k, b in changed:
                raw[k] = b
        qp.solve()
        solve_time = _clock() - t0
        self.n_solves += 1
        if changed:
            if new[0] is not None:
                self._P_list = new[0].tolist()
            if new[1] is not None:
                self._q_list = new[1].tolist()
        info = self._info
        if info.status != self._solved or not self._rows_met():
            return self._failure(solve_time)
        return self._success(info.iter, solve_time)

    def _array_from(self, b: bytes, k: int) -> FloatArray:
        return np.frombuffer(b, dtype=_F64).reshape(self._shapes[k]).copy()

    def _set_pdiag(self, P: FloatArray) -> None:
        """Enable the free check for a diagonal positive ``P`` (see ``free_check``)."""
        d = np.diag(P).copy()
        diagonal = not np.any(P - np.diag(d)) and bool(np.all(d > 0.0))
        self._pdiag = d if (self.free_check and diagonal) else None
        self._pdiag_list = d.tolist()

    def _free(self, given: list[bytes]) -> QPResult | None:
        """The box-clipped unconstrained minimiser if it meets every row, else None.

        In Python floats (the data read from its bytes without copies): for the shields'
        few variables and rows numpy's per-call overhead would cost more than the arithmetic.
        Conservative: an empty box, a non-finite point or a row that is not provably met
        (NaN data compares false) leave the problem to proxsuite.
        """
        t0 = _clock()
        q = memoryview(given[1]).cast("d")
        d = self._pdiag_list
        free = [-qi / di for qi, di in zip(q, d, strict=True)]
        x = free
        if self.box:
            lb, ub = memoryview(given[5]).cast("d"), memoryview(given[6]).cast("d")
            x = [
                lo if v < lo else (hi if v > hi else v) for v, lo, hi in zip(x, lb, ub, strict=True)
            ]
            for v, lo, hi in zip(x, lb, ub, strict=True):
                if not lo <= v <= hi:  # lb > ub, or NaN
                    return None
        for v in x:
            if not -math.inf < v < math.inf:
                return None
        m, n = self.m, self.n
        if m:
            C = memoryview(given[2]).cast("d")
            lo_r, hi_r = memoryview(given[3]).cast("d"), memoryview(given[4]).cast("d")
            for i in range(m):
                r = 0.0
                for j in range(n):
                    r += C[i * n + j] * x[j]
                if not lo_r[i] <= r <= hi_r[i]:
                    return None
        self.n_solves += 1
        self.n_free += 1
        g = [di * v + qi for di, v, qi in zip(d, x, q, strict=True)]  # P x + q
        obj = 0.0
        for gi, qi, v in zip(g, q, x, strict=True):
            obj += 0.5 * (gi + qi) * v  # 1/2 x'Px + q'x with P diagonal
        return QPResult(
            True,
            np.array(x),
            obj,
            0,
            _clock() - t0,
            QPStatus.SOLVED,
            np.zeros(m),
            # stationarity P x + q + z_box = 0; exactly 0 on the coordinates left free
            np.array([0.0 if v == f else -gi for v, f, gi in zip(x, free, g, strict=True)])
            if self.box
            else None,
        )

    def _solve_checked(
        self,
        P: object,
        q: object,
        C: object,
        l: object,
        u: object,
        lb: object,
        ub: object,
    ) -> QPResult:
        """:meth:`solve` with validation: the first call, and every call when ``check``."""
        first = not self._initialised
        if first and (P is None or q is None or (self.m > 0 and C is None)):
            raise QPInputError("the first solve needs P, q and C (when m > 0)")
        raw, given = self._raw, self._given
        # The data as it will be after this call (the latest given where an argument is None),
        # validated before any of it is stored.
        data = [
            self._array_from(given[k], k)
            if v is None
            else as_float_array(_NAMES[k], v, self._shapes[k])
            for k, v in enumerate((P, q, C, l, u, lb, ub))
        ]
        check_problem(*data, require_pd=False)
        for k, a in enumerate(data):
            given[k] = a.tobytes()
        self._P_list = data[0].tolist()
        self._q_list = data[1].tolist()
        if first or P is not None:
            self._set_pdiag(data[0])
        if not first and self._pdiag is not None:
            free = self._free(given)
            if free is not None:
                return free
        new: list[FloatArray | None] = [
            a if (first or given[k] != raw[k]) else None for k, a in enumerate(data)
        ]
        for k in range(7):
            raw[k] = given[k]

        qp = self._qp
        t0 = _clock()
        if first:
            if self.box:
                qp.init(data[0], data[1], None, None, data[2], data[3], data[4], data[5], data[6])
            else:
                qp.init(data[0], data[1], None, None, data[2], data[3], data[4])
            self._initialised = True
        elif any(a is not None for a in new):
            if self.box:
                qp.update(new[0], new[1], None, None, new[2], new[3], new[4], new[5], new[6])
            else:
                qp.update(new[0], new[1], None, None, new[2], new[3], new[4])
        qp.solve()
        solve_time = _clock() - t0
        self.n_solves += 1
        if first:
            self._bind_results()
        info = self._info
        if info.status == self._solved and self._rows_met():
            return self._success(info.iter, solve_time)
        return self._failure(solve_time)

    def _rows_met(self) -> bool:
        """Whether proxsuite's "solved" point meets every row to 1e-6 (relative above 1): a
        nan or an infinite bound in the rows (unchecked data, ``check=False``) can be reported
        solved; the failure path then classifies the problem exactly."""
        m, n = self.m, self.n
        if not m:
            return True
        x = self._rx.tolist()
        C = memoryview(self._raw[2]).cast("d")
        lo_r, hi_r = memoryview(self._raw[3]).cast("d"), memoryview(self._raw[4]).cast("d")
        for i in range(m):
            r = 0.0
            for j in range(n):
                r += C[i * n + j] * x[j]
            lo, hi = lo_r[i], hi_r[i]
            if not (lo - 1e-6 * max(1.0, abs(lo)) <= r <= hi + 1e-6 * max(1.0, abs(hi))):
                return False
        return True

    def _bind_results(self) -> None:
        """Keep views of proxsuite's result vectors and info (their storage never moves)."""
        res = self._qp.results
        self._info = res.info
        self._rx = res.x
        self._rz = res.z

    def _success(self, iterations: int, solve_time: float) -> QPResult:
        """The result of a successful proxsuite solve (copies of its x and z)."""
        if self._restart_cold:
            self._qp.settings.initial_guess = self._warm_guess
            self._restart_cold = False
        x = self._rx.copy()
        z = self._rz.copy()
        m = self.m
        # Positional: cheaper than keywords for the frozen dataclass (it runs every step).
        return QPResult(
            True,
            x,
            self._objective(x),
            iterations,
            solve_time,
            QPStatus.SOLVED,
            z[:m],
            z[m:] if self.box else None,
        )

    def _failure(self, solve_time: float) -> QPResult:
        """Build the result of an unsuccessful proxsuite solve (see the class docstring)."""
        self._qp.settings.initial_guess = self._cold_guess
        self._restart_cold = True
        self._bind_results()
        info = self._info
        status = self._status_names.get(info.status, QPStatus.FAILED)
        iterations = int(info.iter)
        x_iter = np.array(self._rx, dtype=np.float64)
        P, q, C, l, u, lb, ub = (self._array(k) for k in range(7))
        if self.n <= 2:
            x_ex, found_ex, lam = _solve_batch(
                P[None], q[None], C[None], l[None], u[None], lb[None], ub[None]
            )
            if not found_ex[0]:
                return self._result(
                    False, x_ex[0], iterations, solve_time, QPStatus.PRIMAL_INFEASIBLE
                )
            if self.exact_fallback:
                m, n = self.m, self.n
                lam0 = lam[0]
                return QPResult(
                    found=True,
                    x=x_ex[0],
                    obj=self._objective(x_ex[0]),
                    iterations=iterations,
                    solve_time=solve_time,
                    status=QPStatus.SOLVED_EXACT_FALLBACK,
                    z=lam0[:m] - lam0[m : 2 * m],
                    z_box=(lam0[2 * m : 2 * m + n] - lam0[2 * m + n :]) if self.box else None,
                )
        if not np.all(np.isfinite(x_iter)):
            # Keep x finite: the box-clipped unconstrained minimiser replaces bad entries.
            x_free = np.clip(np.linalg.solve(P, -q), lb, ub)
            x_iter = np.where(np.isfinite(x_iter), x_iter, x_free)
        return self._result(False, x_iter, iterations, solve_time, status)

    def _objective(self, x: FloatArray) -> float:
        """1/2 x'Px + q'x; plain floats for n <= 2, where numpy's call overhead dominates."""
        n = self.n
        if n == 1:
            x0 = float(x[0])
            return (0.5 * self._P_list[0][0] * x0 + self._q_list[0]) * x0
        if n == 2:
            x0, x1 = x.tolist()
            (p00, p01), (p10, p11) = self._P_list
            q0, q1 = self._q_list
            return (0.5 * (p00 * x0 + p01 * x1) + q0) * x0 + (0.5 * (p10 * x0 + p11 * x1) + q1) * x1
        P, q = self._array(0), self._array(1)
        return float(0.5 * x @ P @ x + q @ x)

    def _result(
        self, found: bool, x: FloatArray, iterations: int, solve_time: float, status: str
    ) -> QPResult:
        return QPResult(
            found=found,
            x=x,
            obj=self._objective(x),
            iterations=iterations,
            solve_time=solve_time,
            status=status,
        )
