"""Adaptive cruise control plant (paper eq_38, eq_40, eq_41).

State ``x = (v_f, D)``: ego speed [m/s] and gap to the lead car [m]. Control-affine form

    x' = f(x) + g(x) u + d(t),   f(x) = (-F_r(v_f)/m, -v_f),   g(x) = (1/m, 0),   d = (d0, v_l),

with the rolling/aerodynamic resistance ``F_r(v) = f0 + f1 v + f2 v^2`` [N], the input ``u`` a
wheel force [N], ``d0`` an unknown acceleration [m/s^2] and ``v_l`` the lead car's speed [m/s]
(unknown to the ego car unless measured). Outputs ``y = (v_f, D)``. Safety function
``h(x) = D - tau_d v_f`` (relative degree 1).

This module is the single source of the equations: :func:`ACCModel._fg` is the only place where
``f`` and ``g`` are written; it is plain arithmetic and serves floats (the single environment's
RK4, :meth:`ACCModel.rhs_function`) and arrays (the vector environment's RK4 on columns, every
vectorised method) alike.

The model is the paper's: it has no reverse-gear or standstill logic, so ``v_f`` may become negative
under sustained braking (``F_r`` is then evaluated as written).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike

from esor_gym import validation as check
from esor_gym.disturbances import Bound
from esor_gym.plants._common import FloatArray, Num, as_inputs, as_states, scalar_or_array

__all__ = [
    "SPEED_LIMIT",
    "ACCModel",
    "ACCParams",
    "certified_gap",
    "guaranteed_braking",
    "stopping_form",
]

#: Speed box ``|v_f| <= SPEED_LIMIT`` [m/s] over which the certified shield's bounds are taken
#: (its speed-cap rows keep the car inside; 144 km/h, well above ``v_d``).
SPEED_LIMIT = 40.0
#: The speed difference [m/s] over which the model API's relative stopping barrier smooths
#: ``max(v_f - v_l, 0)^2`` (``ACCModel.as_control_affine(barrier="stopping")``): behind the
#: paper's constant lead with its ``d0``, 4 m/s leaves 0.09 % of the box unproven at 10 ms
#: and 6 m/s none at 10 and 20 ms. It costs at most ``eps^2 / (4 (b_f - b_l))`` of gap.
RELATIVE_SMOOTHING = 6.0


@dataclass(frozen=True)
class ACCParams:
    """Physical parameters of the ACC plant (Ames et al. 2014, Table 1; Zhao et al. 2020).

    Attributes:
        m: vehicle mass [kg].
        g: gravitational acceleration [m/s^2].
        f0: constant rolling resistance [N].
        f1: linear resistance coefficient [N s/m].
        f2: quadratic (aerodynamic) resistance coefficient [N s^2/m^2].
        v_d: desired cruise speed [m/s].
        tau_d: desired time headway [s]; the barrier is ``D - tau_d v_f``.
        u_max_g: input bound as a fraction of the weight [-]; ``|u| <= u_max_g m g`` [N].
    """

    m: float = 1650.0  # kg
    g: float = 9.81  # m/s^2
    f0: float = 0.1  # N
    f1: float = 5.0  # N s/m
    f2: float = 0.25  # N s^2/m^2
    v_d: float = 24.0  # m/s
    tau_d: float = 1.8  # s
    u_max_g: float = 0.3  # fraction of m g

    def __post_init__(self) -> None:
        for name in ("m", "g", "v_d", "tau_d", "u_max_g"):
            object.__setattr__(self, name, check.positive(name, getattr(self, name)))
        for name in ("f0", "f1", "f2"):
            object.__setattr__(self, name, check.nonnegative(name, getattr(self, name)))

    @property
    def u_max(self) -> float:
        """Input bound ``u_max_g m g`` [N]."""
        return self.u_max_g * self.m * self.g


class ACCModel:
    """ACC dynamics, output map and barrier for one parameter set (paper eq_38).

    Methods take one state of shape ``(2,)`` or a batch ``(N, 2)`` and return the matching shape
    (scalars per state become a float, or an ``(N,)`` array for a batch).
    """

    n_state: int = 2
    n_input: int = 1
    state_names: tuple[str, ...] = ("v_f", "D")
    output_names: tuple[str, ...] = ("v_f", "D")
    #: State components the right-hand side does not read (``D``: ``dD/dt = v_l - v_f``), so
    #: :func:`esor_gym.integrate.rk4` forms no stage values for them (``unread=``).
    rhs_unread: tuple[int, ...] = (1,)

    def __init__(self, params: ACCParams | None = None) -> None:
        if params is None:
            params = ACCParams()
        if not isinstance(params, ACCParams):
            raise TypeError(f"params must be an ACCParams, got {type(params).__name__}")
        self.params = params
        # Cached as plain floats: the environment's RK4 loop reads them every stage.
        self._inv_m = 1.0 / params.m
        self._f0, self._f1, self._f2 = params.f0, params.f1, params.f2
        self._tau = params.tau_d

    def __repr__(self) -> str:
        return f"ACCModel({self.params!r})"

    # -- the equations (written once) ----------------------------------------------------------
    @overload
    def drag(self, v: float) -> float: ...

    @overload
    def drag(self, v: FloatArray) -> FloatArray: ...

    def drag(self, v: ArrayLike) -> float | FloatArray:
        """Resistance force ``F_r(v) = f0 + f1 v + f2 v^2`` [N] for speed(s) ``v`` [m/s]."""
        if isinstance(v, float):
            return self._f0 + (self._f1 + self._f2 * v) * v
        v = np.asarray(v, dtype=np.float64)
        return scalar_or_array(self._f0 + (self._f1 + self._f2 * v) * v)

    def _fg(self, v_f: Num) -> tuple[Num, Num, float]:
        """Return ``(f_v, f_D, g_v)`` (``g_D = 0``); plain arithmetic, floats or arrays."""
        drag = self._f0 + (self._f1 + self._f2 * v_f) * v_f
        return -drag * self._inv_m, -v_f, self._inv_m

    def as_control_affine(
        self,
        *,
        disturbance: tuple[Any, Any],
        gap_max: float = 1000.0,
        v_max: float = SPEED_LIMIT,
        alpha: float | tuple[float, float] | None = None,
        barrier: str = "headway",
        lead_speed_measured: bool = False,
    ) -> Any:
        """This model through the public API (:class:`esor_gym.model.ControlAffineModel`):
        the same ``f`` and ``g`` (:meth:`_fg` on SymPy symbols), outputs ``(v_f, D)``, the
        disturbances ``d0`` on ``v_f'`` and the lead speed ``v_l`` on ``D'`` (the gap is an
        unactuated channel: its ESO estimates ``v_l``) with the given :class:`Bound` pair, the
        force bound, a barrier at rate ``alpha`` (default 0.25 /s; for ``"stopping"`` a pair
        ``(headway, stopping)``, default ``(0.5, 0.3)``: the headway row needs ``alpha >= 1 /
        (2 tau_d)`` where the lead has stopped, and the stopping barrier's row carries ``alpha
        |grad h| e_x`` of estimation margin, where its speed slope ``tau_d + v_f / b_f`` is
        large; one number sets both) and the
        box ``0 <= v_f <= v_max``,
        ``0 <= D <= gap_max``. The default gap bound covers the suite's episodes (starts up to
        254 m, and a 20 s episode behind a lead of up to 20 m/s); the shield flags a gap beyond
        it (``info["shield"]["outside_box"]``).

        ``barrier="headway"``: the paper's ``D - tau_d v_f``. The generic model shield refuses
        it, as the built-in shield refuses the headway barrier: once the lead may brake, no
        input keeps it where the ego car is much faster than the lead
        (``tests/test_point_mass.py``).

        ``barrier="wall"``: ``D - tau_d v_f - v_f^2 / (2 b_f)``, the headway plus the ego car's
        own stopping distance at the deceleration ``b_f`` full braking guarantees against the
        declared ``d0`` (:func:`guaranteed_braking`). Under full braking ``dh/dt >= v_l + tau_d
        b_f > 0`` for any lead (``v_l >= 0``): it treats the lead as a wall that may stop at
        once, so it needs no bound on the lead's braking and the generic certificate can prove
        it for every lead profile of the suite, at the price of a gap of the ego car's whole
        stopping distance. It keeps ``D - tau_d v_f >= 0``.

        ``barrier="stopping"``: the lead-aware stopping-distance barrier of the certified
        built-in shield (:func:`certified_gap`, ``"rss"`` form), as the two barriers ``D - tau_d
        v_f >= 0`` and ``D - tau_d v_f - v_f^2 / (2 b_f) + v_l^2 / (2 b_L) >= 0`` with ``b_L =
        max(b_l, b_f)`` and the lead's braking ``b_l`` (the lead bound's ``rate``). This
        barrier reads the lead speed, which the model above has as a disturbance; the model
        returned here makes it a third state ``(v_f, D, v_l)`` driven by the lead's
        acceleration, a disturbance ``a_l`` with ``|a_l| <= b_l`` and ``|a_l'| <=`` the lead
        bound's ``rate2`` (which must be declared). The gap becomes a relative-degree-2 output:
        its ESO estimates ``D`` and ``v_l - v_f``, and its total disturbance ``a_l - v_f'``.
        The model's state is then not the environment's ``(v_f, D)``; the ``esor`` method needs
        only the outputs, privileged methods a ``true_state`` map to the three states.
        Certified through the generic certificate at ``dt = 0.01`` for the suite's stop-and-go
        and random leads from the env's own starts with full braking as the shield's
        ``backup_input`` (it keeps the stopping set by itself, wherever the rows cannot be met
        over the ESOs' start-up transient of 0.25 and 0.17 s), or with ``start_at_rest=True``
        (the chain at rest: ``v_f(0) = v_l(0)``, which the env's ``initial_state`` must make
        true); refused with neither (the ESO's start-up error on ``v_l`` is the whole box;
        ``tests/test_point_mass.py``).

        Where the lead brakes at most half as hard as the ego car (``b_l <= b_f / 2``, a
        constant lead declared with a range; :func:`stopping_form` picks the form as the
        built-in shield does), the barrier is the ``"relative"`` form, smoothed: ``D - tau_d v_f
        - s(v_f - v_l) / (2 (b_f - b_l))`` with ``s(w) = ((w + r) / 2)^2``, ``r = sqrt(w^2 +
        eps^2)``, ``eps =`` :data:`RELATIVE_SMOOTHING`: ``s >= max(w, 0)^2`` (at most ``eps^2 /
        2`` more), and ``s'(w) = (w + r)^2 / (2 r) >= 0`` with ``s'(w) / 2 - w = (r - w)^2 / (4
        r) >= 0``, so under full braking (``a_f <= -b_f``, ``a_l >= -b_l``) ``dh/dt >= v_l - v_f
        + tau_d b_f + s'(w) / 2 >= tau_d b_f``: full braking keeps it, as it keeps the exact
        form, whose ``max`` has no second derivative at ``v_f = v_l`` for the sampled-data
        bound. One barrier: it lies below the headway.

        ``lead_speed_measured=True`` (``barrier="stopping"`` only, where the lead speed is a
        state): the outputs are ``(v_f, D, v_l)``, each of relative degree 1. The gap's chain
        is then truncated at its first level (:class:`~esor_gym.model.ControlAffineModel`'s
        ``relative_degrees``): its ESO filters the gap and estimates ``v_l - v_f`` as its total
        disturbance, while the lead speed's own ESO estimates ``v_l`` and ``a_l`` from the
        measurement.
        """
        from esor_gym.model import Barrier, ControlAffineModel, Disturbance

        b0, bl = disturbance
        u = self.params.u_max
        if barrier == "stopping":
            given: Any = (0.5, 0.3) if alpha is None else alpha
            if isinstance(given, numbers.Real):
                given = (given, given)
            if not isinstance(given, tuple | list) or len(given) != 2:
                raise ValueError(
                    f"alpha must be one rate or a pair (headway, stopping), got {alpha!r}"
                )
            rates = (float(given[0]), float(given[1]))
            return self._lead_state_model(b0, bl, gap_max, v_max, rates, bool(lead_speed_measured))
        if alpha is not None and not isinstance(alpha, numbers.Real):
            raise ValueError(f"alpha must be one rate for barrier={barrier!r}, got {alpha!r}")
        if lead_speed_measured:
            raise ValueError(
                f"lead_speed_measured=True needs barrier='stopping' (the lead speed is a state "
                f"there); with barrier={barrier!r} it is a disturbance of the gap"
            )
        alpha = 0.25 if alpha is None else alpha
        if barrier == "headway":
            h = Barrier("headway", lambda x: self.headway(x[0], x[1]), (alpha,))
        elif barrier == "wall":
            b_f = self._stopping_braking(b0, v_max, barrier)
            h = Barrier(
                "wall",
                lambda x: self.headway(x[0], x[1]) - x[0] * x[0] / (2.0 * b_f),
                (alpha,),
            )
        else:
            raise ValueError(f"unknown barrier {barrier!r}; valid: 'headway', 'wall', 'stopping'")
        return ControlAffineModel(
            name="ACC",
            states=("v_f", "D"),
            inputs=("u",),
            f=lambda x: list(self._fg(x[0])[:2]),
            g=lambda x: [[self._fg(x[0])[2]], [0]],
            outputs=lambda x: [x[0], x[1]],
            output_names=("v_f", "D"),
            relative_degrees=(1, 1),
            disturbances=(
                Disturbance.from_bound("d0", 0, b0),
                Disturbance.from_bound("v_l", 1, bl),
            ),
            input_low=(-u,),
            input_high=(u,),
            state_low=(0.0, 0.0),
            state_high=(v_max, gap_max),
            barriers=(h,),
        )

    def _stopping_braking(self, b0: Any, v_max: float, barrier: str) -> float:
        """The deceleration ``b_f`` full braking guarantees against the declared ``d0``
        (:func:`guaranteed_braking`), which a stopping-distance barrier needs > 0."""
        b_f = guaranteed_braking(self.params, float(b0.high), v_max)
        if not b_f > 0.0:
            raise ValueError(
                f"barrier={barrier!r} needs braking that beats the declared d0 (b_f = "
                f"{b_f:.4g} m/s^2 <= 0): no input stops the car; lower d0's upper bound"
            )
        return b_f

    def _lead_state_model(
        self,
        b0: Any,
        bl: Any,
        gap_max: float,
        v_max: float,
        alpha: tuple[float, float],
        measured: bool,
    ) -> Any:
        """The three-state model of ``as_control_affine(barrier="stopping")``."""
        import sympy as sp

        from esor_gym.model import Barrier, ControlAffineModel, Disturbance

        b_f = self._stopping_braking(b0, v_max, "stopping")
        if not float(bl.low) < float(bl.high):
            raise ValueError(
                f"barrier='stopping' makes the lead speed a state, whose declared range "
                f"[{bl.low:g}, {bl.high:g}] is a single speed here (a constant lead): use "
                "barrier='headway' or 'wall', or declare a range (ACCEnv.control_affine_model's "
                "lead_spread)"
            )
        b_l, jerk = float(bl.rate), float(bl.rate2)
        if not math.isfinite(jerk):
            raise ValueError(
                "barrier='stopping' makes the lead speed a state driven by the lead's "
                "acceleration, whose rate the ESO and the sampled-data bound need: declare "
                "the lead bound's rate2 (|d^2 v_l/dt^2|)"
            )
        u = self.params.u_max
        if stopping_form(b_f, b_l) == "relative":
            # max(w, 0)^2 smoothed from above: ((w + sqrt(w^2 + eps^2)) / 2)^2 (see the
            # docstring of as_control_affine for why full braking keeps it)
            eps2, k = RELATIVE_SMOOTHING**2, 1.0 / (2.0 * (b_f - b_l))
            stopping = Barrier(
                "stopping",
                lambda x: (
                    self.headway(x[0], x[1])
                    - k * ((x[0] - x[2]) + sp.sqrt((x[0] - x[2]) ** 2 + eps2)) ** 2 / 4
                ),
                (alpha[1],),
            )
            barriers: tuple[Any, ...] = (stopping,)
        else:
            b_L = max(b_l, b_f)
            barriers = (
                Barrier("headway", lambda x: self.headway(x[0], x[1]), (alpha[0],)),
                Barrier(
                    "stopping",
                    lambda x: (
                        self.headway(x[0], x[1])
                        - x[0] * x[0] / (2.0 * b_f)
                        + x[2] * x[2] / (2.0 * b_L)
                    ),
                    (alpha[1],),
                ),
            )
        return ControlAffineModel(
            name="ACC",
            states=("v_f", "D", "v_l"),
            inputs=("u",),
            f=lambda x: [self._fg(x[0])[0], self._fg(x[0])[1] + x[2], 0],
            g=lambda x: [[self._fg(x[0])[2]], [0], [0]],
            outputs=(lambda x: [x[0], x[1], x[2]]) if measured else (lambda x: [x[0], x[1]]),
            output_names=("v_f", "D", "v_l") if measured else ("v_f", "D"),
            relative_degrees=(1, 1, 1) if measured else (1, 2),
            disturbances=(
                Disturbance.from_bound("d0", 0, b0),
                Disturbance("a_l", 2, b_l, jerk),
            ),
            input_low=(-u,),
            input_high=(u,),
            state_low=(0.0, 0.0, max(0.0, float(bl.low))),
            state_high=(v_max, gap_max, float(bl.high)),
            barriers=barriers,
        )

    def rhs_function(self, batched: bool = False) -> Callable[..., tuple[Any, Any]]:
        """The right-hand side ``rhs(v_f, D, u, d) -> (dv_f/dt, dD/dt)`` [m/s^2, m/s] in the
        convention of :func:`esor_gym.integrate.rk4`, with ``d = (d0, v_l)``.

        Plain arithmetic, so the same function serves floats (``batched=False``, the single
        env) and ``(N,)`` columns (``batched=True``, the vector env); ``D`` does not enter.
        """
        return _RightHandSide(self._fg).rhs

    def rhs(self, v_f: float, u: float, d0: float, v_l: float) -> tuple[float, float]:
        """``(dv_f/dt, dD/dt)`` [m/s^2, m/s] for one state (``D`` does not enter):
        :meth:`rhs_function` evaluated at ``D = 0``."""
        return self.rhs_function()(v_f, 0.0, u, (d0, v_l))

    # -- vectorised interface ------------------------------------------------------------------
    def f(self, x: ArrayLike) -> FloatArray:
        """Drift ``f(x) = (-F_r(v_f)/m, -v_f)`` [m/s^2, m/s], shape like ``x``."""
        x = as_states(x, 2)
        f_v, f_d, _ = self._fg(x[..., 0])
        return np.stack([f_v, f_d], axis=-1)

    def g(self, x: ArrayLike) -> FloatArray:
        """Input vector field ``g(x) = (1/m, 0)`` [1/kg, 0], shape like ``x``."""
        x = as_states(x, 2)
        _, _, g_v = self._fg(x[..., 0])
        out = np.zeros_like(x)
        out[..., 0] = g_v
        return out

    def dynamics(self, x: ArrayLike, u: ArrayLike, d: ArrayLike | None = None) -> FloatArray:
        """``x' = f(x) + g(x) u + d`` with ``u`` [N] and ``d = (d0, v_l)`` [m/s^2, m/s]."""
        x = as_states(x, 2)
        u_arr = as_inputs(u, x.shape[:-1])
        out = self.f(x) + self.g(x) * u_arr[..., None]
        if d is not None:
            out = out + np.broadcast_to(as_states(d, 2, "d"), x.shape)
        return out

    def output(self, x: ArrayLike) -> FloatArray:
        """Measured outputs ``y = (v_f, D)`` [m/s, m], shape like ``x``."""
        return as_states(x, 2).copy()

    def headway(self, v_f: Any, gap: Any) -> Any:
        """The headway barrier ``D - tau_d v_f`` [m], written once: plain arithmetic, so floats,
        arrays and SymPy symbols all work (the env, the shields' barrier, the model API)."""
        return gap - self._tau * v_f

    def h(self, x: ArrayLike) -> float | FloatArray:
        """Safety function ``h(x) = D - tau_d v_f`` [m]; safe iff ``h >= 0``."""
        x = as_states(x, 2)
        return scalar_or_array(self.headway(x[..., 0], x[..., 1]))

    def grad_h(self, x: ArrayLike) -> FloatArray:
        """Gradient ``dh/dx = (-tau_d, 1)`` [s, 1], shape like ``x``."""
        x = as_states(x, 2)
        out = np.empty_like(x)
        out[..., 0] = -self._tau
        out[..., 1] = 1.0
        return out

    def hess_h(self, x: ArrayLike) -> FloatArray:
        """Hessian of ``h`` (zero: ``h`` is linear), shape ``(2, 2)`` or ``(N, 2, 2)``."""
        x = as_states(x, 2)
        return np.zeros((*x.shape, 2))


class _RightHandSide:
    """:meth:`ACCModel.rhs_function`: a method of a slotted object holding the model's ``_fg``,
    as fast to call as a closure (a ``functools.partial`` costs about 40 ns more per call, four
    calls per RK4 sub-step) and, unlike a closure, picklable with the environment."""

    __slots__ = ("fg",)

    def __init__(self, fg: Callable[[Any], tuple[Any, Any, float]]) -> None:
        self.fg = fg

    def rhs(self, v_f: Any, gap: Any, u: Any, d: tuple[Any, Any]) -> tuple[Any, Any]:
        d0, v_l = d
        f_v, f_d, g_v = self.fg(v_f)
        return f_v + g_v * u + d0, f_d + v_l


# -- worst-case stopping distance (the certified barrier's gap, SPEC section 7) ------------------
def guaranteed_braking(params: ACCParams, d0_high: float, v_max: float = SPEED_LIMIT) -> float:
    """``b_f``: the deceleration full braking guarantees against the worst forward ``d0`` [m/s^2].

    ``dv_f/dt = (-F_r(v_f) + u)/m + d0 <= -(u_max + min F_r)/m + max d0`` at ``u = -u_max``,
    with ``min F_r`` over ``|v_f| <= v_max`` (``F_r >= f0 >= 0`` for ``v_f >= 0``: drag only
    helps; it is slightly negative for reversing speeds, the model having no standstill logic).
    Paper scenario: ``0.3 g - 0.2 g = 0.981 m/s^2``. Not positive means no certificate exists.
    """
    p = params
    v_star = min(max(-p.f1 / (2.0 * p.f2), -v_max), v_max) if p.f2 > 0.0 else -v_max
    f_min = min(
        p.f0 + (p.f1 + p.f2 * v) * v for v in (v_star, -v_max, v_max)
    )  # F_r is convex: its minimum over the box is at the vertex or an end
    return (p.u_max + min(f_min, 0.0)) / p.m - d0_high


def drag_mismatch(
    nominal: ACCParams, true: ACCParams, d0_max: float, v_max: float = SPEED_LIMIT
) -> Bound | None:
    """The declared bound of the speed channel's drag mismatch ``(F_nominal(v) - F_true(v)) /
    m`` over ``|v_f| <= v_max`` (``None`` where the drag coefficients agree), with its rate
    ``|dF/dv| |dv_f/dt| / m`` (``|dv_f/dt|`` of the true plant over the box, ``d0`` up to
    ``d0_max``). Only drag may differ for this to be the whole mismatch: raises ``ValueError``
    naming any other parameter that differs (one that scales the input puts ``(g - g_nominal)
    u`` into the total disturbance, whose rate the input's jumps leave unbounded).
    """
    others = [
        f.name
        for f in dataclasses.fields(nominal)
        if f.name not in ("f0", "f1", "f2") and getattr(nominal, f.name) != getattr(true, f.name)
    ]
    if others:
        raise ValueError(
            f"true parameters differ from the nominal ones ({', '.join(others)}): only a drag "
            "mismatch is a bounded disturbance of the speed channel (a parameter that scales "
            "the input puts (g - g_nominal) u into it); use nominal_params=params"
        )
    df0, df1, df2 = true.f0 - nominal.f0, true.f1 - nominal.f1, true.f2 - nominal.f2
    if df0 == df1 == df2 == 0.0:
        return None
    # |dF| is a quadratic in v: its maximum over the box is at an end or the vertex.
    cands = [-v_max, v_max]
    if df2 != 0.0:
        cands.append(min(max(-df1 / (2.0 * df2), -v_max), v_max))
    mag = max(abs(df0 + (df1 + df2 * v) * v) for v in cands) / nominal.m
    slope = max(abs(df1 + 2.0 * df2 * v) for v in (-v_max, v_max)) / nominal.m
    # |dv/dt| of the true plant over the box (its drag is convex: largest at an end).
    drag_max = max(abs(true.f0 + (true.f1 + true.f2 * v) * v) for v in (-v_max, v_max))
    accel = (nominal.u_max + drag_max) / nominal.m + d0_max
    return Bound(mag, slope * accel)


def stopping_form(b_f: float, b_l: float) -> str:
    """Which worst-case gap the certified barrier uses: ``"relative"`` or ``"rss"``.

    Both are invariant under full braking (see :func:`certified_gap`); the relative-speed form
    is the smaller requirement when the lead brakes much less than the ego car can
    (``b_l <= b_f / 2``), the RSS form otherwise (it stays finite as ``b_l -> b_f``).
    """
    return "relative" if b_l <= 0.5 * b_f else "rss"


def certified_gap(
    v_f: Any, v_l: Any, *, tau: float, b_f: float, b_l: float, form: str | None = None
) -> Any:
    """Smallest gap [m] of the certified ACC barrier ``h_c = D - certified_gap(v_f, v_l)``.

    With guaranteed ego braking ``b_f`` and lead braking at most ``b_l`` (both > 0 except
    ``b_l = 0`` for a constant lead), ``v_l >= 0``:

    * ``"rss"`` (Shalev-Shwartz et al. 2017): ``tau v + max(0, v+^2/(2 b_f) - v_l^2/(2 b_L))``
      with ``b_L = max(b_l, b_f)`` and ``v+ = max(v, 0)``: the headway plus the distance the ego
      car still covers after the lead has stopped, both braking fully. ``h_c`` is the minimum of
      ``h1 = D - tau v`` and ``h2 = D - tau v - v+^2/(2 b_f) + v_l^2/(2 b_L)``.
    * ``"relative"`` (Ames et al. 2014 with the lead's braking): ``tau v + max(v - v_l, 0)^2 /
      (2 (b_f - b_l))`` for ``b_l < b_f``: the distance lost while the speed difference is shed at
      the relative deceleration ``b_f - b_l``.

    Invariance under full braking (``a_f <= -b_f`` while ``v > 0``, ``a_l >= -b_l``): for ``h2``,
    ``dh2/dt = v_l - v - (tau + v/b_f) a_f + v_l a_l / b_L >= v_l - v + tau b_f + v - v_l
    = tau b_f``; for the relative form, where ``v > v_l``, ``dh/dt >= v_l - v + tau b_f
    + (v - v_l)(b_f - b_l)/(b_f - b_l) = tau b_f``, and where ``v <= v_l`` it is ``>= tau b_f``
    too. Hence ``h_c`` never decreases under full braking, and ``h_c <= D - tau v``: the certified
    set lies inside the task's headway set. Floats or arrays.
    """
    if form is None:
        form = stopping_form(b_f, b_l)
    if isinstance(v_f, np.ndarray) or isinstance(v_l, np.ndarray):
        if form == "rss":
            vp = np.maximum(v_f, 0.0)
            extra = np.maximum(vp * vp / (2.0 * b_f) - v_l * v_l / (2.0 * max(b_l, b_f)), 0.0)
        else:
            w = np.maximum(v_f - v_l, 0.0)
            extra = w * w / (2.0 * (b_f - b_l))
        return tau * v_f + extra
    if form == "rss":
        vp = max(v_f, 0.0)
        extra = max(vp * vp / (2.0 * b_f) - v_l * v_l / (2.0 * max(b_l, b_f)), 0.0)
    else:
        w = max(v_f - v_l, 0.0)
        extra = w * w / (2.0 * (b_f - b_l))
    return tau * v_f + extra
