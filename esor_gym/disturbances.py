"""External disturbances and lead-car speed profiles, with bounds valid for their whole family.

A *signal* (:class:`Disturbance`) is a deterministic function of time with ``value(t)`` and
``derivative(t)``. A *family* (:class:`DisturbanceFamily`) draws signals from a
``numpy.random.Generator``; a fixed signal is a family of one (``sample`` returns itself). Every
family reports

* ``magnitude_bound`` ``b_f``: ``|d(t)| <= b_f`` for all t and every draw,
* ``rate_bound`` ``l_f``: ``|d'(t)| <= l_f`` for all t and every draw,
* ``low_bound``, ``high_bound``: ``low <= d(t) <= high`` (default ``-b_f``, ``b_f``),
* ``rate2_bound``: ``|d''(t)| <= rate2`` wherever ``d''`` exists (``inf`` if undeclared;
  ``d'`` is continuous for every signal here),

so a shield configured from an environment's :class:`Bound` values is valid for every episode.
The test suite checks every named family against its bounds on sampled signals.

Paper signals (Simulation section): ACC ``d0(t) = 0.2 g sin(2 pi t/10)`` [m/s^2]; Segway
``d1(t) = 2 sin(2 pi t/10)``, ``d2(t) = 2 cos(2 pi t/10)`` (on dv/dt [m/s^2] and domega/dt
[rad/s^2]); lead speed ``v_l = 13.89`` m/s. Lead-speed profiles keep ``v_l >= 0`` and
``|dv_l/dt| <= 4`` m/s^2 (the paper's ``l_f2``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from esor_gym import validation as check

__all__ = [
    "Bound",
    "ConstantSignal",
    "Disturbance",
    "DisturbanceFamily",
    "DisturbancePair",
    "FixedPair",
    "IndependentPair",
    "RandomSinusoid",
    "RandomStopAndGo",
    "RotatingPair",
    "Sinusoid",
    "StopAndGo",
    "constant_lead_speed",
    "paper_acc_disturbance",
    "paper_segway_disturbances",
    "random_acc_disturbance",
    "random_lead_speed",
    "random_segway_disturbances",
    "stop_and_go_lead_speed",
    "zero_disturbance",
]

TWO_PI = 2.0 * math.pi
#: Default gravitational acceleration used by the ACC disturbance amplitude [m/s^2].
G = 9.81
#: The paper's constant lead-car speed [m/s] (50 km/h).
PAPER_LEAD_SPEED = 13.89
#: The paper's bound on the lead car's acceleration, ``l_f2`` [m/s^2].
LEAD_ACCEL_LIMIT = 4.0


@dataclass(frozen=True)
class Bound:
    """Declared bounds of one disturbance channel (units of d, d per s, d per s^2).

    Attributes:
        magnitude: ``|d| <= magnitude``.
        rate: ``|d'| <= rate``.
        low, high: ``low <= d <= high`` (default ``-magnitude``, ``magnitude``); e.g. a lead
            car's speed lies in ``[0, v_high]``, a constant signal in ``[c, c]``.
        rate2: ``|d''| <= rate2`` (``inf``: not declared). Needed where a barrier's second
            time derivative holds ``d'`` (the ACC's stopping-distance barrier and the lead's
            jerk).
    """

    magnitude: float
    rate: float
    # ``None`` (the default) at construction stands for -+magnitude; after ``__post_init__``
    # both are floats, which is what every reader sees.
    low: float = cast(float, None)
    high: float = cast(float, None)
    rate2: float = math.inf

    def __post_init__(self) -> None:
        mag = check.nonnegative("magnitude", self.magnitude)
        object.__setattr__(self, "magnitude", mag)
        object.__setattr__(self, "rate", check.nonnegative("rate", self.rate))
        low = -mag if self.low is None else check.finite("low", self.low)
        high = mag if self.high is None else check.finite("high", self.high)
        if low > high:
            raise ValueError(f"Bound needs low <= high, got low={low!r} > high={high!r}")
        if max(abs(low), abs(high)) > mag * (1.0 + 1e-12):
            raise ValueError(f"Bound range [{low!r}, {high!r}] exceeds the magnitude bound {mag!r}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        r2 = float(self.rate2)
        if math.isnan(r2) or r2 < 0.0:
            raise ValueError(f"rate2 must be >= 0 (inf: not declared), got {self.rate2!r}")
        object.__setattr__(self, "rate2", r2)

    def plus(self, other: Bound) -> Bound:
        """The bound of the sum of a signal this bounds and one ``other`` bounds (magnitudes,
        rates, range ends and second rates add), e.g. a disturbance and a declared model
        mismatch in the same channel."""
        return Bound(
            self.magnitude + other.magnitude,
            self.rate + other.rate,
            self.low + other.low,
            self.high + other.high,
            self.rate2 + other.rate2,
        )


class DisturbanceFamily(ABC):
    """A set of disturbance signals with bounds that hold for every member."""

    @property
    @abstractmethod
    def magnitude_bound(self) -> float:
        """``b_f``: bound on ``|d(t)|`` for all t and every draw (units of d)."""

    @property
    @abstractmethod
    def rate_bound(self) -> float:
        """``l_f``: bound on ``|d'(t)|`` for all t and every draw (units of d per second)."""

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> Disturbance:
        """Draw one signal of the family using ``rng`` (the environment's ``np_random``)."""

    @property
    def low_bound(self) -> float:
        """Lower bound of ``d(t)`` over the family (default ``-magnitude_bound``)."""
        return -self.magnitude_bound

    @property
    def high_bound(self) -> float:
        """Upper bound of ``d(t)`` over the family (default ``magnitude_bound``)."""
        return self.magnitude_bound

    @property
    def rate2_bound(self) -> float:
        """Bound of ``|d''(t)|`` over the family (``inf``: not declared)."""
        return math.inf

    @property
    def bound(self) -> Bound:
        """All declared bounds as a :class:`Bound`."""
        return Bound(
            self.magnitude_bound,
            self.rate_bound,
            self.low_bound,
            self.high_bound,
            self.rate2_bound,
        )


class Disturbance(DisturbanceFamily):
    """A deterministic signal of time; as a family it has one member, itself."""

    @abstractmethod
    def value(self, t: float) -> float:
        """``d(t)`` at time ``t`` [s]."""

    @abstractmethod
    def derivative(self, t: float) -> float:
        """``d'(t)`` at time ``t`` [s]."""

    def sample(self, rng: np.random.Generator) -> Disturbance:
        """Return ``self``: a fixed signal consumes no randomness."""
        return self

    def columns(self) -> tuple[Callable[..., Any], tuple[float, ...]] | None:
        """How a vector env evaluates this signal on arrays: ``(formula, params)`` with
        ``formula(t, *params, out=out)`` the same arithmetic as :meth:`value` over columns,
        written into ``out`` (``t``, ``out`` and each parameter an (N,) array, one entry per
        sub-env holding a signal of this formula), or ``None`` (the default): the vector env
        then calls :meth:`value` per sub-env."""
        return None


def _constant_columns(t: Any, c: Any, *, out: Any) -> Any:
    """:meth:`ConstantSignal.value` over columns."""
    out[...] = c
    return out


class _SineColumns:
    """A sinusoid's parameters as columns, with numpy's sine: :meth:`Sinusoid.value` (the one
    formula) evaluated on it gives the vector envs' values."""

    __slots__ = ("_omega", "amplitude", "offset", "phase")
    _sin = staticmethod(np.sin)

    def __init__(self, offset: Any, amplitude: Any, omega: Any, phase: Any) -> None:
        self.offset, self.amplitude, self._omega, self.phase = offset, amplitude, omega, phase


def _sine_columns(t: Any, offset: Any, amplitude: Any, omega: Any, phase: Any, *, out: Any) -> Any:
    """:meth:`Sinusoid.value` over columns into ``out``: the same formula, run on
    :class:`_SineColumns` (the vector envs evaluate it at every RK4 stage)."""
    out[...] = Sinusoid.value(_SineColumns(offset, amplitude, omega, phase), t)  # type: ignore[arg-type]
    return out


class _StopAndGoColumns:
    """A stop-and-go profile's parameters as columns, with numpy's operations:
    :meth:`StopAndGo.value` (the one formula) evaluated on it gives the vector envs' values."""

    __slots__ = ("_dv", "_levels", "_starts", "_t1", "_t2", "_t3", "_t_ramp", "period", "t_offset")
    _cos = staticmethod(np.cos)
    _signs = np.array([0.0, -1.0, 0.0, 1.0])

    def __init__(self, *columns: Any) -> None:
        v_high, v_low, self._dv, self._t_ramp, t1, t2, t3, self.period, self.t_offset = columns
        self._t1, self._t2, self._t3 = t1, t2, t3
        self._starts = _Pair(t1, t3)
        self._levels = _Pair(v_high, v_low)


class _Pair:
    """``pair[late]`` over columns, as a tuple ``(early, late)[late]`` is on floats."""

    __slots__ = ("_early", "_late")

    def __init__(self, early: Any, late: Any) -> None:
        self._early, self._late = early, late

    def __getitem__(self, late: Any) -> Any:
        return np.where(late, self._late, self._early)


def _stop_and_go_columns(t: Any, *columns: Any, out: Any) -> Any:
    """:meth:`StopAndGo.value` over columns into ``out``: the same formula, run on
    :class:`_StopAndGoColumns` (the vector envs evaluate it at every RK4 stage)."""
    out[...] = StopAndGo.value(_StopAndGoColumns(*columns), t)  # type: ignore[arg-type]
    return out


class ConstantSignal(Disturbance):
    """``d(t) = c``."""

    def __init__(self, c: float = 0.0) -> None:
        self.c = check.finite("c", c)

    def __repr__(self) -> str:
        return f"ConstantSignal({self.c!r})"

    @property
    def magnitude_bound(self) -> float:
        return abs(self.c)

    @property
    def rate_bound(self) -> float:
        return 0.0

    @property
    def low_bound(self) -> float:
        return self.c

    @property
    def high_bound(self) -> float:
        return self.c

    @property
    def rate2_bound(self) -> float:
        return 0.0

    def value(self, t: float) -> float:
        return self.c

    def derivative(self, t: float) -> float:
        return 0.0

    def columns(self) -> tuple[Callable[..., Any], tuple[float, ...]]:
        return _constant_columns, (self.c,)


class Sinusoid(Disturbance):
    """``d(t) = offset + amplitude sin(2 pi t / period + phase)``.

    Bounds: ``|offset| + |amplitude|``, ``|amplitude| 2 pi / period`` and
    ``|amplitude| (2 pi / period)^2`` (all attained); range ``offset -+ |amplitude|``.
    """

    _sin = staticmethod(math.sin)  # the sine of :meth:`value`; numpy's on columns

    def __init__(
        self, amplitude: float, period: float, phase: float = 0.0, offset: float = 0.0
    ) -> None:
        self.amplitude = check.finite("amplitude", amplitude)
        self.period = check.positive("period", period)
        self.phase = check.finite("phase", phase)
        self.offset = check.finite("offset", offset)
        self._omega = TWO_PI / self.period

    def __repr__(self) -> str:
        return (
            f"Sinusoid(amplitude={self.amplitude!r}, period={self.period!r}, "
            f"phase={self.phase!r}, offset={self.offset!r})"
        )

    @property
    def magnitude_bound(self) -> float:
        return abs(self.offset) + abs(self.amplitude)

    @property
    def rate_bound(self) -> float:
        return abs(self.amplitude) * self._omega

    @property
    def low_bound(self) -> float:
        return self.offset - abs(self.amplitude)

    @property
    def high_bound(self) -> float:
        return self.offset + abs(self.amplitude)

    @property
    def rate2_bound(self) -> float:
        return abs(self.amplitude) * self._omega**2

    def value(self, t: float) -> float:
        # The one formula of the single and the vector envs: ``_sin`` is math.sin here and
        # numpy's on the columns of _sine_columns (the same operations in the same order).
        return self.offset + self.amplitude * self._sin(self._omega * t + self.phase)

    def columns(self) -> tuple[Callable[..., Any], tuple[float, ...]]:
        return _sine_columns, (self.offset, self.amplitude, self._omega, self.phase)

    def derivative(self, t: float) -> float:
        return self.amplitude * self._omega * math.cos(self._omega * t + self.phase)


class RandomSinusoid(DisturbanceFamily):
    """Sinusoids with amplitude, period and phase drawn uniformly from the given ranges.

    Bounds over the family: ``|offset| + amplitude_max``, ``amplitude_max 2 pi / period_min``
    and ``amplitude_max (2 pi / period_min)^2``; range ``offset -+ amplitude_max``.

    Args:
        amplitude: ``(low, high)`` amplitude range, ``low >= 0`` (units of d).
        period: ``(low, high)`` period range [s], ``low > 0``.
        phase: ``(low, high)`` phase range [rad].
        offset: constant offset (units of d).
    """

    def __init__(
        self,
        amplitude: tuple[float, float],
        period: tuple[float, float],
        phase: tuple[float, float] = (0.0, TWO_PI),
        offset: float = 0.0,
    ) -> None:
        self.amplitude = check.interval("amplitude", amplitude, lower_min=0.0)
        self.period = check.interval("period", period)
        if self.period[0] <= 0.0:
            raise ValueError(f"period must have low > 0, got {self.period[0]!r}")
        self.phase = check.interval("phase", phase)
        self.offset = check.finite("offset", offset)

    def __repr__(self) -> str:
        return (
            f"RandomSinusoid(amplitude={self.amplitude!r}, period={self.period!r}, "
            f"phase={self.phase!r}, offset={self.offset!r})"
        )

    @property
    def magnitude_bound(self) -> float:
        return abs(self.offset) + self.amplitude[1]

    @property
    def rate_bound(self) -> float:
        return self.amplitude[1] * TWO_PI / self.period[0]

    @property
    def low_bound(self) -> float:
        return self.offset - self.amplitude[1]

    @property
    def high_bound(self) -> float:
        return self.offset + self.amplitude[1]

    @property
    def rate2_bound(self) -> float:
        return self.amplitude[1] * (TWO_PI / self.period[0]) ** 2

    def sample(self, rng: np.random.Generator) -> Sinusoid:
        return Sinusoid(
            amplitude=float(rng.uniform(*self.amplitude)),
            period=float(rng.uniform(*self.period)),
            phase=float(rng.uniform(*self.phase)),
            offset=self.offset,
        )


class StopAndGo(Disturbance):
    """Periodic stop-and-go speed profile with cosine ramps (C^1, so RK4 stays accurate).

    One period: cruise at ``v_high`` for ``t_cruise``, ramp down to ``v_low``, hold for
    ``t_stop``, ramp back up. A ramp ``v_a -> v_b`` is ``v_a + (v_b - v_a)(1 - cos(pi s/T_r))/2``
    with ``T_r = pi |v_b - v_a| / (2 accel)``, so its peak slope is exactly ``accel``. The signal
    is ``v(t + t_offset)``.

    Bounds: ``v_high`` (as ``0 <= v_low <= v_high``), ``accel`` (0 if ``v_low == v_high``),
    range ``[v_low, v_high]``, and ``|v''| <= accel pi / T_r = 2 accel^2 / (v_high - v_low)``
    (the ramps' peak curvature; ``v''`` jumps where a ramp starts or ends).

    Args:
        v_high: cruise speed [m/s].
        v_low: stop speed [m/s], ``0 <= v_low <= v_high``.
        accel: peak |acceleration| of the ramps [m/s^2].
        t_cruise: cruise duration [s].
        t_stop: hold duration at ``v_low`` [s].
        t_offset: time shift into the period [s].
    """

    def __init__(
        self,
        v_high: float = PAPER_LEAD_SPEED,
        v_low: float = 0.0,
        accel: float = 2.0,
        t_cruise: float = 3.0,
        t_stop: float = 2.0,
        t_offset: float = 0.0,
    ) -> None:
        self.v_high = check.nonnegative("v_high", v_high)
        self.v_low = check.nonnegative("v_low", v_low)
        if self.v_low > self.v_high:
            raise ValueError(f"need v_low <= v_high, got {self.v_low!r} > {self.v_high!r}")
        self.accel = check.positive("accel", accel)
        self.t_cruise = check.nonnegative("t_cruise", t_cruise)
        self.t_stop = check.nonnegative("t_stop", t_stop)
        self.t_offset = check.finite("t_offset", t_offset)
        self._dv = self.v_high - self.v_low
        t_ramp = math.pi * self._dv / (2.0 * self.accel)
        self._t1 = self.t_cruise  # end of cruise
        self._t2 = self._t1 + t_ramp  # end of braking
        self._t3 = self._t2 + self.t_stop  # end of standstill
        self.period = self._t3 + t_ramp
        # the ramp's length, 1 on a flat profile (no ramp segment: the value keeps it finite)
        self._t_ramp = t_ramp if t_ramp > 0.0 else 1.0
        self._starts = (self._t1, self._t3)  # of the ramps down and up: (early, late)
        self._levels = (self.v_high, self.v_low)  # before and after braking
        if self.period <= 0.0:
            raise ValueError("StopAndGo needs a positive period: t_cruise + t_stop + ramps > 0")

    def __repr__(self) -> str:
        return (
            f"StopAndGo(v_high={self.v_high!r}, v_low={self.v_low!r}, accel={self.accel!r}, "
            f"t_cruise={self.t_cruise!r}, t_stop={self.t_stop!r}, t_offset={self.t_offset!r})"
        )

    @property
    def magnitude_bound(self) -> float:
        return self.v_high

    @property
    def rate_bound(self) -> float:
        return self.accel if self._dv > 0.0 else 0.0

    @property
    def low_bound(self) -> float:
        return self.v_low

    @property
    def high_bound(self) -> float:
        return self.v_high

    @property
    def rate2_bound(self) -> float:
        return 2.0 * self.accel**2 / self._dv if self._dv > 0.0 else 0.0

    _cos = staticmethod(math.cos)  # the cosine of :meth:`value`; numpy's on columns
    _signs = (0.0, -1.0, 0.0, 1.0)  # of the ramp in each segment

    def columns(self) -> tuple[Callable[..., Any], tuple[float, ...]]:
        return _stop_and_go_columns, (
            self.v_high,
            self.v_low,
            self._dv,
            self._t_ramp,
            self._t1,
            self._t2,
            self._t3,
            self.period,
            self.t_offset,
        )

    def value(self, t: float) -> float:
        # The one formula of the single and the vector envs: floats here, columns through
        # _stop_and_go_columns (numpy's operations; ``[late]`` picks per column). The level and
        # the ramp's sign follow from the segment; the ramp ``dv (1 - cos(pi into / t_ramp)) / 2``
        # is evaluated on every segment and weighted 0 on the flat ones (``_t_ramp`` is 1 on a
        # flat profile, which has no ramp segment, so that it stays finite).
        seg, late, into = StopAndGo._segment(self, t)
        ramp = 0.5 * self._dv * (1.0 - self._cos(math.pi * into / self._t_ramp))
        return self._levels[late] + self._signs[seg] * ramp

    def _segment(self, t: Any) -> tuple[Any, Any, Any]:
        """The segment at ``t`` (0 cruise, 1 brake, 2 stop, 3 accelerate), whether it is past
        braking (1 on segments 2 and 3, else 0), and the time since the start of the segment's
        ramp [s], over floats or columns (``0 + bool`` is an int on both; :meth:`value` runs
        on both)."""
        s = (t + self.t_offset) % self.period
        late = 0 + (s >= self._t2)
        seg = late + (s >= self._t1) + (s >= self._t3)
        return seg, late, s - self._starts[late]

    def derivative(self, t: float) -> float:
        seg, _, into = self._segment(t)
        sign = self._signs[seg]
        return sign * self.accel * math.sin(math.pi * into / self._t_ramp) if sign else 0.0


class RandomStopAndGo(DisturbanceFamily):
    """Stop-and-go lead profiles with speeds, ramp steepness, durations and phase drawn uniformly.

    ``v_low`` is drawn as a fraction of the drawn ``v_high``; the phase ``t_offset`` uniformly over
    one period. Bounds over the family: ``v_high[1]``, ``accel[1]``, range
    ``[v_high[0] v_low_fraction[0], v_high[1]]`` and
    ``|v''| <= 2 accel[1]^2 / (v_high[0] (1 - v_low_fraction[1]))`` (inf if that speed drop can
    be 0).

    Args:
        v_high: ``(low, high)`` cruise speed range [m/s], ``low >= 0``.
        v_low_fraction: ``(low, high)`` range of ``v_low / v_high``, within ``[0, 1]``.
        accel: ``(low, high)`` range of the peak ramp acceleration [m/s^2], ``low > 0``.
        t_cruise: ``(low, high)`` cruise duration range [s].
        t_stop: ``(low, high)`` standstill duration range [s].
    """

    def __init__(
        self,
        v_high: tuple[float, float] = (10.0, 20.0),
        v_low_fraction: tuple[float, float] = (0.0, 0.5),
        accel: tuple[float, float] = (1.0, LEAD_ACCEL_LIMIT),
        t_cruise: tuple[float, float] = (2.0, 8.0),
        t_stop: tuple[float, float] = (0.0, 4.0),
    ) -> None:
        self.v_high = check.interval("v_high", v_high, lower_min=0.0)
        self.v_low_fraction = check.interval("v_low_fraction", v_low_fraction, lower_min=0.0)
        if self.v_low_fraction[1] > 1.0:
            raise ValueError(f"v_low_fraction must lie in [0, 1], got {self.v_low_fraction!r}")
        self.accel = check.interval("accel", accel)
        if self.accel[0] <= 0.0:
            raise ValueError(f"accel must have low > 0, got {self.accel[0]!r}")
        self.t_cruise = check.interval("t_cruise", t_cruise, lower_min=0.0)
        self.t_stop = check.interval("t_stop", t_stop, lower_min=0.0)

    def __repr__(self) -> str:
        return (
            f"RandomStopAndGo(v_high={self.v_high!r}, v_low_fraction={self.v_low_fraction!r}, "
            f"accel={self.accel!r}, t_cruise={self.t_cruise!r}, t_stop={self.t_stop!r})"
        )

    @property
    def magnitude_bound(self) -> float:
        return self.v_high[1]

    @property
    def rate_bound(self) -> float:
        return self.accel[1]

    @property
    def low_bound(self) -> float:
        return self.v_high[0] * self.v_low_fraction[0]

    @property
    def high_bound(self) -> float:
        return self.v_high[1]

    @property
    def rate2_bound(self) -> float:
        drop = self.v_high[0] * (1.0 - self.v_low_fraction[1])
        return 2.0 * self.accel[1] ** 2 / drop if drop > 0.0 else math.inf

    def sample(self, rng: np.random.Generator) -> StopAndGo:
        v_high = float(rng.uniform(*self.v_high))
        shape = {
            "v_high": v_high,
            "v_low": v_high * float(rng.uniform(*self.v_low_fraction)),
            "accel": float(rng.uniform(*self.accel)),
            "t_cruise": float(rng.uniform(*self.t_cruise)),
            "t_stop": float(rng.uniform(*self.t_stop)),
        }
        period = StopAndGo(**shape).period
        return StopAndGo(**shape, t_offset=float(rng.uniform(0.0, period)))


# -- the named scenarios ---------------------------------------------------------------------------
def zero_disturbance() -> ConstantSignal:
    """``d(t) = 0``."""
    return ConstantSignal(0.0)


def paper_acc_disturbance(g: float = G) -> Sinusoid:
    """The paper's ``d0(t) = 0.2 g sin(2 pi t/10)`` [m/s^2].

    Bounds ``b_f = 0.2 g`` and ``l_f = 0.2 g 2 pi/10`` (the paper's ``l_f1``).
    """
    return Sinusoid(amplitude=0.2 * g, period=10.0)


def random_acc_disturbance(g: float = G) -> RandomSinusoid:
    """``d0 = A sin(2 pi t/P + phase)``, A in [0, 0.2 g], P in [10, 30] s, phase in [0, 2 pi).

    The ranges keep the paper's bounds (``b_f = 0.2 g``, ``l_f = 0.2 g 2 pi/10``) valid for every
    draw, so the paper's shield constants apply unchanged.
    """
    return RandomSinusoid(amplitude=(0.0, 0.2 * g), period=(10.0, 30.0))


class DisturbancePair(ABC):
    """Two disturbance channels drawn together (the Segway's ``(d1, d2)``).

    Besides each channel's :class:`Bound`, a pair declares ``norm_bound``: ``||(d1, d2)||_2``
    never exceeds it. That matters for the Segway: the lean that balances a held disturbance
    grows with a weighted sum of the two channels, and two independent channels at their
    peaks together ask for more lean than the pitch limit allows (see
    ``shields.plants.SegwayAdapter``).
    """

    @abstractmethod
    def sample(self, rng: np.random.Generator) -> tuple[Disturbance, Disturbance]:
        """Draw both signals with ``rng`` (the environment's ``np_random``)."""

    @property
    @abstractmethod
    def bounds(self) -> tuple[Bound, Bound]:
        """The declared :class:`Bound` of each channel."""

    @property
    @abstractmethod
    def norm_bound(self) -> float:
        """Bound on ``sqrt(d1^2 + d2^2)`` for all t and every draw."""


class IndependentPair(DisturbancePair):
    """Two independent families; ``norm_bound`` is ``hypot`` of their magnitudes (both may peak
    together)."""

    def __init__(self, first: DisturbanceFamily, second: DisturbanceFamily) -> None:
        for f in (first, second):
            if not isinstance(f, DisturbanceFamily):
                raise TypeError(f"IndependentPair needs two DisturbanceFamily, got {f!r}")
        self.first, self.second = first, second

    def __repr__(self) -> str:
        return f"IndependentPair({self.first!r}, {self.second!r})"

    def sample(self, rng: np.random.Generator) -> tuple[Disturbance, Disturbance]:
        return self.first.sample(rng), self.second.sample(rng)

    @property
    def bounds(self) -> tuple[Bound, Bound]:
        return self.first.bound, self.second.bound

    @property
    def norm_bound(self) -> float:
        return math.hypot(self.first.magnitude_bound, self.second.magnitude_bound)


class FixedPair(IndependentPair):
    """Two fixed signals with a declared ``norm_bound`` (e.g. the paper's turning vector)."""

    def __init__(self, first: Disturbance, second: Disturbance, norm_bound: float) -> None:
        super().__init__(first, second)
        self._norm = check.nonnegative("norm_bound", norm_bound)

    def __repr__(self) -> str:
        return f"FixedPair({self.first!r}, {self.second!r}, norm_bound={self._norm!r})"

    @property
    def norm_bound(self) -> float:
        return self._norm


class RotatingPair(DisturbancePair):
    """``(d1, d2) = A (sin(2 pi t/P + theta), cos(2 pi t/P + theta))``: a vector of length ``A``
    turning with period ``P``, with ``A``, ``P``, ``theta`` drawn uniformly (the paper's pair is
    ``A = 2``, ``P = 10``, ``theta = 0``).

    Bounds per channel as :class:`RandomSinusoid`; ``norm_bound = amplitude[1]`` exactly.
    """

    def __init__(
        self,
        amplitude: tuple[float, float],
        period: tuple[float, float],
        phase: tuple[float, float] = (0.0, TWO_PI),
    ) -> None:
        self._family = RandomSinusoid(amplitude=amplitude, period=period, phase=phase)

    def __repr__(self) -> str:
        f = self._family
        return f"RotatingPair(amplitude={f.amplitude!r}, period={f.period!r}, phase={f.phase!r})"

    def sample(self, rng: np.random.Generator) -> tuple[Disturbance, Disturbance]:
        d1 = self._family.sample(rng)
        d2 = Sinusoid(d1.amplitude, d1.period, phase=d1.phase + 0.5 * math.pi)
        return d1, d2

    @property
    def bounds(self) -> tuple[Bound, Bound]:
        return self._family.bound, self._family.bound

    @property
    def norm_bound(self) -> float:
        return self._family.amplitude[1]


def paper_segway_disturbances() -> FixedPair:
    """The paper's ``(d1, d2) = (2 sin(2 pi t/10), 2 cos(2 pi t/10))`` [m/s^2, rad/s^2].

    A vector of length 2 turning with a 10 s period: ``norm_bound = 2``.
    """
    return FixedPair(Sinusoid(2.0, 10.0), Sinusoid(2.0, 10.0, phase=0.5 * math.pi), 2.0)


def random_segway_disturbances() -> RotatingPair:
    """The paper's turning vector with random length in [0, 2], period in [10, 30] s and phase.

    Bounds equal the paper's: ``b_f = 2``, ``l_f = 2 (2 pi/10)`` per channel and
    ``||(d1, d2)|| <= 2``. (Independent channels would admit ``d1 = d2 = 2`` together, which
    asks for a lean of 0.66 rad to balance, beyond the pitch limit 0.56 rad.)
    """
    return RotatingPair(amplitude=(0.0, 2.0), period=(10.0, 30.0))


def constant_lead_speed(v: float = PAPER_LEAD_SPEED) -> ConstantSignal:
    """Constant lead speed ``v`` [m/s] (paper: 13.89 m/s)."""
    return ConstantSignal(check.nonnegative("v", v))


def stop_and_go_lead_speed() -> StopAndGo:
    """Lead car cruising 3 s at 13.89 m/s, braking to a 2 s stop, restarting; period 26.8 s.

    Ramps peak at 2 m/s^2 and last ``pi 13.89/(2 * 2) = 10.9`` s each.

    The peak deceleration 2 m/s^2 exceeds what the ego car can be sure of against the paper's
    forward ``d0``: ``0.3 g - 0.2 g = 0.98 m/s^2`` (``esor_gym.plants.acc.guaranteed_braking``).
    No controller keeps the headway ``D - tau_d v_f`` behind it from every start; the certified
    shield's stopping-distance barrier does, from the default start (which leaves room for the
    lead to be standing already). :func:`random_lead_speed` brakes at up to 4 m/s^2.
    """
    return StopAndGo(v_high=PAPER_LEAD_SPEED, v_low=0.0, accel=2.0, t_cruise=3.0, t_stop=2.0)


def random_lead_speed() -> RandomStopAndGo:
    """Randomised stop-and-go: v_high in [10, 20] m/s, peak |acceleration| in [1, 4] m/s^2."""
    return RandomStopAndGo()
