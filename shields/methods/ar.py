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
from shields.plants import ACCAdapter, SegwayAdapter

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
        unknown = [i for i in (0, 1) if not ad.measured_channels[i]]
        b_d = math.sqrt(sum(ad.bounds[ad.channel_names[i]].magnitude ** 2 for i in unknown))
        l_t = math.sqrt(sum(ad.bounds[ad.channel_names[i]].rate ** 2 for i in unknown))
        if isinstance(ad, ACCAdapter):
            # F = (-F_r(v)/m + u/m, -v [+ v_l]): Lipschitz in x about 1 (the -v of the gap row).
            l_known = 1.0 + (ad.model.params.f1 + 2 * ad.model.params.f2 * ad.v_max) / (
                ad.model.params.m
            )
            phi = math.hypot(ad.rate_bound, ad.v_max + ad.bounds["v_l"].magnitude)
        else:
            l_known, phi = self._segway_lipschitz()
        sh = self.shield
        return ar_error_bound(
            ad.n_state, sh.ar_gain, sh.dt, b_d=b_d, l_t=l_t, l_x=0.0, phi=phi, l_known=l_known
        )

    def _segway_lipschitz(self) -> tuple[float, float]:
        """Numerical Lipschitz constant of f + g u over the Segway box, and phi = max ||x'||."""
        ad = self.adapter
        assert isinstance(ad, SegwayAdapter)
        rng = np.random.default_rng(1)
        N = 20000
        x = np.column_stack(
            [
                np.zeros(N),
                rng.uniform(-ad.phi_max, ad.phi_max, N),
                rng.uniform(-ad.v_max, ad.v_max, N),
                rng.uniform(-ad.omega_max, ad.omega_max, N),
            ]
        )
        u = rng.uniform(-ad.u_max, ad.u_max, N)
        model = ad.model
        eps = 1e-6
        J = np.empty((N, 4, 4))
        for j in range(4):
            dx = np.zeros(4)
            dx[j] = eps
            J[:, :, j] = (model.dynamics(x + dx, u) - model.dynamics(x - dx, u)) / (2 * eps)
        lip = float(np.max(np.linalg.norm(J, ord=2, axis=(1, 2))))
        b = ad.bounds
        dmax = np.array([0, 0, b["d1"].magnitude, b["d2"].magnitude])
        phi = float(np.max(np.linalg.norm(model.dynamics(x, u) + dmax, axis=1)))
        return 1.2 * lip, 1.2 * phi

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
        if isinstance(ad, ACCAdapter):
            d_hat = [float(dh[0]), v_l if ad.measured_channels[1] else float(dh[1])]
        else:
            d_hat = [float(dh[2]), float(dh[3])]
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
        F = np.asarray(ad.model.dynamics(np.asarray(x, dtype=float), u), dtype=float)
        if isinstance(ad, ACCAdapter) and ad.measured_channels[1]:
            F[1] += d_hat[1]
        self._last_F = F
