"""One decision of the built-in shield, written once for floats and for arrays.

:class:`shields.core.Shield` (one plant, floats) and :class:`shields.batch.BatchShield` (N
plants, one column per sub-env) run the same steps through :func:`decide`: the method's
estimates, the adapter's row (or, for an interval constraint, its input interval), the margins,
the optional CLF row and viability override, the QP's closed form and the bookkeeping. Every
step is written once here; the method and adapter functions it calls are plain arithmetic valid
on floats and on arrays, and what is not (a comparison's branch, a copy, a column of the info
record) goes through the shell's ``_ops``: :data:`FLOAT_OPS` for the single shield (Python's
``min``, ``max`` and conditionals: cheaper than numpy on one number) or an :class:`ArrayOps` of
N columns for the batch. The two give the same numbers, as the primitives are exact on
finite data, and a row or bound that is not a number is infeasible in both (Python's
``max(-u_max, nan)`` is ``-u_max`` where numpy's is nan: the closed forms test for NaN first).

Nothing here knows a plant or a method by name.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from shields.plants import PlantAdapter

__all__ = [
    "FLOAT_OPS",
    "ArrayOps",
    "FloatOps",
    "IterativeQP",
    "Shell",
    "apply_override",
    "decide",
    "finish",
    "solve_interval",
    "solve_row",
]

_clock = time.perf_counter


class FloatOps:
    """The primitives of the closed forms on floats (one plant)."""

    min = staticmethod(min)
    max = staticmethod(max)

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return a if cond else b

    @staticmethod
    def any(cond: Any) -> bool:
        return bool(cond)

    @staticmethod
    def not_(cond: Any) -> Any:
        return not cond

    @staticmethod
    def ratio(b: Any, a: Any) -> Any:
        """``b / a`` where ``a != 0``, else 0 (read only where ``a != 0``)."""
        return b / a if a != 0.0 else 0.0

    @staticmethod
    def zeros() -> Any:
        return 0.0

    @staticmethod
    def each(cond: Any, fn: Callable[..., Any], a: Any, b: Any, r: Any, u: Any) -> Any:
        """``fn(a, b, r)`` where ``cond`` holds, else ``u`` (``fn`` takes floats)."""
        return fn(a, b, r) if cond else u

    @staticmethod
    def choose(cond: Any, fn: Callable[[Any], Any], x: Any, other: Any) -> Any:
        """``fn(x)`` where ``cond`` holds, else ``other`` (``fn`` evaluated only if needed)."""
        return fn(x) if cond else other

    @staticmethod
    def clip(v: Any, lo: Any, hi: Any) -> Any:
        return min(max(v, lo), hi)

    @staticmethod
    def columns(*values: Any) -> tuple[Any, ...]:
        """Info entries (a float is its own copy)."""
        return values

    copies = columns

    @staticmethod
    def flag_column(v: Any) -> Any:
        return v

    #: a counter's increment: a Python bool (a numpy bool would make the counter numpy's)
    flag = staticmethod(bool)

    @staticmethod
    def estimates(x: tuple[Any, ...], d_hat: list[Any]) -> Any:
        return x, (d_hat[0], d_hat[1])

    @staticmethod
    def share(solve_time: float) -> Any:
        return solve_time


#: The single shield's primitives.
FLOAT_OPS = FloatOps()


class ArrayOps:
    """The primitives of the closed forms on ``(N,)`` columns (N plants)."""

    min = staticmethod(np.minimum)
    max = staticmethod(np.maximum)
    where = staticmethod(np.where)
    not_ = staticmethod(np.logical_not)

    def __init__(self, num_envs: int) -> None:
        self.num_envs = num_envs

    @staticmethod
    def any(cond: Any) -> bool:
        return bool(np.any(cond))

    def ratio(self, b: Any, a: Any) -> Any:
        """``b / a`` where ``a != 0``, else 0 (read only where ``a != 0``)."""
        out = np.zeros(self.num_envs)
        np.divide(b, a, out=out, where=a != 0.0)
        return out

    def zeros(self) -> Any:
        return np.zeros(self.num_envs)

    def each(self, cond: Any, fn: Callable[..., Any], a: Any, b: Any, r: Any, u: Any) -> Any:
        """``fn(a_i, b_i, r_i)`` on floats for the sub-envs where ``cond`` holds (a backup
        input: rare, and written for one plant), else ``u``."""
        N = self.num_envs
        a, b, r = (np.broadcast_to(v, (N,)) for v in (a, b, r))
        u = np.array(u, dtype=np.float64)
        for i in np.flatnonzero(cond).tolist():
            u[i] = fn(float(a[i]), float(b[i]), float(r[i]))
        return u

    @staticmethod
    def choose(cond: Any, fn: Callable[[Any], Any], x: Any, other: Any) -> Any:
        return np.where(cond, fn(x), other)

    @staticmethod
    def clip(v: Any, lo: Any, hi: Any) -> Any:
        return np.minimum(np.maximum(v, lo), hi)

    def columns(self, *values: Any) -> tuple[Any, ...]:
        """Info entries: owned ``(N,)`` float columns (a scalar is broadcast)."""
        N = self.num_envs
        return tuple(np.broadcast_to(np.asarray(v, dtype=np.float64), (N,)).copy() for v in values)

    @staticmethod
    def copies(*values: Any) -> tuple[Any, ...]:
        """Owned copies of ``(N,)`` columns."""
        return tuple(np.array(v, copy=True) for v in values)

    @staticmethod
    def flag(v: Any) -> Any:
        """A counter's increment: the bool column itself."""
        return v

    def flag_column(self, v: Any) -> Any:
        """An info entry of flags: an owned ``(N,)`` bool column (a scalar is broadcast)."""
        return np.broadcast_to(np.asarray(v, dtype=bool), (self.num_envs,)).copy()

    def estimates(self, x: tuple[Any, ...], d_hat: list[Any]) -> Any:
        N = self.num_envs
        return (
            np.column_stack([np.broadcast_to(c, (N,)) for c in x]),
            np.column_stack([np.broadcast_to(c, (N,)) for c in d_hat]),
        )

    def share(self, solve_time: float) -> Any:
        """One closed form serves the batch: each sub-env's share of its time."""
        return np.full(self.num_envs, solve_time / self.num_envs)


class Shell(Protocol):
    """What :func:`decide` needs of a shield: its configuration, its method and adapter, its
    primitives (``_ops``), its optional iterative QP (``_solver``) and its counters."""

    adapter: PlantAdapter
    _method: Any
    _ops: Any
    _interval: bool
    _half_dt: float
    _omega_err: float
    _lead_accel_term: bool
    _override: Any
    u_max: float
    record: bool
    records: list[dict[str, Any]]
    timing: bool
    applied_input: Callable[[Any], Any] | None
    n_steps: Any
    n_interventions: Any
    n_infeasible: Any
    n_overrides: Any

    @property
    def clf(self) -> bool: ...

    @property
    def sampled_data(self) -> bool: ...

    @property
    def _solver(self) -> IterativeQP | None: ...

    def _clf_argmin(self, r: Any, clf_row: tuple[Any, Any]) -> Any: ...


class IterativeQP(Protocol):
    """An iterative solver of the step's QP on a non-empty interval (the single shield's
    proxsuite backend); the closed forms serve where a shell has none."""

    def row(self, a: Any, b: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any]: ...

    def interval(self, lo: Any, hi: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any] | None: ...


def decide(sh: Shell, y: Any, r: Any, nonfinite: Any, state: Any, disturbance: Any) -> Any:
    """The shield's decision for the measurement ``y`` and the reference ``r`` (already made
    finite), returned as :func:`finish` returns it.

    ``row`` handed to :func:`finish` is what the QP was built from: ``(a, b, clf_row)`` for a row,
    ``(lo, hi, clf_row)`` for an interval (the recorded QP data of ``record=True``).
    """
    ad = sh.adapter
    method = sh._method
    if sh._interval:
        lo, hi, h_lo, margin, x, d_hat = method.interval_bounds(y, state, disturbance)
        clf_row = _clf_row(ad, x, d_hat) if sh.clf else None
        t0 = _clock()
        u, feasible, slack = solve_interval(sh, lo, hi, r, clf_row)
        solve_time = _clock() - t0
        return finish(
            sh,
            y,
            r,
            r,
            u,
            feasible,
            slack,
            solve_time,
            (lo, hi, clf_row),
            x,
            d_hat,
            None,
            h_lo,
            margin,
            nonfinite,
            False,
        )
    x, d_hat, v_l = method.estimate(y, state, disturbance)
    terms = ad.terms(x, v_l)
    margin = method.margin(x, terms)
    effect = method.effect(terms, d_hat)
    if sh._lead_accel_term:
        margin = margin + ad.unknown_rate_margin(x, v_l)
    if sh.sampled_data:
        margin = margin + ad.sd_bound_at(x, sh._omega_err) * sh._half_dt
    b = margin - (terms.c_psi + terms.kappa + effect)
    clf_row = _clf_row(ad, x, d_hat) if sh.clf else None
    r_policy = r
    override: Any = False
    if ad.has_backup_law:
        r, override = apply_override(sh, x, r)
    t0 = _clock()
    u, feasible, slack = solve_row(sh, terms.a, b, r, clf_row)
    solve_time = _clock() - t0
    return finish(
        sh,
        y,
        r,
        r_policy,
        u,
        feasible,
        slack,
        solve_time,
        (terms.a, b, clf_row),
        x,
        d_hat,
        terms,
        terms.h,
        margin,
        nonfinite,
        override,
    )


def _clf_row(ad: PlantAdapter, x: tuple[Any, ...], d_hat: list[Any]) -> tuple[Any, Any]:
    """The CLF row ``cu u - delta <= -(c0 + cd0 d0hat)`` as ``(cu, e)``."""
    cu, c0, cd0 = ad.clf.row(x[0])
    return cu, -(c0 + cd0 * d_hat[0])


def solve_row(sh: Shell, a: Any, b: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any]:
    """The QP with the row ``a u >= b`` and the box ``|u| <= u_max``: ``(u, feasible, slack)``
    (slack: the CLF relaxation, or the row's violation where it cannot be met).

    The row and the box leave an interval of inputs; the solution is the CLF-QP's unconstrained
    minimiser (the reference without a CLF row) clipped to it. An empty interval (or ``0 u >=
    b > 0``) gets the adapter's documented backup input. With the proxsuite backend (single
    shield) a non-empty interval goes to the solver instead.
    """
    X = sh._ops
    umax = sh.u_max
    pos, neg = a > 0.0, a < 0.0
    q = X.ratio(b, a)
    lo = X.where(pos, X.max(-umax, q), -umax)
    hi = X.where(neg, X.min(umax, q), umax)
    # no authority (pos == neg: a = 0, or a not a number) and a positive demand: no input
    # meets the row; a row not a number proves no input safe (``|`` and ``&`` are exact on
    # Python bools and on bool arrays alike; ``v != v`` holds for a NaN only)
    infeasible = (lo > hi) | ((pos == neg) & (b > 0.0)) | (a != a) | (b != b)
    if sh._solver is not None and not infeasible:
        return sh._solver.row(a, b, r, clf_row)
    u, slack = _clipped(sh, lo, hi, r, clf_row)
    if X.any(infeasible):
        u = _backed_up(X, infeasible, X.each(infeasible, sh.adapter.backup, a, b, r, u), r, umax)
        slack = X.where(infeasible, b - a * u, slack)
    return u, X.not_(infeasible), slack


def _backed_up(X: Any, infeasible: Any, u: Any, r: Any, umax: float) -> Any:
    """The backup input where it is a number, else (a backup read from a NaN row) the
    reference clipped to the box, as the model shields do: the returned input is finite."""
    return X.where(infeasible & (u != u), X.clip(r, -umax, umax), u)


def solve_interval(sh: Shell, lo: Any, hi: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any]:
    """The QP with the rows as an input interval ``lo <= u <= hi``: ``(u, feasible, slack)``.

    Infeasible (``lo > hi`` after the box): full braking if the stopping rows alone cannot
    be met (every piece of the barrier rises under it), else their bound (the reverse-speed
    cap yields); ``slack`` is the violation.
    """
    X = sh._ops
    umax = sh.u_max
    lo_c = X.max(lo, -umax)
    hi_c = X.min(hi, umax)
    infeasible = (lo_c > hi_c) | (lo != lo) | (hi != hi)  # a NaN bound proves nothing
    if sh._solver is not None and not infeasible:
        res = sh._solver.interval(lo_c, hi_c, r, clf_row)
        if res is not None:
            return res
    u, slack = _clipped(sh, lo_c, hi_c, r, clf_row)
    if X.any(infeasible):
        u = _backed_up(
            X, infeasible, X.where(infeasible, X.where(hi < -umax, -umax, hi_c), u), r, umax
        )
        slack = X.where(infeasible, X.max(lo_c - u, u - hi), slack)
    return u, X.not_(infeasible), slack


def _clipped(sh: Shell, lo: Any, hi: Any, r: Any, clf_row: Any) -> tuple[Any, Any]:
    """The exact QP's input on the interval ``[lo, hi]`` and its CLF slack."""
    X = sh._ops
    if clf_row is None:
        return X.clip(r, lo, hi), X.zeros()
    u = X.clip(sh._clf_argmin(r, clf_row), lo, hi)
    cu, e = clf_row
    return u, X.max(cu * u - e, 0.0)


def apply_override(sh: Shell, x: tuple[Any, ...], r: Any) -> tuple[Any, Any]:
    """The viability backup's reference while its override holds (with hysteresis)."""
    ad = sh.adapter
    override = sh._ops.flag(ad.viability_override(x, sh._override))
    sh._override = override
    sh.n_overrides += override
    return sh._ops.choose(override, ad.backup_law, x, r), override


def finish(
    sh: Shell,
    y: Any,
    r: Any,
    r_policy: Any,
    u: Any,
    feasible: Any,
    slack: Any,
    solve_time: float,
    row: tuple[Any, ...],
    x: tuple[Any, ...],
    d_hat: list[Any],
    terms: Any,
    h_hat: Any,
    margin: Any,
    nonfinite: Any,
    override: Any,
) -> tuple[Any, dict[str, Any]]:
    """The step's common tail: counters, QP record, observer update, info record."""
    X = sh._ops
    umax = sh.u_max
    sh.n_infeasible += X.not_(feasible)  # a Python bool, or a bool column
    intervened = X.flag(abs(u - X.clip(r, -umax, umax)) > 1e-9 * umax)
    sh.n_interventions += intervened
    sh.n_steps += 1
    if sh.record:
        keys = ("lo", "hi") if terms is None else ("a", "b")
        sh.records.append(
            {
                keys[0]: row[0],
                keys[1]: row[1],
                "u_ref": r,
                "clf": row[2],
                "u": u,
                "feasible": feasible,
            }
        )
    if sh.applied_input is not None:
        u = sh.applied_input(u)
    r_policy, u_info, u_out = X.copies(r_policy, u, u)
    slack, h_hat, margin = X.columns(slack, h_hat, margin)
    info = {
        "u_ref": r_policy,
        "u_safe": u_info,
        "intervened": intervened,
        "feasible": feasible,
        "slack": slack,
        "h_hat": h_hat,
        "margin": margin,
        "estimates": X.estimates(x, d_hat),
        "nonfinite_ref": nonfinite,
        "override": X.flag_column(override),
    }
    if sh.timing:
        info["solve_time"] = X.share(solve_time)
    sh._method.absorb(y, u, x, d_hat, terms)  # after the info's copies: x, d_hat may view it
    return u_out, info
