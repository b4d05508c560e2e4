"""Planar Segway plant of Molnar et al. 2022 (paper eq_segway1 .. eq_segway4).

Generalised coordinates ``q = (p, phi)``: wheel position [m] and pitch [rad] (0 upright, positive
leaning forward); state ``x = (p, phi, v, omega)`` with ``v = dp/dt`` [m/s], ``omega = dphi/dt``
[rad/s]; input ``u`` the motor voltage [V]. Matrix form

    D(q) q'' + H(q, q') = B u,
    D = [[m0, m L cos phi], [m L cos phi, J0]],
    H = [-m L sin(phi) omega^2 + (bt/R)(v - R omega), -m g L sin(phi) - bt (v - R omega)],
    B = [Km/R, -Km],

and the explicit control-affine form used for simulation and by the shields (eq_segway1),
``Delta = J0 m0 - (m L cos phi)^2``:

    f_v = [J0 m L sin(phi) omega^2 - (m L)^2 g sin(phi) cos(phi)
           - bt (v - R omega)(J0/R + m L cos phi)] / Delta
    f_omega = [m0 m g L sin(phi) - (m L)^2 sin(phi) cos(phi) omega^2
               + bt (v - R omega)(m0 + m L cos(phi)/R)] / Delta
    g_v = Km (J0 + m L R cos phi) / (R Delta),   g_omega = -Km (R m0 + m L cos phi) / (R Delta)

so that ``x' = (v, omega, f_v + g_v u + d1, f_omega + g_omega u + d2)``. The two forms are the same
equations (``(f_v, f_omega) = D^-1 (-H)``, ``(g_v, g_omega) = D^-1 B``); the test suite checks
them against each other. The explicit form is written once, in :meth:`SegwayModel.fg_trig`, as plain
arithmetic on ``sin phi`` and ``cos phi`` so that the same code serves floats (the single
environment's RK4, with ``math.sin``) and arrays (the vector environment's RK4 on columns and the
vectorised methods, with ``numpy.sin``): :meth:`SegwayModel.rhs_function` picks the functions.

Outputs ``y = (p, phi)``. Safety function ``h = pi/10 - phi^2`` (relative degree 2).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from esor_gym import validation as check
from esor_gym.plants._common import FloatArray, Num, as_inputs, as_states, scalar_or_array

__all__ = ["SegwayModel", "SegwayParams"]

#: Safe pitch set ``phi^2 <= PHI_SAFE_SQ`` [rad^2] of the barrier ``h = pi/10 - phi^2``.
PHI_SAFE_SQ: float = math.pi / 10.0


@dataclass(frozen=True)
class SegwayParams:
    """Physical parameters, input bound and nominal-law gains of the Segway.

    Physical values are Molnar et al. 2022 (two motors, hence the factors 2 in ``Km`` and ``bt``).

    Attributes:
        m0: total mass seen by the wheel axis (wheels + body) [kg].
        m: body (pendulum) mass [kg].
        J0: pitch inertia about the wheel axis [kg m^2].
        L: distance from the wheel axis to the body's centre of mass [m].
        R: wheel radius [m].
        Km: motor torque constant, both motors [N m/V].
        bt: motor back-EMF/viscous coefficient, both motors [N s].
        g: gravitational acceleration [m/s^2].
        u_max: motor voltage bound, ``|u| <= u_max`` [V]. The paper states none; 24 V is chosen
            because in the paper scenario the unshielded nominal law peaks at about 14 V, while a
            HOCBF-QP that knows d exactly (alpha1 = alpha2 = 5 .. 10 s^-1) needs up to about 19 V
            to hold ``|phi|`` at ``sqrt(pi/10)`` against gravity, ``d2`` and the back-EMF of the
            growing wheel speed; 15 V lets the Segway fall. 24 V leaves about 25 % headroom for a
            robust margin.
        p_d: desired wheel position of the nominal law [m].
        Kp: position gain [V/m]; Kv: speed gain [V s/m]; Kphi: pitch gain [V/rad];
        Komega: pitch-rate gain [V s/rad] (paper eq_segway2).
    """

    m0: float = 52.710  # kg
    m: float = 44.798  # kg
    J0: float = 5.108  # kg m^2
    L: float = 0.169  # m
    R: float = 0.195  # m
    Km: float = 2 * 1.262  # N m / V
    bt: float = 2 * 1.225  # N s
    g: float = 9.81  # m/s^2
    u_max: float = 24.0  # V
    p_d: float = 1.0  # m
    Kp: float = 4.0  # V/m
    Kv: float = 8.0  # V s/m
    Kphi: float = 40.0  # V/rad
    Komega: float = 10.0  # V s/rad

    def __post_init__(self) -> None:
        for name in ("m0", "m", "J0", "L", "R", "Km", "g", "u_max"):
            object.__setattr__(self, name, check.positive(name, getattr(self, name)))
        object.__setattr__(self, "bt", check.nonnegative("bt", self.bt))
        for name in ("p_d", "Kp", "Kv", "Kphi", "Komega"):
            object.__setattr__(self, name, check.finite(name, getattr(self, name)))
        # D(q) must be positive definite at every pitch, i.e. Delta > 0 even at cos(phi) = 1.
        if self.J0 * self.m0 <= (self.m * self.L) ** 2:
            raise ValueError(
                "Segway mass matrix is singular: need J0 * m0 > (m * L)**2, got "
                f"{self.J0 * self.m0!r} <= {(self.m * self.L) ** 2!r}"
            )


class SegwayModel:
    """Segway dynamics, matrix form, output map, barrier and nominal law (paper eq_segway1).

    Methods take one state of shape ``(4,)`` or a batch ``(N, 4)`` and return the matching shape
    (scalars per state become a float, or an ``(N,)`` array for a batch).
    """

    n_state: int = 4
    n_input: int = 1
    state_names: tuple[str, ...] = ("p", "phi", "v", "omega")
    output_names: tuple[str, ...] = ("p", "phi")
    #: State components the right-hand side does not read (``p``: ``dp/dt = v``), so
    #: :func:`esor_gym.integrate.rk4` forms no stage values for them (``unread=``).
    rhs_unread: tuple[int, ...] = (0,)

    def __init__(self, params: SegwayParams | None = None) -> None:
        if params is None:
            params = SegwayParams()
        if not isinstance(params, SegwayParams):
            raise TypeError(f"params must be a SegwayParams, got {type(params).__name__}")
        self.params = params
        p = params
        # Products cached as floats because the RK4 loop evaluates fg_trig four times per sub-step.
        self._mL = p.m * p.L
        self._mL2 = self._mL**2
        self._J0m0 = p.J0 * p.m0
        self._J0mL = p.J0 * self._mL
        self._mL2g = self._mL2 * p.g
        self._m0mgL = p.m0 * self._mL * p.g
        self._J0_R = p.J0 / p.R
        self._mL_R = self._mL / p.R
        self._R = p.R
        self._m0 = p.m0
        self._bt = p.bt
        self._Km_R = p.Km / p.R
        self._J0 = p.J0
        self._Rm0 = p.R * p.m0
        self._mLR = self._mL * p.R

    def __repr__(self) -> str:
        return f"SegwayModel({self.params!r})"

    # -- the equations (written once) ----------------------------------------------------------
    def fg_trig(self, s: Num, c: Num, v: Num, w: Num) -> tuple[Num, Num, Num, Num]:
        """Return ``(f_v, f_omega, g_v, g_omega)`` from ``sin phi, cos phi, v, omega``.

        Plain arithmetic: valid for floats and for arrays of equal shape.
        """
        mLc = self._mL * c
        inv_delta = 1.0 / (self._J0m0 - mLc * mLc)
        slip = self._bt * (v - self._R * w)  # bt (v - R omega) [N]
        w2 = w * w
        f_v = (self._J0mL * s * w2 - self._mL2g * s * c - slip * (self._J0_R + mLc)) * inv_delta
        f_w = (self._m0mgL * s - self._mL2 * s * c * w2 + slip * (self._m0 + self._mL_R * c)) * (
            inv_delta
        )
        g_v = self._Km_R * (self._J0 + self._mLR * c) * inv_delta
        g_w = -self._Km_R * (self._Rm0 + mLc) * inv_delta
        return f_v, f_w, g_v, g_w

    def as_control_affine(
        self,
        *,
        disturbance: tuple[Any, Any],
        v_max: float = 2.0,
        omega_max: float = 3.0,
        p_max: float = 10.0,
        alphas: tuple[float, float] = (1.0, 1.0),
        barrier: str = "pitch",
    ) -> Any:
        """This model through the public API (:class:`esor_gym.model.ControlAffineModel`):
        the same ``f`` and ``g`` (:meth:`fg_trig` on SymPy symbols), outputs ``(p, phi)``, the
        disturbances ``(d1, d2)`` on ``(v', omega')`` with the given :class:`Bound` pair, the
        voltage bound, the pitch barrier and a box with ``|phi|`` up to 0.6 rad.

        ``barrier="pitch"``: the HOCBF ``pi/10 - phi^2``. The generic model shield refuses it,
        as the built-in shield does: the HOCBF set is not control invariant under 24 V
        (``tests/test_point_mass.py``); near ``phi = 0`` its last row reads ``-2 omega^2 +
        alpha_1 alpha_2 pi/10``, which no input changes.

        ``barrier="pitch_linear"``: the same set ``|phi| <= sqrt(pi/10)`` as two HOCBFs
        ``sqrt(pi/10) -+ phi``, whose first levels bound ``|omega|`` by ``2 alpha_1
        sqrt(pi/10)`` (give ``omega_max`` above it). At ``alphas=(3, 12)``, the paper's
        ``dt = 0.01`` and the automatic ESO bandwidth (80 rad/s) the generic certificate proves it
        (with the drift a known part of the ESOs, and with it estimated at 160 rad/s), but it
        assumes ``|v| <= v_max``, which no barrier keeps: holding a
        lean against a disturbance takes acceleration, and the speed leaves the box
        (``tests/test_model_drift.py``).
        """
        import sympy as sp

        from esor_gym.model import Barrier, ControlAffineModel, Disturbance

        def fg(x: Any) -> tuple[Any, Any, Any, Any]:
            return self.fg_trig(sp.sin(x[1]), sp.cos(x[1]), x[2], x[3])

        if barrier == "pitch":
            barriers: tuple[Barrier, ...] = (
                Barrier("pitch", lambda x: PHI_SAFE_SQ - x[1] * x[1], alphas),
            )
        elif barrier == "pitch_linear":
            limit = math.sqrt(PHI_SAFE_SQ)
            barriers = (
                Barrier("pitch+", lambda x: limit - x[1], alphas),
                Barrier("pitch-", lambda x: limit + x[1], alphas),
            )
        else:
            raise ValueError(f"unknown barrier {barrier!r}; valid: 'pitch', 'pitch_linear'")
        b1, b2 = disturbance
        u = self.params.u_max
        return ControlAffineModel(
            name="Segway",
            states=("p", "phi", "v", "omega"),
            inputs=("u",),
            f=lambda x: [x[2], x[3], *fg(x)[:2]],
            g=lambda x: [[0], [0], [fg(x)[2]], [fg(x)[3]]],
            outputs=lambda x: [x[0], x[1]],
            output_names=("p", "phi"),
            relative_degrees=(2, 2),
            disturbances=(Disturbance.from_bound("d1", 2, b1), Disturbance.from_bound("d2", 3, b2)),
            input_low=(-u,),
            input_high=(u,),
            state_low=(-p_max, -0.6, -v_max, -omega_max),
            state_high=(p_max, 0.6, v_max, omega_max),
            barriers=barriers,
        )

    def rhs_function(self, batched: bool = False) -> Callable[..., tuple[Any, Any, Any, Any]]:
        """The right-hand side ``rhs(p, phi, v, omega, u, d) -> x'`` in the convention of
        :func:`esor_gym.integrate.rk4`, with ``d = (d1, d2)`` (``p`` does not enter).

        One function over :meth:`fg_trig`; ``sin`` and ``cos`` are chosen once: ``math`` for floats
        (``batched=False``, the single env; ``numpy.sin`` costs several times more on a float)
        or ``numpy`` for ``(N,)`` columns (``batched=True``, the vector env).
        """
        sin, cos = (np.sin, np.cos) if batched else (math.sin, math.cos)
        return _RightHandSide(self.fg_trig, sin, cos).rhs

    def rhs(
        self, phi: float, v: float, w: float, u: float, d1: float, d2: float
    ) -> tuple[float, float, float, float]:
        """``x'`` for one state (``p`` does not enter): :meth:`rhs_function` at ``p = 0``."""
        return self.rhs_function()(0.0, phi, v, w, u, (d1, d2))

    # -- vectorised interface ------------------------------------------------------------------
    def _fg_x(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        phi = x[..., 1]
        return self.fg_trig(np.sin(phi), np.cos(phi), x[..., 2], x[..., 3])

    def f(self, x: ArrayLike) -> FloatArray:
        """Drift ``f(x) = (v, omega, f_v, f_omega)``, shape like ``x``."""
        x = as_states(x, 4)
        f_v, f_w, _, _ = self._fg_x(x)
        return np.stack([x[..., 2], x[..., 3], f_v, f_w], axis=-1)

    def g(self, x: ArrayLike) -> FloatArray:
        """Input field ``g(x) = (0, 0, g_v, g_omega)`` [per volt], shape like ``x``."""
        x = as_states(x, 4)
        _, _, g_v, g_w = self._fg_x(x)
        out = np.zeros_like(x)
        out[..., 2] = g_v
        out[..., 3] = g_w
        return out

    def dynamics(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> FloatArray:
        """``x' = f(x) + g(x) u + d`` with ``u`` [V] and ``d = (0, 0, d1, d2)``."""
        x = as_states(x, 4)
        u_arr = as_inputs(u, x.shape[:-1])
        out = self.f(x) + self.g(x) * u_arr[..., None]
        if d is not None:
            out = out + np.broadcast_to(as_states(d, 4, "d"), x.shape)
        return out

    def mass_matrix(self, q: ArrayLike) -> FloatArray:
        """``D(q)`` [kg, kg m, kg m^2], shape ``(2, 2)`` or ``(N, 2, 2)``."""
        q = as_states(q, 2, "q")
        c = self._mL * np.cos(q[..., 1])
        out = np.empty((*q.shape[:-1], 2, 2))
        out[..., 0, 0] = self._m0
        out[..., 0, 1] = c
        out[..., 1, 0] = c
        out[..., 1, 1] = self._J0
        return out

    def bias(self, q: ArrayLike, qdot: ArrayLike) -> FloatArray:
        """``H(q, q')`` of ``D q'' + H = B u`` [N, N m], shape like ``q``."""
        q = as_states(q, 2, "q")
        qdot = as_states(qdot, 2, "qdot")
        s = np.sin(q[..., 1])
        v, w = qdot[..., 0], qdot[..., 1]
        slip = self._bt * (v - self._R * w)
        return np.stack(
            [-self._mL * s * w * w + slip / self._R, -self._mL * self.params.g * s - slip], axis=-1
        )

    @property
    def input_matrix(self) -> FloatArray:
        """``B = (Km/R, -Km)`` [N/V, N m/V] of ``D q'' + H = B u``."""
        return np.array([self._Km_R, -self.params.Km])

    def output(self, x: ArrayLike) -> FloatArray:
        """Measured outputs ``y = (p, phi)`` [m, rad], shape ``(2,)`` or ``(N, 2)``."""
        return as_states(x, 4)[..., :2].copy()

    def h(self, x: ArrayLike) -> float | FloatArray:
        """Safety function ``h = pi/10 - phi^2`` [rad^2]; safe iff ``h >= 0``."""
        x = as_states(x, 4)
        return scalar_or_array(PHI_SAFE_SQ - x[..., 1] ** 2)

    def grad_h(self, x: ArrayLike) -> FloatArray:
        """Gradient ``dh/dx = (0, -2 phi, 0, 0)``, shape like ``x``."""
        x = as_states(x, 4)
        out = np.zeros_like(x)
        out[..., 1] = -2.0 * x[..., 1]
        return out

    def hess_h(self, x: ArrayLike) -> FloatArray:
        """Hessian of ``h`` (only ``d2h/dphi2 = -2``), shape ``(4, 4)`` or ``(N, 4, 4)``."""
        x = as_states(x, 4)
        out = np.zeros((*x.shape, 4))
        out[..., 1, 1] = -2.0
        return out

    def nominal_law(self, x: ArrayLike) -> float | FloatArray:
        """Nominal tracking law ``k(x) = Kp (p - p_d) + Kv v + Kphi phi + Komega omega`` [V].

        Paper eq_segway2; not saturated (the environment clips the applied input to ``u_max``).
        """
        x = as_states(x, 4)
        p = self.params
        k = (
            p.Kp * (x[..., 0] - p.p_d)
            + p.Kv * x[..., 2]
            + p.Kphi * x[..., 1]
            + p.Komega * x[..., 3]
        )
        return scalar_or_array(k)


class _RightHandSide:
    """:meth:`SegwayModel.rhs_function`: a method of a slotted object holding the model's
    ``fg_trig`` and the chosen ``sin``, ``cos``, as fast to call as a closure (a
    ``functools.partial`` costs about 40 ns more per call, four calls per RK4 sub-step) and,
    unlike a closure, picklable with the environment."""

    __slots__ = ("cos", "fg", "sin")

    def __init__(self, fg: Callable[..., tuple[Any, Any, Any, Any]], sin: Any, cos: Any) -> None:
        self.fg, self.sin, self.cos = fg, sin, cos

    def rhs(
        self, p: Any, phi: Any, v: Any, w: Any, u: Any, d: tuple[Any, Any]
    ) -> tuple[Any, Any, Any, Any]:
        d1, d2 = d
        f_v, f_w, g_v, g_w = self.fg(self.sin(phi), self.cos(phi), v, w)
        return v, w, f_v + g_v * u + d1, f_w + g_w * u + d2
