"""``dob``: DOB-CBF-QP (Das & Murray 2022), a paper baseline on the true state (privileged).

A disturbance observer on the barrier's last derivative
(:class:`shields.observers.dob.CBFDisturbanceObserver`, gain ``k_b``) estimates the whole
disturbance term of the row; the margin is its error bound ``b_h / k_b`` in the sampled form
(D3) plus the hold error of its known part over the period (state dependent on the Segway).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from shields.methods.base import BarrierTermMethod, register
from shields.observers.dob import CBFDisturbanceObserver, dob_error_bound

if TYPE_CHECKING:
    from shields.core import Shield

__all__ = ["DOBMethod"]


@register
class DOBMethod(BarrierTermMethod):
    """The DOB baseline (module docstring).

    Attributes:
        dob: the observer; ``bound``: its steady error bound (D3) without the hold error.
    """

    name = "dob"

    def __init__(self, shield: Shield) -> None:
        super().__init__(shield)
        self.dob = CBFDisturbanceObserver(shield.k_b, shield.dt)
        # the a_e hold error is added per step (state dependent on the Segway)
        self.bound = dob_error_bound(shield.k_b, shield.dt, self.adapter.dob_rate)
        self._last_known: float | None = None

    def reset(self, y: list[float], x: np.ndarray | None) -> None:
        assert x is not None
        terms = self.adapter.terms(tuple(x), self._lead(y, None))
        self.dob.reset(terms.psi, 0.0)
        self._last_known = None

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        x = self._state(state)
        v_l = self._lead(y, None)
        terms = self.adapter.terms(x, v_l)
        if self._last_known is not None:
            self.dob.update(terms.psi, self._last_known)
        return x, self._measured(y), v_l

    def _measured_effect(self, terms: Any, d_hat: list[float]) -> float:
        """The row's term of the measured channels (the DOB estimates the rest)."""
        measured = self.adapter.measured_channels
        return sum((terms.bd0, terms.bd1)[i] * d_hat[i] for i in (0, 1) if measured[i])

    def effect(self, terms: Any, d_hat: list[float]) -> float:
        return float(self.dob.dhat) + self._measured_effect(terms, d_hat)

    def margin(self, x: tuple[float, ...], terms: Any) -> float:
        return self.bound + self.adapter.dob_hold_error_at(x)

    def absorb(
        self, y: list[float], u: float, x: tuple[float, ...], d_hat: list[float], terms: Any
    ) -> None:
        self._last_known = terms.a * u + terms.c_psi + self._measured_effect(terms, d_hat)
