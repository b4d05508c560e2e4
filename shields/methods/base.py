"""The method contract of the built-in shield and its registry.

A method object supplies what :class:`shields.core.Shield` needs at each step and at
construction, and nothing else:

* class flags: ``privileged`` (reads the true state; the wrappers then hand it over and say so),
  ``certifiable`` (has a certified error bound; the others are the paper's baselines) and
  ``batch`` (its :class:`BatchMethod` for :class:`shields.batch.BatchShield`, or ``None``; each
  class names its own, a subclass does not inherit it);
* ``validate(adapter, interval=...)``: refusals at construction (a class method, before any
  bound is computed);
* ``checks()``, ``numbers()``: its own certificate conditions and constants;
* ``reset(y, x)``: the episode's start; ``estimate(y, state, disturbance) -> (x, d_hat, v_l)``:
  the state, disturbance-channel and lead-speed estimates used at this step;
  ``effect(terms, d_hat)``: its estimate of the disturbance term of the barrier row;
  ``margin(x, terms)``: the bound on that estimate's error; ``absorb(y, u, x, d_hat, terms)``:
  the update once the input is chosen;
* ``interval_bounds(...)``: the certified ACC barrier's input interval from its estimates.

The shield adds what every method shares (the sampled-data margin, the QP, the backup and the
records); nothing in it branches on a method's name. Adding a method is one class in a file of
its own::

    from shields.methods import ShieldMethod, register

    @register
    class MyMethod(ShieldMethod):
        name = "mine"
        ...

after which ``make_shield(env, "mine")`` and ``SafetyShield(env, method="mine")`` use it.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from shields._registry import add
from shields.certificate import Check
from shields.plants import PlantAdapter

if TYPE_CHECKING:
    from shields.batch import BatchShield
    from shields.core import Shield
    from shields.observers.eso import DiscreteESO

__all__ = [
    "SHIELD_METHODS",
    "BarrierTermMethod",
    "BatchMethod",
    "PrivilegedMethod",
    "ShieldError",
    "ShieldMethod",
    "method_class",
    "register",
]


class ShieldError(ValueError):
    """A shield was configured or called wrongly (bad setting, shape, missing privileged data)."""


def _no_intervals(name: str) -> str:
    return (
        f"method {name!r} gives no intervals for the certified barrier's rows (it defines no "
        "interval_bounds); use barrier='headway'"
    )


class ShieldMethod(ABC):
    """One estimation method of :class:`shields.core.Shield` (module docstring).

    Args:
        shield: the shield being built (its adapter and settings are set, its observers not).

    Attributes:
        esos, eso_gamma, eso_state_error, eso_hsum, eso_omegas, eso_schedules, eso_tables,
            eso_channels_known: the method's ESOs and their bounds (empty for methods without
            ESOs; see :class:`shields.methods.esor.ESOMethod`).
        rate_error: the error of the state estimate that widens the sampled-data look-up
            (:meth:`shields.plants.PlantAdapter.sd_bound_at`); 0 on the true state.
    """

    name: ClassVar[str]
    privileged: ClassVar[bool] = False
    certifiable: ClassVar[bool] = False
    batch: ClassVar[type[BatchMethod] | None] = None

    esos: list[DiscreteESO]
    eso_gamma: list[float]
    eso_state_error: list[list[float]]
    eso_hsum: list[float]
    eso_omegas: list[float]
    eso_schedules: list[Any]
    eso_tables: list[list[list[float]]]
    eso_channels_known: list[float]
    rate_error: float = 0.0

    def __init__(self, shield: Shield) -> None:
        self.shield = shield
        self.adapter = shield.adapter
        self.esos, self.eso_gamma, self.eso_state_error, self.eso_hsum = [], [], [], []
        self.eso_omegas, self.eso_schedules, self.eso_tables = [], [], []
        self.eso_channels_known = []

    @classmethod
    def validate(cls, adapter: PlantAdapter, *, interval: bool) -> None:
        """Refuse a plant or barrier the method cannot serve (raise :class:`ShieldError`);
        ``interval``: the certified ACC barrier, whose rows need :meth:`interval_bounds`."""
        if interval and cls.interval_bounds is ShieldMethod.interval_bounds:
            raise ShieldError(_no_intervals(cls.name))

    @classmethod
    def batch_class(cls) -> type[BatchMethod] | None:
        """The method's batch counterpart: its own ``batch`` attribute, not a parent's (a
        subclass changes per-step pieces that its parent's batch class does not know of)."""
        return vars(cls).get("batch")

    def channel_widths(self) -> list[float]:
        """Steady width of each disturbance channel's interval that an interval constraint
        is built for (:meth:`shields.plants.PlantAdapter.build_constraint`): 0 by default,
        for the true values."""
        return [0.0] * len(self.adapter.channel_names)

    def checks(self) -> list[Check]:
        """The method's own certificate conditions (none by default)."""
        return []

    def numbers(self) -> dict[str, float]:
        """Constants to report in the certificate."""
        return {}

    def reset(self, y: list[float], x: np.ndarray | None) -> None:  # noqa: B027 - optional hook
        """Start an episode at the first measurement ``y`` (and the true state ``x`` if
        privileged, else ``None``)."""

    @abstractmethod
    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        """``(x, d_hat, v_l)`` for this step: state, disturbance channels, lead speed."""

    def peek(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], tuple[float, float]]:
        """The estimates of :meth:`Shield.estimate`, without updating anything."""
        x, d_hat, _ = self.estimate(y, state, disturbance)
        return x, (d_hat[0], d_hat[1])

    def _measured(self, y: Any, zero: Any = 0.0) -> list[Any]:
        """``d_hat`` with ``d = 0`` except for the measured channels (their outputs)."""
        return [zero if out is None else y[out] for out in self.adapter.channel_outputs]

    def effect(self, terms: Any, d_hat: list[float]) -> float:
        """The estimate of the row's disturbance term ``bd . d``."""
        return terms.bd0 * d_hat[0] + terms.bd1 * d_hat[1]

    def margin(self, x: tuple[float, ...], terms: Any) -> float:
        """Bound on the error of :meth:`effect` and of the row at the estimate (no
        sampled-data part)."""
        return 0.0

    def absorb(  # noqa: B027 - optional hook
        self, y: list[float], u: float, x: tuple[float, ...], d_hat: list[float], terms: Any
    ) -> None:
        """Take in the step's measurement with the applied input ``u``."""

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """``(lo, hi, h_lo, sd_margin, x, d_hat)`` of the certified ACC constraint this step
        (:meth:`shields.acc_certified.ACCStoppingConstraint.bounds` over the method's
        intervals of the state, ``d0`` and ``v_l``)."""
        raise ShieldError(_no_intervals(self.name))


class PrivilegedMethod(ShieldMethod):
    """A method on the true state; subclasses say what it assumes about ``d``."""

    privileged = True

    def __init__(self, shield: Shield) -> None:
        super().__init__(shield)
        self._check_state = shield._check_state

    def _state(self, state: Any) -> tuple[float, ...]:
        return tuple(float(v) for v in self._check_state(state))

    def _lead(self, y: Any, disturbance: Any) -> float:
        """The row's exogenous argument the method may use (the ACC's lead speed: measured,
        else the true one if given, as the oracle does)."""
        return self.adapter.exogenous(y, disturbance)


class BarrierTermMethod(PrivilegedMethod):
    """A paper baseline that runs its own observer on the true state (``dob``, ``ar``): it
    estimates the barrier's disturbance term, not the channel ranges of the certified rows,
    and its estimate advances as it is read, so :meth:`peek` reports no disturbance."""

    @classmethod
    def validate(cls, adapter: PlantAdapter, *, interval: bool) -> None:
        if interval:
            raise ShieldError(
                f"method {cls.name!r} estimates the barrier's disturbance term, not d0 and v_l, "
                "so it cannot bound the certified barrier's rows; use barrier='headway' "
                "(the paper's setting) for this baseline"
            )

    def peek(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], tuple[float, float]]:
        return self._state(state), (math.nan, math.nan)


class BatchMethod:
    """A method of :class:`shields.batch.BatchShield`: :class:`ShieldMethod`'s per-step
    pieces on columns (one entry per sub-env), built from the single shield's method object.

    Args:
        batch: the batch shield being built.
        single: the method object of the single shield it is built from (never stepped).
    """

    def __init__(self, batch: BatchShield, single: ShieldMethod) -> None:
        self.batch = batch
        self.single = single
        self.adapter = batch.adapter

    def reset(self, y: np.ndarray, mask: np.ndarray) -> None:
        """Start the episodes of the sub-envs in ``mask`` at their rows of ``y`` (N, n_y)."""

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        """:meth:`ShieldMethod.estimate` on columns."""
        raise NotImplementedError

    def effect(self, terms: Any, d_hat: list[Any]) -> Any:
        """:meth:`ShieldMethod.effect` on columns."""
        return terms.bd0 * d_hat[0] + terms.bd1 * d_hat[1]

    def margin(self, x: tuple[Any, ...], terms: Any) -> Any:
        """:meth:`ShieldMethod.margin` on columns."""
        return 0.0

    def absorb(
        self,
        ycols: list[np.ndarray],
        u: np.ndarray,
        x: tuple[Any, ...],
        d_hat: list[Any],
        terms: Any = None,
    ) -> None:
        """:meth:`ShieldMethod.absorb` on columns."""

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        """:meth:`ShieldMethod.interval_bounds` on columns."""
        raise NotImplementedError


#: The registry: method name -> class.
SHIELD_METHODS: dict[str, type[ShieldMethod]] = {}


def register(cls: type[ShieldMethod]) -> type[ShieldMethod]:
    """Add a method class to :data:`SHIELD_METHODS` under its ``name`` (a decorator)."""
    return add(SHIELD_METHODS, ShieldMethod, cls)


def method_class(name: str) -> type[ShieldMethod]:
    """The registered class of the method ``name``; an unknown name raises
    :class:`ShieldError` listing the registered ones."""
    cls = SHIELD_METHODS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ShieldError(
            f"unknown shield method {name!r}; valid: {', '.join(SHIELD_METHODS)} (add one with "
            "shields.methods.register)"
        )
    return cls
