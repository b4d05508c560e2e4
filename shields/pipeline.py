"""One decision of the built-in shield, written once for floats and for arrays.

:class:`shields.core.Shield` (one plant, floats) and :class:`shields.batch.BatchShield` (N
plants, one column per sub-env) run the same steps through :func:`decide`: the method's
estimates, the adapter's row (or, for an interval constraint, its input interval), the margins,
the optional CLF row and viability override, the QP and the bookkeeping. The method and adapter
functions it calls are plain arithmetic valid on floats and on arrays; what differs between the
two shells is how the QP is solved (a closed form on floats or on columns) and how counters and
the info record are kept, which each shell supplies as four hooks:

* ``_solve(a, b, r, clf_row) -> (u, feasible, slack)``: the row ``a u >= b`` with the box;
* ``_solve_interval(lo, hi, r, clf_row) -> (u, feasible, slack)``: the input interval;
* ``_apply_override(x, r) -> (r, override)``: the viability backup's reference (adapters with
  ``has_backup_law``);
* ``_finish(y, r, r_policy, u, feasible, slack, solve_time, row, x, d_hat, terms, h_hat,
  margin, nonfinite, override)``: counters, observer update, info record.

Nothing here knows a plant or a method by name.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

from shields.plants import PlantAdapter

__all__ = ["Shell", "decide"]

_clock = time.perf_counter


class Shell(Protocol):
    """What :func:`decide` needs of a shield (see the module docstring)."""

    adapter: PlantAdapter
    _method: Any
    _interval: bool
    _half_dt: float
    _omega_err: float
    _lead_accel_term: bool

    @property
    def clf(self) -> bool: ...

    @property
    def sampled_data(self) -> bool: ...

    def _solve(self, a: Any, b: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any]: ...

    def _solve_interval(self, lo: Any, hi: Any, r: Any, clf_row: Any) -> tuple[Any, Any, Any]: ...

    def _apply_override(self, x: tuple[Any, ...], r: Any) -> tuple[Any, Any]: ...

    def _finish(
        self,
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
    ) -> Any: ...


def decide(sh: Shell, y: Any, r: Any, nonfinite: Any, state: Any, disturbance: Any) -> Any:
    """The shield's decision for the measurement ``y`` and the reference ``r`` (already made
    finite), returned through the shell's ``_finish``.

    ``row`` handed to ``_finish`` is what the QP was built from: ``(a, b, clf_row)`` for a row,
    ``(lo, hi, clf_row)`` for an interval (the recorded QP data of ``record=True``).
    """
    ad = sh.adapter
    method = sh._method
    if sh._interval:
        lo, hi, h_lo, margin, x, d_hat = method.interval_bounds(y, state, disturbance)
        clf_row = _clf_row(ad, x, d_hat) if sh.clf else None
        t0 = _clock()
        u, feasible, slack = sh._solve_interval(lo, hi, r, clf_row)
        solve_time = _clock() - t0
        return sh._finish(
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
        r, override = sh._apply_override(x, r)
    t0 = _clock()
    u, feasible, slack = sh._solve(terms.a, b, r, clf_row)
    solve_time = _clock() - t0
    return sh._finish(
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
