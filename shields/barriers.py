"""Barrier and Lyapunov functions of the two plants, written once with analytic derivatives.

Every shield method builds the same constraint from these classes; the methods differ only in
what they know about the state and the disturbance. The constraint is affine in the input:

    c(x, u, d) = a(x) u + c_psi(x) + kappa(x) + bd(x) . d  >=  margin,

where ``psi`` is the function whose time derivative carries the input and the disturbance
(``psi = h`` for the ACC's relative-degree-1 barrier, ``psi = dh/dt`` for the Segway's
high-order barrier), ``dpsi/dt = a u + c_psi + bd . d`` and ``kappa`` holds the class-K terms:

* ACC (rate ``alpha``):  ``c = dh/dt + alpha h``;  ``kappa = alpha h``.
* Segway HOCBF (rates ``alpha1``, ``alpha2``): ``psi1 = dh/dt + alpha1 h`` and
  ``c = dpsi1/dt + alpha2 psi1 = d2h/dt2 + (alpha1 + alpha2) dh/dt + alpha1 alpha2 h``;
  ``kappa = (alpha1 + alpha2) psi + alpha1 alpha2 h``.

``d`` is the vector of the plant's disturbance channels (ACC ``(d0, v_l)``; Segway
``(d1, d2)``). The DOB baseline estimates the product ``bd . d`` on ``dpsi/dt`` directly; the
other methods estimate ``d`` (or know it).

The functions take Python floats (the per-step hot path). :meth:`terms_array`-style batch use is
provided by the same formulas applied to numpy arrays, which the sampled-data bounds use.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from esor_gym.plants.acc import ACCModel
from esor_gym.plants.segway import PHI_SAFE_SQ, SegwayModel
from shields import _validation as check

__all__ = ["ACCBarrier", "ACCSpeedCLF", "SegwayHOCBF", "Terms"]


class Terms(NamedTuple):
    """The pieces of the affine constraint at one state (see the module docstring).

    Attributes:
        h: barrier value; psi: the function whose derivative carries u and d;
        a: input coefficient; c_psi: drift part of ``dpsi/dt``; kappa: class-K terms;
        bd0, bd1: coefficients of the two disturbance channels in ``dpsi/dt``.
    """

    h: float
    psi: float
    a: float
    c_psi: float
    kappa: float
    bd0: float
    bd1: float


@dataclass(frozen=True)
class ACCBarrier:
    """ACC barrier: headway ``h = D - tau_d v_f`` or the braking-distance barrier of Ames 2014.

    ``kind="headway"`` (paper): ``dh/dt = v_l - v_f - tau_d dv_f/dt``.
    ``kind="braking"``: ``h_B = D - tau_d v_f - max(v_f - v_l, 0)^2 / (2 c_d g)``: the gap must
    also cover the distance needed to shed the speed difference at deceleration ``c_d g``; its
    derivative involves the lead acceleration, which no method measures, so it is treated as a
    bounded unknown (``lead_accel_bound``) in the margin.

    Args:
        model: the nominal :class:`~esor_gym.plants.acc.ACCModel`.
        alpha: class-K rate [1/s] (linear ``beta(h) = alpha h``).
        kind: ``"headway"`` or ``"braking"``.
        c_d: braking deceleration as a fraction of g for ``"braking"`` [-].
    """

    model: ACCModel
    alpha: float = 1.0
    kind: str = "headway"
    c_d: float = 0.3
    # Plain floats for the per-step path, set in __post_init__: (tau, 1/m, f0, f1, f2, alpha)
    # and 1 / (c_d g).
    _c: tuple[float, float, float, float, float, float] = field(init=False, repr=False)
    _braking_gain: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha", check.positive("alpha", self.alpha))
        object.__setattr__(self, "c_d", check.positive("c_d", self.c_d))
        if self.kind not in ("headway", "braking"):
            raise ValueError(f"unknown ACC barrier {self.kind!r}; valid: 'headway', 'braking'")
        p = self.model.params
        # Plain floats for the per-step path (attribute chains cost more than the arithmetic).
        object.__setattr__(self, "_c", (p.tau_d, 1.0 / p.m, p.f0, p.f1, p.f2, self.alpha))
        object.__setattr__(self, "_braking_gain", 1.0 / (self.c_d * p.g))

    @property
    def tau(self) -> float:
        return self.model.params.tau_d

    def value(self, v: Any, gap: Any, v_l: Any) -> Any:
        """Barrier value [m] (floats or arrays)."""
        h = self.model.headway(v, gap)
        if self.kind == "braking":
            rel = np.maximum(v - v_l, 0.0) if isinstance(v, np.ndarray) else max(v - v_l, 0.0)
            h = h - rel * rel / (2.0 * self.c_d * self.model.params.g)
        return h

    def lead_coefficient(self, v: float, v_l: float) -> float:
        """``dh/dv_l``: multiplies the (unmeasured) lead acceleration in ``dh/dt``."""
        if self.kind == "braking" and v > v_l:
            return (v - v_l) / (self.c_d * self.model.params.g)
        return 0.0

    def terms(self, v: float, gap: float, v_l: float) -> Terms:
        """Constraint pieces at ``(v_f, D)`` with lead speed ``v_l`` (measured or estimated).

        ``dh/dt = v_l - v - s dv/dt (+ (dh/dv_l) dv_l/dt)`` with ``s = tau_d + dh_rel``,
        ``dv/dt = (-F_r(v) + u)/m + d0``; the ``v_l`` channel enters with coefficient 1.
        """
        tau, inv_m, f0, f1, f2, alpha = self._c
        s = tau
        h = self.model.headway(v, gap)
        if self.kind == "braking" and v > v_l:
            rel = v - v_l
            s += rel * self._braking_gain
            h -= 0.5 * rel * rel * self._braking_gain
        drag = f0 + (f1 + f2 * v) * v
        return Terms(h, h, -s * inv_m, -v + s * drag * inv_m, alpha * h, -s, 1.0)


@dataclass(frozen=True)
class ACCSpeedCLF:
    """Speed-tracking CLF ``V = (v_f - v_d)^2``, decay condition ``dV/dt + rate V <= delta``.

    Returns the row ``cu u + c0 + cd0 d0 <= delta`` pieces via :meth:`row`.
    """

    model: ACCModel
    rate: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate", check.positive("clf_rate", self.rate))

    def row(self, v: float) -> tuple[float, float, float]:
        """``(cu, c0, cd0)`` with ``dV/dt + rate V = cu u + c0 + cd0 d0``."""
        p = self.model.params
        e = v - p.v_d
        return 2.0 * e / p.m, -2.0 * e * self.model.drag(v) / p.m + self.rate * e * e, 2.0 * e


@dataclass(frozen=True)
class SegwayHOCBF:
    """High-order CBF of ``h = pi/10 - phi^2`` (relative degree 2), SPEC 2.2.

    ``dh/dt = -2 phi omega``, ``d2h/dt2 = -2 omega^2 - 2 phi domega/dt`` with
    ``domega/dt = f_omega + g_omega u + d2``; so ``a = -2 phi g_omega``,
    ``c_psi = -2 omega^2 - 2 phi f_omega``, ``bd = (0, -2 phi)``.

    Args:
        model: the nominal :class:`~esor_gym.plants.segway.SegwayModel`.
        alpha1, alpha2: class-K rates [1/s] of ``psi1 = dh/dt + alpha1 h`` and of the constraint.
    """

    model: SegwayModel
    alpha1: float = 5.0
    alpha2: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "alpha1", check.positive("alpha1", self.alpha1))
        object.__setattr__(self, "alpha2", check.positive("alpha2", self.alpha2))

    def fg(self, phi: Any, v: Any, w: Any) -> tuple[Any, Any, Any, Any]:
        """``(f_v, f_omega, g_v, g_omega)`` of the nominal model (floats or arrays)."""
        if isinstance(phi, np.ndarray):
            return self.model.fg_trig(np.sin(phi), np.cos(phi), v, w)
        return self.model.fg_trig(math.sin(phi), math.cos(phi), v, w)

    def terms(self, phi: Any, v: Any, w: Any) -> Terms:
        """Constraint pieces at pitch ``phi``, wheel speed ``v``, pitch rate ``w`` [SI units]."""
        return self.terms_fg(phi, w, self.fg(phi, v, w))

    def terms_fg(self, phi: Any, w: Any, fg: tuple[Any, Any, Any, Any]) -> Terms:
        """:meth:`terms` from ``fg = self.fg(phi, v, w)`` already evaluated."""
        _, f_w, _, g_w = fg
        h = PHI_SAFE_SQ - phi * phi
        psi = -2.0 * phi * w
        a1, a2 = self.alpha1, self.alpha2
        return Terms(
            h=h,
            psi=psi,
            a=-2.0 * phi * g_w,
            c_psi=-2.0 * w * w - 2.0 * phi * f_w,
            kappa=(a1 + a2) * psi + a1 * a2 * h,
            bd0=0.0 * phi,
            bd1=-2.0 * phi,
        )

    def psi1(self, phi: float, w: float) -> float:
        """``psi1 = dh/dt + alpha1 h`` (the first HOCBF function; kept >= 0)."""
        return -2.0 * phi * w + self.alpha1 * (PHI_SAFE_SQ - phi * phi)
