"""The estimation methods of :class:`shields.model_shield.ModelShield`, as objects in a registry.

A method supplies what the shield's single filter pipeline needs and nothing else:

* ``privileged``: whether it reads the true state (it then says so everywhere it appears);
  ``reads_disturbance``: whether it also reads the true disturbance;
* ``state_error``, ``disturbance_error``: bounds of ``|x - xhat|`` and ``|d - dhat|`` at every
  step ``k`` of an episode (rows; the last row holds from then on);
* ``checks()`` and ``numbers()``: its own conditions and constants for the certificate;
* ``reset(y0)``, ``estimate(state, disturbance) -> (xhat, dhat)``, ``absorb(y, u)``: the
  episode's start, the estimate used at this step, and the update after the input is chosen;
* optionally ``batch(N)``: the same on N columns (a :class:`BatchModelMethod`), for
  :class:`shields.model_shield.BatchModelShield` and the vector envs. All five built-in
  methods have one.

Adding a method is one class, here or in a file of its own::

    @register
    class MyMethod(ModelMethod):
        name = "mine"
        ...

after which ``ModelShield(model, method="mine", ...)`` and ``SafetyShield.from_model(env, model,
method="mine")`` use it. Nothing in the shield branches on a method's name.
"""

from __future__ import annotations

import copy
import math
import numbers
import weakref
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

from shields._registry import add
from shields._validation import per_entry
from shields.bounds import best_bandwidth, eso_error_schedule, eso_gains
from shields.certificate import Check
from shields.intervals import Interval, cells_per_dim, grid_cells, interval_function
from shields.observers.adaptive import PiecewiseConstantEstimator, ar_error_bound
from shields.observers.dob import CBFDisturbanceObserver, dob_error_bound
from shields.observers.eso import DiscreteESO

if TYPE_CHECKING:
    from esor_gym.model import ControlAffineModel
    from shields.model_shield import ModelShield

__all__ = [
    "MODEL_METHODS",
    "ARMethod",
    "BatchModelMethod",
    "DOBMethod",
    "ESOMethod",
    "ModelMethod",
    "ModelShieldError",
    "register",
]

FloatArray = NDArray[np.float64]


#: How an ESO treats a state-dependent drift ``L_f^r y``: ``"estimated"`` (part of its total
#: disturbance, whose rate then carries the drift's) or ``"known"`` (evaluated at the estimate,
#: like a state-dependent gain; its error joins the known-part error).
DRIFT_MODES = ("estimated", "known")


class _NotClosed(Exception):
    """The ESO bounds' fixed point did not close (the message says why)."""


class ModelShieldError(ValueError):
    """A model shield was given bad settings or bad data."""


#: Symbolic derivations per model (see :func:`derive_once`), released with the model.
_DERIVED: weakref.WeakKeyDictionary[ControlAffineModel, dict[Any, Any]] = (
    weakref.WeakKeyDictionary()
)


def derive_once(model: ControlAffineModel, key: Any, derive: Callable[[], Any]) -> Any:
    """``derive()``, computed once per model and ``key``: the SymPy expressions a shield derives
    from its model's own expressions alone (the Hessians, the sampled-data rates, ...), so that
    the shields of one model (other methods, bandwidths, periods) differentiate it once. A
    model's expressions are fixed at its construction. ``key`` names the derivation (the code
    of the function that builds it, and its arguments): ``derive`` must read nothing but the
    model and what ``key`` holds, or a later shield gets an earlier one's result."""
    table = _DERIVED.setdefault(model, {})
    if key not in table:
        table[key] = derive()
    return table[key]


def _gradients(model: ControlAffineModel, exprs: list[Any]) -> list[Any]:
    """The gradients of ``exprs`` (flat, expression-major), once per model and expressions."""
    return derive_once(
        model,
        ("gradients", tuple(exprs)),
        lambda: [sp.diff(e, xi) for e in exprs for xi in model.x],
    )


def _drifts(model: ControlAffineModel) -> list[Any]:
    """The chains' drifts ``L_f^r y``, expanded, once per model."""
    return derive_once(model, "drifts", lambda: [sp.expand(ch.b) for ch in model.chains])


def _batch_fns(model: ControlAffineModel) -> tuple[Any, Any]:
    """numpy forms of the chains' drifts and input gains (the batched ESO's)."""
    drifts = _drifts(model)
    gains = [v for ch in model.chains for v in ch.a]
    return (
        sp.lambdify(model.x, drifts, modules="numpy", cse=True),
        sp.lambdify(model.x, gains, modules="numpy", cse=True),
    )


def _nominal_fn(model: ControlAffineModel) -> tuple[list[Any], Any]:
    """The right-hand side without disturbances and its compiled ``(x, u) -> x'``."""
    nominal = [sp.expand(e.subs(dict.fromkeys(model.d, 0))) for e in model.rhs_exprs]
    return nominal, sp.lambdify((*model.x, *model.u), nominal, modules="math", cse=True)


class ModelMethod(ABC):
    """One estimation method of the model shield (module docstring).

    Args:
        shield: the shield being built (its model, bounds, ``dt`` and noise are set).
        settings: the shield's method settings (``omega_c``, ``start_at_rest``, ``k_b``,
            ``ar_gain``); each method takes the ones it uses and ignores the rest.
    """

    name: ClassVar[str]
    #: whether the error bounds use the declared start (``start_at_rest``)
    uses_start: ClassVar[bool] = False
    privileged: ClassVar[bool] = False
    reads_disturbance: ClassVar[bool] = False
    state_error: FloatArray
    disturbance_error: FloatArray

    def __init__(self, shield: ModelShield, **settings: Any) -> None:
        self.shield = shield
        self.model = shield.model

    def checks(self) -> list[Check]:
        """The method's own certificate conditions (none by default)."""
        return []

    def numbers(self) -> dict[str, float]:
        """Constants to report in the certificate."""
        return {}

    def reset(self, y0: FloatArray) -> None:  # noqa: B027 - optional hook
        """Start an episode at its first measurement."""

    @abstractmethod
    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        """``(xhat, dhat)`` for the current step."""

    def peek(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        """``(xhat, dhat)`` as :meth:`estimate` returns them, leaving the method as it was (for
        :meth:`shields.model_shield.ModelShield.estimate`); the same call where reading changes
        nothing."""
        return self.estimate(state, disturbance)

    def measure(self, y: FloatArray | None) -> None:  # noqa: B027 - optional hook
        """The step's measurement, handed over before :meth:`estimate` (``None``: none, the
        estimate is the method's prediction for the step)."""

    def absorb(self, y: FloatArray, u: FloatArray) -> None:  # noqa: B027 - optional hook
        """Take in the step's measurement with the applied input."""

    @classmethod
    def batched(cls) -> bool:
        """Whether the class has a batched form of its own (:meth:`batch` defined on it, not
        inherited: a subclass changes per-step pieces its parent's batch does not know of)."""
        return "batch" in vars(cls)

    def batch(self, num_envs: int) -> BatchModelMethod:
        """This method on ``num_envs`` columns (:class:`shields.model_shield.BatchModelShield`),
        sharing its construction; a method without a batched form raises."""
        raise ModelShieldError(f"method {self.name!r} is not batched")


class BatchModelMethod(ABC):
    """A method on N columns, one sub-env each (the batched counterpart of
    :class:`ModelMethod`, built by :meth:`ModelMethod.batch`). Rows are sub-envs; each has its
    own episode. ``state`` and ``disturbance`` are ``(N, n)`` and ``(N, p)`` arrays (privileged
    methods only)."""

    def __init__(self, method: ModelMethod, num_envs: int) -> None:
        self.method = method
        self.model = method.model
        self.shield = method.shield
        self.num_envs = num_envs

    @abstractmethod
    def reset(self, rows: NDArray[np.bool_], Y: FloatArray) -> None:
        """Start the episodes of the sub-envs in ``rows`` from their first measurements."""

    @abstractmethod
    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        """``(xhat, dhat)`` of every sub-env for the current step, ``(N, n)`` and ``(N, p)``."""

    def measure(self, Y: FloatArray | None) -> None:  # noqa: B027 - optional hook
        """The step's measurements ``(N, outputs)``, handed over before :meth:`estimate`."""

    def absorb(self, Y: FloatArray, U: FloatArray, xhat: FloatArray) -> None:  # noqa: B027
        """Take in the step's measurements with the applied inputs (``xhat``: the estimates
        the inputs were chosen at)."""


#: The registry: method name -> class.
MODEL_METHODS: dict[str, type[ModelMethod]] = {}


def register(cls: type[ModelMethod]) -> type[ModelMethod]:
    """Add a method class to :data:`MODEL_METHODS` under its ``name`` (a decorator)."""
    return add(MODEL_METHODS, ModelMethod, cls)


#: The range of :func:`best_bandwidth`'s search for an automatic ESO bandwidth [rad/s]: its
#: upper end is the paper's 20 rad/s.
OMEGA_RANGE = (0.1, 20.0)
#: The largest ``omega_c dt`` the ladder of :func:`bandwidth_ladder` climbs to (the sampled
#: ESO's poles at ``exp(-omega_c dt)`` >= 0.135).
OMEGA_DT_MAX = 2.0


def bandwidth_ladder(dt: float) -> list[float]:
    """The factors on :data:`OMEGA_RANGE`'s upper end an automatic bandwidth tries where the
    declared noise is too small to bound it (:func:`best_bandwidth` stops at the cap): 1,
    sqrt 2, 2, ... while ``omega_c dt <= OMEGA_DT_MAX`` (20 to 160 rad/s at 10 ms; 1 alone at
    ``dt >= 0.1``).

    There the noise no longer limits the bandwidth, but the error bounds still do: the state
    errors and, through them, a state-dependent known part's error (the gain's, a known
    drift's) fall with the bandwidth only up to a point. The model ESO keeps the rung with the
    smallest steady error bounds (:meth:`ESOMethod._spread`; it stops climbing once they
    have grown two rungs in a row); on the Segway's linear pitch
    barriers at 10 ms that is 80 rad/s, where the certificate holds (at 20 rad/s 3.3 % of the
    box is unproven).
    """
    top = OMEGA_DT_MAX / (dt * OMEGA_RANGE[1])
    out = [1.0]
    while out[-1] * math.sqrt(2.0) <= top * (1.0 + 1e-12):
        out.append(out[-1] * math.sqrt(2.0))
    return out


#: Rounds of choosing the ESO bandwidths again for the known-part error found (ESOMethod).
REFINEMENTS = 3


def left_inverse(R: FloatArray, weights: FloatArray) -> FloatArray:
    """A left inverse ``L`` of ``R`` (q x p, full column rank: ``L R = I``) whose rows
    minimise the bounds ``|L| weights`` of ``dhat = L fhat`` with errors ``weights`` on ``fhat``.

    Square ``R``: its inverse (the only one). Taller (more outputs than disturbances, e.g. a
    truncated chain, whose row is 0): each row solves the linear program ``min sum_i w_i |l_i|``
    subject to ``l R = e_k`` (HiGHS), so every disturbance is read from the outputs that
    estimate it best; a zero row of ``R`` gets weight 0 in every ``l``. The program runs on
    ``R`` with its rows and columns scaled to 1 (outputs and disturbances in any units), and a
    row that does not meet ``l R = e_k`` to rounding falls back to the scaled pseudo-inverse's.
    """
    q, p = R.shape
    if q == p:
        return np.asarray(np.linalg.inv(R), dtype=np.float64)
    from scipy.optimize import linprog

    row_scale = np.abs(R).max(axis=1)
    row_scale = np.where(row_scale > 0.0, row_scale, 1.0)
    Rr = R / row_scale[:, None]
    col_scale = np.abs(Rr).max(axis=0)  # > 0: full column rank
    Rs = Rr / col_scale[None, :]
    # L = Ls S_row^-1 / col: the cost of row k is sum_i (w_i / s_i) |Ls_ki| / col_k
    w = np.maximum(np.asarray(weights, dtype=np.float64), 1e-12) / row_scale
    A_eq = np.hstack([Rs.T, -Rs.T])  # l = l_plus - l_minus, both >= 0
    cost = np.concatenate([w, w])
    pinv = np.asarray(np.linalg.pinv(Rs), dtype=np.float64)
    Ls = np.empty((p, q))
    for k in range(p):
        target = np.eye(p)[k]
        res = linprog(cost, A_eq=A_eq, b_eq=target, bounds=(0.0, None), method="highs")
        row = pinv[k]
        if res.status == 0:
            # the LP meets l R = e_k to its tolerance; least squares on its support makes it
            # exact to rounding
            lp = res.x[:q] - res.x[q:]
            cols = np.flatnonzero(np.abs(lp) > 1e-9 * max(np.abs(lp).max(), 1e-300))
            sol, *_ = np.linalg.lstsq(Rs[cols].T, target, rcond=None)
            candidate = np.zeros(q)
            candidate[cols] = sol
            if np.abs(candidate @ Rs - target).max() <= 1e-9:
                row = candidate
        Ls[k] = row
    if np.abs(Ls @ Rs - np.eye(p)).max() > 1e-9:
        raise ValueError("left_inverse: R is not of full column rank to rounding")
    return Ls / row_scale[None, :] / col_scale[:, None]


@register
class ESOMethod(ModelMethod):
    """ESOR: one discrete ESO per output, from the outputs alone (see
    :mod:`shields.model_shield` for the bounds).

    A state-dependent drift ``b_i = L_f^r y_i`` is handled in one of two ways (``drift``):

    * ``"known"``: a known part, like a state-dependent gain: the ESO's known part over a
      period is ``b_i(xhat) + a_i(xhat) u``, its total disturbance ``f_i = R_i d`` and
      ``dhat = R^-1 fhat``. The known part's error ``|b_i(x(t)) - b_i(xhat)|`` is bounded by
      the drift's rate over the period (or its Lipschitz bound times ``dt |x'|max``) plus its
      Lipschitz bound times the state error, and joins the gain's error ``delta_i`` in the
      fixed point of the ESO bounds.
    * ``"estimated"``: part of the total disturbance, ``f_i = b_i(x) + R_i d``, whose rate
      then carries the drift's rate over the box; ``dhat = R^-1 (fhat - b(xhat))``.

    Both give sound bounds. ``None`` (the default) derives both and keeps the one with the
    smaller steady error bounds, relative to the box's widths and the disturbances' ranges (the
    latter capped there; a mode whose fixed point does not close drops out); the certificate's
    ``drift_known`` says which. ``"known"`` wins where the drift varies fast along
    trajectories but little with the state error (a slope, drag, a pendulum, a drift on a
    measured output, whose error is the noise); ``"estimated"`` where the drift is stiff on an
    estimated state (a damper ``-c v`` with ``c = 10``: the known mode's fixed point diverges)
    or stiff enough that its error outweighs its rate (a spring ``-k p`` with ``k = 1e4``).
    On the Segway through the model API (``omega_c`` 20, start at rest) the pitch ESO's steady
    disturbance error bound is 1.35 known against 16.9 estimated; on the ACC's gap ESO (the
    lead speed, ``barrier="wall"``, also at 20 rad/s) 0.026 against 0.61 m/s.
    """

    name = "esor"
    uses_start = True
    _capped: bool
    gain_error: FloatArray

    def __init__(
        self,
        shield: ModelShield,
        *,
        omega_c: Any = None,
        start_at_rest: bool = False,
        drift: str | None = None,
        **settings: Any,
    ) -> None:
        super().__init__(shield)
        model = self.model
        if drift is not None and drift not in DRIFT_MODES:
            raise ModelShieldError(
                f"drift must be None (choose) or one of {', '.join(map(repr, DRIFT_MODES))}, "
                f"got {drift!r}"
            )
        chains = model.chains
        p = model.p
        self._y: FloatArray | None = None
        #: where each output's first chain level sits in the stacked chain coordinates
        self._first_levels = tuple(int(v) for v in np.cumsum([0] + [ch.r for ch in chains])[:-1])
        R = np.array([ch.R for ch in chains], dtype=np.float64).reshape(len(chains), p)
        if p and (R.shape[0] < p or np.linalg.matrix_rank(R, tol=1e-12) < p):
            raise ModelShieldError(
                f"model {model.name!r}: the ESOs estimate one total disturbance per output "
                f"({R.shape[0]}), which must determine the {p} disturbance channels "
                "(a disturbance row matrix R of full column rank); declare one disturbance "
                "per output, entering its last chain level"
            )
        # The known part a_i(xhat) u. A state-dependent gain is evaluated at the estimate; its
        # error over a period, |a_i(x(t)) - a_i(xhat)| |u| <= sum_j |u_j|max |grad a_ij|max
        # (e_x + (t - t_k) |x'|max), enters the ESO bound as the known-part error delta_i (the
        # growing part at half its largest value, see gain_error). The bound
        # on e_x depends on delta in turn: the two are solved by a fixed-point iteration.
        gains = derive_once(model, "gains", lambda: [sp.simplify(v) for ch in chains for v in ch.a])
        self._gain_constant = all(not v.free_symbols for v in gains)
        self._a_rows = np.array(
            [[float(v) if not v.free_symbols else np.nan for v in ch.a] for ch in chains]
        ).reshape(len(chains), model.m)
        self._gain = derive_once(
            model, "gain fn", lambda: sp.lambdify(model.x, gains, modules="math")
        )
        if omega_c is None:
            omegas: list[float | None] = [None] * len(chains)
        else:
            try:
                arr = per_entry("omega_c", omega_c, len(chains))
            except ValueError as exc:
                raise ModelShieldError(
                    f"{exc} (outputs: {', '.join(model.output_names)})"
                ) from None
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0.0):
                raise ModelShieldError(f"omega_c must be > 0 per output, got {omega_c!r}")
            omegas = [float(v) for v in arr]
        # "estimated": the drift b_i = L_f^r y_i joins the total disturbance, f_i = b_i(x) +
        # R_i d, with |f_i'| <= sup |grad b_i . x'| + sum_k |R_ik| rate_k over the box, the
        # inputs and the ranges (interval arithmetic on cells); the known part is a_i u only.
        drifts = _drifts(model)
        self._drift_free = all(not b.free_symbols for b in drifts)
        self._drift = derive_once(
            model, "drift fn", lambda: sp.lambdify(model.x, drifts, modules="math")
        )
        constant = np.array([float(b) for b in drifts]) if self._drift_free else None
        self._drift_offset = constant if constant is not None and np.any(constant != 0.0) else None
        self._no_drift = (0.0,) * len(chains)  # absorb's drift where it is not a known part
        # drift="known": a state-dependent drift is part of the known part instead, evaluated
        # at the estimate like the gain; the ESO's total disturbance is then R d alone, and
        # the drift's error at the estimate joins delta.
        if self._drift_free:
            modes: tuple[str, ...] = ("estimated",)
        elif drift is None:
            modes = ("known", "estimated")
        else:
            modes = (drift,)
        built: list[tuple[float, str, dict[str, Any]]] = []
        reason = ""
        ladder = bandwidth_ladder(self.shield.dt)
        for mode in modes:
            self._drift_known = mode == "known"
            spreads: list[float] = []
            for scale in ladder:
                try:
                    self._derive(R, gains, drifts, omegas, start_at_rest, scale)
                except _NotClosed as exc:
                    reason = str(exc)
                    if not self._capped:  # every rung would repeat this derivation
                        break
                    continue
                capped = self._capped
                best = (self._spread(), {k: getattr(self, k) for k in self._DERIVED})
                # The automatic bandwidths were chosen without the known part's error, which
                # the fixed point finds only after them (it depends on them through the state
                # error): choose them again for the error found, while that lowers the bounds.
                for _ in range(REFINEMENTS):
                    guess = self.gain_error
                    if all(w is not None for w in omegas) or not np.any(guess > 0.0):
                        break
                    try:
                        self._derive(R, gains, drifts, omegas, start_at_rest, scale, guess)
                    except _NotClosed:
                        break
                    spread = self._spread()
                    if not spread < best[0]:
                        break
                    best = (spread, {k: getattr(self, k) for k in self._DERIVED})
                self._capped = capped
                spreads.append(best[0])
                built.append((best[0], mode, best[1]))
                if not self._capped:  # no automatic bandwidth at the cap: nothing to climb
                    break
                if len(spreads) >= 3 and spreads[-1] > spreads[-2] > spreads[-3]:
                    break  # past the bottom: two rungs up in a row
        if not built:
            raise ModelShieldError(reason)
        # Every mode and bandwidth gives sound bounds; the smaller steady errors (relative to
        # the box and the ranges) decide.
        _, self.drift_mode, derived = min(built, key=lambda b: b[0])
        self._drift_known = self.drift_mode == "known"
        for k, v in derived.items():
            setattr(self, k, v)

    #: What :meth:`_derive` sets.
    _DERIVED = (
        "esos",
        "omegas",
        "_f0",
        "state_error",
        "gain_error",
        "disturbance_error",
        "_Rinv",
    )

    def _spread(self) -> float:
        """The steady error bounds relative to the box's widths and the disturbances' ranges,
        summed: the figure by which ``drift=None`` chooses its mode. A disturbance's term is at
        most 1 (the estimate is clipped to the range, and the rows intersect its error interval
        with the range: a larger bound costs nothing more) and 0 for a range of zero width;
        the state errors count in full (the rows evaluate at the estimate projected onto the
        box, whose error the box's width caps, but an error beyond it still tells the modes
        apart)."""
        model, sh = self.model, self.shield
        total = float(np.sum(self.state_error[-1] / (model.state_high - model.state_low)))
        width = sh.d_high - sh.d_low
        if model.p:
            rel_d = self.disturbance_error[-1] / np.where(width > 0, width, 1.0)
            total += float(np.sum(np.where(width > 0, np.minimum(rel_d, 1.0), 0.0)))
        return total

    def _derive(
        self,
        R: FloatArray,
        gains: list[sp.Expr],
        drifts: list[sp.Expr],
        omegas: list[float | None],
        start_at_rest: bool,
        scale: float = 1.0,
        known_guess: FloatArray | None = None,
    ) -> None:
        """The ESOs and their error bounds for the drift mode ``self._drift_known``; raises
        :class:`_NotClosed` where the known-part error and the state error do not close.

        An automatic bandwidth (``omegas[i]`` None) is :func:`best_bandwidth`'s, for the known
        part's error ``known_guess[i]`` (default 0; the error itself is found after the
        bandwidths, see ``__init__``) and the chain's total disturbance, or its states where no
        disturbance is read from it (a zero row of ``R``: a truncated chain, or no
        disturbances); where that stops at its cap (the noise too small to bound it), ``scale``
        times the cap. ``self._capped`` says whether any did (set before the bounds, which may
        not close)."""
        model, sh = self.model, self.shield
        chains, p, m = model.chains, model.p, model.m
        self._capped = False
        cells = grid_cells(model.state_low, model.state_high, cells_per_dim(model.n, 4096))
        X = [Interval(cells[0][:, j], cells[1][:, j]) for j in range(model.n)]
        U = [Interval(a, b) for a, b in zip(sh.u_low, sh.u_high, strict=True)]
        D = [Interval(a, b) for a, b in zip(sh.d_low, sh.d_high, strict=True)]
        args = (*model.x, *model.u, *model.d)
        rates_b = derive_once(
            model,
            ("drift rates", tuple(drifts)),
            lambda: [sp.expand(model.lie(b, model.rhs_exprs)) for b in drifts],
        )
        try:
            b_rate = [
                float(v.abs_max().max()) for v in interval_function(args, rates_b)(*X, *U, *D)
            ]
            b_range = [
                (float(v.lo.min()), float(v.hi.max()))
                for v in interval_function(model.x, drifts)(*X)
            ]
        except (ArithmeticError, ValueError) as exc:
            raise ModelShieldError(
                f"model {model.name!r}: the drift L_f^r y or its rate along trajectories has no "
                f"finite bound over the declared box ({exc}): a pole or a domain edge within "
                "the box, or one its interval enclosure cannot keep away from; shrink the box "
                "or move the pole away"
            ) from None
        #: |b_i(x(t)) - b_i(x(t_k))| over a period, where the drift is a known part
        drift_motion = np.array(b_rate) * sh.dt
        if self._drift_known:  # the drift is no part of the ESO's total disturbance
            b_rate = [0.0] * len(chains)
            b_range = [(0.0, 0.0)] * len(chains)
        x_speed = np.array(
            [float(v.abs_max().max()) for v in interval_function(args, model.rhs_exprs)(*X, *U, *D)]
        )
        self.esos: list[DiscreteESO] = []
        self.omegas: list[float] = []
        capped = False
        self._f0: list[float] = []
        setup = []
        box = [Interval(a, b) for a, b in zip(model.state_low, model.state_high, strict=True)]
        for i, ch in enumerate(chains):
            Ri = R[i]
            rate = b_rate[i] + (float(np.abs(Ri) @ sh.d_rate) if p else 0.0)
            f_lo = b_range[i][0] + (
                float(np.minimum(Ri * sh.d_low, Ri * sh.d_high).sum()) if p else 0.0
            )
            f_hi = b_range[i][1] + (
                float(np.maximum(Ri * sh.d_low, Ri * sh.d_high).sum()) if p else 0.0
            )
            self._f0.append(0.5 * (f_lo + f_hi))
            drift = 0.5 * rate * sh.dt  # the total disturbance's drift within a period
            nu = float(sh.noise_bound[i])
            w = omegas[i]
            if w is None:
                w = best_bandwidth(
                    ch.r,
                    rate,
                    nu,
                    sh.dt,
                    known=drift + (0.0 if known_guess is None else float(known_guess[i])),
                    omega_range=OMEGA_RANGE,
                    target="disturbance" if p and np.any(Ri != 0.0) else "state",
                )
                if w >= OMEGA_RANGE[1]:
                    capped = True
                    w = OMEGA_RANGE[1] * scale
            self.omegas.append(float(w))
            self.esos.append(DiscreteESO(ch.r, w, sh.dt, discretization="zoh"))
            if start_at_rest:
                rates = [0.0] * (ch.r - 1)
            else:
                vals = interval_function(model.x, ch.coords[1:])(*box)
                rates = [float(v.abs_max()) for v in vals]
            setup.append(
                (
                    eso_gains(ch.r, w, sh.dt, "zoh"),
                    rate,
                    nu,
                    drift,
                    [nu, *rates, 0.5 * (f_hi - f_lo)],
                )
            )
        self._capped = capped

        def bounds(delta: FloatArray) -> tuple[FloatArray, FloatArray]:
            tables = []
            for (g, rate, nu, drift, initial), dl in zip(setup, delta, strict=True):
                sched = eso_error_schedule(
                    g, rate=rate, noise=nu, known=drift + float(dl), initial=initial
                )
                tables.append(np.vstack([sched.steady + sched.transient, sched.steady[None, :]]))
            K = max(len(t) for t in tables)
            ez = np.zeros((K, model.n))
            ef = np.zeros((K, len(chains)))
            col = 0
            for i, (ch, t) in enumerate(zip(chains, tables, strict=True)):
                rows = np.vstack([t, np.repeat(t[-1:], K - len(t), axis=0)])
                ez[:, col : col + ch.r] = rows[:, : ch.r]
                # the first level is the output itself, read from the measurement (estimate)
                ez[:, col] = sh.noise_bound[i]
                ef[:, i] = rows[:, ch.r]
                col += ch.r
            return ez @ np.abs(model.chain_to_state).T, ef

        delta = np.zeros(len(chains))
        self.state_error, ef = bounds(delta)
        if not self._gain_constant or self._drift_known:
            grad_fn = interval_function(model.x, _gradients(model, gains))
            drift_grad = interval_function(model.x, _gradients(model, drifts))

            def gain_error(e_max: FloatArray) -> FloatArray:
                """The known-part error delta allowed by the state error bound ``e_max``: the
                effective constant error of ``|b(x(t)) - b(xhat)| + |a(x(t)) - a(xhat)| |u|``
                over a period (its growing part at half its end value, below), the drift's
                term only where it is part of the known part. The ESO bounds read it through
                ``ESOGains.known``; it is not a pointwise bound."""
                wide = [
                    Interval(a - e, b + e)
                    for a, b, e in zip(model.state_low, model.state_high, e_max, strict=True)
                ]
                La = np.array([v.abs_max().max() for v in grad_fn(*wide)])
                La = La.reshape(len(chains), m, model.n)
                # An error growing at most linearly over the period, |m(s)| <= c s, moves the
                # ESO like a constant error of c dt / 2: its effect is int K(dt - s) m(s) ds with
                # the chain's kernel K >= 0 and non-increasing in s (Chebyshev's integral
                # inequality), against int K = Gamma for a constant one (ESOGains' known gain).
                step = e_max + 0.5 * sh.dt * x_speed
                gain = np.einsum("imn,m,n->i", La, sh.u_abs, step)
                if not self._drift_known:
                    return gain
                Lb = np.array([np.max(v.abs_max()) for v in drift_grad(*wide)])
                Lb = Lb.reshape(len(chains), model.n)
                # b(x(t)) - b(xhat_k) = [b(x(t)) - b(x_k)] + [b(x_k) - b(xhat_k)]: the first
                # grows at most at the drift's rate (or its slope times the state's speed), the
                # second is bounded by its slope over the estimate's error
                motion = 0.5 * np.minimum(drift_motion, Lb @ (sh.dt * x_speed))
                return gain + motion + Lb @ e_max

            def bounded_error(e_max: FloatArray) -> FloatArray:
                """:func:`gain_error`, infinite where the box widened by ``e_max`` reaches a
                pole or a domain edge of the gain or the drift (the bounds cannot close)."""
                try:
                    return gain_error(e_max)
                except (ArithmeticError, ValueError):
                    return np.full(len(chains), np.inf)

            closed = False
            for _ in range(200):
                new = bounded_error(self.state_error.max(axis=0))
                if not np.all(np.isfinite(new)) or np.any(new > 1e12):
                    break
                if np.all(new <= delta * (1.0 + 1e-9) + 1e-300):
                    closed = True
                    break
                delta = np.maximum(new, delta) * (1.0 + 1e-6)  # monotone, slightly ahead
                self.state_error, ef = bounds(delta)
            # A certificate of the fixed point: delta bounds the error its own bounds allow.
            if not closed or np.any(bounded_error(self.state_error.max(axis=0)) > delta):
                raise _NotClosed(
                    f"model {model.name!r}: the ESO bounds do not close with this "
                    "state-dependent known part (the known-part error and the state error feed "
                    "each other without converging); reduce the gain's variation over the box "
                    "or the input bounds"
                    + (
                        " (with the drift as a known part; drift='estimated' makes it part of "
                        "the estimated total disturbance)"
                        if self._drift_known
                        else ""
                    )
                )
        self.gain_error = delta
        # dhat = R^-1 (fhat - b(xhat)): |d - dhat| <= |R^-1| (e_f + |grad b|_max e_x), with the
        # gradient bounded over the box widened by the largest state error.
        if p and self._drift_known:  # dhat = R^-1 fhat, fhat estimating R d
            self._Rinv = left_inverse(R, ef[-1])
            self.disturbance_error = ef @ np.abs(self._Rinv).T
        elif p:
            e_max = self.state_error.max(axis=0)
            wide = [
                Interval(a - e, b + e)
                for a, b, e in zip(model.state_low, model.state_high, e_max, strict=True)
            ]
            grads = _gradients(model, drifts)
            try:
                L = np.array([v.abs_max().max() for v in interval_function(model.x, grads)(*wide)])
            except (ArithmeticError, ValueError):
                raise _NotClosed(
                    f"model {model.name!r}: the drift's slope is unbounded over the box widened "
                    f"by the ESOs' largest state errors {np.round(e_max, 4).tolist()} (a pole "
                    "or a domain edge of L_f^r y within reach): shrink the box or the errors "
                    "(a start at rest, less noise), or move the pole away"
                ) from None
            L = L.reshape(len(chains), model.n)
            weights = ef + self.state_error @ L.T
            self._Rinv = left_inverse(R, weights[-1])
            self.disturbance_error = weights @ np.abs(self._Rinv).T
        else:
            self._Rinv = np.zeros((0, len(chains)))
            self.disturbance_error = np.zeros((len(self.state_error), 0))

    def numbers(self) -> dict[str, float]:
        out = {}
        for ch, w, dl in zip(self.model.chains, self.omegas, self.gain_error, strict=True):
            out[f"omega_c[{ch.name}]"] = w
            out[f"gain_error[{ch.name}]"] = float(dl)
        if not self._drift_free:  # 1: the drift is a known part; 0: part of the disturbance
            out["drift_known"] = float(self._drift_known)
        return out

    def reset(self, y0: FloatArray) -> None:
        for eso, f0, yi in zip(self.esos, self._f0, y0, strict=True):
            eso.reset(yi, f0=f0)
        self._y = None

    def measure(self, y: FloatArray | None) -> None:
        self._y = y

    def _chain_estimate(self, y: FloatArray | None, values: list[list[float]]) -> list[float]:
        """The chain coordinates from the ESOs' ``values``: their predictions, with each
        output's first level read from its measurement ``y`` where there is one (its error is
        the noise bound; an ESO's worst-case noise gain on it is at least 1, its DC gain)."""
        if y is None:
            return [v for vals, eso in zip(values, self.esos, strict=True) for v in vals[: eso.r]]
        return [
            v
            for yi, vals, eso in zip(y.tolist(), values, self.esos, strict=True)
            for v in (yi, *vals[1 : eso.r])
        ]

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        sh = self.shield
        values = [eso.values() for eso in self.esos]
        xhat = self.model.state_from_chain(self._chain_estimate(self._y, values))
        if not self.model.p:
            return xhat, np.zeros(0)
        f = np.array([vals[eso.r] for vals, eso in zip(values, self.esos, strict=True)])
        if not (self._drift_free or self._drift_known):  # fhat estimates b(x) + R d
            f -= self._drift(*xhat)
        elif self._drift_offset is not None:
            f -= self._drift_offset
        return xhat, np.minimum(np.maximum(self._Rinv @ f, sh.d_low), sh.d_high)

    def absorb(self, y: FloatArray, u: FloatArray) -> None:
        self._y = None  # the ESOs now predict the next step
        if self._gain_constant and not self._drift_known:
            for eso, yi, ki in zip(self.esos, y.tolist(), (self._a_rows @ u).tolist(), strict=True):
                eso.update(yi, known=ki)
            return
        values = [eso.values() for eso in self.esos]
        xhat = self.model.state_from_chain(self._chain_estimate(y, values))  # the one used for u
        a = self._gain(*xhat)
        b = self._drift(*xhat) if self._drift_known else self._no_drift
        m = self.model.m
        for i, eso in enumerate(self.esos):
            eso.update(y[i], known=float(b[i] + sum(a[i * m + j] * u[j] for j in range(m))))

    def batch(self, num_envs: int) -> BatchModelMethod:
        return _BatchESO(self, num_envs)


class _BatchESO(BatchModelMethod):
    """The ESOs of :class:`ESOMethod` on columns: one batched observer per output."""

    def __init__(self, method: ESOMethod, num_envs: int) -> None:
        super().__init__(method, num_envs)
        self.esos = [
            DiscreteESO(e.r, e.omega_c, e.T, discretization="zoh", batch_size=num_envs)
            for e in method.esos
        ]
        model = self.model
        self._eso_method = method
        # numpy forms of the drift and the gain (the single method's run on floats)
        self._drift, self._gain = derive_once(model, "batch fns", lambda: _batch_fns(model))
        self._T, self._t0 = model.chain_to_state, model.chain_offset
        self._first = list(method._first_levels)
        self._Y: FloatArray | None = None

    def _columns(self, values: list[Any]) -> list[FloatArray]:
        return [np.broadcast_to(v, (self.num_envs,)) for v in values]

    def reset(self, rows: NDArray[np.bool_], Y: FloatArray) -> None:
        for j, (eso, f0) in enumerate(zip(self.esos, self._eso_method._f0, strict=True)):
            state = eso.xhat  # (N, r + 1): a live view of the batched observer's estimates
            state[rows] = 0.0
            state[rows, 0] = Y[rows, j]
            state[rows, eso.r] = f0
        self._Y = None

    def measure(self, Y: FloatArray | None) -> None:
        self._Y = Y

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        Z = np.concatenate([eso.zhat for eso in self.esos], axis=1)
        if self._Y is not None:  # the first levels from the measurements (ESOMethod)
            Z[:, self._first] = self._Y
        xhat = (Z - self._t0) @ self._T.T
        if not self.model.p:
            return xhat, np.zeros((self.num_envs, 0))
        F = np.column_stack([eso.fhat for eso in self.esos])
        meth = self._eso_method
        if not (meth._drift_free or meth._drift_known):  # F estimates b(x) + R d
            F = F - np.column_stack(self._columns(self._drift(*xhat.T)))
        elif meth._drift_offset is not None:
            F = F - meth._drift_offset
        sh = self.shield
        return xhat, np.minimum(np.maximum(F @ meth._Rinv.T, sh.d_low), sh.d_high)

    def absorb(self, Y: FloatArray, U: FloatArray, xhat: FloatArray) -> None:
        meth, m = self._eso_method, self.model.m
        self._Y = None  # the ESOs now predict the next step
        if meth._gain_constant:
            known = [U @ a for a in meth._a_rows]
        else:
            gains = self._columns(self._gain(*xhat.T))
            known = [
                sum(gains[i * m + j] * U[:, j] for j in range(m)) for i in range(len(self.esos))
            ]
        if meth._drift_known:
            known = [k + b for k, b in zip(known, self._columns(self._drift(*xhat.T)), strict=True)]
        for j, eso in enumerate(self.esos):
            eso.update(Y[:, j], known=known[j])


class _Privileged(ModelMethod):
    """Reads the true state (no state error); subclasses say what it assumes about ``d``."""

    privileged = True

    def __init__(self, shield: ModelShield, **settings: Any) -> None:
        super().__init__(shield)
        self.state_error = np.zeros((1, self.model.n))

    def _state(self, state: ArrayLike | None) -> FloatArray:
        if state is None:
            raise ModelShieldError(
                f"method {self.name!r} is privileged: pass the true state (state=...)"
            )
        try:
            x = np.array(state, dtype=np.float64).reshape(-1)  # a copy: the info keeps it
        except (TypeError, ValueError):
            x = np.zeros(0)  # ragged or not numbers: refused below
        if x.shape != (self.model.n,) or not np.all(np.isfinite(x)):
            raise ModelShieldError(f"state must be {self.model.n} finite numbers, got {state!r}")
        return x


def _batch_array(name: str, value: ArrayLike, shape: tuple[int, int]) -> FloatArray:
    """``value`` as a float copy of ``shape`` (an env's info may be a live view), checked:
    the shape, then the finite entries, naming the sub-envs that are not."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelShieldError(f"{name} must be numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise ModelShieldError(f"{name} must have shape {shape}, got {arr.shape}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ModelShieldError(
            f"{name} must be finite; sub-env(s) {np.flatnonzero(bad).tolist()} are not"
        )
    return arr


class _BatchPrivileged(BatchModelMethod):
    """A privileged method on columns: the true states ``(N, n)`` (and disturbances)."""

    def reset(self, rows: NDArray[np.bool_], Y: FloatArray) -> None:
        pass

    def _states(self, state: ArrayLike | None) -> FloatArray:
        name, shape = self.method.name, (self.num_envs, self.model.n)
        if state is None:
            raise ModelShieldError(
                f"method {name!r} is privileged: pass the true states (state=, shape {shape})"
            )
        return _batch_array("state", state, shape)


class _BatchOracle(_BatchPrivileged):
    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        x = self._states(state)
        shape = (self.num_envs, self.model.p)
        if not self.model.p:
            return x, np.zeros(shape)
        if disturbance is None:
            raise ModelShieldError(
                f"the oracle needs the true disturbances (disturbance=, shape {shape})"
            )
        return x, _batch_array("disturbance", disturbance, shape)


class _BatchNominal(_BatchPrivileged):
    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        return self._states(state), np.zeros((self.num_envs, self.model.p))


@register
class OracleMethod(_Privileged):
    """The true state and the true disturbance (privileged): no estimation margin."""

    name = "oracle"
    reads_disturbance = True

    def __init__(self, shield: ModelShield, **settings: Any) -> None:
        super().__init__(shield)
        self.disturbance_error = np.zeros((1, self.model.p))

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        x = self._state(state)
        p = self.model.p
        if not p:
            return x, np.zeros(0)
        if disturbance is None:
            raise ModelShieldError("the oracle needs the true disturbance (disturbance=...)")
        try:
            d = np.array(disturbance, dtype=np.float64).reshape(-1)  # a copy, as the state
        except (TypeError, ValueError):
            d = np.zeros(0)  # ragged or not numbers: refused below
        if d.shape != (p,) or not np.all(np.isfinite(d)):
            raise ModelShieldError(f"disturbance must be {p} finite numbers, got {disturbance!r}")
        return x, d

    def batch(self, num_envs: int) -> BatchModelMethod:
        return _BatchOracle(self, num_envs)


@register
class NominalMethod(_Privileged):
    """The nominal CBF-QP of the paper: true state (privileged), ``d = 0`` and no margin for
    it. The certificate refuses it wherever the model declares a disturbance (run it with
    ``certify="warn"`` as the uncertified baseline)."""

    name = "nominal"

    def __init__(self, shield: ModelShield, **settings: Any) -> None:
        super().__init__(shield)
        self.disturbance_error = np.zeros((1, self.model.p))

    def checks(self) -> list[Check]:
        d = self.shield.d_abs
        if not (self.model.p and np.any(d > 0.0)):
            return []
        return [
            Check(
                "disturbance_free",
                False,
                float(np.max(d)),
                0.0,
                "the nominal CBF-QP assumes d = 0; the model declares disturbances",
                "use method='esor' (or declare zero disturbance bounds)",
            )
        ]

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        return self._state(state), np.zeros(self.model.p)

    def batch(self, num_envs: int) -> BatchModelMethod:
        return _BatchNominal(self, num_envs)


def _positive_setting(name: str, value: Any) -> float:
    if (
        isinstance(value, bool | np.bool_)
        or not isinstance(value, numbers.Real)
        or not math.isfinite(value)
    ):
        raise ModelShieldError(f"{name} must be a finite number > 0, got {value!r}")
    if value <= 0.0:
        raise ModelShieldError(f"{name} must be > 0, got {value!r}")
    return float(value)


class _DisturbedStates(_Privileged):
    """A privileged baseline that estimates each channel ``d_k`` on the state equation it enters,
    ``x_s' = F_s(x, u) + d_k`` with ``F = f + g u`` of the nominal model: the shared set-up of
    ``dob`` and ``ar`` (the channels' states, ``F`` compiled, the box's cells, the start at the
    middle of each range).

    The observer runs as its batched form with one row (``_core``, set by the subclass): the
    start on an episode's first state and the absorption of each period on the first read of
    the next step are written once, in :class:`_BatchDisturbedStates`, for both shields.
    """

    #: the error-schedule horizon: the transient from the start is tabulated this many steps
    _horizon: ClassVar[int] = 20_000
    _core: _BatchDisturbedStates  #: the observer, as a batch of one (set by the subclass)

    def __init__(self, shield: ModelShield, **settings: Any) -> None:
        super().__init__(shield)
        model, sh = self.model, shield
        states = [dist.state for dist in model.disturbances]
        if len(set(states)) != len(states):
            shared = sorted({s for s in states if states.count(s) > 1})
            raise ModelShieldError(
                f"method {self.name!r} estimates each disturbance on the state equation it "
                f"enters; channels of model {model.name!r} share state(s) "
                f"{', '.join(model.state_names[s] for s in shared)}: declare one channel per "
                "state (their sum is one channel)"
            )
        self._states = np.array(states, dtype=np.int64)
        self._nominal, self._F = derive_once(model, "nominal", lambda: _nominal_fn(model))
        self._mid = 0.5 * (sh.d_low + sh.d_high)
        self._half = 0.5 * (sh.d_high - sh.d_low)

    def _max(self, exprs: list[sp.Expr]) -> FloatArray:
        """``max |e|`` of each expression of ``(x, u, d)`` over the box (4096 cells), the
        inputs and the disturbance ranges, by interval arithmetic."""
        model, sh = self.model, self.shield
        lo, hi = grid_cells(model.state_low, model.state_high, cells_per_dim(model.n, 4096))
        X = [Interval(lo[:, j], hi[:, j]) for j in range(model.n)]
        U = [Interval(a, b) for a, b in zip(sh.u_low, sh.u_high, strict=True)]
        D = [Interval(a, b) for a, b in zip(sh.d_low, sh.d_high, strict=True)]
        vals = interval_function((*model.x, *model.u, *model.d), exprs)(*X, *U, *D)
        return np.array([float(v.abs_max().max()) for v in vals])

    def _schedule(self, e0: FloatArray, steady: FloatArray, lam: float) -> FloatArray:
        """Rows ``min(lam^k e0 + (1 - lam^k) B, 2 e0)`` up to where the transient is spent (the
        last row bounds every later step), with ``state_error`` zero rows of the same length."""
        K = 1
        gap = np.abs(e0 - steady)
        while K < self._horizon and np.any(lam**K * gap > 1e-9 * np.maximum(steady, 1e-300)):
            K += 1
        k = np.arange(K + 1, dtype=np.float64)[:, None]
        rows = lam**k * e0 + (1.0 - lam**k) * steady
        rows[-1] = np.maximum(rows[-1], steady)
        self.state_error = np.zeros((len(rows), self.model.n))
        return np.minimum(rows, 2.0 * e0)

    def reset(self, y0: FloatArray) -> None:
        self._core.restart(None)

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        x = self._state(state)
        return x, self._core.read(x[None, :])[0]

    def peek(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        # reading a new step's state advances the observer: do it on a copy of it
        twin = copy.copy(self)
        twin._core = self._core.copy()
        return twin.estimate(state, disturbance)

    def absorb(self, y: FloatArray, u: FloatArray) -> None:
        x = self._core.current(self.name)
        # F on floats (math functions), the period's known part of the next read
        F = np.array(self._F(*x[0].tolist(), *u.tolist()), dtype=np.float64)
        self._core.hold(F[None, :])


class _BatchDisturbedStates(_BatchPrivileged):
    """``dob`` or ``ar`` on columns: each sub-env's observer starts at its first state (the
    middle of each range) and then absorbs its periods. The single method runs this with one
    row (``_DisturbedStates._core``), so the two cannot drift apart."""

    method: _DisturbedStates
    _obs: Any  #: the subclass's observer of the N rows

    def __init__(self, method: _DisturbedStates, num_envs: int) -> None:
        super().__init__(method, num_envs)
        self._F: Any = None  # F on columns, compiled on the first absorb (the single method
        # evaluates F on floats and never needs it)
        self._fresh = np.ones(num_envs, dtype=bool)  # sub-envs whose next state is a start
        self._x: FloatArray | None = None  # the states of this step (read by absorb)
        self._F_last: FloatArray | None = None  # F(x(k), u(k)) of the period that just ended

    def reset(self, rows: NDArray[np.bool_], Y: FloatArray) -> None:
        self.restart(rows)

    def restart(self, rows: NDArray[np.bool_] | None) -> None:
        """The next read of ``rows`` (all if None) starts their observers afresh."""
        if rows is None:  # a new episode everywhere: nothing of the last one is absorbed
            self._fresh[:] = True
            self._x = self._F_last = None
        else:
            self._fresh |= rows

    def estimate(
        self, state: ArrayLike | None, disturbance: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray]:
        x = self._states(state)
        return x, self.read(x)

    def read(self, x: FloatArray) -> FloatArray:
        """The clipped estimates ``(N, p)`` at the step's checked states ``x`` (N, n): the
        first read of a step absorbs the period that ended at ``x``, and the rows marked by
        :meth:`restart` start at ``x`` (after that absorption, which they overwrite)."""
        if self._F_last is not None:
            self._advance(x, self._F_last)
            self._F_last = None
        if self._fresh.any():
            self._start(x, None if self._fresh.all() else self._fresh.copy())
            self._fresh[:] = False
        self._x = x
        sh = self.shield
        return np.minimum(np.maximum(self._dhat(), sh.d_low), sh.d_high)

    def current(self, name: str) -> FloatArray:
        """The states of this step's read (refused before one)."""
        if self._x is None:
            raise ModelShieldError(f"method {name!r}: absorb before the step's estimate")
        return self._x

    def hold(self, F: FloatArray) -> None:
        """The known parts ``F(x(k), u(k))`` (N, n) of the period the next read absorbs."""
        self._F_last = F

    def absorb(self, Y: FloatArray, U: FloatArray, xhat: FloatArray) -> None:
        x = self.current(self.method.name)
        if self._F is None:
            model = self.model
            self._F = sp.lambdify(
                (*model.x, *model.u), self.method._nominal, modules="numpy", cse=True
            )
        cols = self._F(*x.T, *U.T)
        self.hold(np.column_stack([np.broadcast_to(v, (self.num_envs,)) for v in cols]))

    def copy(self) -> _BatchDisturbedStates:
        """A copy whose reads do not advance this one's observer (for ``peek``)."""
        twin = copy.copy(self)
        twin._obs = copy.deepcopy(self._obs)
        twin._fresh = self._fresh.copy()
        return twin

    @abstractmethod
    def _start(self, x: FloatArray, rows: NDArray[np.bool_] | None) -> None:
        """Start the observers of ``rows`` (all if None) at the states ``x``."""

    @abstractmethod
    def _advance(self, x: FloatArray, F: FloatArray) -> None:
        """Absorb the period that ended at ``x`` with the known parts ``F``."""

    @abstractmethod
    def _dhat(self) -> FloatArray:
        """The estimates ``(N, p)`` before clipping to the ranges."""


class _BatchDOB(_BatchDisturbedStates):
    method: DOBMethod

    def __init__(self, method: DOBMethod, num_envs: int) -> None:
        super().__init__(method, num_envs)
        p = self.model.p
        self._obs = CBFDisturbanceObserver(
            method.k_b, method.shield.dt, batch_size=max(num_envs * p, 1)
        )
        self._mid = np.tile(method._mid, num_envs)

    def _start(self, x: FloatArray, rows: NDArray[np.bool_] | None) -> None:
        p = self.model.p
        if p:
            mask = None if rows is None else np.repeat(rows, p)
            self._obs.reset(x[:, self.method._states].ravel(), self._mid, mask=mask)

    def _advance(self, x: FloatArray, F: FloatArray) -> None:
        if self.model.p:
            st = self.method._states
            self._obs.update(x[:, st].ravel(), F[:, st].ravel())

    def _dhat(self) -> FloatArray:
        p = self.model.p
        if not p:
            return np.zeros((self.num_envs, 0))
        return np.asarray(self._obs.dhat, dtype=np.float64).reshape(self.num_envs, p)


class _BatchAR(_BatchDisturbedStates):
    method: ARMethod

    def __init__(self, method: ARMethod, num_envs: int) -> None:
        super().__init__(method, num_envs)
        n = self.model.n
        self._obs = PiecewiseConstantEstimator(
            n, method.gain, method.shield.dt, batch_size=num_envs
        )
        self._d0 = np.zeros((num_envs, n))
        self._d0[:, method._states] = method._mid

    def _start(self, x: FloatArray, rows: NDArray[np.bool_] | None) -> None:
        self._obs.reset(x, self._d0, mask=rows)

    def _advance(self, x: FloatArray, F: FloatArray) -> None:
        self._obs.update(x, F)

    def _dhat(self) -> FloatArray:
        return np.asarray(self._obs.dhat, dtype=np.float64)[:, self.method._states]


@register
class DOBMethod(_DisturbedStates):
    """DOB-CBF-QP's observer (Das & Murray 2022, :mod:`shields.observers.dob`) on every disturbed
    state equation, privileged (true state): ``psi = x_s``, known part ``a_e = F_s(x, u)``,
    gain ``k_b``. One estimate per channel serves every barrier of the model; the built-in ACC
    and Segway shields put the observer on the barrier's derivative instead.

    Bound (D2-D3 of :mod:`shields.observers.dob`): ``|d_k - dhat_k| <= lam^k e0 + (1 - lam^k) B``
    with ``lam = exp(-k_b dt)``, ``e0`` the half range (the start is its middle) and
    ``B = r dt / (exp(k_b dt) - 1) + r dt / 2 + eps`` for the rate ``r`` of ``d_k`` and the hold
    error ``eps = max |dF_s/dt| dt / 2`` of the known part over a period (``u`` held; the
    maximum over the box, the inputs and the ranges)."""

    name = "dob"

    def __init__(self, shield: ModelShield, *, k_b: Any = 10.0, **settings: Any) -> None:
        super().__init__(shield)
        model, sh = self.model, shield
        self.k_b = _positive_setting("k_b", k_b)
        p = model.p
        states = tuple(self._states.tolist())
        rates = derive_once(
            model,
            ("nominal rates", states),
            lambda: [sp.expand(model.lie(self._nominal[s], model.rhs_exprs)) for s in states],
        )
        self.hold_error = self._max(rates) * sh.dt / 2.0 if p else np.zeros(0)
        self.steady = np.array(
            [
                dob_error_bound(self.k_b, sh.dt, float(r), a_e_hold_error=float(eps))
                for r, eps in zip(sh.d_rate, self.hold_error, strict=True)
            ]
        )
        self.lam = math.exp(-self.k_b * sh.dt)
        self.disturbance_error = self._schedule(self._half, self.steady, self.lam)
        self._core = _BatchDOB(self, 1)

    def numbers(self) -> dict[str, float]:
        out = {"k_b": self.k_b}
        for dist, b, eps in zip(self.model.disturbances, self.steady, self.hold_error, strict=True):
            out[f"dob_bound[{dist.name}]"] = float(b)
            out[f"dob_hold_error[{dist.name}]"] = float(eps)
        return out

    def batch(self, num_envs: int) -> BatchModelMethod:
        return _BatchDOB(self, num_envs)


@register
class ARMethod(_DisturbedStates):
    """aR-QP's piecewise-constant adaptive estimator (Zhao et al. 2020,
    :mod:`shields.observers.adaptive`), privileged (true state), gain ``ar_gain``, sampling time
    ``dt``: it estimates an uncertainty in every state equation and the channels read theirs.

    Bound: ``|d_k - dhat_k| <= e0`` (the half range) during the first period and Zhao et al.'s
    ``gamma(T_s)`` (A4, with the sampled predictor's hold term) from the second on, with
    ``b_d = |d_max|``, ``l_t = |rates|`` (2-norms over the channels), ``l_x = 0``, ``phi`` the
    norm of the entry-wise largest ``|x'_i|`` and ``l_known`` the Frobenius norm of the
    entry-wise largest Jacobian of ``F = f + g u`` (a bound of its spectral norm), all over the
    box, the inputs and the ranges."""

    name = "ar"

    def __init__(self, shield: ModelShield, *, ar_gain: Any = 10.0, **settings: Any) -> None:
        super().__init__(shield)
        model, sh = self.model, shield
        self.gain = _positive_setting("ar_gain", ar_gain)
        n = model.n
        jac = _gradients(model, self._nominal)
        self.l_known = float(np.sqrt((self._max(jac) ** 2).sum()))
        # |x'| <= the norm of the entry-wise bounds over the box
        self.phi = float(np.sqrt((self._max(list(model.rhs_exprs)) ** 2).sum()))
        self.gamma = ar_error_bound(
            n,
            self.gain,
            sh.dt,
            b_d=float(np.sqrt((sh.d_abs**2).sum())),
            l_t=float(np.sqrt((sh.d_rate**2).sum())),
            l_x=0.0,
            phi=self.phi,
            l_known=self.l_known,
        )
        e0 = self._half
        rows = np.vstack([e0, np.minimum(self.gamma, 2.0 * e0)]) if model.p else np.zeros((2, 0))
        self.disturbance_error = rows
        self.state_error = np.zeros((2, n))
        self._core = _BatchAR(self, 1)

    def numbers(self) -> dict[str, float]:
        return {
            "ar_gain": self.gain,
            "ar_bound": float(self.gamma),
            "ar_phi": self.phi,
            "ar_l_known": self.l_known,
        }

    def batch(self, num_envs: int) -> BatchModelMethod:
        return _BatchAR(self, num_envs)
