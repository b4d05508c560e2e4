"""What each shield needs to know about a plant, derived once from the plant model.

A *plant adapter* turns the nominal model (``esor_gym.plants``) and the disturbance bounds into:
the ESO channels (which output, relative degree, which state coordinates form its chain, which
disturbance channel its total disturbance stands for, and the known part ``b + a u``), the
constraint pieces (:mod:`shields.barriers`), and the bounds the margins need: the sampled-data
bound of SPEC section 5, the DOB's ``b_h`` and Lemma 3's rate bound, all over a stated state
box. Everything here is computed at construction; the per-step methods take and return floats.

Sampled-data margin. The QP runs once per period ``dt`` and the input is held in between. If
the constraint function at the sample satisfies ``c_k >= M dt / 2``, where ``M`` bounds
``|d^2 psi_0/dt^2|`` with ``u`` held (``psi_0 = h`` for the ACC, ``psi_0 = psi1`` for the
Segway HOCBF), then for ``0 <= s <= dt`` (and ``alpha dt <= 1``)::

    psi_0(t_k + s) >= psi_0(t_k) (1 - alpha s) + s (M dt / 2 - M s / 2) >= 0,

so ``psi_0`` stays non-negative between samples, not only at them (for the HOCBF ``psi1 >= 0``
then keeps ``h >= 0`` in continuous time). ``M`` is computed over the state box: in closed form
for the ACC, by interval arithmetic over cells of the box for the Segway
(:meth:`SegwayAdapter._interval_sd`), so both are bounds; the DOB's hold error and Lemma 3's
rate on the Segway remain sampled maxima times a safety factor (the paper's baselines).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from esor_gym.disturbances import Bound
from esor_gym.plants.acc import SPEED_LIMIT, ACCModel, guaranteed_braking
from esor_gym.plants.segway import PHI_SAFE_SQ, SegwayModel
from shields import _validation as check
from shields.acc_certified import ACCStoppingConstraint, intersect
from shields.barriers import ACCBarrier, ACCSpeedCLF, SegwayHOCBF, Terms
from shields.certificate import Check
from shields.intervals import Interval

#: Largest default class-K rate of the certified ACC barrier [1/s]: with the stopping distance
#: in the barrier, the rate only sets how late the shield starts to act, and a certified
#: barrier may be approached quickly (the paper's headway barrier needs 0.25 to stay feasible).
CERTIFIED_ALPHA = 1.0
#: Relative rounding of a float32 observation (half an ulp).
FLOAT32_ROUNDING = 2.0**-24
#: Gap [m] up to which the float32 rounding of the gap observation is bounded in the ESO's
#: noise term (an assumption of the certificate; default episodes stay below 1 km).
GAP_SCALE = 1.0e4
#: ACC barriers: the certified stopping-distance barrier and the paper's two.
ACC_BARRIERS: tuple[str, ...] = ("certified", "headway", "braking")

__all__ = ["ACCAdapter", "ESOChannel", "PlantAdapter", "SegwayAdapter"]


def _signed(lo: np.ndarray, hi: np.ndarray, sign: float) -> Interval:
    """``[lo, hi]`` (sign +1) or ``[-hi, -lo]`` (sign -1) as an :class:`Interval`."""
    return Interval(lo, hi) if sign > 0 else Interval(-hi, -lo)


#: The Segway's pitch limit ``sqrt(pi/10)`` [rad].
PHI_LIMIT = math.sqrt(PHI_SAFE_SQ)


@dataclass(frozen=True)
class ESOChannel:
    """One ESO of the ESOR shield.

    Attributes:
        name: label (the output it reads).
        output: index of the measured output in ``y``.
        r: relative degree.
        chain: state indices of ``(z_1, ..., z_r)`` in the plant state.
        channel: index of the disturbance channel its total disturbance estimates (0 or 1).
        rate: ``l_f`` of the channel's disturbance [unit of f per s].
        magnitude: ``b_f`` of the channel's disturbance.
        internal_rate: bound on the rate of the model-mismatch part of the total disturbance,
            added to ``rate`` (units of f per s).
        noise: bound of the output's measurement noise (units of y).
        known: bound ``delta`` of the known part's error over a period (units of f): the known
            part evaluated at noisy outputs or estimates, and the variation of ``f`` within the
            period (:class:`shields.bounds.ESOGains`).
        low, high: declared range of the total disturbance; the ESO starts at its midpoint, and
            the certified margin intersects the estimate's error interval with it.
        initial_rates: bounds of the initial errors of the unmeasured chain states
            ``z_2 .. z_r`` (the declared start: 0 for a start at rest).
    """

    name: str
    output: int
    r: int
    chain: tuple[int, ...]
    channel: int
    rate: float
    magnitude: float
    internal_rate: float = 0.0
    noise: float = 0.0
    known: float = 0.0
    low: float = 0.0
    high: float = 0.0
    initial_rates: tuple[float, ...] = ()

    @property
    def f0(self) -> float:
        """The ESO's initial total-disturbance estimate: the middle of the declared range."""
        return 0.5 * (self.low + self.high)

    def initial_error(self) -> list[float]:
        """Bounds of ``|e(0)|``: the output's noise, the chain's start, the range's half width."""
        rates = list(self.initial_rates) + [0.0] * (self.r - 1 - len(self.initial_rates))
        return [self.noise, *rates[: self.r - 1], 0.5 * (self.high - self.low)]


@dataclass
class PlantAdapter:
    """What :class:`shields.core.Shield` and its methods know of a plant (the contract).

    See :class:`ACCAdapter` and :class:`SegwayAdapter`. The attributes are set at construction;
    the per-step methods take floats, or arrays for a batch (one entry per sub-env).

    Attributes:
        n_state, n_outputs: state and output dimensions; ``u_max`` the input bound; ``dt`` the
            control period.
        channel_names, bounds: the disturbance channels and their declared bounds.
        channel_states: the state equation each channel enters, i.e. its index in the env's
            ``info["disturbance"]`` (the privileged methods read the true values there).
        measured_channels: whether a channel is itself measured (the ACC's lead speed as a
            third output); ``channel_outputs`` then gives its output index.
        exogenous_channel: the channel that enters the row as its exogenous argument (the
            ACC's lead speed), if any.
        noise: bound of each output's measurement noise.
        eso_channels: the ESOs of the ``esor`` method.
        sd_bound, dob_rate, dob_hold_error, rate_bound: the margins' constants (module
            docstring); ``rate_bound`` is Lemma 3's ``phi`` of the chain that carries the barrier.
        has_backup_law: whether :meth:`viability_override` and :meth:`backup_law` act.
        interval_constraint: the constraint is an input interval over interval estimates
            (the certified ACC barrier), from :meth:`estimated_rows` and :meth:`exact_rows`,
            instead of one row ``a u >= b`` from :meth:`terms`.
        unknown_rate_term: the barrier's derivative holds a term no method estimates (the
            braking barrier's lead acceleration), bounded by :meth:`unknown_rate_margin`.
        margin_modes: the margin modes the barrier takes, the default first; ``margin_hint``
            what to change for another (shown when a mode is refused).
        clf: the speed CLF of the optional CLF row, or ``None`` where the plant has none.
        model: the nominal plant model (``dynamics(x, u)``; aR-QP's predictor).
        kind: the barrier's name in the certificate.
    """

    n_state: int
    u_max: float
    dt: float
    channel_names: tuple[str, str]
    bounds: dict[str, Bound]
    measured_channels: tuple[bool, bool] = (False, False)
    eso_channels: tuple[ESOChannel, ...] = field(default_factory=tuple)
    sd_bound: float = 0.0
    dob_rate: float = 0.0
    dob_hold_error: float = 0.0
    rate_bound: float = 0.0
    has_backup_law: bool = False
    channel_states: tuple[int, int] = (0, 1)
    channel_outputs: tuple[int | None, int | None] = (None, None)
    exogenous_channel: int | None = None
    n_outputs: int = 0
    noise: tuple[float, ...] = ()
    interval_constraint: bool = False
    unknown_rate_term: bool = False
    margin_modes: tuple[str, ...] = ("certified", "rigorous", "steady_state")
    margin_hint: str = ""
    clf: Any = None
    kind: str = "hocbf"
    model: Any = None

    # -- the barrier row -------------------------------------------------------------------------
    def terms(self, x: tuple[Any, ...], v_l: Any = 0.0) -> Terms:
        """The barrier row's pieces at the state ``x`` (``v_l``: the exogenous argument,
        the ACC's lead speed)."""
        raise NotImplementedError(f"{type(self).__name__} defines no barrier row")

    def exogenous(self, y: Any, disturbance: Any) -> Any:
        """The row's exogenous argument a privileged method may use (the ACC's lead speed:
        measured, else the true one if given); 0 where the barrier has none. Floats, or
        columns for a batch."""
        return 0.0

    def backup(self, a: float, b: float, r: float) -> float:
        """The input when the row ``a u >= b`` cannot be met within the box."""
        raise NotImplementedError(f"{type(self).__name__} defines no backup input")

    def viability_override(self, x: tuple[Any, ...], engaged: Any) -> Any:
        """Whether :meth:`backup_law` replaces the reference (only if ``has_backup_law``)."""
        return False

    def backup_law(self, x: tuple[Any, ...]) -> Any:
        """The stabilising reference used while :meth:`viability_override` holds."""
        raise NotImplementedError(f"{type(self).__name__} has no backup law")

    def unknown_rate_margin(self, x: tuple[float, ...], v_l: float) -> float:
        """Bound of the row's term that no method estimates (see ``unknown_rate_term``)."""
        return 0.0

    def certificate_checks(
        self, shield: Any = None
    ) -> tuple[list[Check], dict[str, float], tuple[str, ...]]:
        """The plant's certificate conditions, constants and assumptions."""
        return [], {}, ()

    # -- the ESOR method -------------------------------------------------------------------------
    def esor_estimate(self, y: Any, states: Any) -> tuple[tuple[Any, ...], list[Any], Any]:
        """``(x, d_hat, v_l)`` from the outputs and the ESO states ``states[c][j]``."""
        raise NotImplementedError(f"{type(self).__name__} has no ESO channels")

    def known_parts(self, y: Any, xhat: Any, fhat: list[Any], u: Any) -> list[Any]:
        """The known part ``b + a u`` of each ESO channel over the coming period."""
        raise NotImplementedError(f"{type(self).__name__} has no ESO channels")

    def rigorous_gradient(self, x: tuple[Any, ...], terms: Terms) -> list[list[Any]]:
        """Gradient of the barrier's last constraint function with respect to each ESO
        channel's chain (eq_33's first term)."""
        raise NotImplementedError(f"{type(self).__name__} has no rigorous margin")

    def rigorous_extra(self, x: tuple[Any, ...], state_err: list[list[float]]) -> Any:
        """eq_33's terms beyond the first (the gradient mismatch): none by default."""
        return 0.0

    def certified_margin(self, x: tuple[Any, ...], rows: list[Any], known: list[float]) -> Any:
        """Bound on the row's error from this step's ESO error bounds (SPEC section 7)."""
        raise NotImplementedError(f"{type(self).__name__} has no certified row margin")

    def couple_known(self, errors: list[float]) -> bool:
        """Widen the ESO channels' known-part errors where a known part reads another
        channel's estimate; ``errors[c]`` bounds ESO ``c``'s disturbance estimate at every
        step. Returns whether a channel changed (its error schedule is then rebuilt)."""
        return False

    def effective_noise(self) -> tuple[float, ...]:
        """The noise bounds of the outputs as the shield sees them (with any rounding)."""
        return self.noise

    # -- an input-interval constraint (``interval_constraint``) ----------------------------------
    def build_constraint(self, widths: list[float]) -> None:
        """Build the interval constraint once the methods' bounds are known; ``widths[c]``
        is the steady width of channel ``c``'s interval (0 where it is exact)."""

    def constraint_alpha(self) -> float:
        """The interval constraint's class-K rate [1/s]."""
        raise NotImplementedError(f"{type(self).__name__} has no interval constraint")

    def channel_ranges(self) -> list[tuple[float, float]]:
        """The declared range of each disturbance channel."""
        return [(b.low, b.high) for b in (self.bounds[n] for n in self.channel_names)]

    def estimated_rows(
        self, y: Any, centres: list[Any], errors: list[Any]
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        """``(lo, hi, h_lo, sd_margin, x, d_hat)`` of the interval constraint from the
        outputs (with their noise bounds) and, per unmeasured channel, an estimate ``centres[c]``
        with its error bound ``errors[c]`` (``None`` for a measured channel)."""
        raise NotImplementedError(f"{type(self).__name__} has no interval constraint")

    def exact_rows(
        self, x: Any, d_lo: list[Any], d_hi: list[Any]
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...]]:
        """``(lo, hi, h_lo, sd_margin, x)`` at the true state ``x`` (a vector, or an (N, n)
        batch) with the channels in ``[d_lo, d_hi]``."""
        raise NotImplementedError(f"{type(self).__name__} has no interval constraint")

    # -- the paper's baselines -------------------------------------------------------------------
    def ar_constants(self) -> tuple[float, float]:
        """aR-QP's Lipschitz constant of the known dynamics ``f + g u`` over the box and its
        ``phi = max ||x'||``."""
        raise NotImplementedError(f"{type(self).__name__} gives no aR-QP constants")

    def sd_bound_at(self, x: tuple[float, ...], omega_err: float = 0.0) -> float:
        """Sampled-data bound over the coming period (constant unless a plant refines it)."""
        return self.sd_bound

    def dob_hold_error_at(self, x: tuple[float, ...]) -> float:
        """The DOB's hold error over the coming period (constant unless refined)."""
        return self.dob_hold_error

    def sd_state_error(self, state_err: list[list[float]]) -> float:
        """The estimate error that widens :meth:`sd_bound_at`'s look-up, from the ESOs' state
        error bounds (per channel, per chain state): none unless a plant's look-up needs one."""
        return 0.0


class ACCAdapter(PlantAdapter):
    """ACC: state ``(v_f, D)``, channels ``(d0, v_l)``, outputs ``(v_f, D[, v_l])``.

    Args:
        model: nominal ACC model.
        bounds: ``{"d0": Bound, "v_l": Bound}`` (from the environment).
        dt: control period [s].
        lead_speed_measured: whether ``v_l`` is the third output.
        alpha: class-K rate [1/s]. ``None``: 0.25 for the paper's barriers; for the certified
            barrier 90 % of the largest rate with a certified-feasible QP, at most
            :data:`CERTIFIED_ALPHA` (see :mod:`shields.acc_certified`).
        barrier: ``"certified"`` (the stopping-distance barrier of SPEC section 7, default),
            ``"headway"`` (the paper's ``D - tau v_f``) or ``"braking"`` (Ames et al. 2014).
        v_max: speed range ``|v_f| <= v_max`` of the state box [m/s].
        lead_jerk_bound: bound of ``|d^2 v_l/dt^2|`` for the braking barrier's sampled-data term
            (the certified barrier uses the lead family's declared ``rate2``).
        clf_rate: rate of the speed CLF (used when the shield adds the CLF row).
        noise: bound of each output's measurement noise (the env's ``noise_bound``).
        internal: declared bound of the model-mismatch part of the speed channel (drag only;
            ``None``: none).
        alpha_cap: class-K rate of the certified barrier's speed caps [1/s].
    """

    def __init__(
        self,
        model: ACCModel,
        bounds: dict[str, Bound],
        dt: float,
        *,
        lead_speed_measured: bool,
        alpha: float | None = None,
        barrier: str = "certified",
        v_max: float = SPEED_LIMIT,
        lead_jerk_bound: float = 2.0,
        clf_rate: float = 5.0,
        noise: tuple[float, ...] | None = None,
        internal: Bound | None = None,
        alpha_cap: float = 1.0,
    ) -> None:
        p = model.params
        super().__init__(
            n_state=2,
            u_max=p.u_max,
            dt=check.positive("dt", dt),
            channel_names=("d0", "v_l"),
            bounds=dict(bounds),
            measured_channels=(False, bool(lead_speed_measured)),
        )
        if barrier not in ACC_BARRIERS:
            raise ValueError(f"unknown ACC barrier {barrier!r}; valid: {', '.join(ACC_BARRIERS)}")
        self.model = model
        self.kind = barrier
        self.certified_barrier = barrier == "certified"
        self.interval_constraint = self.certified_barrier
        self.unknown_rate_term = barrier == "braking"
        self.margin_modes = (
            ("certified",) if self.certified_barrier else ("steady_state", "rigorous")
        )
        if not self.certified_barrier:
            self.margin_hint = "margin 'certified' needs barrier='certified' on the ACC"
        self.lead_speed_measured = bool(lead_speed_measured)
        self.n_outputs = 3 if self.lead_speed_measured else 2
        self.channel_states = (0, 1)
        self.channel_outputs = (None, 2 if self.lead_speed_measured else None)
        self.exogenous_channel = 1
        nu = (0.0,) * self.n_outputs if noise is None else tuple(float(v) for v in noise)
        if len(nu) != self.n_outputs or any(not math.isfinite(v) or v < 0.0 for v in nu):
            raise ValueError(f"noise must be {self.n_outputs} finite bounds >= 0, got {noise!r}")
        self.noise = nu
        self.v_max = check.positive("v_max", v_max)
        self.alpha_cap = check.positive("alpha_cap", alpha_cap)
        b0, bl = bounds["d0"], bounds["v_l"]
        self.internal = internal
        # The speed channel's total disturbance: d0 plus the declared drag mismatch.
        if internal is not None:
            b0 = b0.plus(internal)
        self.speed_bound = b0
        self.lead_bound = bl
        alpha_paper = 0.25 if alpha is None else check.positive("alpha", alpha)
        self.barrier = ACCBarrier(
            model, alpha=alpha_paper, kind="headway" if self.certified_barrier else barrier
        )
        self.alpha_setting = alpha
        self.clf = ACCSpeedCLF(model, rate=clf_rate)
        # |dv/dt| <= A1 over v in [0, v_max], |u| <= u_max (F_r >= 0 and increasing there).
        inv_m = 1.0 / p.m
        self._speed_terms = (inv_m, p.f0, p.f1, p.f2)  # plain floats for known_parts
        A1 = (model.drag(self.v_max) + p.u_max) * inv_m + b0.magnitude
        drag_slope = p.f1 + 2.0 * p.f2 * self.v_max
        vdd = drag_slope * A1 * inv_m + b0.rate  # |d2v/dt2| with u held
        s_max = p.tau_d
        extra = 0.0
        if barrier == "braking":
            s_max += self.v_max / (self.barrier.c_d * p.g)
            rel_acc = A1 + bl.rate
            extra = (rel_acc * rel_acc + self.v_max * (vdd + lead_jerk_bound)) / (
                self.barrier.c_d * p.g
            )
        # d2h/dt2 = dv_l/dt - dv/dt - tau d2v/dt2 (- braking terms).
        self.sd_bound = bl.rate + A1 + s_max * vdd + extra
        self.lead_accel_bound = bl.rate
        # DOB: b_e = -s d0 (+ v_l when not measured); its rate and the hold error of a_e.
        self.dob_rate = s_max * b0.rate + (0.0 if self.lead_speed_measured else bl.rate)
        self.dob_hold_error = A1 * (1.0 + s_max * drag_slope * inv_m) * self.dt / 2.0
        self.rate_bound = A1
        # ESO channels. Rates of the internal parts of their total disturbances
        # (ESOChannel.internal_rate, the paper modes' bounds): the speed ESO evaluates F_r at
        # the sample, so F_r(v(t))/m drifts within the period at |F_r'| |dv/dt| / m; the gap
        # ESO's known part predicts the mean speed linearly, so its residual changes from
        # period to period at most like |d2v/dt2|. The certified mode bounds the same effects
        # as known-part errors ``delta`` (ESOChannel.known) instead.
        lip_drag = drag_slope * inv_m  # |dF_r/dv| / m over the box
        dt_ = self.dt
        # The observation is float32: its rounding joins the noise the ESOs see, at the
        # box's largest speed and a gap of up to GAP_SCALE (the interval rows take the
        # rounding of each measurement itself).
        nu_v = nu[0] + FLOAT32_ROUNDING * self.v_max
        nu_eso = (nu_v, nu[1] + FLOAT32_ROUNDING * GAP_SCALE)
        speed = ESOChannel(
            "v_f",
            0,
            1,
            (0,),
            0,
            b0.rate,
            b0.magnitude,
            internal_rate=lip_drag * A1,
            noise=nu_v,
            known=0.5 * b0.rate * dt_ + lip_drag * (nu_v + 0.5 * A1 * dt_),
            low=b0.low,
            high=b0.high,
        )
        chans = [speed]
        if not self.lead_speed_measured:
            chans.append(
                ESOChannel(
                    "D",
                    1,
                    1,
                    (1,),
                    1,
                    bl.rate,
                    bl.magnitude,
                    internal_rate=vdd,
                    noise=nu_eso[1],
                    # the mean speed over the period: noise, the acceleration estimate's error
                    # over half a period (filled in by the shield), the curvature term
                    known=0.5 * bl.rate * dt_ + nu_v + dt_ * dt_ * vdd / 6.0,
                    low=max(0.0, bl.low),
                    high=bl.high,
                )
            )
        self.eso_channels = tuple(chans)
        self._gap_known = chans[1].known if len(chans) > 1 else 0.0
        self.constraint: ACCStoppingConstraint | None = None
        # The declared ranges of d0 (with the drag mismatch) and of v_l (non-negative).
        self._ranges = [(b0.low, b0.high), (max(0.0, bl.low), bl.high)]

    def effective_noise(self) -> tuple[float, ...]:
        """The noise bounds with the float32 rounding of the observations (speed at
        ``v_max``, gap at :data:`GAP_SCALE`, lead speed at its declared maximum)."""
        scale = (self.v_max, GAP_SCALE, self.lead_bound.magnitude)
        return tuple(n + FLOAT32_ROUNDING * s for n, s in zip(self.noise, scale, strict=False))

    def couple_known(self, errors: list[float]) -> bool:
        """Add the speed channel's estimate error bound to the gap ESO's known-part error.

        The gap ESO's known part is the mean speed over the period, ``y_v + dt/2 a_hat``; the
        acceleration estimate's error ``errors[0]`` [m/s^2] costs ``dt/2`` of it.
        Idempotent: the channel keeps its own bound and gets this term once.
        """
        if len(self.eso_channels) < 2:
            return False
        ch = self.eso_channels[1]
        self.eso_channels = (
            self.eso_channels[0],
            dataclasses.replace(ch, known=self._gap_known + 0.5 * self.dt * errors[0]),
        )
        return True

    def build_constraint(self, widths: list[float]) -> None:
        """Build the certified constraint once the ESO bounds are known (certified barrier).

        ``widths[1]``: steady width of the lead-speed interval [m/s]; a measured lead speed
        has its noise band (twice its bound) for the methods that read it.
        """
        if not self.certified_barrier:
            return
        vl_width = widths[1]
        alpha = self.alpha_setting
        nu = self.effective_noise()
        if alpha is None:
            probe = ACCStoppingConstraint(
                self.model,
                self.speed_bound,
                self.lead_bound,
                self.dt,
                alpha=0.25,
                alpha_cap=self.alpha_cap,
                v_max=self.v_max,
            )
            _, num = probe.checks(nu_v=nu[0], nu_D=nu[1], vl_width=vl_width)  # nu: with rounding
            a_max = num["alpha_max"]
            alpha = min(CERTIFIED_ALPHA, 0.9 * a_max)
            if alpha <= 0.0:
                alpha = CERTIFIED_ALPHA  # nothing certifies; the certificate says why
        self.constraint = cons = ACCStoppingConstraint(
            self.model,
            self.speed_bound,
            self.lead_bound,
            self.dt,
            alpha=alpha,
            alpha_cap=self.alpha_cap,
            v_max=self.v_max,
        )
        self.vl_width = vl_width
        self._bounds = cons.bounds

    def constraint_alpha(self) -> float:
        assert self.constraint is not None
        return self.constraint.alpha

    def channel_ranges(self) -> list[tuple[float, float]]:
        """The declared ranges of ``d0`` (with the drag mismatch) and ``v_l`` (non-negative)."""
        return self._ranges

    def estimated_rows(
        self, y: Any, centres: list[Any], errors: list[Any]
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        """The certified rows over the speed and gap measured with their noise bounds, ``d0``
        estimated within ``errors[0]`` and the lead speed measured (``y[2]``, its noise bound)
        or estimated (``centres[1]``, ``errors[1]``), all intersected with the declared
        ranges. Floats, or columns for a batch."""
        (f_low, f_high), (vl_low, vl_high) = self._ranges
        nu = self.noise
        fh = centres[0]
        f_lo, f_hi = intersect(fh, errors[0], f_low, f_high)
        if self.lead_speed_measured:
            vc = y[2]
            verr = nu[2] + FLOAT32_ROUNDING * abs(vc)
        else:
            vc, verr = centres[1], errors[1]
        vl_lo, vl_hi = intersect(vc, verr, vl_low, vl_high)
        v, gap = y[0], y[1]
        # The observation is float32: its rounding is part of the measurement error.
        ev = nu[0] + FLOAT32_ROUNDING * abs(v)
        D_lo = gap - nu[1] - FLOAT32_ROUNDING * abs(gap)
        rb = self._bounds(v - ev, v + ev, D_lo, f_lo, f_hi, vl_lo, vl_hi)
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [fh, vc]

    def exact_rows(
        self, x: Any, d_lo: list[Any], d_hi: list[Any]
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...]]:
        """The certified rows at the true speed and gap."""
        if x.ndim == 2:
            v, gap = x[:, 0], x[:, 1]
        else:
            v, gap = float(x[0]), float(x[1])
        rb = self._bounds(v, v, gap, d_lo[0], d_hi[0], d_lo[1], d_hi[1])
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap)

    def exogenous(self, y: Any, disturbance: Any) -> Any:
        """The lead speed: measured, else the true one if given, else 0 (floats, or columns
        of a batch's outputs and its (N, 4) disturbances)."""
        if self.lead_speed_measured:
            return y[2]
        if disturbance is not None:
            d = np.asarray(disturbance, dtype=float)
            return float(d[1]) if d.ndim == 1 else d[:, 1]
        return 0.0

    def unknown_rate_margin(self, x: tuple[float, ...], v_l: float) -> float:
        """The braking barrier's lead-acceleration term: its coefficient times the bound."""
        return self.barrier.lead_coefficient(x[0], v_l) * self.lead_accel_bound

    def ar_constants(self) -> tuple[float, float]:
        """``F = (-F_r(v)/m + u/m, -v [+ v_l])``: Lipschitz in x about 1 (the -v of the gap
        row); ``phi`` from the speed's rate bound and the gap's ``v_max + max v_l``."""
        p = self.model.params
        l_known = 1.0 + (p.f1 + 2 * p.f2 * self.v_max) / (p.m)
        phi = math.hypot(self.rate_bound, self.v_max + self.bounds["v_l"].magnitude)
        return l_known, phi

    def certificate_checks(
        self, shield: Any = None
    ) -> tuple[list[Check], dict[str, float], tuple[str, ...]]:
        """The plant's conditions (the certified barrier; the paper's barriers fail)."""
        if not self.certified_barrier:
            b_f = guaranteed_braking(
                self.model.params,
                self.speed_bound.high,
                self.v_max,
            )
            tau = self.model.params.tau_d
            return (
                [
                    Check(
                        "barrier",
                        False,
                        math.nan,
                        math.nan,
                        f"the {self.kind} barrier is not control invariant: with guaranteed "
                        f"braking b_f = {b_f:.3g} m/s^2 it can only hold while the ego car is at "
                        f"most tau b_f = {tau * b_f:.3g} m/s faster than the lead"
                        + (
                            f", and the lead brakes at up to {self.lead_bound.rate:.3g} m/s^2"
                            if self.lead_bound.rate > 0.0
                            else ""
                        ),
                        "use barrier='certified' (the default)",
                    )
                ],
                {"b_f": b_f},
                (),
            )
        assert self.constraint is not None
        nu = self.effective_noise()
        checks, numbers = self.constraint.checks(nu_v=nu[0], nu_D=nu[1], vl_width=self.vl_width)
        numbers["gap_scale"] = GAP_SCALE
        assumptions = (
            "the lead speed, d0 and the noise obey the environment's declared bounds",
            "the episode starts inside the certified set (reported per reset)",
            f"the gap stays below {GAP_SCALE:g} m (the float32 rounding of its observation "
            "enters the gap ESO's bound up to that size)",
        )
        return checks, numbers, assumptions

    def terms(self, x: tuple[Any, ...], v_l: Any = 0.0) -> Terms:
        return self.barrier.terms(x[0], x[1], v_l)

    def backup(self, a: float, b: float, r: float) -> float:
        """Backup for an infeasible QP: full braking (SPEC section 5; ``a < 0`` always)."""
        return -self.u_max

    def esor_estimate(
        self, y: list[float], states: list[list[float]]
    ) -> tuple[tuple[float, ...], list[float], float]:
        """State, disturbance channels and lead speed from the outputs and the ESO states."""
        v_l = y[2] if self.lead_speed_measured else states[1][1]
        return (y[0], y[1]), [states[0][1], v_l], v_l

    def known_parts(self, y: Any, xhat: Any, fhat: list[float], u: float) -> list[float]:
        """``b + a u`` of each ESO at the estimate (eq_42, eq_43).

        The speed ESO evaluates F_r at the measured speed (eq_42). The gap ESO's known part is
        ``-v_f`` averaged over the hold period, ``-(y_1 + dt/2 dv_f/dt)`` with the speed ESO's
        acceleration estimate: with ``-y_1`` alone the jump of ``u`` between periods would leak
        into the estimated lead speed at coarse ``dt``.
        """
        inv_m, f0, f1, f2 = self._speed_terms
        v = y[0]
        acc = (u - f0 - (f1 + f2 * v) * v) * inv_m
        out = [acc]
        if not self.lead_speed_measured:
            out.append(-(v + 0.5 * self.dt * (acc + fhat[0])))
        return out

    def rigorous_gradient(self, x: tuple[float, ...], terms: Terms) -> list[list[float]]:
        """Gradient of ``psi_0 = h`` with respect to each ESO channel's chain state."""
        grads = [[terms.bd0]]  # dh/dv_f = -(tau + braking term) = bd0
        if not self.lead_speed_measured:
            grads.append([1.0])
        return grads

    def rigorous_extra(self, x: tuple[float, ...], state_err: list[list[float]]) -> float:
        """State-error terms beyond eq_33's first term: none (all chain states are measured)."""
        return 0.0


#: Numerical bounds of identical Segway set-ups are computed once per process.
_SEGWAY_TABLES: dict[tuple[Any, ...], dict[str, Any]] = {}
_TABLE_ATTRS = (
    "_sd_rows",
    "_sd_cols",
    "_w_top",
    "_sd_table",
    "_sd_array",
    "_ae_table",
    "_wdot_max",
    "sd_bound",
    "sd_sampled_ratio",
    "rate_bound",
    "dob_hold_error",
)


class SegwayAdapter(PlantAdapter):
    """Segway: state ``(p, phi, v, omega)``, channels ``(d1, d2)``, outputs ``(p, phi)``.

    Args:
        model: nominal Segway model.
        bounds: ``{"d1": Bound, "d2": Bound}``.
        dt: control period [s].
        alpha1, alpha2: HOCBF rates [1/s].
        omega_max, v_max: the state box ``|omega| <= omega_max`` [rad/s], ``|v| <= v_max``
            [m/s]; ``|phi| <= sqrt(pi/10) + phi_slack``.
        samples: number of random box samples for the numerical bounds.
        safety_factor: multiplies the sampled maxima (sampling finds a lower estimate).
    """

    def __init__(
        self,
        model: SegwayModel,
        bounds: dict[str, Bound],
        dt: float,
        *,
        alpha1: float = 5.0,
        alpha2: float = 5.0,
        omega_max: float = 3.0,
        v_max: float = 6.0,
        phi_slack: float = 0.05,
        v_on: float | None = None,
        v_off: float | None = None,
        viability_backup: bool = True,
        backup_weight: float = 1.0,
        samples: int = 200_000,
        safety_factor: float = 1.2,
        seed: int = 0,
        noise: tuple[float, ...] | None = None,
        norm_bound: float | None = None,
    ) -> None:
        super().__init__(
            n_state=4,
            u_max=model.params.u_max,
            dt=check.positive("dt", dt),
            channel_names=("d1", "d2"),
            bounds=dict(bounds),
        )
        self.model = model
        self.channel_states = (2, 3)  # d1, d2 act on v' and omega'
        self.barrier = SegwayHOCBF(model, alpha1=alpha1, alpha2=alpha2)
        self._fg_at: tuple[Any, Any] = ((), ())  # (x, fg) of the last terms() call
        self.omega_max = check.positive("omega_max", omega_max)
        self.v_max = check.positive("v_max", v_max)
        self.phi_max = math.sqrt(PHI_SAFE_SQ) + check.nonnegative("phi_slack", phi_slack)
        self.v_on = 0.6 * self.v_max if v_on is None else check.positive("v_on", v_on)
        self.v_off = 0.3 * self.v_max if v_off is None else check.positive("v_off", v_off)
        self.omega_on = 0.6 * self.omega_max
        self.omega_off = 0.3 * self.omega_max
        if not self.v_off <= self.v_on <= self.v_max:
            raise ValueError(
                f"need v_off <= v_on <= v_max, got {self.v_off}, {self.v_on}, {self.v_max}"
            )
        self.has_backup_law = bool(viability_backup)
        self.backup_weight = check.positive("backup_weight", backup_weight)
        b1, b2 = bounds["d1"], bounds["d2"]
        nu = (0.0, 0.0) if noise is None else tuple(float(v) for v in noise)
        if len(nu) != 2 or any(not math.isfinite(v) or v < 0.0 for v in nu):
            raise ValueError(f"noise must be 2 finite bounds >= 0, got {noise!r}")
        self.noise = nu
        self.norm_bound = (
            math.hypot(b1.magnitude, b2.magnitude) if norm_bound is None else float(norm_bound)
        )
        # The ESOs start at rest (the declared start) with the middle of each declared range.
        self.eso_channels = tuple(
            ESOChannel(
                name,
                k,
                2,
                (k, k + 2),
                k,
                b.rate,
                b.magnitude,
                noise=nu[k],
                known=0.5 * b.rate * self.dt,
                low=b.low,
                high=b.high,
            )
            for k, (name, b) in enumerate((("p", b1), ("phi", b2)))
        )
        self.n_outputs = 2
        key = (
            model.params,
            tuple(sorted(self.bounds.items())),
            self.dt,
            self.barrier.alpha1,
            self.barrier.alpha2,
            self.omega_max,
            self.v_max,
            self.phi_max,
            int(samples),
            float(safety_factor),
            int(seed),
        )
        cached = _SEGWAY_TABLES.get(key)
        if cached is None:
            self._numeric_bounds(samples, safety_factor, seed)
            if len(_SEGWAY_TABLES) > 64:
                _SEGWAY_TABLES.clear()
            _SEGWAY_TABLES[key] = {k: getattr(self, k) for k in _TABLE_ATTRS}
        else:
            for k, v in cached.items():
                setattr(self, k, v)
        # |dc/dphi| over the box (all inputs and disturbances), for the noise on phi.
        self._c_phi_lipschitz = self._phi_lipschitz()
        # DOB on psi = dh/dt: b_e = -2 phi d2, d b_e/dt = -2 omega d2 - 2 phi d2'.
        self.dob_rate = 2.0 * self.omega_max * b2.magnitude + 2.0 * self.phi_max * b2.rate

    def _phi_lipschitz(self) -> float:
        """``max |dc/dphi|`` of the HOCBF row over the box, |u| <= u_max, |d2| <= bound."""
        g = np.linspace(-1.0, 1.0, 9)
        phi, v, w, u, d2 = np.meshgrid(
            g * self.phi_max,
            g * self.v_max,
            g * 2.0 * self.omega_max,
            (-1.0, 1.0),
            (-1.0, 1.0),
            indexing="ij",
        )
        u = u * self.u_max
        d2 = d2 * self.bounds["d2"].magnitude
        eps = 1e-6

        def c(ph: Any) -> Any:
            t = self.barrier.terms(ph, v, w)
            return t.a * u + t.c_psi + t.kappa + t.bd1 * d2

        return float(np.max(np.abs(c(phi + eps) - c(phi - eps)) / (2 * eps))) * 1.2

    def _numeric_bounds(self, samples: int, safety: float, seed: int) -> None:
        """Tables of the sampled-data bound and the DOB hold error over ``(|omega|, |phi|)``.

        ``d psi1/dt`` is differentiated along the flow by central differences at random samples
        of the box (``|omega|`` up to twice ``omega_max``) with every input, disturbance and
        disturbance rate; the maxima are taken per cell of a grid in ``(|omega|, |phi|)`` and
        made cumulative (cell ``(i, j)`` holds the maximum over all ``|omega| <= w_i``,
        ``|phi| <= p_j``), so a look-up at an upper estimate of the state over the coming period
        bounds the whole period. The constant attributes keep the box maxima.
        """
        rng = np.random.default_rng(seed)
        N = int(samples)
        w_top = 2.0 * self.omega_max
        phi = rng.uniform(-self.phi_max, self.phi_max, N)
        v = rng.uniform(-self.v_max, self.v_max, N)
        w = rng.uniform(-w_top, w_top, N)
        u = rng.choice([-1.0, 1.0], N) * self.u_max * rng.uniform(0.0, 1.0, N) ** 0.25
        b1, b2 = self.bounds["d1"], self.bounds["d2"]
        d1 = rng.choice([-1.0, 1.0], N) * b1.magnitude * rng.uniform(0.0, 1.0, N) ** 0.25
        d2 = rng.choice([-1.0, 1.0], N) * b2.magnitude * rng.uniform(0.0, 1.0, N) ** 0.25
        dd2 = rng.choice([-1.0, 1.0], N) * b2.rate
        bar = self.barrier

        def psi1_dot(ph: Any, vv: Any, ww: Any, dist2: Any) -> Any:
            t = bar.terms(ph, vv, ww)
            # d psi1/dt = d2h/dt2 + alpha1 dh/dt
            return t.a * u + t.c_psi + t.bd1 * dist2 + bar.alpha1 * t.psi

        f_v, f_w, g_v, g_w = bar.fg(phi, v, w)
        vdot = f_v + g_v * u + d1
        wdot = f_w + g_w * u + d2
        eps = 1e-6
        up = psi1_dot(phi + eps * w, v + eps * vdot, w + eps * wdot, d2 + eps * dd2)
        dn = psi1_dot(phi - eps * w, v - eps * vdot, w - eps * wdot, d2 - eps * dd2)
        sd = np.abs(up - dn) / (2 * eps)
        t_up = bar.terms(phi + eps * w, v + eps * vdot, w + eps * wdot)
        t_dn = bar.terms(phi - eps * w, v - eps * vdot, w - eps * wdot)
        ae = np.abs((t_up.a - t_dn.a) * u + (t_up.c_psi - t_dn.c_psi)) / (2 * eps)
        nw, npp = 24, 8
        # Cell (i, j) covers i w_top/nw <= |omega| < (i+1) w_top/nw (likewise |phi|).
        iw = np.minimum((np.abs(w) * nw / w_top).astype(int), nw - 1)
        ip = np.minimum((np.abs(phi) * npp / self.phi_max).astype(int), npp - 1)
        tables = []
        for vals in (sd, ae):
            cell = np.zeros((nw, npp))
            np.maximum.at(cell, (iw, ip), vals)
            tables.append(safety * cell)
        # The sampled-data table is certified: interval enclosures of |d^2 psi1/dt^2| per cell
        # (the sampled maxima stay as a cross-check: they must lie below).
        rigorous, wdot_max = self._interval_sd(nw, npp, w_top)
        self.sd_sampled_ratio = float(np.max(tables[0] / safety / np.maximum(rigorous, 1e-300)))
        tables[0] = rigorous
        sd_cum, ae_cum = (
            np.maximum.accumulate(np.maximum.accumulate(t, axis=0), axis=1) for t in tables
        )
        self._sd_table, self._ae_table = sd_cum.tolist(), ae_cum.tolist()  # fast scalar look-up
        self._sd_array = sd_cum
        self._sd_rows, self._sd_cols, self._w_top = nw, npp, w_top
        self._wdot_max = wdot_max
        self.sd_bound = float(sd_cum[min(int(self.omega_max * nw / w_top), nw) - 1, -1])
        # Lemma 3 for the (phi, omega) chain, and the DOB's a_e hold error (Lipschitz x rate):
        # sampled maxima times the safety factor (the paper modes and the DOB baseline).
        in_box = np.abs(w) <= self.omega_max
        self.rate_bound = safety * float(np.max(np.hypot(w, wdot)[in_box]))
        self.dob_hold_error = safety * float(np.max(ae[in_box])) * self.dt / 2.0

    def _interval_sd(self, nw: int, npp: int, w_top: float) -> tuple[np.ndarray, float]:
        """Certified ``max |d^2 psi1/dt^2|`` per ``(|omega|, |phi|)`` cell, and ``max |omega'|``.

        ``psi1 = -2 phi omega + alpha1 h`` gives, with ``u`` held,
        ``d^2 psi1/dt^2 = -6 omega omega' - 2 phi omega'' - 2 alpha1 omega^2
        - 2 alpha1 phi omega'``, ``omega' = f_w + g_w u + d2``, ``v' = f_v + g_v u + d1`` and
        ``omega'' = (df_w/dphi) omega + (df_w/dv) v' + (df_w/domega) omega'
        + (dg_w/dphi) omega u + d2'``. Every factor is enclosed by interval arithmetic
        (:class:`shields.intervals.Interval`) over each cell, both signs of ``phi`` and
        ``omega``, 24 slices of ``|v| <= v_max``, every ``|u| <= u_max`` and every declared
        ``d1, d2, d2'``: the maxima are bounds, not estimates.
        """
        p = self.model.params
        mL = p.m * p.L
        mL2 = mL * mL
        b1, b2 = self.bounds["d1"], self.bounds["d2"]
        nv = 24
        w_edges = np.linspace(0.0, w_top, nw + 1)
        p_edges = np.linspace(0.0, self.phi_max, npp + 1)
        v_edges = np.linspace(-self.v_max, self.v_max, nv + 1)
        W, P, V = np.meshgrid(np.arange(nw), np.arange(npp), np.arange(nv), indexing="ij")
        out = np.zeros((nw, npp))
        wdot_max = 0.0
        U = Interval(-self.u_max, self.u_max)
        D1 = Interval(b1.low, b1.high)
        D2 = Interval(b2.low, b2.high)
        DD2 = Interval(-b2.rate, b2.rate)
        a1 = self.barrier.alpha1
        for sp in (-1.0, 1.0):
            for sw in (-1.0, 1.0):
                ph = _signed(p_edges[P], p_edges[P + 1], sp)
                w = _signed(w_edges[W], w_edges[W + 1], sw)
                v = Interval(v_edges[V], v_edges[V + 1])
                s, c = ph.sin(), ph.cos()
                delta = p.J0 * p.m0 - mL2 * c.sqr()
                slip = p.bt * (v - p.R * w)
                w2 = w.sqr()
                f_v = (
                    p.J0 * mL * s * w2 - mL2 * p.g * s * c - slip * (p.J0 / p.R + mL * c)
                ) / delta
                n_w = p.m0 * mL * p.g * s - mL2 * s * c * w2 + slip * (p.m0 + (mL / p.R) * c)
                f_w = n_w / delta
                g_v = (p.Km / p.R) * (p.J0 + mL * p.R * c) / delta
                g_w = -(p.Km / p.R) * (p.R * p.m0 + mL * c) / delta
                d_delta = 2.0 * mL2 * c * s
                dfw_dv = p.bt * (p.m0 + (mL / p.R) * c) / delta
                dfw_dw = (-2.0 * mL2 * s * c * w - p.bt * p.R * (p.m0 + (mL / p.R) * c)) / delta
                dn_dphi = (
                    p.m0 * mL * p.g * c - mL2 * (c.sqr() - s.sqr()) * w2 - slip * ((mL / p.R) * s)
                )
                dfw_dphi = dn_dphi / delta - f_w * d_delta / delta
                dgw_dphi = (p.Km / p.R) * (
                    mL * s / delta + (p.R * p.m0 + mL * c) * d_delta / (delta.sqr())
                )
                wdot = f_w + g_w * U + D2
                vdot = f_v + g_v * U + D1
                wddot = dfw_dphi * w + dfw_dv * vdot + dfw_dw * wdot + dgw_dphi * w * U + DD2
                psi_dd = (
                    (-6.0) * w * wdot - 2.0 * ph * wddot - 2.0 * a1 * w2 - (2.0 * a1) * ph * wdot
                )
                out = np.maximum(out, psi_dd.abs_max().max(axis=2))
                wdot_max = max(wdot_max, float(wdot.abs_max().max()))
        return out, wdot_max

    def _cell(self, x: tuple[Any, ...], omega_err: float) -> tuple[Any, Any]:
        """Grid cell covering the state over the coming period (upper estimates).

        The edges are uniform, so the cell index is arithmetic (``searchsorted`` on a scalar
        costs more than the whole constraint). Floats give ints; arrays (a batch) index arrays.
        """
        dt = self.dt
        nw, npp = self._sd_rows, self._sd_cols
        if isinstance(x[3], np.ndarray):
            aw = np.abs(x[3]) + omega_err
            w_up = aw + self._wdot_max * dt
            p_up = np.abs(x[1]) + aw * dt + 0.5 * self._wdot_max * dt * dt
            iw = np.minimum((w_up * nw / self._w_top).astype(np.intp), nw - 1)
            return iw, np.minimum((p_up * npp / self.phi_max).astype(np.intp), npp - 1)
        aw = abs(x[3]) + omega_err
        w_up = aw + self._wdot_max * dt
        p_up = abs(x[1]) + aw * dt + 0.5 * self._wdot_max * dt * dt
        return min(int(w_up * nw / self._w_top), nw - 1), min(
            int(p_up * npp / self.phi_max), npp - 1
        )

    def sd_bound_at(self, x: tuple[Any, ...], omega_err: float = 0.0) -> Any:
        """Bound of ``|d^2 psi1/dt^2|`` over the coming period from the table (see above)."""
        iw, ip = self._cell(x, omega_err)
        if isinstance(iw, np.ndarray):
            return self._sd_array[iw, ip]
        return self._sd_table[iw][ip]

    def sd_state_error(self, state_err: list[list[float]]) -> float:
        """The pitch-rate estimate's error bound (the pitch ESO's second chain state)."""
        return state_err[-1][-1]

    def dob_hold_error_at(self, x: tuple[float, ...]) -> float:
        """The DOB's ``a_e`` hold error over the coming period: ``max |d a_e/dt| dt / 2``."""
        iw, ip = self._cell(x, 0.0)
        return self._ae_table[iw][ip] * self.dt / 2.0

    def terms(self, x: tuple[Any, ...], v_l: Any = 0.0) -> Terms:
        phi, v, w = x[1], x[2], x[3]
        if isinstance(w, np.ndarray):
            return self.barrier.terms(phi, v, w)
        # The dynamics at the estimate, kept for known_parts, which needs them at the same x
        # (the estimate this step's input is chosen at) in the same step.
        fg = self.barrier.fg(phi, v, w)
        self._fg_at = (x, fg)
        return self.barrier.terms_fg(phi, w, fg)

    def ar_constants(self) -> tuple[float, float]:
        """Numerical Lipschitz constant of ``f + g u`` over the box and ``phi = max ||x'||``
        (sampled maxima times 1.2)."""
        rng = np.random.default_rng(1)
        N = 20000
        x = np.column_stack(
            [
                np.zeros(N),
                rng.uniform(-self.phi_max, self.phi_max, N),
                rng.uniform(-self.v_max, self.v_max, N),
                rng.uniform(-self.omega_max, self.omega_max, N),
            ]
        )
        u = rng.uniform(-self.u_max, self.u_max, N)
        model = self.model
        eps = 1e-6
        J = np.empty((N, 4, 4))
        for j in range(4):
            dx = np.zeros(4)
            dx[j] = eps
            J[:, :, j] = (model.dynamics(x + dx, u) - model.dynamics(x - dx, u)) / (2 * eps)
        lip = float(np.max(np.linalg.norm(J, ord=2, axis=(1, 2))))
        b = self.bounds
        dmax = np.array([0, 0, b["d1"].magnitude, b["d2"].magnitude])
        phi = float(np.max(np.linalg.norm(model.dynamics(x, u) + dmax, axis=1)))
        return 1.2 * lip, 1.2 * phi

    def balance_demand(self) -> tuple[float, float]:
        """``(demand, capacity)`` [N m] of the quasi-static balance (a necessary condition).

        The motor torque cancels from ``R (first row) + (second row)`` of ``D q'' + H = B u``:
        ``a(phi) (dv/dt - d1) + b(phi) (domega/dt - d2) = m L sin(phi) (R omega^2 + g)`` with
        ``a = R m0 + m L cos phi``, ``b = m L R cos phi + J0``. Holding a disturbance with the
        wheel speed bounded (``dv/dt`` zero on average) and the pitch still needs
        ``m L g sin(phi) = -(a d1 + b d2)``: no input achieves it unless the worst
        ``|a d1 + b d2|`` over the declared set (channel bounds and ``norm_bound``) is below
        ``m L g sin(phi_max)`` at the pitch limit (``a``, ``b`` taken at ``cos(phi_max)``,
        where they are smallest).
        """
        p = self.model.params
        c = math.cos(math.sqrt(PHI_SAFE_SQ))
        a = p.R * p.m0 + p.m * p.L * c
        b = p.m * p.L * p.R * c + p.J0
        b1, b2 = self.bounds["d1"].magnitude, self.bounds["d2"].magnitude
        rho = self.norm_bound
        demand = min(a * b1 + b * b2, rho * math.hypot(a, b))
        # With both constraints the maximiser of a d1 + b d2 is on the circle, clipped to the box.
        if rho < math.hypot(b1, b2):
            best = 0.0
            for d1 in np.linspace(-b1, b1, 2001):
                rest = max(rho * rho - d1 * d1, 0.0)
                d2 = min(b2, math.sqrt(rest))
                best = max(best, abs(a * d1) + b * d2)
            demand = min(demand, best)
        capacity = p.m * p.L * p.g * math.sin(math.sqrt(PHI_SAFE_SQ))
        return demand, capacity

    def certificate_checks(
        self, shield: Any = None
    ) -> tuple[list[Check], dict[str, float], tuple[str, ...]]:
        """The Segway's conditions (see :meth:`invariance_grid`).

        Two necessary conditions, each a sound refusal when it fails: the declared disturbances
        can be balanced at all (:meth:`balance_demand`), and the upright Segway at rest
        satisfies the HOCBF row with its margins (else the period is too long for any state).
        One sufficient condition, the row's feasibility on the whole safe set inside the box,
        which the paper's HOCBF does not meet: its set ``{psi1 >= 0, h >= 0}`` holds states
        (pitch moving fast towards the limit) from which no input keeps the pitch, so the
        Segway shield is not certified (SPEC section 7; a certified Segway barrier has to
        manage the wheel speed and the pitch rate as well, which is open work).
        """
        demand, capacity = self.balance_demand()
        lean = math.degrees(math.asin(min(demand / capacity, 1.0) * math.sin(PHI_LIMIT)))
        checks = [
            Check(
                "balance",
                demand < capacity,
                demand,
                capacity,
                "the declared disturbances must be balanceable at the pitch limit: the worst "
                f"held (d1, d2) needs a torque-free lean of {lean:.3g} deg against a limit of "
                f"{math.degrees(PHI_LIMIT):.3g} deg (a necessary condition for any controller)",
                "declare a joint bound on ||(d1, d2)|| (a DisturbancePair's norm_bound, as the "
                "paper's turning vector) or smaller amplitudes",
            )
        ]
        numbers: dict[str, float] = {"balance_demand": demand, "balance_capacity": capacity}
        if shield is not None:
            tables = shield.eso_tables  # none for the methods on the true state
            rows = [tab[-1] for tab in tables] if tables else None
            known = shield.eso_channels_known if tables else None
            rest = (0.0, 0.0, 0.0, 0.0)
            c_rest = self.barrier.alpha1 * self.barrier.alpha2 * PHI_SAFE_SQ
            m_rest = (
                self.certified_margin(rest, rows, known)
                if rows is not None and known is not None
                else 0.0
            )
            M_rest = float(self.sd_bound_at(rest, shield._omega_err))
            need = m_rest + 0.5 * M_rest * self.dt
            dt_rest = 2.0 * max(c_rest - m_rest, 0.0) / M_rest if M_rest > 0 else math.inf
            checks.append(
                Check(
                    "dt",
                    c_rest >= need,
                    self.dt,
                    dt_rest,
                    f"dt = {self.dt:.4g} s must let the upright Segway at rest meet the HOCBF "
                    f"row with its margins (alpha1 alpha2 pi/10 = {c_rest:.4g} against the "
                    f"ESO margin {m_rest:.3g} and the sampled-data margin M dt/2, "
                    f"M = {M_rest:.4g}): the largest such period is about {dt_rest:.3g} s",
                    f"use dt <= {0.9 * dt_rest:.3g} s",
                )
            )
            frac, worst, where = self.invariance_grid(rows, known, shield._omega_err)
            checks.append(
                Check(
                    "invariance",
                    frac == 0.0,
                    frac,
                    0.0,
                    "the HOCBF row must be feasible on the whole safe set {psi1 >= 0, h >= 0} "
                    f"inside the box |v| <= {self.v_max:g} m/s, |omega| <= {self.omega_max:g} "
                    f"rad/s; it is not on {100 * frac:.3g} % of it (worst slack {worst:.3g} at "
                    f"phi = {where[0]:.3g} rad, v = {where[1]:.3g} m/s, omega = {where[2]:.3g} "
                    "rad/s: the pitch moves towards the limit faster than the input can stop "
                    "it), so the set is not control invariant and no period certifies it",
                    "no certified Segway barrier exists yet; certify='warn' runs the paper's "
                    "HOCBF with the viability backup, without the guarantee",
                )
            )
            numbers.update(
                {
                    "dt_max_rest": dt_rest,
                    "sd_margin_rest": 0.5 * M_rest * self.dt,
                    "infeasible_fraction": frac,
                    "worst_slack": worst,
                }
            )
        assumptions = ("the episode starts at rest (the ESOs' start-up bound)",)
        return checks, numbers, assumptions

    def invariance_grid(
        self, rows: list[list[float]] | None, known: list[float] | None, omega_err: float
    ) -> tuple[float, float, tuple[float, float, float]]:
        """Feasibility of the robust HOCBF row on a grid of the safe set inside the box.

        At each grid state with ``h >= 0`` and ``psi1 >= 0``: the best input's row value
        ``|a| u_max + c_psi + kappa - 2 |phi| b_d2`` (the worst ``d2``) minus the ESO margin and
        the sampled-data margin. Returns the fraction of grid states where that is negative,
        the worst value and where it is. A negative grid state is a state of the set where the
        row cannot be met: a counterexample, so the refusal is sound.
        """
        g = np.linspace(-1.0, 1.0, 41)
        P, V, W = np.meshgrid(
            g * self.phi_max,
            np.linspace(-1, 1, 13) * self.v_max,
            g * self.omega_max,
            indexing="ij",
        )
        h = PHI_SAFE_SQ - P * P
        inside = (h >= 0.0) & (-2.0 * P * W + self.barrier.alpha1 * h >= 0.0)
        t = self.barrier.terms(P, V, W)
        b2 = self.bounds["d2"].magnitude
        best = np.abs(t.a) * self.u_max + t.c_psi + t.kappa - 2.0 * np.abs(P) * b2
        x = (0.0, P, V, W)
        if rows is not None and known is not None:
            best = best - self.certified_margin(x, rows, known)
        best = best - 0.5 * self.dt * self.sd_bound_at(x, omega_err)
        vals = best[inside]
        k = int(np.argmin(vals))
        where = (float(P[inside][k]), float(V[inside][k]), float(W[inside][k]))
        return float(np.count_nonzero(vals < 0.0)) / vals.size, float(vals[k]), where

    def viability_override(self, x: tuple[float, ...], engaged: bool) -> bool:
        """Whether the policy's reference is replaced by :meth:`backup_law` (with hysteresis).

        Holding the pitch at its limit needs a wheel acceleration of about ``g tan(phi)``, so a
        policy that leans on the barrier (constant full voltage, random actions) runs the wheel
        away; the back-EMF ``bt (v - R omega)`` then eats the voltage the HOCBF needs and the
        constraint becomes infeasible. The QP certificate (sampled-data margin, feasibility) is
        computed over the box ``|v| <= v_max``, ``|omega| <= omega_max``: when ``|v|`` exceeds
        ``v_on`` or ``|omega|`` exceeds ``omega_on``, the stabilising backup law takes over as the
        reference (still filtered by the QP) until both are back below ``v_off``, ``omega_off``.

        The pitch rate matters as much as the speed: ``psi1 = -2 phi omega + alpha1 h`` does
        not restrain ``omega`` while ``phi`` moves towards zero, and at ``phi = 0`` the HOCBF row
        has no input authority (``a = -2 phi g_omega``); a policy that swings the body through
        upright at several rad/s leaves the other side with more rotation than the input can
        stop before ``|phi| = sqrt(pi/10)``.
        """
        v, w = x[2], x[3]
        if isinstance(v, np.ndarray):  # a batch: hysteresis per sub-environment
            on = (np.abs(v) > self.v_on) | (np.abs(w) > self.omega_on)
            off = (np.abs(v) > self.v_off) | (np.abs(w) > self.omega_off)
            return np.where(engaged, off, on)
        if engaged:
            return abs(v) > self.v_off or abs(w) > self.omega_off
        return abs(v) > self.v_on or abs(w) > self.omega_on

    def backup_law(self, x: tuple[float, ...]) -> float:
        """``Kv v + Kphi phi + Komega omega`` [V]: the nominal law without its position term.

        With ``Kp = 0`` the linearised loop of (phi, v, omega) has eigenvalues about -3.98 and
        -2.15 +- 1.84j (p is left free), so it brings the wheel speed back to zero.
        """
        p = self.model.params
        return p.Kv * x[2] + p.Kphi * x[1] + p.Komega * x[3]

    def backup(self, a: float, b: float, r: float) -> float:
        """Backup for an infeasible QP: the slack-relaxed QP's input (SPEC section 5).

        ``min ((u - r)/u_max)^2 + backup_weight s^2`` s.t. ``a u + s >= b``, ``|u| <= u_max``:
        ``u = r + w a u_max^2 (b - a r) / (1 + w a^2 u_max^2)``, clipped. Where the input has
        authority (``w a^2 u_max^2 >> 1``) this is the least-violating box vertex; near
        ``phi = 0``, where ``a = -2 phi g_omega`` vanishes and the HOCBF row cannot be met by
        any input (while ``psi1`` itself is far from zero), it stays near the reference instead
        of jolting the wheel with full voltage.
        """
        w = self.backup_weight
        um2 = self.u_max * self.u_max
        u = r + w * a * um2 * (b - a * r) / (1.0 + w * a * a * um2)
        return min(max(u, -self.u_max), self.u_max)

    def esor_estimate(
        self, y: list[float], states: list[list[float]]
    ) -> tuple[tuple[float, ...], list[float], float]:
        """State ``(p, phi, vhat, omegahat)`` and disturbance channels ``(d1hat, d2hat)``."""
        sp, sw = states
        return (y[0], y[1], sp[1], sw[1]), [sp[2], sw[2]], 0.0

    def known_parts(self, y: Any, xhat: Any, fhat: list[float], u: float) -> list[float]:
        """``f_v + g_v u`` and ``f_omega + g_omega u`` over the coming hold period.

        Evaluated at the estimate predicted for the middle of the period,
        ``xhat + dt/2 xhat'`` (with the held input and the disturbance estimates), not at its
        start: the ZOH chain holds the known part constant over the period, and its drift
        ``grad(f) . x'`` jumps with every jump of ``u``. Evaluated at the start, half of that
        drift (``dt/2 grad(f) . g du``, about 0.1 rad/s^2 per full-range input jump here)
        would leak into the total disturbance as a step that Assumption 2 does not allow.
        """
        phi, v, w = y[1], xhat[2], xhat[3]
        at = self._fg_at
        if at[0] is xhat and phi == xhat[1]:  # terms() evaluated them at this estimate
            f_v, f_w, g_v, g_w = at[1]
        else:
            f_v, f_w, g_v, g_w = self.barrier.fg(phi, v, w)
        h = 0.5 * self.dt
        vdot = f_v + g_v * u + fhat[0]
        wdot = f_w + g_w * u + fhat[1]
        f_v, f_w, g_v, g_w = self.barrier.fg(phi + h * w, v + h * vdot, w + h * wdot)
        return [f_v + g_v * u, f_w + g_w * u]

    def rigorous_gradient(self, x: tuple[float, ...], terms: Terms) -> list[list[float]]:
        """Gradient of ``psi1`` with respect to each chain: (p, v) none; (phi, omega) below."""
        phi, w = x[1], x[3]
        return [[0.0, 0.0], [-2.0 * w - 2.0 * self.barrier.alpha1 * phi, -2.0 * phi]]

    def certified_margin(self, x: tuple[Any, ...], rows: list[Any], known: list[float]) -> Any:
        """Bound on ``c(x) - c(xhat)`` of the HOCBF row from this step's ESO error bounds.

        ``c = d psi1/dt + alpha2 psi1`` with ``psi1 = -2 phi omega + alpha1 h``:
        ``d psi1/dt = (-2 omega - 2 alpha1 phi) omega - 2 phi domega/dt``. With ``phi`` measured
        (noise ``nu_phi``), ``|omega - omegahat| <= E_w`` and ``|domega/dt - its estimate| <=
        Gamma + delta`` (the pitch ESO's total-disturbance bound and known-part error):
        ``|(-2 omega - 2 alpha1 phi) omega - (..)(xhat)| <= |2 omegahat + 2 alpha1 phi| E_w
        + 2 E_w (|omegahat| + E_w)``, the disturbance term ``2 |phi| (Gamma + delta)``, and
        ``alpha2 2 |phi| E_w``; the noise on ``phi`` enters through ``L_phi nu_phi`` with the
        box bound of ``|dc/dphi|``.
        """
        phi, w = x[1], x[3]
        row = rows[1]
        e_w, gam = row[1], row[2]
        a1, a2 = self.barrier.alpha1, self.barrier.alpha2
        aw = abs(w)
        total = (
            abs(2.0 * w + 2.0 * a1 * phi) * e_w
            + 2.0 * e_w * (aw + e_w)
            + 2.0 * abs(phi) * (gam + known[1])
            + a2 * 2.0 * abs(phi) * e_w
        )
        if self.noise[1] > 0.0:
            total += self._c_phi_lipschitz * self.noise[1]
        return total

    def rigorous_extra(self, x: tuple[float, ...], state_err: list[list[float]]) -> float:
        """eq_33's gradient-mismatch term and the error of ``alpha2 psi1(xhat)``.

        With ``phi`` measured, ``grad psi1(x) - grad psi1(xhat) = (-2 (omega - omegahat), 0)``,
        bounded by ``2 E_omega`` and multiplied by Lemma 3's ``phi``; ``psi1`` itself is off by
        at most ``2 |phi| E_omega``, which ``alpha2`` multiplies.
        """
        e_w = state_err[1][1]
        return 2.0 * e_w * self.rate_bound + self.barrier.alpha2 * 2.0 * abs(x[1]) * e_w
