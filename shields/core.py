"""The shield: one interface for ESOR-QP and the paper's baselines (SPEC section 5).

Every method solves, once per control period ``dt``, the QP (eq_37)::

    min_u  (u - u_ref)^2  [+ clf_weight delta^2]
    s.t.   a u + c_psi + kappa + effect  >=  margin + sampled_data_margin     (robust CBF)
           [cu u + c0 + cd0 d0hat <= delta]                                   (optional CLF)
           |u| <= u_max

with the constraint pieces of :mod:`shields.barriers` evaluated at the method's state estimate,
``effect`` its estimate of the disturbance term ``bd . d`` and ``margin`` the bound on that
estimate's error. The methods:

========  =====================================================  ==========================
method    state / disturbance                                    margin
========  =====================================================  ==========================
esor      ESOs on the outputs (this paper); outputs used         eq_33, ``rigorous`` or
          directly, derivatives and total disturbance from ESO   ``steady_state``
nominal   true state (privileged), d = 0                         none
oracle    true state and true d (privileged)                     none
dob       true state (privileged); DOB on d psi/dt (Das-Murray)  ``b_h / k_b`` (sampled form)
ar        true state (privileged); piecewise-constant aR-QP      Zhao et al. ``gamma(T_s)``
========  =====================================================  ==========================

Each method is an object in the registry of :mod:`shields.methods` (one file per method, the
privileged flag, reset, estimate, effect, margin and absorb in one place); the shield calls it
and branches on no method's name. The decision itself is :func:`shields.pipeline.decide`, the
one written for floats here and for the columns of :class:`shields.batch.BatchShield`.

All methods add the sampled-data margin of :mod:`shields.plants` (``sampled_data=True``), so the
true ``h`` stays non-negative between decisions, not only at them. Privileged methods read the
true state from the caller (the wrapper passes ``info["state"]``); ``esor`` never does.

The ACC's default, certified barrier (:mod:`shields.acc_certified`) replaces the single row by
input bounds computed over interval estimates (``margin="certified"``): the outputs and their
noise bounds, the ESO estimates and their per-step error bounds (rate, noise, start-up
transient; :func:`shields.bounds.eso_error_schedule`), intersected with the declared ranges.
Every shield computes its :class:`~shields.certificate.Certificate` at construction
(:attr:`Shield.certificate`) and checks at each ``reset`` whether the episode starts inside the
certified set (:attr:`Shield.start_certified`; a start outside warns once and is counted).

Infeasible QP: the documented backup input is applied and flagged: the box vertex that maximises
the constraint (ACC: full braking; Segway: full voltage in the direction that raises ``c``), i.e.
the least-violating input. The returned input is always finite.
"""

from __future__ import annotations

import math
import struct
import warnings
from collections.abc import Callable, KeysView
from dataclasses import dataclass
from typing import Any

import numpy as np

from shields import _validation as check
from shields.certificate import Certificate, Check, UncertifiedWarning
from shields.methods import SHIELD_METHODS, ShieldError, ShieldMethod, method_class
from shields.observers.eso import DiscreteESO
from shields.pipeline import FLOAT_OPS, decide, solve_interval, solve_row
from shields.plants import PlantAdapter
from shields.qp import DenseQP, solve_with_qpsolvers

__all__ = [
    "METHODS",
    "PRIVILEGED_METHODS",
    "Shield",
    "ShieldError",
    "clf_argmin",
    "privileged_inputs",
]

#: Every method name the shield accepts: the names in the registry
#: (:data:`shields.methods.SHIELD_METHODS`, a live view).
METHODS: KeysView[str] = SHIELD_METHODS.keys()
#: The built-in methods that read the true state (and, for the oracle, the true disturbance);
#: a registered method says so with its ``privileged`` flag.
PRIVILEGED_METHODS: frozenset[str] = frozenset(
    name for name, cls in SHIELD_METHODS.items() if cls.privileged
)
MARGIN_MODES = ("certified", "rigorous", "steady_state")
QP_BACKENDS = ("exact", "proxsuite")


_F32 = struct.Struct("f")


class _Float32Action:
    """``u -> float32(u / u_max) * u_max`` (a class, not a closure, so that shields pickle)."""

    __slots__ = ("_pack", "_unpack", "u_max")

    def __init__(self, u_max: float) -> None:
        self.u_max = float(u_max)
        # C's float cast through struct: the bits of numpy's, at a third of its cost
        self._pack, self._unpack = _F32.pack, _F32.unpack

    def __reduce__(self) -> tuple[Any, ...]:
        return (_Float32Action, (self.u_max,))

    def __call__(self, u: Any) -> Any:
        if isinstance(u, np.ndarray):
            return (u / self.u_max).astype(np.float32).astype(np.float64) * self.u_max
        return self._unpack(self._pack(u / self.u_max))[0] * self.u_max


def float32_action(u_max: float) -> Callable[[Any], Any]:
    """The input an env applies for a decided input ``u`` when the action is ``u / u_max``
    rounded to float32 and the env multiplies it by ``u_max`` again (esor_gym's envs and the
    shield wrappers): ``float32(u / u_max) * u_max``, on a float or on an array."""
    return _Float32Action(u_max)


def clf_argmin(r: Any, cu: Any, e: Any, w: float, p: float) -> Any:
    """Minimiser over u of ``w (u - r)^2 + p max(cu u - e, 0)^2`` (floats or arrays).

    For fixed u the optimal slack of ``cu u - delta <= e`` is ``max(cu u - e, 0)``; the
    remaining function of u is convex and piecewise quadratic: its minimiser is ``r`` where the
    CLF row holds at ``r``, else ``(w r + p cu e) / (w + p cu^2)`` (which then violates the row,
    so it lies on the quadratic piece). Clipping it to the CBF/box interval gives the QP's u.
    """
    if isinstance(r, np.ndarray) or isinstance(cu, np.ndarray):
        with np.errstate(divide="ignore", invalid="ignore"):
            relaxed = (w * r + p * cu * e) / (w + p * cu * cu)
        return np.where(cu * r <= e, r, relaxed)
    if cu * r <= e:
        return r
    return (w * r + p * cu * e) / (w + p * cu * cu)


def privileged_inputs(privileged: bool, info: dict[str, Any]) -> dict[str, Any]:
    """The keyword arguments a shield's ``reset``/``filter`` get from an env's ``info``.

    Empty for the output-only ``esor`` method: only privileged baselines are handed the true
    state and disturbance. One place, so that no caller can leak them by accident.
    """
    if not privileged:
        return {}
    return {"state": info["state"], "disturbance": info["disturbance"]}


@dataclass
class _Row:
    """One step's constraint, kept for the info record and for QP cross-checks."""

    a: float
    b: float  # a u >= b
    clf: tuple[float, float] | None  # (cu, e): cu u - delta <= e


class _ProxsuiteSolver:
    """The proxsuite backend's QP for :func:`shields.pipeline.solve_row` and
    :func:`~shields.pipeline.solve_interval`, on a non-empty interval (the solver object is
    built once and warm-started, :class:`shields.qp.DenseQP`)."""

    def __init__(self, shield: Shield, qp: DenseQP) -> None:
        self.shield = shield
        self.qp = qp

    def row(
        self, a: float, b: float, r: float, clf_row: tuple[float, float] | None
    ) -> tuple[float, bool, float]:
        """The row's QP: ``(u, feasible, slack)``, the backup input if the solver fails."""
        sh = self.shield
        res = self.qp.solve(**sh.qp_matrices(a, b, r, clf_row))
        if not res.found:
            u = sh.adapter.backup(a, b, r)
            return u, False, b - a * u
        u = min(max(float(res.x[0]) * sh.u_max, -sh.u_max), sh.u_max)
        return u, True, float(res.x[1]) if clf_row is not None else 0.0

    def interval(
        self, lo_c: float, hi_c: float, r: float, clf_row: tuple[float, float] | None
    ) -> tuple[float, bool, float] | None:
        """The interval's QP (in the box); None if the solver fails (the closed form then)."""
        sh = self.shield
        res = self.qp.solve(**sh.qp_matrices(1.0, lo_c, r, clf_row, upper=hi_c))
        if not res.found:
            return None
        u = min(max(float(res.x[0]) * sh.u_max, lo_c), hi_c)
        return u, True, float(res.x[1]) if clf_row is not None else 0.0


class Shield:
    """Safety filter for one environment; build it with :func:`shields.make_shield`.

    Args:
        adapter: the plant adapter (model, bounds, barrier).
        method: one of :data:`METHODS` (the registry :data:`shields.methods.SHIELD_METHODS`;
            :mod:`shields.methods` says how to add one).
        margin: ``"certified"`` (the certified barrier's interval margins: noise, start-up
            transient and declared ranges inside, SPEC section 7), ``"rigorous"`` (eq_33) or
            ``"steady_state"`` (the paper's remark); the last two are the paper's modes, for the
            paper's barriers. ``None``: ``"certified"`` where the barrier supports it.
        omega_c: ESO bandwidth [rad/s]; ``None``: per channel, the bandwidth that minimises the
            channel's error bound given its noise (:func:`shields.bounds.best_bandwidth`, at most
            20 rad/s, the paper's value, which is also the choice without noise).
        k_b: DOB gain [1/s].
        ar_gain: aR-QP adaptation gain ``a`` [1/s].
        rate_scale: multiplies the disturbances' rate bounds ``l_f`` for the ESO bounds (on top
            of each channel's ``internal_rate``), to cover
            the internal (model-mismatch) part of the total disturbance (see the factory).
        sampled_data: add the sampled-data margin (SPEC section 5).
        clf: add the speed CLF row (ACC only), relaxed by a slack with weight ``clf_weight``.
        qp_backend: ``"exact"`` (closed form for these one-input QPs) or ``"proxsuite"`` (dense
            QP object built once, updated and warm-started every step).
        record: keep every step's QP data in :attr:`records` (for cross-checks).
        timing: put the QP's wall-clock time in the info record (``solve_time`` [s]); off by
            default, so that two runs with the same seed give equal infos (gymnasium's
            ``check_env`` compares them).
        bound_T: compute the ESO bounds of Lemma 1 at this estimation sample time (the paper
            uses 1e-4 s) instead of for the observer as it runs at ``dt``. The paper's setting
            for reproductions; at ``dt = 0.01`` it under-covers the sampled observer's error.
    """

    def __init__(
        self,
        adapter: PlantAdapter,
        method: str = "esor",
        *,
        margin: str | None = None,
        omega_c: float | None = None,
        k_b: float = 10.0,
        ar_gain: float = 10.0,
        rate_scale: float = 1.0,
        sampled_data: bool = True,
        clf: bool = False,
        clf_weight: float = 1e-3,
        qp_backend: str = "exact",
        record: bool = False,
        bound_T: float | None = None,
        timing: bool = False,
    ) -> None:
        method_cls = method_class(method)
        interval = adapter.interval_constraint
        modes = adapter.margin_modes
        if margin is None:
            margin = modes[0]
        if margin not in MARGIN_MODES:
            raise ShieldError(f"unknown margin mode {margin!r}; valid: {', '.join(MARGIN_MODES)}")
        if margin not in modes and interval:
            raise ShieldError(
                f"margin {margin!r} belongs to the paper's barriers; the certified ACC barrier "
                "bounds its estimates by intervals (margin='certified'); use barrier='headway' "
                "for the paper's margins"
            )
        if margin not in modes:
            raise ShieldError(
                f"the {adapter.kind} barrier takes margin {' or '.join(repr(m) for m in modes)}, "
                f"not {margin!r}" + (f" ({adapter.margin_hint})" if adapter.margin_hint else "")
            )
        method_cls.validate(adapter, interval=interval)
        if qp_backend not in QP_BACKENDS:
            raise ShieldError(f"unknown qp_backend {qp_backend!r}; valid: {', '.join(QP_BACKENDS)}")
        if clf and adapter.clf is None:
            raise ShieldError("clf=True is available for the ACC only (speed-tracking CLF)")
        self.adapter = adapter
        self.method = method
        self.privileged = method_cls.privileged
        self.margin_mode = margin
        self.dt = adapter.dt
        self.u_max = adapter.u_max
        self.omega_c = None if omega_c is None else check.positive("omega_c", omega_c)
        self.k_b = check.positive("k_b", k_b)
        self.ar_gain = check.positive("ar_gain", ar_gain)
        self.rate_scale = check.positive("rate_scale", rate_scale)
        self.sampled_data = bool(sampled_data)
        self.clf = bool(clf)
        self.clf_weight = check.positive("clf_weight", clf_weight)
        self.qp_backend = qp_backend
        self.record = bool(record)
        self.timing = bool(timing)
        self.records: list[dict[str, Any]] = []
        #: ``u -> the input the plant receives`` for a decided ``u`` (e.g. after the env's
        #: float32 action), or None (the same ``u``): the observers absorb, and ``filter``
        #: returns, what the plant gets, so that the action's rounding does not enter the
        #: estimated disturbance. The wrappers set it (:func:`float32_action`).
        self.applied_input: Callable[[float], float] | None = None
        self.bound_T = None if bound_T is None else check.positive("bound_T", bound_T)
        self._interval = interval
        self._ops = FLOAT_OPS  # shields.pipeline's primitives, on floats
        self._method: ShieldMethod = method_cls(self)
        if interval:
            self._build_interval_constraint()
        self._qp: DenseQP | None = None
        #: the iterative QP of shields.pipeline's closed forms (the proxsuite backend), or None
        self._solver: _ProxsuiteSolver | None = None
        if qp_backend == "proxsuite":
            n = 2 if self.clf else 1
            self._qp = DenseQP(n, 2 if self.clf else 1, box=True, check=False)
            self._solver = _ProxsuiteSolver(self, self._qp)
        self._ready = False
        self._half_dt = 0.5 * self.dt
        # The estimate's error widens the sampled-data look-up (the Segway's pitch rate).
        self._omega_err = self._method.rate_error
        # The braking barrier's dh/dt holds the lead acceleration, which no method knows.
        self._lead_accel_term = adapter.unknown_rate_term
        self.reset_counters()
        self.start_certified = True
        self.n_uncertified_starts = 0
        self._warned_start = False
        self.certificate = self._certify()

    # -- construction ----------------------------------------------------------------------------
    @property
    def esos(self) -> list[DiscreteESO]:
        """The method's ESOs (none for the methods on the true state)."""
        return self._method.esos

    @property
    def eso_gamma(self) -> list[float]:
        """Lemma 1's disturbance-error bound of each ESO (see :class:`ShieldMethod`)."""
        return self._method.eso_gamma

    @property
    def eso_state_error(self) -> list[list[float]]:
        """Lemma 2's state-error bounds of each ESO, per chain state."""
        return self._method.eso_state_error

    @property
    def eso_hsum(self) -> list[float]:
        """eq_33's norm sum ``||H|| + ||L0 C0 G||`` of each ESO."""
        return self._method.eso_hsum

    @property
    def eso_omegas(self) -> list[float]:
        """The ESO bandwidths [rad/s]."""
        return self._method.eso_omegas

    @property
    def eso_schedules(self) -> list[Any]:
        """The per-step error schedules of the ESOs (SPEC section 7)."""
        return self._method.eso_schedules

    @property
    def eso_tables(self) -> list[list[list[float]]]:
        """The schedules' rows: ``eso_tables[c][k]`` bounds channel c's errors at step k."""
        return self._method.eso_tables

    @property
    def eso_channels_known(self) -> list[float]:
        """Each ESO channel's known-part error bound ``delta``."""
        return self._method.eso_channels_known

    # -- construction ----------------------------------------------------------------------------
    def _build_interval_constraint(self) -> None:
        """The certified ACC constraint, once the method's bounds are known."""
        ad = self.adapter
        ad.build_constraint(self._method.channel_widths())
        self.alpha = ad.constraint_alpha()

    def _certify(self) -> Certificate:
        """The shield's :class:`~shields.certificate.Certificate` (plant and method checks)."""
        ad = self.adapter
        checks, numbers, assumptions = ad.certificate_checks(self)
        checks = list(checks)
        m = self.method
        certifiable = self._method.certifiable
        checks.append(
            Check(
                "method",
                certifiable,
                math.nan,
                math.nan,
                f"method {m!r} has a certified error bound"
                + ("" if certifiable else " (it is one of the paper's baselines)"),
                "use method='esor' (or 'oracle'/'nominal' as privileged references)",
            )
        )
        checks.extend(self._method.checks())
        numbers = {**numbers, **self._method.numbers()}
        plant = type(ad).__name__.replace("Adapter", "")
        barrier = ad.kind
        return Certificate.from_checks(
            checks,
            numbers=numbers,
            assumptions=assumptions,
            plant=plant,
            method=m,
            barrier=barrier,
        )

    def add_checks(self, checks: list[Check]) -> None:
        """Add conditions to :attr:`certificate` (e.g. the factory's model-mismatch check)."""
        c = self.certificate
        self.certificate = Certificate.from_checks(
            [*c.checks, *checks],
            numbers=c.numbers,
            assumptions=c.assumptions,
            plant=c.plant,
            method=c.method,
            barrier=c.barrier,
        )

    # -- episode ---------------------------------------------------------------------------------
    def reset_counters(self) -> None:
        """Zero the per-episode counters."""
        self.n_steps = 0
        self.n_interventions = 0
        self.n_infeasible = 0
        self.n_nonfinite = 0
        self.n_overrides = 0
        self._override = False

    def reset(self, y0: Any, *, state: Any = None, disturbance: Any = None) -> None:
        """Start an episode from the first measurement ``y0`` (and the true state if privileged)."""
        y = self._check_y(y0)
        self._method.reset(y, self._check_state(state) if self.privileged else None)
        self._ready = True
        self.reset_counters()
        self.start_certified = self._start_check(y, state if self.privileged else None)
        if not self.start_certified:
            self.n_uncertified_starts += 1
            if not self._warned_start:
                self._warned_start = True
                warnings.warn(
                    "episode start outside the shield's certified set (the lower estimate of "
                    f"the barrier is {self._start_h:.4g} < 0): the guarantee does not cover "
                    "this episode; start further inside (info['shield']['start_certified'] "
                    "reports every start)",
                    UncertifiedWarning,
                    stacklevel=2,
                )

    def _start_check(self, y: list[float], state: Any) -> bool:
        """Whether the first decision starts inside the certified set (lower estimate >= 0)."""
        if not self._interval:
            self._start_h = math.nan
            return True
        h_lo = self._method.interval_bounds(y, state, None, first=True)[2]
        self._start_h = float(h_lo)
        return bool(h_lo >= 0.0)

    def estimate(
        self, y: Any, *, state: Any = None, disturbance: Any = None
    ) -> tuple[tuple[float, ...], tuple[float, float]]:
        """The current state and disturbance-channel estimates, without filtering or updating.

        For ``esor`` these are the ESO predictions for this step with the measured outputs in
        place of their estimates; privileged methods return the true state they are given
        (``dob`` and ``ar``, whose observers advance as they are read, no disturbance: NaN).
        """
        if not self._ready:
            raise ShieldError("Shield.estimate called before reset(y0)")
        return self._method.peek(self._check_y(y), state, disturbance)

    def observe(self, y: Any, u: float) -> None:
        """Absorb ``y`` and the applied input ``u`` without filtering (an observer-only use).

        Lets the ESOs follow an unshielded loop, so that both arms of a comparison can see the
        same estimate features. Output-only methods (``esor``) only.
        """
        if self.privileged:
            raise ShieldError(
                f"Shield.observe is for output-only methods such as 'esor'; {self.method!r} "
                "reads the true state"
            )
        if not self._ready:
            raise ShieldError("Shield.observe called before reset(y0)")
        yv = self._check_y(y)
        x, d_hat, _ = self._method.estimate(yv, None, None)
        self._method.absorb(yv, float(u), x, d_hat, None)

    # -- the per-step filter ---------------------------------------------------------------------
    def filter(
        self, y: Any, u_ref: float, *, state: Any = None, disturbance: Any = None
    ) -> tuple[float, dict[str, Any]]:
        """Return the safe input [physical units] for the reference ``u_ref`` and an info record.

        ``y`` is the current measurement; ``state``/``disturbance`` the true values, required by
        the privileged methods only. A non-finite ``u_ref`` is treated as no reference (0),
        flagged and counted. The observers absorb ``y`` and the returned input before returning.
        """
        if not self._ready:
            raise ShieldError("Shield.filter called before reset(y0)")
        yv = self._check_y(y)
        try:
            r = float(u_ref)
        except (TypeError, ValueError):
            raise ShieldError(f"u_ref must be a real number, got {u_ref!r}") from None
        nonfinite = not math.isfinite(r)
        if nonfinite:
            r = 0.0
            self.n_nonfinite += 1
        return decide(self, yv, r, nonfinite, state, disturbance)

    # -- QP ----------------------------------------------------------------------------------------
    def _clf_argmin(self, r: Any, clf_row: tuple[Any, Any]) -> Any:
        """Unconstrained minimiser of the CLF-QP objective; see :func:`clf_argmin`."""
        return clf_argmin(
            r, clf_row[0], clf_row[1], 1.0 / (self.u_max * self.u_max), self.clf_weight
        )

    def qp_matrices(
        self,
        a: float,
        b: float,
        r: float,
        clf_row: tuple[float, float] | None,
        *,
        upper: float = math.inf,
    ) -> dict[str, np.ndarray]:
        """The step's QP in solver form, ``min 1/2 x'Px + q'x, l <= Cx <= u, lb <= x <= ub``.

        The row is ``b <= a u <= upper`` (the certified ACC barrier's rows are an input
        interval: ``a = 1``).

        The variable is the normalised input ``x_0 = u / u_max`` (and the CLF slack ``x_1``):
        in newtons the CBF row's coefficient is ``-tau/m ~ 1e-3`` against a box of ``~5e3``,
        a scaling that costs iterative solvers digits.
        """
        umax = self.u_max
        rn = r / umax
        if clf_row is None:
            return {
                "P": np.array([[2.0]]),
                "q": np.array([-2.0 * rn]),
                "C": np.array([[a * umax]]),
                "l": np.array([b]),
                "u": np.array([upper]),
                "lb": np.array([-1.0]),
                "ub": np.array([1.0]),
            }
        cu, e = clf_row
        return {
            "P": np.diag([2.0, 2.0 * self.clf_weight]),
            "q": np.array([-2.0 * rn, 0.0]),
            "C": np.array([[a * umax, 0.0], [cu * umax, -1.0]]),
            "l": np.array([b, -np.inf]),
            "u": np.array([upper, e]),
            "lb": np.array([-1.0, -np.inf]),
            "ub": np.array([1.0, np.inf]),
        }

    def record_matrices(self, record: dict[str, Any]) -> dict[str, np.ndarray]:
        """:meth:`qp_matrices` of a recorded step (``record=True``)."""
        if "lo" in record:  # the certified ACC barrier: an input interval
            umax = self.u_max
            return self.qp_matrices(
                1.0,
                max(record["lo"], -umax),
                record["u_ref"],
                record["clf"],
                upper=min(record["hi"], umax),
            )
        return self.qp_matrices(record["a"], record["b"], record["u_ref"], record["clf"])

    def solve_record(self, record: dict[str, Any]) -> tuple[float, bool, float]:
        """Solve a recorded step's QP again with this shield's own backend (benchmarks)."""
        if "lo" in record:
            return solve_interval(self, record["lo"], record["hi"], record["u_ref"], record["clf"])
        return solve_row(self, record["a"], record["b"], record["u_ref"], record["clf"])

    def solve_with_qpsolvers(self, record: dict[str, Any], **solver_options: Any) -> float:
        """Re-solve a recorded step's QP through qpsolvers (cross-check); returns u [N or V]."""
        m = self.record_matrices(record)
        res = solve_with_qpsolvers(
            m["P"], m["q"], m["C"], m["l"], m["u"], m["lb"], m["ub"], **solver_options
        )
        return float(res.x[0]) * self.u_max

    # -- helpers ---------------------------------------------------------------------------------
    def _check_y(self, y: Any) -> list[float]:
        """``y`` as a list of floats (cheaper than an array for 2-3 entries), shape-checked."""
        vals = y.tolist() if isinstance(y, np.ndarray) else list(np.asarray(y, dtype=float).flat)
        n = self.adapter.n_outputs
        if (isinstance(y, np.ndarray) and y.shape != (n,)) or len(vals) != n:
            raise ShieldError(f"measurement y must have shape ({n},), got {np.shape(y)}")
        for v in vals:
            if not math.isfinite(v):
                raise ShieldError(f"measurement y must be finite, got {y!r}")
        return vals

    def _check_state(self, state: Any) -> np.ndarray:
        if state is None:
            raise ShieldError(
                f"method {self.method!r} is privileged: pass the true state "
                "(state=info['state']); only 'esor' works from outputs alone"
            )
        arr = np.asarray(state, dtype=float)
        if arr.shape != (self.adapter.n_state,):
            raise ShieldError(f"state must have shape ({self.adapter.n_state},), got {arr.shape}")
        return arr
