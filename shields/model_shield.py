"""An ESOR shield for any :class:`esor_gym.model.ControlAffineModel`, from its outputs alone.

Everything is derived from the model (SPEC section 8):

* **ESOs.** One discrete ESO (zero-order-hold chain, :class:`~shields.observers.DiscreteESO`) per
  output of relative degree ``r``, with the known part ``a u`` of its chain. Its total
  disturbance is ``f_i = b_i(x) + R_i d`` (the drift ``b_i = L_f^r y_i`` and the disturbance
  row), ``l_f = sup |grad b_i . x'| + sum_k |R_ik| rate_k`` over the box. The bandwidth
  minimises the steady bound with the declared noise (:func:`~shields.bounds.best_bandwidth`,
  up to 20 rad/s) unless given; where that stops at 20 rad/s (the noise too small to bound
  it), it climbs :func:`~shields.model_methods.bandwidth_ladder` and keeps the rung with the
  smallest steady error bounds. The per-step error bounds
  (:func:`~shields.bounds.eso_error_schedule`) hold the rate, the noise, the in-period drift
  ``l_f dt / 2`` and the start-up transient from the declared start (the first measurement,
  the chain at rest or anywhere in the box, ``f`` at the middle of its range).
  The state estimate is ``xhat = T (zhat - t0)`` (the model's chain inverse), with each
  output's first level ``z_i1 = y_i`` read from the step's measurement (error ``nu_i``: the ESO
  predicts the step from the previous one, and its worst-case noise gain on ``z_i1`` is at
  least its DC gain, 1), so ``|x - xhat| <= |T| e_z``; the disturbance estimate is ``dhat = R^-1
  (fhat - b(xhat))``, clipped to the declared ranges, with ``|d - dhat| <= |R^-1| (e_f +
  |grad b|_max e_x)``, ``R^-1`` a left inverse where outputs outnumber the disturbances
  (:func:`~shields.model_methods.left_inverse`).
* **Rows.** For every barrier the HOCBF row ``Psi = a(x) + b(x) u + e(x) d >= 0``
  (:class:`esor_gym.model.BarrierChain`) is enforced at the estimate with a margin that bounds
  ``Psi(x, u, d) - Psi(xhat, u, dhat)`` for every ``|u_i| <= u_max,i``: first-order terms from
  the gradients at ``xhat`` and second-order terms ``1/2 e' H e`` with ``H`` the entry-wise
  bound of each Hessian over the declared box (widened by the largest estimation error), by
  interval arithmetic (:class:`~shields.intervals.Interval`) on a grid of cells.
* **Sampled data.** With ``u`` held for ``dt``, let ``M`` bound ``|d^2 psi/dt^2|`` of the top
  level ``psi = psi_(r-1)`` over the box, the inputs, the disturbance ranges and rates (intervals
  again); each row asks for ``M dt / 2`` more. A row met at ``t_k`` with ``psi(t_k) >= 0`` and
  ``alpha_r dt <= 1`` then keeps ``psi >= 0`` up to the next decision (the argument of
  :mod:`shields.plants`): ``psi(t_k + s) >= psi(t_k) + s dpsi/dt(t_k) - M s^2 / 2 >=
  psi(t_k) (1 - alpha_r s) + M s (dt - s) / 2 >= 0``, and the HOCBF chain keeps the lower levels
  and ``h >= 0`` in continuous time from a start inside the set.
* **Certificate.** The rows can always be met together if, for every state of the safe set
  inside the box, some input satisfies every robust row (with the largest error bounds) for every
  estimate the errors allow and every disturbance in range. That is checked on cells of the box
  by interval arithmetic, with the vertices of the input box (and ``u = 0``) as candidate
  witnesses, bisecting cells that fail; cells that provably lie outside the safe set are dropped.
  A check that passes is a proof (floating-point rounding aside, far below the margins); one that
  fails names the region. The guarantee also assumes the state stays in the box: the model's
  barriers have to keep it there (the point mass's speed barriers do), or the episode has to end
  when it leaves (the point mass's arena).
* **QP.** ``min ||u - u_ref||^2`` over the input box and the rows, solved by one warm-started
  proxsuite :class:`~shields.qp.DenseQP` built once (any number of inputs); with one input the
  rows bound ``u`` to an interval, and the reference clipped to it is the exact optimum. When it
  is infeasible the least-violating input is applied (exact for ``m <= 2``) and flagged.

Methods are objects in a registry (:mod:`shields.model_methods`; a new one is one class there or
in a file of its own, added with ``register``): ``esor`` (outputs only), ``oracle`` (privileged:
the true state and disturbance from an explicit function, no estimation margins), ``nominal``
(privileged true state, ``d = 0``, certified only without disturbances), and the privileged
baselines ``dob`` and ``ar``, which estimate each channel on its state equation with the error
bounds of Das & Murray and of Zhao et al. derived from the model.
"""

from __future__ import annotations

import copy
import itertools
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from esor_gym.model import BarrierChain, ControlAffineModel
from shields._validation import count, flag, per_entry
from shields.certificate import Certificate, Check, UncertifiedWarning, enforce
from shields.intervals import (
    Interval,
    cells_per_dim,
    grid_cells,
    has_real_power,
    interval_function,
)
from shields.model_methods import (
    MODEL_METHODS,
    BatchModelMethod,
    ModelMethod,
    ModelShieldError,
    _gradients,
    _positive_setting,
    derive_once,
)
from shields.qp import DenseQP, solve_small_qp_batch

__all__ = [
    "MODEL_METHODS",
    "BatchModelShield",
    "ModelShield",
    "ModelShieldError",
    "interval_function",
    "robust_rows",
]

FloatArray = NDArray[np.float64]


#: With a ``backup_input``, the start-up transient ends where every state error is within this
#: factor of its steady bound (the invariance check budgets the errors from then on).
SETTLE_FACTOR = 2.0

#: Built shields' derivations and certificates, by configuration (see ``ModelShield``).
_BUILT: dict[Any, Any] = {}


def _fingerprint(model: ControlAffineModel) -> tuple[Any, ...]:
    """Everything of a model that the shield derives from (expressions, the barriers as written
    too, the outputs' chain lengths, bounds, box)."""
    return (
        model.name,
        sp.srepr(tuple(model.rhs_exprs)),
        sp.srepr(tuple(model.output_exprs)),
        tuple(ch.r for ch in model.chains),
        tuple(
            (sp.srepr(bc.psi[0]), sp.srepr(bc.forms()[-1].psi[0]), bc.alphas)
            for bc in model.barrier_chains
        ),
        tuple((d.state, d.magnitude, d.rate, d.range) for d in model.disturbances),
        tuple(model.input_low.tolist()),
        tuple(model.input_high.tolist()),
        tuple(model.state_low.tolist()),
        tuple(model.state_high.tolist()),
    )


def robust_rows(
    V: FloatArray,
    G: FloatArray,
    first: FloatArray,
    second: FloatArray,
    sd: FloatArray,
    dt: float,
    dhat: FloatArray,
    e_d: FloatArray,
    d_low: FloatArray,
    d_high: FloatArray,
    m: int,
    rounding: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The robust rows ``C u >= l`` at the estimates: the one assembly of the single and the
    batched model shield (leading dimensions broadcast: ``()`` for one shield, ``(N,)`` for N).

    Args:
        V: values at the estimate of each row's parts ``(a, b_1..b_m, e_1..e_p)``,
            shape ``(..., rows, 1 + m + p)``.
        G: absolute gradients of those parts, ``(..., rows, (1 + m + p) n)``.
        first: the first-order weights ``kron(w, e_x)`` of the step, ``(..., (1 + m + p) n)``.
        second: the second-order terms of the step, ``(..., rows)``.
        sd: the sampled-data bound ``|d^2 psi/dt^2|`` at the estimate's cell, ``(..., rows)``
            (the row asks for ``sd dt / 2``).
        dhat, e_d: disturbance estimate and its error bound, ``(..., p)``.
        rounding: bound of ``|u_applied - u|`` per input (the action's rounding on its way to
            the plant), or None: each row asks for ``|b(xhat)| . rounding`` more.

    Returns:
        ``(C, l, margin)`` with ``C`` of shape ``(..., rows, m)``.
    """
    margin = np.matmul(G, first[..., :, None])[..., 0] + second + sd * (0.5 * dt)
    C = V[..., 1 : 1 + m]
    if rounding is not None:
        margin = margin + np.abs(C) @ rounding
    l = margin - V[..., 0]
    if V.shape[-1] > 1 + m:
        # The worst disturbance the estimate allows: d in [dhat -+ e_d], within the range.
        E = V[..., 1 + m :]
        lo = np.maximum(dhat - e_d, d_low)[..., None, :]
        hi = np.minimum(dhat + e_d, d_high)[..., None, :]
        l -= np.minimum(E * lo, E * hi).sum(axis=-1)
    return C, l, margin


def _bisect(
    lo: FloatArray, hi: FloatArray, width: FloatArray, fixed: int | None = None
) -> tuple[FloatArray, FloatArray]:
    """Each cell ``[lo, hi]`` halved along its widest side relative to ``width`` (never along
    coordinate ``fixed``): the two halves' corners, first halves first."""
    rel = (hi - lo) / width
    if fixed is not None:
        rel[:, fixed] = -1.0
    axis = np.argmax(rel, axis=1)
    rows = np.arange(len(lo))
    mid = 0.5 * (lo[rows, axis] + hi[rows, axis])
    lo1, hi1, lo2, hi2 = lo.copy(), hi.copy(), lo.copy(), hi.copy()
    hi1[rows, axis] = mid
    lo2[rows, axis] = mid
    return np.vstack([lo1, lo2]), np.vstack([hi1, hi2])


def _open_faces(
    model: ControlAffineModel,
    psi_fn: Callable[..., Any],
    grad_fn: Callable[..., Any],
    lo: FloatArray,
    hi: FloatArray,
    rounds: int = 6,
) -> list[str]:
    """The faces of the model's box that the safe set may reach, as ``"name <= high"`` or
    ``"name >= low"``: where the state can leave the box without leaving the safe set, so that
    the certificate must assume it does not.

    Each face is covered by the grid cells ``(lo, hi)`` that touch it, flattened onto the face
    (``psi_fn``: the HOCBF levels, ``grad_fn``: their gradients, level by level). A cell is
    closed where some level is provably negative on it, or at most 0 with a provably negative
    outward derivative (a barrier whose boundary lies on the face): just beyond it that level is
    negative, so the barriers keep the state from crossing. A level that is 0 on the face but
    not falling outward (the safe set touching the face at a point or tangentially) leaves the
    cell open. The undecided cells are bisected up to ``rounds`` times. Enclosures
    over-approximate: a face listed may be one the safe set only comes near.
    """
    out = []
    n = model.n
    width = model.state_high - model.state_low
    for j, name in enumerate(model.state_names):
        for side, bound in (("low", model.state_low[j]), ("high", model.state_high[j])):
            edge = lo[:, j] if side == "low" else hi[:, j]
            near = np.abs(edge - bound) <= 1e-9 * width[j]
            flo, fhi = lo[near].copy(), hi[near].copy()
            flo[:, j] = fhi[:, j] = bound
            outward = 1.0 if side == "high" else -1.0
            for rnd in range(rounds + 1):
                X = [Interval(flo[:, i], fhi[:, i]) for i in range(n)]
                vals = psi_fn(*X)
                grads = grad_fn(*X)
                maybe = np.ones(len(flo), dtype=bool)
                for k, v in enumerate(vals):
                    g = grads[k * n + j]
                    falls = np.asarray(g.hi < 0.0 if outward > 0 else g.lo > 0.0)
                    closed = (np.asarray(v.hi) < 0.0) | ((np.asarray(v.hi) <= 0.0) & falls)
                    maybe &= ~closed
                flo, fhi = flo[maybe], fhi[maybe]
                if len(flo) == 0 or rnd == rounds:
                    break
                flo, fhi = _bisect(flo, fhi, width, fixed=j)
            if len(flo):
                op = ">=" if side == "low" else "<="
                out.append(f"{name} {op} {float(bound)!r}")  # exact: a rounded one is another box
    return out


def _applied(fn: Callable[[FloatArray], ArrayLike], u: FloatArray) -> FloatArray:
    """``fn(u)``, the input the plant receives for the chosen ``u`` (one row or ``(N, m)``),
    checked: the same shape, finite."""
    v = np.asarray(fn(u), dtype=np.float64)
    if v.shape != u.shape or not np.isfinite(v).all():
        raise ModelShieldError(
            f"applied_input must map inputs of shape {u.shape} to finite numbers of the same "
            f"shape, got {v!r}"
        )
    return v


@dataclass(frozen=True)
class _Rows:
    """Compiled row data: values and gradients at a point, Hessian and rate bounds."""

    n_rows: int
    values: Callable[..., Any]  # (x...) -> flat list: rows x (1 + m + p) values then gradients
    hess: FloatArray  # (rows, 1 + m + p, n, n) entry-wise bounds
    sd_table: FloatArray  # (rows, *counts): bound of |d^2 psi/dt^2| (top level) per cell
    sd_near: FloatArray  # (rows, cells): the maximum over each cell and its neighbours
    sd_far: FloatArray  # (rows, cells): the maximum over two neighbours
    grid_low: FloatArray
    cell_width: FloatArray
    counts: NDArray[np.int64]
    strides: NDArray[np.int64]


def _bounds_per_entry(name: str, value: Any, names: Sequence[str], what: str) -> FloatArray:
    """``value`` as one finite bound >= 0 per ``what`` (one number for all, or one each), or
    a :class:`ModelShieldError` naming them."""
    try:
        arr: FloatArray = per_entry(name, value, len(names), what)
    except ValueError as exc:
        raise ModelShieldError(f"{exc} ({what}s: {', '.join(names)})") from None
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ModelShieldError(f"{name} must be finite and >= 0 per {what}, got {value!r}")
    return arr


def _matvec(A: FloatArray, x: FloatArray) -> FloatArray:
    """``A x`` for one ``(rows, k)`` matrix and ``(k,)`` vector, or for ``(N, rows, k)`` and
    ``(N, k)`` stacks."""
    return A @ x if x.ndim == 1 else np.einsum("...km,...m->...k", A, x)


def _decide(
    sh: ModelShield | BatchModelShield,
    y: FloatArray,
    ur: FloatArray,
    nonfinite: Any,
    xhat: FloatArray,
    dhat: FloatArray,
    e_d: FloatArray,
    k: Any,
    V: FloatArray,
    G: FloatArray,
    cell: Any,
    outside: Any,
) -> tuple[FloatArray, dict[str, Any]]:
    """The step after the rows' values at the estimate, written once for one model shield
    (``(m,)`` inputs, an int step ``k`` and ``cell``) and for N (``(N, m)``, ``(N,)`` steps and
    cells): the robust rows, the free check, the QP (the shell's ``_solve_qp``), the counters,
    the observers' update and the info record.

    The free check: the reference clipped to the box is the exact optimum wherever it meets
    every row (NaN rows compare false and go on). Rows the model could not evaluate at the
    estimate (inf or nan) admit no provably safe input: the clipped reference goes on there,
    flagged infeasible. The other steps solve the QP.
    """
    s = sh.single
    m = s.model.m
    C, l, margin = robust_rows(
        V,
        G,
        s._first_order[k],
        s._second_order[k],
        s._rows.sd_near.T[cell],
        s.dt,
        dhat,
        e_d,
        s.d_low,
        s.d_high,
        m,
        s._rounding,
    )
    ref = np.minimum(np.maximum(ur, s.u_low), s.u_high)
    # the sum of products, not a matrix product (BLAS's fused multiply-adds round otherwise):
    # the single and the batched shield then decide a tie alike
    free = ((C * ref[..., None, :]).sum(axis=-1) >= l).all(axis=-1)
    if sh._all(free):  # the common step: the reference meets every row
        U, found, solve_time = ref, free, 0.0
    else:
        evaluated = np.isfinite(C).all(axis=(-2, -1)) & np.isfinite(l).all(axis=-1)
        U_qp, found, solve_time = sh._solve_qp(C, l, ur, ~free & evaluated)
        found = found & (free | evaluated)
        if U_qp is None:
            U = ref
        else:
            clipped = np.minimum(np.maximum(U_qp, s.u_low), s.u_high)
            keep = np.asarray(free | ~evaluated)  # the reference stands there
            U = np.where(keep[..., None], ref, clipped)
    backup: Any = np.zeros(np.shape(found), dtype=bool)
    if s.backup_input is not None:
        # The certified backup where the rows cannot be met. Any input that meets them keeps
        # the safe set over the period; the backup keeps it by itself. Over the start-up
        # transient the certificate does not promise feasible rows, and an infeasible step
        # there is the backup's, not a failure.
        backup = np.logical_not(found)
        if sh._any(backup):
            U = np.where(np.asarray(backup)[..., None], s.backup_input, U)
    intervened = np.abs(U - ref).max(axis=-1) > 1e-9
    # the rows' values and slack at the chosen input: the margin budgets the applied one's
    # rounding (input_rounding)
    Cu = _matvec(C, U)
    if sh.applied_input is not None:
        U = _applied(sh.applied_input, U)
    slack = np.zeros(found.shape)
    if not sh._all(found):  # the violation of the rows, on infeasible steps only
        slack = np.where(found, 0.0, np.maximum((l - Cu).max(axis=-1), 0.0))
    effect = _matvec(V[..., 1 + m :], dhat) if s.model.p else 0.0
    sh.n_steps += 1
    sh.n_interventions += sh._flags(intervened)
    counted = ~found
    if s._backup_covers and sh._any(counted):  # the transient's infeasible steps: the backup's
        counted = np.logical_and(counted, sh._k >= s.settle_steps)
    sh.n_infeasible += sh._flags(counted)
    sh.n_nonfinite += sh._flags(nonfinite)
    sh._absorb(y, U, xhat)
    sh._k += 1
    info = {
        "u_ref": ur,
        "u_safe": U,
        "intervened": sh._flags(intervened),
        "feasible": sh._flags(found),
        "slack": sh._numbers(slack),
        "row_values": V[..., 0] + Cu + effect - margin,
        "margin": margin,
        "state_estimate": xhat,
        "disturbance_estimate": dhat,
        "nonfinite_ref": nonfinite,
        "outside_box": outside,
        "backup": sh._flags(backup),
    }
    if sh.timing:
        info["solve_time"] = sh._share(solve_time)
    return U, info


def _handed_over(
    sh: ModelShield | BatchModelShield,
    y: FloatArray,
    ur: FloatArray,
    nonfinite: Any,
    state: ArrayLike | None,
    disturbance: ArrayLike | None,
) -> tuple[FloatArray, dict[str, Any]]:
    """Hand the step's measurement ``y`` to the method, then take the step (``sh._step``): a
    step that fails anywhere leaves no measurement behind, for a later ``estimate()``."""
    sh._method.measure(y)
    try:
        return sh._step(y, ur, nonfinite, state, disturbance)
    except BaseException:
        sh._method.measure(None)
        raise


def _expanded(expr: Any) -> Any:
    """``sympy.expand(expr)`` for the interval tables, except where ``expr`` holds a
    non-integer power (a square root): expanding splits ``(v - w) A(v - w)`` into ``v A - w
    A``, whose interval loses the cancellation and, on the sampled-data table's fixed cells,
    never regains it."""
    return expr if has_real_power(expr) else sp.expand(expr)


def _enclosures(
    model: ControlAffineModel,
    args: Sequence[sp.Symbol],
    build: Callable[[tuple[BarrierChain, ...], bool], list[Any]],
) -> Callable[..., list[Interval]]:
    """:func:`~shields.intervals.interval_function` of ``build(chains, written)``, the
    expressions some bound needs of the model's barrier chains, over every form of the chains:
    the expanded (``written=False``, the one the shield evaluates at the estimates) and, where
    the user's ``h`` was not already expanded, as written (``BarrierChain.written``). The
    enclosures are intersected: the same functions, often much tighter in the written form.
    The expressions are derived once per model, ``build``'s code and the values it closes over
    (:func:`derive_once`): ``build`` must read nothing but the model and those values."""
    chains = model.barrier_chains

    def derive() -> list[list[Any]]:
        forms = [build(chains, False)]
        if any(bc.written is not None for bc in chains):
            forms.append(build(tuple(bc.forms()[-1] for bc in chains), True))
        return forms

    # the key: build's code and what it closes over (the model's symbols), by value where
    # hashable, so that two closures of one code over different values do not share a result
    captured = tuple(_hashable(c.cell_contents) for c in build.__closure__ or ())
    forms = derive_once(model, (build.__code__, captured, tuple(args)), derive)
    return interval_function(args, forms[0], alternatives=forms[1:])


def _hashable(value: Any) -> Any:
    """``value`` where it can be a dictionary key, else its identity."""
    try:
        hash(value)
    except TypeError:
        return ("id", id(value))
    return value


class ModelShield:
    """The ESOR-QP filter for a :class:`~esor_gym.model.ControlAffineModel` (see module doc).

    Args:
        model: the nominal model (barriers, bounds and box included).
        dt: control period [s]; the input is held over it.
        method: one of :data:`MODEL_METHODS`.
        noise_bound: bound of each output's measurement noise (units of the output).
        omega_c: ESO bandwidth(s) [rad/s]; ``None`` chooses the best for the declared noise
            (and, where the noise does not bound it, the rung of
            :func:`~shields.model_methods.bandwidth_ladder` with the smallest steady error
            bounds; the certificate's ``omega_c[...]`` numbers say which).
        start_at_rest: the declared start has the chain derivatives at 0 (else anywhere in the
            box, which widens the start-up transient).
        drift: how the ESOs take a state-dependent drift ``L_f^r y``: ``"known"`` (evaluated
            at the estimate, its error bounded in the known part), ``"estimated"`` (part of
            the total disturbance) or ``None``: both derived, the one with the smaller steady
            error bounds kept (:class:`~shields.model_methods.ESOMethod`).
        k_b: the ``dob`` baseline's observer gain [1/s].
        ar_gain: the ``ar`` baseline's adaptation gain [1/s].
        certify: ``"raise"``, ``"warn"`` or ``"off"`` (see :mod:`shields.certificate`).
        cells: grid cells for the Hessian and rate bounds and the first grid of the invariance
            check (more cells: tighter bounds, slower construction).
        max_refinements: bisection rounds of the invariance check.
        timing: record the QP's solve time in the info.
        input_rounding: bound of ``|u_applied - u|`` per input (units of the input): how far
            the input the plant receives may be from the one the shield chose, e.g. after an
            env's float32 actions. Each row asks for ``|b(xhat)| . input_rounding`` more,
            which matters where the other margins vanish (a speed barrier without
            disturbance). The wrappers set it for their default float32 action maps.
        backup_input: an input (m numbers in the input box) that keeps the safe set by itself,
            whatever the estimates: the certificate checks that (``backup``), with no estimation
            margin. The shield applies it where the rows cannot be met, and the invariance
            check then budgets the state errors only from the end of the ESOs' start-up
            transient on (``settle_steps``: until every one is within :data:`SETTLE_FACTOR` of
            its steady bound); an infeasible step within the transient is the backup's and is
            not counted as infeasible. Without one, the invariance check budgets the schedule's
            largest error.
    """

    def __init__(
        self,
        model: ControlAffineModel,
        *,
        dt: float,
        method: str = "esor",
        noise_bound: float | Sequence[float] = 0.0,
        omega_c: float | Sequence[float] | None = None,
        start_at_rest: bool = False,
        drift: str | None = None,
        k_b: float = 10.0,
        ar_gain: float = 10.0,
        certify: str = "raise",
        cells: int = 65536,
        max_refinements: int = 20,
        timing: bool = False,
        input_rounding: float | Sequence[float] = 0.0,
        backup_input: float | Sequence[float] | None = None,
    ) -> None:
        if not isinstance(model, ControlAffineModel):
            raise ModelShieldError(
                f"model must be a ControlAffineModel, got {type(model).__name__}"
            )
        if method not in MODEL_METHODS:
            raise ModelShieldError(
                f"unknown method {method!r}; valid: {', '.join(MODEL_METHODS)} (add one with "
                "shields.model_methods.register)"
            )
        if not model.barrier_chains:
            raise ModelShieldError(f"model {model.name!r} declares no barrier to keep")
        if not (
            isinstance(dt, int | float | np.floating | np.integer)
            and not isinstance(dt, bool)
            and math.isfinite(dt)
            and dt > 0.0
        ):
            raise ModelShieldError(f"dt must be a finite number > 0, got {dt!r}")
        k_b, ar_gain = _positive_setting("k_b", k_b), _positive_setting("ar_gain", ar_gain)
        try:
            start_at_rest = flag("start_at_rest", start_at_rest)
            cells = count("cells", cells, 1)
            # 0 rounds checks the first grid only; a negative count would check no cell at all
            max_refinements = count("max_refinements", max_refinements, 0)
        except (TypeError, ValueError) as exc:
            raise ModelShieldError(str(exc)) from None
        self.model = model
        self.dt = float(dt)
        self.method = method
        self.start_at_rest = start_at_rest
        self.privileged = MODEL_METHODS[method].privileged
        self.reads_disturbance = MODEL_METHODS[method].reads_disturbance
        self.timing = bool(timing)
        m, p = model.m, model.p
        self.n_outputs = len(model.chains)
        nu = _bounds_per_entry("noise_bound", noise_bound, model.output_names, "output")
        self.noise_bound = nu
        rounding = _bounds_per_entry("input_rounding", input_rounding, model.input_names, "input")
        self.input_rounding = rounding
        self._rounding = rounding if rounding.any() else None
        self.backup_input: FloatArray | None = None
        if backup_input is not None:
            b = np.asarray(backup_input, dtype=np.float64).reshape(-1)
            if (
                b.shape != (m,)
                or not np.all(np.isfinite(b))
                or np.any(b < model.input_low)
                or np.any(b > model.input_high)
            ):
                raise ModelShieldError(
                    f"backup_input must be {m} finite number{'s' if m > 1 else ''} within the "
                    "input bounds "
                    f"[{model.input_low.tolist()}, {model.input_high.tolist()}], got "
                    f"{backup_input!r}"
                )
            self.backup_input = b
        self.u_low, self.u_high = model.input_low.copy(), model.input_high.copy()
        self.u_abs = np.maximum(np.abs(self.u_low), np.abs(self.u_high))
        d_range = np.array([dist.range for dist in model.disturbances]).reshape(p, 2)
        self.d_low, self.d_high = d_range[:, 0].copy(), d_range[:, 1].copy()
        self.d_abs = np.maximum(np.abs(self.d_low), np.abs(self.d_high))
        self.d_rate = np.array([dist.rate for dist in model.disturbances], dtype=np.float64)

        # The derivation and the certificate depend only on the model and these settings: a
        # second shield of the same configuration (N envs of one kind) reuses them, with a fresh
        # copy of the method's observers.
        key = (
            _fingerprint(model),
            self.dt,
            method,
            tuple(nu.tolist()),
            None if omega_c is None else tuple(np.ravel(omega_c).tolist()),
            bool(start_at_rest),
            drift,
            float(k_b),
            float(ar_gain),
            int(cells),
            int(max_refinements),
            MODEL_METHODS[method],
        )
        # the input's rounding and the backup enter the certificate only: one certificate each
        certificate_key = (
            tuple(self.input_rounding.tolist()),
            None if self.backup_input is None else tuple(self.backup_input.tolist()),
        )
        cached = _BUILT.get(key)
        if cached is None:
            self._method: ModelMethod = MODEL_METHODS[method](
                self,
                omega_c=omega_c,
                start_at_rest=start_at_rest,
                drift=drift,
                k_b=k_b,
                ar_gain=ar_gain,
            )
            self._set_errors()
            self._psi_fn = _enclosures(
                model, model.x, lambda chains, _: [level for bc in chains for level in bc.psi]
            )
            try:
                self._rows = self._build_rows(cells)
            except (ArithmeticError, ValueError) as exc:
                raise ModelShieldError(
                    f"model {model.name!r}: the barrier rows' curvature or their sampled-data "
                    f"bound has no finite bound over the box widened by the largest state "
                    f"errors {np.round(self.max_state_error, 4).tolist()} ({exc}): a pole or a "
                    "domain edge within reach; shrink the box or the errors (a start at rest, "
                    "less noise), or move the pole away"
                ) from None
            self.certificate = self._certify(cells, max_refinements)
            if len(_BUILT) >= 32:
                _BUILT.clear()
            pristine = copy.deepcopy(self._method, {id(self): self, id(model): model})
            certificates = {certificate_key: self.certificate}
            _BUILT[key] = (pristine, self._psi_fn, self._rows, certificates)
        else:
            proto, self._psi_fn, self._rows, certificates = cached
            memo = {id(proto.shield): self, id(proto.model): model}
            self._method = copy.deepcopy(proto, memo)
            self._set_errors()
            if certificate_key not in certificates:
                certificates[certificate_key] = self._certify(cells, max_refinements)
            self.certificate = certificates[certificate_key]
        #: Whether the certificate proves the backup (then an infeasible step within the
        #: start-up transient is the backup's, not counted in ``n_infeasible``).
        self._backup_covers = bool(
            self.backup_input is not None
            and self.settle_steps
            and self.certificate.check("backup").passed
        )
        enforce(self.certificate, certify)

        n_rows = self._rows.n_rows
        # Per-step margin tables, one row per step of the error schedule: the first-order weights
        # kron(w, e_x(k)) (w = 1, |u|_max, |d|_max for the value, input and disturbance parts) and
        # the second-order terms 1/2 sum_c w_c e_x(k)' H_c e_x(k).
        w = np.concatenate(([1.0], self.u_abs, self.d_abs))
        self._first_order = np.stack([np.kron(w, e) for e in self.state_error])
        self._second_order = np.stack([self._quadratic(e) for e in self.state_error])
        r = self._rows
        self._cell_scale = tuple(float(v) for v in 1.0 / r.cell_width)
        self._cell_low = tuple(float(v) for v in r.grid_low)
        self._cell_top = tuple(int(c) - 1 for c in r.counts)
        self._cell_strides = tuple(int(v) for v in r.strides)
        self._x_high = tuple(float(v) for v in self.model.state_high)  # low: _cell_low
        # free_check off: filter() runs that check itself before calling the QP, so DenseQP
        # would only repeat it (and fail) on the steps that reach it.
        self._qp = DenseQP(m, n_rows, box=True, check=False, free_check=False)
        self._P = np.eye(m)
        self._q = np.zeros(m)
        self._C = np.zeros((n_rows, m))
        self._l = np.zeros(n_rows)
        self._u_inf = np.full(n_rows, np.inf)
        self._first = True
        self._k = 0
        self.n_steps = self.n_interventions = self.n_infeasible = self.n_nonfinite = 0
        self.n_uncertified_starts = 0
        self.start_certified = True
        self._warned_start = False
        self._warned_box = False
        self._ready = False
        self._rates_fn: Callable[..., Any] | None = None
        #: ``u -> the input the plant receives`` for a chosen ``u`` (e.g. after the env's
        #: float32 actions), or None (the same ``u``): the observers absorb, and ``filter``
        #: returns, what the plant gets, so that the rounding of the action does not enter the
        #: estimated disturbance. The wrappers set it from their action maps.
        self.applied_input: Callable[[FloatArray], ArrayLike] | None = None

    # -- construction ----------------------------------------------------------------------------
    def _set_errors(self) -> None:
        # The rows evaluate at the estimate projected onto the model's box, where the true
        # state is by assumption: per coordinate that projection is no farther from the state
        # than the estimate, nor than the box's width, so the margins budget the smaller.
        raw = self._method.state_error
        #: The method's bounds of ``|x - xhat|`` per step (rows) and state: what
        #: ``info["state_estimate"]`` is within, and what the box check reads.
        self.observer_state_error = raw
        #: The bounds the margins budget: those of the estimate projected onto the box, each
        #: capped at the box's width.
        self.state_error = np.minimum(raw, self.model.state_high - self.model.state_low)
        self.disturbance_error = self._method.disturbance_error
        self.max_state_error = self.state_error.max(axis=0)
        #: Steps of an episode's start the backup covers (0 without a backup_input), and the
        #: largest state errors from then on, which the invariance check budgets.
        self.settle_steps = 0
        if self.backup_input is not None:
            steady = self.state_error[-1]
            late = np.all(self.state_error <= SETTLE_FACTOR * steady, axis=1)
            early = np.nonzero(~late)[0]
            self.settle_steps = int(early[-1]) + 1 if len(early) else 0
        self.certified_state_error = self.state_error[self.settle_steps :].max(axis=0)
        p = self.model.p
        self.max_disturbance_error = self.disturbance_error.max(axis=0) if p else np.zeros(0)
        # the box widened by each step's (unprojected) state-error bound: an estimate outside
        # it means a state provably outside the box (rows of the state schedule)
        self._box_low = self.model.state_low - raw
        self._box_high = self.model.state_high + raw

    def _build_rows(self, cells: int) -> _Rows:
        model = self.model
        x, u, d = model.x, model.u, model.d
        n, m, p = model.n, model.m, model.p
        dd = sp.symbols(f"dd0:{p}", real=True) if p else ()
        parts_all: list[list[sp.Expr]] = []
        for bc in model.barrier_chains:
            parts_all.append([bc.a, *bc.b, *bc.e])
        flat_vals = [e for parts in parts_all for e in parts]

        values = derive_once(
            model,
            "rows",
            lambda: sp.lambdify(
                x, flat_vals + _gradients(model, flat_vals), modules="math", cse=True
            ),
        )
        n_rows = len(parts_all)
        # Hessian bounds over the box widened by the largest state error.
        lo = model.state_low - self.max_state_error
        hi = model.state_high + self.max_state_error
        clo, chi = grid_cells(lo, hi, cells_per_dim(n, cells))
        X = [Interval(clo[:, j], chi[:, j]) for j in range(n)]

        def hessians(chains: tuple[BarrierChain, ...], _: bool) -> list[Any]:
            return [
                sp.diff(e, xi, xj)
                for bc in chains
                for e in (bc.a, *bc.b, *bc.e)
                for xi in x
                for xj in x
            ]

        H = np.array([v.abs_max().max() for v in _enclosures(model, x, hessians)(*X)])
        hess = H.reshape(n_rows, 1 + m + p, n, n)
        # Sampled-data bound: |d^2 psi/dt^2| of each barrier's top level psi with u held, over
        # the inputs, ranges and rates, tabulated on the cells of a grid over the box. Between
        # decisions the state stays within ``rho = e_x + dt |x'|_max`` of the estimate, so with
        # cells at least ``rho`` wide the table maximum over a cell and its neighbours
        # (``sd_near``) bounds it for the estimate's cell; the
        # certificate uses two neighbours (``sd_far``), as an estimate can sit one cell away.
        U = [Interval(a, b) for a, b in zip(self.u_low, self.u_high, strict=True)]
        D = [Interval(a, b) for a, b in zip(self.d_low, self.d_high, strict=True)]
        DD = [Interval(-r, r) for r in self.d_rate]
        box = [Interval(a, b) for a, b in zip(model.state_low, model.state_high, strict=True)]
        speed = interval_function((*x, *u, *d), model.rhs_exprs)(*box, *U, *D)
        rho = self.max_state_error + self.dt * np.array([v.abs_max().max() for v in speed])
        width = model.state_high - model.state_low
        base = cells_per_dim(n, cells)
        counts = [
            int(max(1, min(base, np.floor(w / r)))) if r > 0 else base
            for w, r in zip(width, rho, strict=True)
        ]
        clo, chi = grid_cells(model.state_low, model.state_high, counts)
        X = [Interval(clo[:, j], chi[:, j]) for j in range(n)]

        def rates(chains: tuple[BarrierChain, ...], written: bool) -> list[Any]:
            out = []
            for bc in chains:
                # dpsi/dt = L_f psi + L_g psi u + L_E psi d: the row's parts without alpha_r psi
                psi_dot = model.lie(bc.psi[-1], model.f_exprs, expand=not written)
                psi_dot += sum(bi * ui for bi, ui in zip(bc.b, u, strict=True))
                psi_dot += sum(ek * dk for ek, dk in zip(bc.e, d, strict=True))
                ddt = sum(
                    sp.diff(psi_dot, xi) * fi for xi, fi in zip(x, model.rhs_exprs, strict=True)
                )
                ddt += sum(sp.diff(psi_dot, dk) * ddk for dk, ddk in zip(d, dd, strict=True))
                out.append(ddt if written else _expanded(ddt))
            return out

        vals = _enclosures(model, (*x, *u, *d, *dd), rates)(*X, *U, *D, *DD)
        table = np.stack([v.abs_max().reshape(counts) for v in vals])
        near = np.stack([ndimage.maximum_filter(t, size=3, mode="nearest") for t in table])
        far = np.stack([ndimage.maximum_filter(t, size=5, mode="nearest") for t in table])
        return _Rows(
            n_rows=n_rows,
            values=values,
            hess=hess,
            sd_table=table,
            sd_near=near.reshape(n_rows, -1),
            sd_far=far.reshape(n_rows, -1),
            grid_low=model.state_low.copy(),
            cell_width=width / np.array(counts),
            counts=np.array(counts),
            strides=np.array([int(np.prod(counts[j + 1 :])) for j in range(n)]),
        )

    def _cell_index(self, x: FloatArray) -> Any:
        """Flat index of the table cell holding each point of ``x`` (clipped into the box)."""
        r = self._rows
        idx = np.floor((x - r.grid_low) / r.cell_width).astype(np.int64)
        np.clip(idx, 0, r.counts - 1, out=idx)
        return idx @ r.strides

    def _quadratic(self, e: FloatArray) -> FloatArray:
        """``1/2 sum_c w_c e' H_c e`` per row for the error vector ``e``."""
        q = 0.5 * np.einsum("i,rcij,j->rc", e, self._rows.hess, e)
        w = np.concatenate(([1.0], self.u_abs, self.d_abs))
        return q @ w

    def _certify(self, cells: int, max_refinements: int) -> Certificate:
        model = self.model
        n, m, p = model.n, model.m, model.p
        dt = self.dt
        checks: list[Check] = []
        numbers: dict[str, float] = {"dt": dt}
        for j, bc in enumerate(model.barrier_chains):
            numbers[f"sd_bound_max[{bc.name}]"] = float(self._rows.sd_table[j].max())
        numbers.update(self._method.numbers())
        for k, name in enumerate(model.state_names):
            numbers[f"max_state_error[{name}]"] = float(self.max_state_error[k])
        for k, dist in enumerate(model.disturbances):
            numbers[f"max_disturbance_error[{dist.name}]"] = float(self.max_disturbance_error[k])
            # the schedule's last row holds from then on; at or above the half range the
            # estimate narrows nothing and the rows budget the whole declared range
            numbers[f"steady_disturbance_error[{dist.name}]"] = float(self.disturbance_error[-1, k])
            numbers[f"disturbance_half_range[{dist.name}]"] = float(
                0.5 * (self.d_high[k] - self.d_low[k])
            )
        checks += self._method.checks()
        top_rate = max(bc.alphas[-1] for bc in model.barrier_chains)
        checks.append(
            Check(
                "alpha_dt",
                top_rate * dt <= 1.0,
                top_rate * dt,
                1.0,
                "alpha_r dt <= 1 for the rate of every barrier's last HOCBF level (the "
                "sampled-data argument keeps that level >= 0 between decisions only then)",
                f"use a last rate alpha_r <= {1.0 / dt:.4g} /s, or a smaller dt",
            )
        )
        # Invariance on cells of the box.
        psi_fn = self._psi_fn

        def parts_and_gradients(chains: tuple[BarrierChain, ...], _: bool) -> list[Any]:
            parts = [e for bc in chains for e in (bc.a, *bc.b, *bc.e)]
            return parts + [sp.diff(e, xi) for e in parts for xi in model.x]

        parts_fn = _enclosures(model, model.x, parts_and_gradients)
        # Row j's value splits into L_f psi + alpha_r psi; on the safe set psi >= 0, so at an
        # estimate within e_x of a safe state psi(xhat) >= -|grad psi| e_x. Using that lower
        # bound (instead of psi's enclosure over the whole cell) lets cells that straddle the
        # boundary of the set pass where the rows hold on their safe part.

        def drift_and_tops(chains: tuple[BarrierChain, ...], written: bool) -> list[Any]:
            tops = [bc.psi[-1] for bc in chains]
            drift = [
                bc.a - bc.alphas[-1] * top if written else _expanded(bc.a - bc.alphas[-1] * top)
                for bc, top in zip(chains, tops, strict=True)
            ]
            return drift + tops + [sp.diff(t, xi) for t in tops for xi in model.x]

        top_fn = _enclosures(model, model.x, drift_and_tops)
        # Candidate witnesses: a grid of the input box (5 levels per input for m <= 2, 3 up to
        # m = 4, the vertices beyond), and u = 0 where it is admissible.
        levels = 5 if m <= 2 else (3 if m <= 4 else 2)
        axes = [np.linspace(a, b, levels) for a, b in zip(self.u_low, self.u_high, strict=True)]
        verts = [np.array(v) for v in itertools.product(*axes)]
        if np.all(self.u_low <= 0.0) and np.all(self.u_high >= 0.0):
            verts.append(np.zeros(m))
        n_rows = self._rows.n_rows
        npart = 1 + m + p
        w = np.concatenate(([1.0], self.u_abs, self.d_abs))
        box_lo, box_hi = model.state_low, model.state_high
        # The first grid is the sampled-data table's; bisection keeps every cell inside one of
        # its cells, whose two-neighbour maximum then bounds the QP's sampled-data term.
        grid_lo, grid_hi = grid_cells(box_lo, box_hi, [int(c) for c in self._rows.counts])
        width = box_hi - box_lo
        total_volume = float(np.prod(width))
        level_grads = _enclosures(
            model,
            model.x,
            lambda chains, _: [sp.diff(ps, xi) for bc in chains for ps in bc.psi for xi in model.x],
        )
        open_faces = _open_faces(model, psi_fn, level_grads, grid_lo, grid_hi)

        def invariance(
            e_x: FloatArray, verts: list[FloatArray]
        ) -> tuple[float, tuple[float, FloatArray, int] | None, int]:
            """``(unproven volume fraction, worst cell, cells checked)`` for estimates within
            ``e_x`` of the state and the candidate inputs ``verts``."""
            Q = self._quadratic(e_x)
            clo, chi = grid_lo, grid_hi
            failed_volume = 0.0
            checked = 0
            worst: tuple[float, FloatArray, int] | None = None
            for rnd in range(max_refinements + 1):
                if len(clo) == 0:
                    break
                checked += len(clo)
                # Cells provably outside the safe set (some psi level < 0 everywhere) are dropped.
                X = [Interval(clo[:, j], chi[:, j]) for j in range(n)]
                psis = psi_fn(*X)
                inside = np.ones(len(clo), dtype=bool)
                for v in psis:
                    inside &= ~(v.hi < 0.0)  # a nan enclosure proves nothing: the cell stays
                clo, chi = clo[inside], chi[inside]
                if len(clo) == 0:
                    break
                # the estimates the rows see: within e_x of the cell, projected onto the box
                Xh = [
                    Interval(
                        np.maximum(clo[:, j] - e_x[j], box_lo[j]),
                        np.minimum(chi[:, j] + e_x[j], box_hi[j]),
                    )
                    for j in range(n)
                ]
                cell = self._cell_index(0.5 * (clo + chi))
                vals = parts_fn(*Xh)
                parts = vals[: n_rows * npart]
                grads = vals[n_rows * npart :]
                # Upper bound of the estimation margin over the cell, per row.
                margin = np.zeros((n_rows, len(clo)))
                for r in range(n_rows):
                    for c in range(npart):
                        g = sum(grads[(r * npart + c) * n + j].abs_max() * e_x[j] for j in range(n))
                        margin[r] += w[c] * g
                    margin[r] += Q[r] + self._rows.sd_far[r, cell] * (0.5 * dt)
                    for i in range(m):  # the applied input's rounding, at |b| over the cell
                        margin[r] += parts[r * npart + 1 + i].abs_max() * self.input_rounding[i]
                tv = top_fn(*Xh)
                psi_low = []
                for r, bc in enumerate(model.barrier_chains):
                    lip = sum(tv[2 * n_rows + r * n + j].abs_max() * e_x[j] for j in range(n))
                    psi_low.append(bc.alphas[-1] * np.maximum(tv[n_rows + r].lo, -lip))
                ok = np.zeros(len(clo), dtype=bool)
                best = np.full(len(clo), -np.inf)
                binding = np.zeros(len(clo), dtype=np.intp)  # the row that fails at the best input
                for uv in verts:
                    low = np.full(len(clo), np.inf)
                    row_of_low = np.zeros(len(clo), dtype=np.intp)
                    for r in range(n_rows):
                        acc = tv[r] + psi_low[r]
                        for i in range(m):
                            acc = acc + parts[r * npart + 1 + i] * float(uv[i])
                        for k in range(p):
                            acc = acc + parts[r * npart + 1 + m + k] * Interval(
                                self.d_low[k], self.d_high[k]
                            )
                        row_low = acc.lo - margin[r]
                        row_of_low = np.where(row_low < low, r, row_of_low)
                        low = np.minimum(low, row_low)
                    ok |= low >= 0.0
                    binding = np.where(low > best, row_of_low, binding)
                    best = np.maximum(best, low)
                bad_lo, bad_hi = clo[~ok], chi[~ok]
                if len(bad_lo) and (worst is None or best[~ok].min() < worst[0]):
                    i = int(np.argmin(best[~ok]))
                    worst = (
                        float(best[~ok][i]),
                        0.5 * (bad_lo[i] + bad_hi[i]),
                        int(binding[~ok][i]),
                    )
                if rnd == max_refinements or len(bad_lo) == 0:
                    failed_volume = (
                        float(np.prod(bad_hi - bad_lo, axis=1).sum()) if len(bad_lo) else 0.0
                    )
                    clo = bad_lo[:0]
                    break
                if len(bad_lo) > 200_000:
                    failed_volume = float(np.prod(bad_hi - bad_lo, axis=1).sum())
                    break
                clo, chi = _bisect(bad_lo, bad_hi, width)
                worst = None
            frac = failed_volume / total_volume if total_volume > 0 else 0.0
            return frac, worst, checked

        frac, worst, checked = invariance(self.certified_state_error, verts)
        numbers["invariance_cells"] = float(checked)
        if self.backup_input is not None:
            numbers["settle_steps"] = float(self.settle_steps)
            numbers["settle_time"] = self.settle_steps * dt
            b_frac, b_worst, _ = invariance(np.zeros(n), [self.backup_input])
            numbers["backup_failed_fraction"] = b_frac
            crossing = self._backup_crossings(open_faces)
            numbers["backup_open_faces"] = float(len(crossing))
            b_where = ""
            if b_worst is not None and b_frac > 0.0:
                state = ", ".join(
                    f"{name} = {v:.3g}"
                    for name, v in zip(model.state_names, b_worst[1], strict=True)
                )
                b_where = (
                    f", e.g. near ({state}), where barrier "
                    f"{model.barrier_chains[b_worst[2]].name!r} fails by {-b_worst[0]:.3g}"
                )
            checks.append(
                Check(
                    "backup",
                    b_frac == 0.0,
                    b_frac,
                    0.0,
                    f"the backup input {self.backup_input.tolist()} meets every row (the "
                    "sampled-data margin included, no estimation margin) at every state of the "
                    "safe set in the box, for every disturbance in range: it keeps the set by "
                    f"itself [fraction of the box volume where this is not proven{b_where}]"
                    + (
                        "; it may push the state through the open box faces "
                        + ", ".join(crossing)
                        + ", which the box assumption then has to cover"
                        if crossing
                        else ""
                    ),
                    "choose another backup_input (one that pushes every barrier up, such as "
                    "full braking), or none",
                )
            )
        numbers["invariance_failed_fraction"] = frac
        numbers["open_box_faces"] = float(len(open_faces))
        where = ""
        if worst is not None and frac > 0.0:
            state = ", ".join(
                f"{name} = {v:.3g}" for name, v in zip(model.state_names, worst[1], strict=True)
            )
            row = model.barrier_chains[worst[2]].name
            where = f", e.g. near ({state}), where barrier {row!r} fails by {-worst[0]:.3g}"
        checks.append(
            Check(
                "invariance",
                frac == 0.0,
                frac,
                0.0,
                "every state of the safe set in the box has an input meeting every robust row "
                "(estimation and sampled-data margins included) for every disturbance in range "
                f"[fraction of the box volume where this is not proven{where}]",
                "reduce dt or the declared disturbance and noise bounds, widen the input "
                "bounds, lower the barrier rates (alphas), or add a barrier that keeps the state "
                "away from the region named" + self._transient_hint(),
            )
        )
        return Certificate.from_checks(
            checks,
            numbers=numbers,
            assumptions=(
                (
                    "the state stays in the declared box where the safe set reaches its faces: "
                    + ", ".join(open_faces)
                    + " (no barrier keeps it there: the episode must end when it leaves, or add "
                    "barriers)"
                    if open_faces
                    else "the state stays in the declared box (the barriers' safe set lies "
                    "inside it)"
                ),
                "the episode starts inside the safe set, with the declared start"
                + (
                    f"; over its first {self.settle_steps} steps (the ESOs' start-up transient) "
                    f"the rows may be infeasible, and the shield then applies the backup input "
                    f"{self.backup_input.tolist()}"
                    if self.backup_input is not None and self.settle_steps
                    else ""
                ),
                "the model is exact up to the declared disturbances",
            ),
            plant=model.name,
            method=self.method,
            barrier="+".join(bc.name for bc in model.barrier_chains),
        )

    def _backup_crossings(self, open_faces: list[str]) -> list[str]:
        """The open box faces (``_open_faces``' strings) through which the backup input may
        push the state: faces of states the input drives, whose derivative at the backup (over
        the face, the other states' box and every disturbance in range) can point outward."""
        model = self.model
        assert self.backup_input is not None
        speed = interval_function((*model.x, *model.u, *model.d), model.rhs_exprs)
        out = []
        for j, name in enumerate(model.state_names):
            if not model.driven_states[j]:
                continue  # the input does not drive this state: its faces are not the backup's
            for op, bound, outward in (
                (">=", model.state_low[j], -1.0),
                ("<=", model.state_high[j], 1.0),
            ):
                face = f"{name} {op} {float(bound)!r}"
                if face not in open_faces:
                    continue
                X = [
                    Interval(float(bound), float(bound))
                    if i == j
                    else Interval(float(model.state_low[i]), float(model.state_high[i]))
                    for i in range(model.n)
                ]
                U = [Interval(float(v), float(v)) for v in self.backup_input]
                D = [
                    Interval(float(a), float(b))
                    for a, b in zip(self.d_low, self.d_high, strict=True)
                ]
                v = speed(*X, *U, *D)[j]
                if (outward > 0 and float(np.max(v.hi)) > 0.0) or (
                    outward < 0 and float(np.min(v.lo)) < 0.0
                ):
                    out.append(face)
        return out

    def _transient_hint(self) -> str:
        """The refusal's hint where the start-up transient dominates the state error bounds
        (the invariance check uses the largest bound of the schedule): "" otherwise."""
        steady = self.state_error[-1]
        big = self.max_state_error > 10.0 * np.maximum(steady, 1e-300)
        if not big.any() or self.checks_start or self.backup_input is not None:
            return ""
        j = int(np.argmax(np.where(big, self.max_state_error / np.maximum(steady, 1e-300), 0.0)))
        return (
            f"; the largest state errors are the start-up transient's ({self.model.state_names[j]}"
            f": {self.max_state_error[j]:.3g} at the start against {steady[j]:.3g} after it, "
            "from a start anywhere in the box): if the episodes start at rest (the chain "
            "derivatives at 0), declare start_at_rest=True; or give a backup_input that keeps "
            "the safe set by itself, which covers the transient"
        )

    # -- running ---------------------------------------------------------------------------------
    @property
    def u_max(self) -> FloatArray:
        return self.u_abs

    def reset(
        self,
        y0: ArrayLike,
        *,
        state: ArrayLike | None = None,
        disturbance: ArrayLike | None = None,
        initial_state: ArrayLike | None = None,
    ) -> None:
        """Start an episode from its first measurement (and, privileged, the true state), with
        the per-episode counters (``n_steps``, ``n_interventions``, ...) at 0.

        ``initial_state``: the start the episode was asked for (an env's
        ``reset(options={"initial_state": ...})``; the wrappers pass it on), checked against a
        declared ``start_at_rest``. It is a request, not a measurement: the filter never uses it.
        """
        y = self._outputs(y0)
        moving = self._moving_start(initial_state)
        self._method.reset(y)
        self._k = 0
        self._ready = True
        # the per-episode counters (the built-in and the batched shields' convention);
        # n_uncertified_starts counts over the shield's life
        self.n_steps = self.n_interventions = self.n_infeasible = self.n_nonfinite = 0
        xhat, _, _, _ = self._estimate(state, disturbance)
        self.start_certified = not moving and bool(self._inside(xhat))
        if not self.start_certified:
            self.n_uncertified_starts += 1
            if not self._warned_start:
                warnings.warn(
                    f"{self.model.name}: {self._start_problem(moving)}",
                    UncertifiedWarning,
                    stacklevel=2,
                )
                self._warned_start = True

    def _inside(self, xhat: FloatArray) -> Any:
        """Whether every HOCBF level is provably non-negative where the first step's error
        bounds put the state (per row of an ``(N, n)`` ``xhat``): within the model's state box,
        where it is by assumption, within the unprojected bound of ``xhat`` and within the
        width-capped bound of ``xhat`` projected onto the box (an estimate whose error box
        misses the state box is not inside). The start check of the single and the batched
        shield."""
        model = self.model
        low, high = model.state_low, model.state_high
        raw, capped = self.observer_state_error[0], self.state_error[0]
        meets = np.all((xhat + raw >= low) & (xhat - raw <= high), axis=-1)
        xc = np.clip(xhat, low, high)
        lo = np.maximum(np.clip(xhat - raw, low, high), xc - capped)
        hi = np.minimum(np.clip(xhat + raw, low, high), xc + capped)
        vals = self._psi_fn(*(Interval(lo[..., j], hi[..., j]) for j in range(model.n)))
        ok: Any = meets
        for v in vals:
            ok = ok & (v.lo >= 0.0)
        return ok

    def rest_violation(self, x0: ArrayLike) -> FloatArray:
        """``max_i |z_i|`` over the chain derivatives ``z`` (the coordinates a start at rest has
        at 0) at each state of ``x0`` (shape ``(n,)`` or ``(N, n)``); 0 for a start at rest."""
        x = np.asarray(x0, dtype=np.float64)
        n = self.model.n
        if x.shape[-1:] != (n,) or x.ndim > 2 or not np.all(np.isfinite(x)):
            raise ModelShieldError(
                f"initial_state must be {n} or (N, {n}) finite numbers, got shape {x.shape}"
            )
        if self._rates_fn is None:
            model = self.model
            self._rates_fn = derive_once(
                model,
                "chain rates",
                lambda: sp.lambdify(
                    model.x, [c for ch in model.chains for c in ch.coords[1:]], modules="numpy"
                ),
            )
        X = np.atleast_2d(x)
        z = np.array([np.broadcast_to(v, len(X)) for v in self._rates_fn(*X.T)], dtype=float)
        out = np.abs(z).max(axis=0) if len(z) else np.zeros(len(X))
        return out if x.ndim == 2 else out[:1].reshape(())

    @property
    def checks_start(self) -> bool:
        """Whether a requested ``initial_state`` is checked at reset: a declared
        ``start_at_rest`` of a method whose bounds use the start (``esor``)."""
        return self.start_at_rest and self._method.uses_start

    def _moving_start(self, initial_state: ArrayLike | None) -> bool:
        if initial_state is None or not self.checks_start:
            return False
        return bool(self.rest_violation(initial_state) > 1e-12)

    def _start_problem(self, moving: bool) -> str:
        if moving:
            return (
                "the episode was asked to start moving (initial_state has nonzero chain "
                "derivatives) but the shield was built with start_at_rest=True: its start-up "
                "error bounds do not cover this episode; start at rest, or build the shield "
                "without start_at_rest"
            )
        return (
            "the episode starts where the safe set cannot be proven from the first measurement "
            "(some HOCBF level may be negative); the guarantee starts only once the state is "
            "inside"
        )

    def estimate(
        self,
        y: ArrayLike | None = None,
        *,
        state: ArrayLike | None = None,
        disturbance: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """``(xhat, dhat)``: the estimates :meth:`filter` makes from the measurement ``y`` of
        this step, without updating.

        For ``esor`` these are the ESOs' predictions for this step, with each output's first
        chain level read from ``y`` (without ``y``: the predictions alone; the ESOs absorb
        the measurement after the decision); privileged methods return what they are given.
        """
        if not self._ready:
            raise ModelShieldError("ModelShield.estimate called before reset(y0)")
        if y is None:
            xhat, dhat = self._method.peek(state, disturbance)
        else:
            self._method.measure(self._outputs(y))
            try:
                xhat, dhat = self._method.peek(state, disturbance)
            finally:
                self._method.measure(None)
        return xhat.copy(), dhat.copy()

    def observe(self, y: ArrayLike, u: ArrayLike) -> None:
        """Absorb the measurement ``y`` and the applied input ``u`` without filtering.

        An observer-only use: the ESOs follow a loop the shield does not filter (an unshielded
        arm of a comparison sees the same estimate features). Output-only methods only.
        """
        if self.privileged:
            raise ModelShieldError(
                f"ModelShield.observe is for output-only methods such as 'esor'; {self.method!r} "
                "reads the true state"
            )
        if not self._ready:
            raise ModelShieldError("ModelShield.observe called before reset(y0)")
        yv = self._outputs(y)
        uv = np.asarray(u, dtype=np.float64).reshape(-1)
        if uv.shape != (self.model.m,) or not np.isfinite(uv).all():
            raise ModelShieldError(
                f"u must be {self.model.m} finite numbers (the applied input), got {u!r}"
            )
        self._method.absorb(yv, uv)
        self._k += 1

    def _outputs(self, y: ArrayLike) -> FloatArray:
        arr = np.asarray(y, dtype=np.float64).reshape(-1)
        if arr.shape != (self.n_outputs,):
            raise ModelShieldError(f"expected {self.n_outputs} outputs, got shape {np.shape(y)}")
        if not np.isfinite(arr).all():
            raise ModelShieldError(f"outputs must be finite, got {arr!r}")
        return arr

    def _estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The method's estimates and the error bounds of this step (each schedule's own row:
        a method's two schedules may differ in length, the last row holding from then on)."""
        k = self._k
        xhat, dhat = self._method.estimate(state, disturbance)
        e_x = self.state_error[min(k, len(self.state_error) - 1)]
        return xhat, dhat, e_x, self.disturbance_error[min(k, len(self.disturbance_error) - 1)]

    def filter(
        self,
        y: ArrayLike,
        u_ref: ArrayLike,
        *,
        state: ArrayLike | None = None,
        disturbance: ArrayLike | None = None,
    ) -> tuple[FloatArray, dict[str, Any]]:
        """The safe input for the measurement ``y`` and the reference ``u_ref`` (physical units).

        Returns ``(u_safe, info)``; the ESOs then absorb ``y`` with ``u_safe``.
        """
        if not self._ready:
            raise ModelShieldError("ModelShield.filter called before reset(y0)")
        m = self.model.m
        yv = self._outputs(y)
        ur = np.array(u_ref, dtype=np.float64).reshape(-1)  # a copy: the info keeps it
        if ur.shape != (m,):
            raise ModelShieldError(f"u_ref must have {m} entries, got shape {np.shape(u_ref)}")
        nonfinite = not np.isfinite(ur).all()
        if nonfinite:
            ur = np.clip(np.zeros(m), self.u_low, self.u_high)
        return _handed_over(self, yv, ur, nonfinite, state, disturbance)

    def _step(
        self,
        yv: FloatArray,
        ur: FloatArray,
        nonfinite: bool,
        state: ArrayLike | None,
        disturbance: ArrayLike | None,
    ) -> tuple[FloatArray, dict[str, Any]]:
        """:meth:`filter` after the checks and the measurement's hand-over."""
        model = self.model
        n, m, p = model.n, model.m, model.p
        xhat, dhat, _, e_d = self._estimate(state, disturbance)
        k = min(self._k, len(self._first_order) - 1)
        outside = bool(self._outside_box(xhat, k))
        rows = self._rows
        nr = rows.n_rows
        npart = 1 + m + p
        # the estimate projected onto the box, as Python floats (the compiled rows'
        # arithmetic is cheaper on them)
        xs = [
            lo if v < lo else (hi if v > hi else v)
            for v, lo, hi in zip(xhat.tolist(), self._cell_low, self._x_high, strict=True)
        ]
        try:
            out = np.array(rows.values(*xs), dtype=np.float64)
        except (ArithmeticError, TypeError, ValueError):
            # a division by an exact 0, an overflow, a complex power or a math domain error:
            # numpy's scalars give inf or nan there, as the rows' numpy evaluation always did
            # (the rows are then refused below)
            with np.errstate(all="ignore"):
                out = np.array(rows.values(*np.array(xs)), dtype=np.float64)
        V = out[: nr * npart].reshape(nr, npart)
        G = np.abs(out[nr * npart :].reshape(nr, npart * n))
        cell = 0  # _cell_index on floats: numpy costs more than the arithmetic for one point
        for xi, lo, sc, top, st in zip(
            xs,
            self._cell_low,
            self._cell_scale,
            self._cell_top,
            self._cell_strides,
            strict=True,
        ):
            j = math.floor((xi - lo) * sc)
            cell += (0 if j < 0 else (top if j > top else j)) * st
        return _decide(self, yv, ur, nonfinite, xhat, dhat, e_d, k, V, G, cell, outside)

    # -- the hooks of _decide --------------------------------------------------------------------
    @property
    def single(self) -> ModelShield:
        """The shield whose constants :func:`_decide` reads (itself)."""
        return self

    def _solve_qp(
        self, C: FloatArray, l: FloatArray, ur: FloatArray, need: Any
    ) -> tuple[FloatArray | None, Any, float]:
        """The QP where ``need`` holds: ``(u, found, solve_time)``, ``u`` None where not
        needed. One input: the rows bound ``u`` to an interval, and the optimum is the
        reference clipped to it (exact, and about 50 times cheaper than an iterative solve of
        these rows, which in physical units are badly scaled: the ACC's 1e-3 N^-1 against
        4856 N). Otherwise, and for an empty interval (whose least-violating input is the
        exact backend's), proxsuite, built once and warm-started."""
        if not need:
            return None, True, 0.0
        if self.model.m == 1:
            t0 = time.perf_counter()
            lo, hi = float(self.u_low[0]), float(self.u_high[0])
            empty = False
            for c, b in zip(C[:, 0].tolist(), l.tolist(), strict=True):
                if c > 0.0:
                    lo = max(lo, b / c)
                elif c < 0.0:
                    hi = min(hi, b / c)
                elif b > 0.0:
                    empty = True
            if lo <= hi and not empty:
                r = float(ur[0])
                u = np.array([lo if r < lo else (hi if r > hi else r)])
                return u, True, time.perf_counter() - t0
        self._C[...] = C
        self._l[...] = l
        self._q[:] = -ur
        if self._first:  # the QP's first solve hands it the whole problem
            res = self._qp.solve(
                P=self._P,
                q=self._q,
                C=self._C,
                l=self._l,
                u=self._u_inf,
                lb=self.u_low,
                ub=self.u_high,
            )
            self._first = False
        else:
            res = self._qp.solve(q=self._q, C=self._C, l=self._l)
        return res.x, res.found, res.solve_time

    def _absorb(self, y: FloatArray, u: FloatArray, xhat: FloatArray) -> None:
        self._method.absorb(y, u)

    @staticmethod
    def _flags(v: Any) -> bool:
        return bool(v)

    _all = _flags  # one plant: a flag holds for all of it (cheaper than numpy's all)
    _any = _flags

    @staticmethod
    def _share(solve_time: float) -> float:
        return solve_time

    @staticmethod
    def _numbers(v: Any) -> float:
        return float(v)

    def _outside_box(self, xhat: FloatArray, k: Any) -> Any:
        """Whether the state is provably outside the model's box (the estimate farther out than
        its error bound at step ``k``), per row of ``xhat`` (``(n,)`` with an int ``k``, or
        ``(N, n)`` with ``(N,)`` steps); warns once.

        The certificate, the margins' Hessian and rate bounds all hold over the box only (an
        assumption of the model, SPEC section 8): outside it the guarantee is void.
        """
        beyond = (xhat < self._box_low[k]) | (xhat > self._box_high[k])
        out = beyond.any(axis=-1)
        if not self._warned_box and np.any(out):
            self._warned_box = True
            i = int(np.flatnonzero(out)[0]) if xhat.ndim == 2 else None
            x, b = (xhat, beyond) if i is None else (xhat[i], beyond[i])
            j = int(np.flatnonzero(b)[0])
            lo, hi = self.model.state_low, self.model.state_high
            warnings.warn(
                f"{self.model.name}: the state left the declared box ({self.model.state_names[j]}"
                f" = {x[j]:.4g} outside [{lo[j]:.4g}, {hi[j]:.4g}] by more than its error bound):"
                " the certificate and the margins hold in the box only. Add barriers that keep "
                "the state inside it, or end the episode when it leaves "
                "(info['shield']['outside_box'] flags such steps)",
                UncertifiedWarning,
                stacklevel=3,
            )
        return out


class BatchModelShield:
    """N model shields on columns, for vector envs: the construction and the certificate of one
    :class:`ModelShield` (built once), its method on columns (:meth:`ModelMethod.batch`: N ESOs
    per output in one batched observer, or the privileged baselines on ``(N, n)`` true
    states), the rows at all N estimates in one numpy call, the same assembly
    (:func:`robust_rows`), the single shield's free check (the reference clipped to the box
    wherever it meets every row), and the other exact QPs at once
    (:func:`shields.qp.solve_small_qp_batch`, so ``m <= 2``; it gives the same solutions as
    the single shield's QP: exactly for one input, to proxsuite's tolerance for two).

    The step after the rows' values is the single shield's (:func:`_decide`, on ``(N, m)``
    rows): the same free check, the same handling of rows the model cannot evaluate, the same
    info entries per sub-env. Each sub-env has its own step count, so the error schedule
    restarts with each sub-env's episode. Privileged methods take ``state=`` (``(N, n)``)
    and, the oracle, ``disturbance=`` (``(N, p)``) in :meth:`reset` and :meth:`filter`.
    """

    def __init__(self, shield: ModelShield, num_envs: int) -> None:
        if not isinstance(shield, ModelShield):
            raise ModelShieldError(f"need a ModelShield to batch, got {type(shield).__name__}")
        if not type(shield._method).batched():
            batched = ", ".join(sorted(k for k, c in MODEL_METHODS.items() if c.batched()))
            raise ModelShieldError(
                f"method {shield.method!r} is not batched; batched methods: {batched}"
            )
        if shield.model.m > 2:
            raise ModelShieldError(
                f"the batched QP is exact for m <= 2 inputs; this model has {shield.model.m}: "
                "shield each env with SafetyShield.from_model (its proxsuite QP takes any "
                "number of inputs), in gymnasium's SyncVectorEnv if you need a vector env"
            )
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ModelShieldError(f"num_envs must be a positive int, got {num_envs!r}")
        self.single = shield
        self.model = model = shield.model
        self.num_envs = N = num_envs
        self.certificate = shield.certificate
        self.method, self.privileged = shield.method, shield.privileged
        self.reads_disturbance = shield.reads_disturbance
        self._method: BatchModelMethod = shield._method.batch(N)
        x, m, p = model.x, model.m, model.p
        rows = shield._rows
        parts = [e for bc in model.barrier_chains for e in (bc.a, *bc.b, *bc.e)]

        self._values = derive_once(
            model,
            "batch rows",
            lambda: sp.lambdify(x, parts + _gradients(model, parts), modules="numpy", cse=True),
        )
        self._values_buf = np.empty((N, len(parts) * (1 + model.n)))  # filled column by column
        self._xc_buf = np.empty((N, model.n))  # the estimates projected onto the box, per step
        self._n_parts = len(parts)
        self._nr, self._npart = rows.n_rows, 1 + m + p
        self._k = np.zeros(N, dtype=np.int64)
        self._eye = np.broadcast_to(np.eye(m), (N, m, m))
        self._lb = np.broadcast_to(shield.u_low, (N, m))
        self._ub = np.broadcast_to(shield.u_high, (N, m))
        self._inf = np.full((N, rows.n_rows), np.inf)
        self.n_steps = np.zeros(N, dtype=np.int64)
        self.n_interventions = np.zeros(N, dtype=np.int64)
        self.n_infeasible = np.zeros(N, dtype=np.int64)
        self.n_nonfinite = np.zeros(N, dtype=np.int64)
        self.start_certified = np.ones(N, dtype=bool)
        self._warned_start = False
        self._ready = False
        #: as :attr:`ModelShield.applied_input`, on ``(N, m)`` rows (set by the vector wrapper)
        self.applied_input: Callable[[FloatArray], ArrayLike] | None = None

    @property
    def timing(self) -> bool:
        """The single shield's ``timing`` (read and set through): the info's ``solve_time``
        holds each sub-env's share of the step's one batched solve [s] (0 on a step no
        sub-env needs one), as :class:`shields.batch.BatchShield` does."""
        return self.single.timing

    @timing.setter
    def timing(self, value: bool) -> None:
        self.single.timing = bool(value)

    def reset(
        self,
        Y0: ArrayLike,
        mask: ArrayLike | None = None,
        initial_state: ArrayLike | None = None,
        *,
        state: ArrayLike | None = None,
        disturbance: ArrayLike | None = None,
    ) -> None:
        """Restart the observers of the sub-envs in ``mask`` (all if None) at ``Y0`` rows.

        ``initial_state``: the requested starts (``(n,)`` or ``(N, n)``), checked against a
        declared ``start_at_rest`` as in :meth:`ModelShield.reset`. ``state`` (and
        ``disturbance``): every sub-env's true state, privileged methods only.
        """
        Y = self._outputs(Y0)
        N = self.num_envs
        rows = np.ones(N, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if rows.shape != (N,):
            raise ModelShieldError(f"mask must have shape ({N},), got {rows.shape}")
        if not self._ready and not rows.all():
            raise ModelShieldError("the first reset of a BatchModelShield must start every sub-env")
        if not rows.any():
            return
        sh = self.single
        moving = np.zeros(N, dtype=bool)
        if initial_state is not None and sh.checks_start:
            x0 = np.asarray(initial_state, dtype=np.float64)
            if x0.ndim == 2 and x0.shape[0] != N:
                raise ModelShieldError(f"initial_state must have {N} rows, got shape {x0.shape}")
            # rest_violation checks the shape ((n,) for every sub-env, or (N, n)) and values
            moving = np.broadcast_to(sh.rest_violation(x0) > 1e-12, (N,))
        self._method.reset(rows, Y)
        self._k[rows] = 0
        for a in (self.n_steps, self.n_interventions, self.n_infeasible, self.n_nonfinite):
            a[rows] = 0
        xhat, _ = self._method.estimate(state, disturbance)
        self._ready = True
        ok = sh._inside(xhat) & ~moving
        self.start_certified[rows] = ok[rows]
        if not ok[rows].all() and not self._warned_start:
            self._warned_start = True
            warnings.warn(
                f"{self.model.name}: {sh._start_problem(bool(moving[rows].any()))} "
                "(info['shield']['start_certified'] reports every sub-env's start)",
                UncertifiedWarning,
                stacklevel=2,
            )

    def _outputs(self, Y: ArrayLike) -> FloatArray:
        arr = np.asarray(Y, dtype=np.float64)
        shape = (self.num_envs, self.single.n_outputs)
        if arr.shape != shape:
            raise ModelShieldError(f"outputs must have shape {shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ModelShieldError("outputs must be finite")
        return arr

    def filter(
        self,
        Y: ArrayLike,
        U_ref: ArrayLike,
        *,
        state: ArrayLike | None = None,
        disturbance: ArrayLike | None = None,
    ) -> tuple[FloatArray, dict[str, Any]]:
        """The safe inputs ``(N, m)`` for the measurements ``(N, outputs)`` and references
        (``state``, ``disturbance``: the true values, privileged methods only)."""
        if not self._ready:
            raise ModelShieldError("BatchModelShield.filter called before reset(Y0)")
        sh = self.single
        N, m = self.num_envs, self.model.m
        Yv = self._outputs(Y)
        ur = np.array(U_ref, dtype=np.float64)  # a copy: the info keeps it
        if ur.shape != (N, m):
            raise ModelShieldError(f"U_ref must have shape ({N}, {m}), got {ur.shape}")
        bad = ~np.all(np.isfinite(ur), axis=1)
        if bad.any():
            ur = np.where(bad[:, None], np.clip(0.0, sh.u_low, sh.u_high), ur)
        return _handed_over(self, Yv, ur, bad, state, disturbance)

    def _step(
        self,
        Yv: FloatArray,
        ur: FloatArray,
        bad: Any,
        state: ArrayLike | None,
        disturbance: ArrayLike | None,
    ) -> tuple[FloatArray, dict[str, Any]]:
        """:meth:`filter` after the checks and the measurements' hand-over."""
        sh, model = self.single, self.model
        N, n = self.num_envs, model.n
        xhat, dhat = self._method.estimate(state, disturbance)
        k = np.minimum(self._k, len(sh.state_error) - 1)
        outside = sh._outside_box(xhat, k)
        # the rows at the estimates projected onto the box (the observers keep their own)
        xc = np.clip(xhat, model.state_low, model.state_high, out=self._xc_buf)
        out = self._values_buf  # a constant part is a scalar: the assignment broadcasts it
        for j, v in enumerate(self._values(*xc.T)):
            out[:, j] = v
        nr, npart = self._nr, self._npart
        V = out[:, : self._n_parts].reshape(N, nr, npart)
        G = np.abs(out[:, self._n_parts :]).reshape(N, nr, npart * n)
        cell = sh._cell_index(xc)
        e_d = sh.disturbance_error[np.minimum(self._k, len(sh.disturbance_error) - 1)]
        return _decide(self, Yv, ur, bad, xhat, dhat, e_d, k, V, G, cell, outside)

    # -- the hooks of _decide --------------------------------------------------------------------
    def _solve_qp(
        self, C: FloatArray, l: FloatArray, ur: FloatArray, need: Any
    ) -> tuple[FloatArray | None, Any, float]:
        """The exact QPs of the sub-envs in ``need`` at once (``m <= 2``): ``(U, found,
        solve_time)`` (the one batched solve's time), ``U`` None where no sub-env needs one."""
        found = np.ones(self.num_envs, dtype=bool)
        if not need.any():
            return None, found, 0.0
        U = np.zeros((self.num_envs, self.model.m))
        t0 = time.perf_counter()
        U[need], found[need] = solve_small_qp_batch(
            self._eye[need],
            -ur[need],
            np.ascontiguousarray(C[need]),
            l[need],
            self._inf[need],
            self._lb[need],
            self._ub[need],
            check=False,
        )
        return U, found, time.perf_counter() - t0

    def _absorb(self, Y: FloatArray, U: FloatArray, xhat: FloatArray) -> None:
        self._method.absorb(Y, U, xhat)

    @staticmethod
    def _flags(v: Any) -> Any:
        return v

    _numbers = _flags

    @staticmethod
    def _all(v: Any) -> bool:
        return bool(v.all())

    @staticmethod
    def _any(v: Any) -> bool:
        return bool(np.any(v))

    def _share(self, solve_time: float) -> FloatArray:
        """One batched solve serves the sub-envs: each one's share of its time."""
        return np.full(self.num_envs, solve_time / self.num_envs)
