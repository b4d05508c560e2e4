"""``ar``: aR-QP (Zhao et al. 2020), a paper baseline on the true state (privileged).

A piecewise-constant adaptive estimator with a state predictor
(:class:`shields.observers.adaptive.PiecewiseConstantEstimator`, gain ``ar_gain``, sampling
time ``dt``) estimates the disturbance of every state equation; the margin is Zhao et al.'s
``gamma(T_s)`` on the unmeasured channels, weighted by their coefficients in the row.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from shields.methods.base import BarrierTermMethod, register
from shields.observers.adaptive import PiecewiseConstantEstimator, ar_error_bound

if TYPE_CHECKING:
    from shields.core import Shield

__all__ = ["ARMethod"]


@register
class ARMethod(BarrierTermMethod):
    """The aR-QP baseline (module docstring).

    Attributes:
        ar: the estimator; ``bound``: Zhao et al.'s ``gamma(T_s)`` of the unknown channels.
    """

    name = "ar"

    def __init__(self, shield: Shield) -> None:
        super().__init__(shield)
        self.ar = PiecewiseConstantEstimator(self.adapter.n_state, shield.ar_gain, shield.dt)
        self.bound = self._bound()
        self._last_F: np.ndarray | None = None

    def _bound(self) -> float:
        """Zhao et al.'s gamma(T_s) for the unknown channels (d depends on t only: l_x = 0)."""
        ad = self.adapter
        unknown = [i for i, known in enumerate(ad.measured_channels) if not known]
        b_d = math.sqrt(sum(ad.bounds[ad.channel_names[i]].magnitude ** 2 for i in unknown))
        l_t = math.sqrt(sum(ad.bounds[ad.channel_names[i]].rate ** 2 for i in unknown))
        l_known, phi = ad.ar_constants()
        sh = self.shield
        return ar_error_bound(
            ad.n_state, sh.ar_gain, sh.dt, b_d=b_d, l_t=l_t, l_x=0.0, phi=phi, l_known=l_known
        )

    def reset(self, y: list[float], x: np.ndarray | None) -> None:
        self.ar.reset(np.asarray(x, dtype=float))
        self._last_F = None

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        xs = self._check_state(state)
        x = tuple(float(v) for v in xs)
        v_l = self._lead(y, None)
        if self._last_F is not None:
            self.ar.update(xs, self._last_F)
        dh = self.ar.dhat
        ad = self.adapter
        # The estimate of each channel's state equation; a measured channel is its output.
        d_hat = [
            float(dh[i]) if out is None else y[out]
            for i, out in zip(ad.channel_states, ad.channel_outputs, strict=True)
        ]
        return x, d_hat, v_l

    def margin(self, x: tuple[float, ...], terms: Any) -> float:
        coeff = 0.0
        for i, bd in enumerate((terms.bd0, terms.bd1)):
            if not self.adapter.measured_channels[i]:
                coeff += bd * bd
        return math.sqrt(coeff) * self.bound

    def absorb(
        self, y: list[float], u: float, x: tuple[float, ...], d_hat: list[float], terms: Any
    ) -> None:
        ad = self.adapter
        F = np.asarray(ad.model.dynamics(np.asarray(x, dtype=np.float64), u), dtype=np.float64)
        for j, i in enumerate(ad.channel_states):
            if ad.measured_channels[j]:  # a measured channel is part of the known dynamics
                F[i] += d_hat[j]
        self._last_F = F
