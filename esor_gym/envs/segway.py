"""Segway environment ``esor_gym/Segway-v0`` (paper eq_segway1)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from esor_gym import disturbances as dist
from esor_gym.disturbances import Bound, DisturbanceFamily
from esor_gym.envs._base import DEFAULT_DT, EPISODE_SECONDS, ObsType, PlantEnv, signal_pair
from esor_gym.envs._raster import Canvas
from esor_gym.plants.segway import PHI_SAFE_SQ, SegwayModel, SegwayParams

__all__ = ["SegwayEnv"]

#: Named ``(d1, d2)`` scenarios (``disturbance=``).
D_SCENARIOS: dict[str, Any] = {
    "paper": dist.paper_segway_disturbances,
    "random": dist.random_segway_disturbances,
    "none": lambda: dist.FixedPair(dist.zero_disturbance(), dist.zero_disturbance(), 0.0),
}
#: Pitch at which the Segway has fallen [rad].
FALL_PITCH = 0.5 * math.pi

_SKY = (235, 242, 250)
_GROUND = (120, 100, 80)
_TICK = (250, 250, 250)
_WHEEL = (40, 40, 45)
_BODY = (40, 110, 220)
_BODY_UNSAFE = (230, 40, 40)
_LIMIT = (240, 150, 30)
_TARGET = (40, 170, 80)


#: The fields of :class:`SegwayParams` the dynamics read (the others are design constants).
PHYSICAL_PARAMS = ("m0", "m", "J0", "L", "R", "Km", "bt", "g")


class SegwayEnv(PlantEnv):
    """
    ## Description

    Planar Segway of Molnar et al. (2022) with motor-voltage input, as in the ESOR-QP paper
    (eq_segway1). State `x = (p, phi, v, omega)`: wheel position, pitch (0 upright, positive
    leaning forward), and their rates. In control-affine form

        x' = (v, omega, f_v(x) + g_v(phi) u + d1(t), f_omega(x) + g_omega(phi) u + d2(t))

    with `d = (0, 0, d1, d2)`, paper `d1 = 2 sin(2 pi t/10)`, `d2 = 2 cos(2 pi t/10)` (see
    `esor_gym.plants.segway` for `f` and `g`). The safety function is `h = pi/10 - phi^2` (keep
    `|phi| <= sqrt(pi/10) = 0.56 rad`, relative degree 2). Only `p` and `phi` are observed. The
    task is to drive the wheel to `p_d = 1 m`; the paper's nominal law
    `k(x) = Kp (p - p_d) + Kv v + Kphi phi + Komega omega` (`env.model.nominal_law`) needs the
    full state and, unshielded, leaves the safe set under the paper disturbances.

    ## Action Space

    `ndarray` of shape `(1,)`, float32 in `[-1, 1]`: the motor voltage as a fraction of `u_max`,
    `u = action * u_max` [V], `u_max = 24 V` by default (see `SegwayParams`). Out-of-range actions
    are clipped; a non-finite or wrongly shaped action raises `ValueError`.

    | Num | Action        | Min | Max | Unit        |
    |-----|---------------|-----|-----|-------------|
    | 0   | motor voltage | -1  | 1   | `u_max` (V) |

    ## Observation Space

    `ndarray` of shape `(2,)`, float32, the measured outputs plus optional Gaussian noise of
    standard deviation `noise_std` truncated at `+-noise_bound` (default `3 noise_std`):

    | Num | Observation           | Min  | Max | Unit |
    |-----|-----------------------|------|-----|------|
    | 0   | wheel position `p`    | -1e6 | 1e6 | m    |
    | 1   | pitch angle `phi`     | -1e6 | 1e6 | rad  |

    ## Rewards

    With `e = ((p - p_d)/1 m)^2 + (phi/1 rad)^2` at the true state after the step,
    `r = -e/(1 + e) - effort_weight * action^2`, minus `termination_penalty` on the step that
    ends in a fall. The tracking term is quadratic near the goal and bounded by 1, so with the
    defaults (`effort_weight = 0.01`, `termination_penalty = 2000`) falling never pays within a
    default episode. Safety is not in the reward: `info["cost"]` is 1.0 on every step with
    `h(x) < 0`.

    ## Starting State

    `x = 0`, at rest (override with `initial_state=` or `reset(options={"initial_state": x0})`;
    the shields' start-up bound assumes a start at rest, since the outputs do not show the
    initial speeds). At reset the disturbance signals are drawn with `np_random` (`"paper"` is
    deterministic; `"random"` is the paper's turning vector with random length in [0, 2],
    period in [10, 30] s and phase).

    ## Episode End

    1. Termination: fall, `|phi| >= pi/2`.
    2. Truncation: after `max_episode_seconds` (default 20 s, i.e. `max_episode_steps = 2000` at
       `dt = 0.01` and 400 at `dt = 0.05`); `None`: never. `gym.make(..., max_episode_steps=N)`
       adds gymnasium's step-count `TimeLimit` on top.

    ## Info

    `info` is for evaluation only, all at time `info["t"]`: `state` (true `(p, phi, v, omega)`,
    float64 copy), `disturbance` (true `(0, 0, d1, d2)`), `h` (true barrier value, rad^2), `cost`
    (1.0 if `h < 0` else 0.0), `t` (s), `u` (voltage applied over the last step, V; 0 at reset).

    ## Arguments

    | Parameter             | Type                  | Default   | Description                  |
    |-----------------------|-----------------------|-----------|------------------------------|
    | `dt`                  | float                 | 0.01      | control period [s], >= 1e-4  |
    | `max_substep`         | float                 | 0.005     | longest RK4 sub-step [s]     |
    | `disturbance`         | str, (fam, fam), pair | `"paper"` | `(d1, d2)`: paper, random, none |
    | `initial_state`       | (p, phi, v, omega)    | zeros     | [m, rad, m/s, rad/s]         |
    | `params`              | `SegwayParams`        | defaults  | true plant parameters        |
    | `nominal_params`      | `SegwayParams`        | defaults  | known to the controller      |
    | `noise_std`           | float or sequence     | 0.0       | noise std per output         |
    | `noise_bound`         | float, sequence, None | 3 std     | noise truncation per output  |
    | `effort_weight`       | float                 | 0.01      | weight of `action^2`         |
    | `termination_penalty` | float                 | 2000.0    | subtracted on a fall         |
    | `max_episode_seconds` | float or None         | 20.0      | truncation time [s]          |
    | `render_mode`         | None or `"rgb_array"` | None      | numpy-rasterised frames      |

    `fam` is a `esor_gym.disturbances.DisturbanceFamily` (a fixed signal is one too; two are
    independent), `pair` a `esor_gym.disturbances.DisturbancePair`.

    Physical parameters of the truth come from `params`; design constants (`p_d`, gains) and the
    actuator bound `u_max` from `nominal_params`. `disturbance_bounds` maps `"d1"` and `"d2"` to a
    `Bound(magnitude, rate, low, high, rate2)` valid for every episode, and
    `disturbance_norm_bound` bounds `||(d1, d2)||`.

    ## Version History

    * v0: Initial version.
    """

    model: SegwayModel
    true_model: SegwayModel

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        dt: float = DEFAULT_DT,
        max_substep: float = 0.005,
        disturbance: str
        | tuple[DisturbanceFamily, DisturbanceFamily]
        | dist.DisturbancePair = "paper",
        initial_state: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
        params: SegwayParams | None = None,
        nominal_params: SegwayParams | None = None,
        noise_std: float | Sequence[float] = 0.0,
        noise_bound: float | Sequence[float] | None = None,
        effort_weight: float = 0.01,
        termination_penalty: float = 2000.0,
        max_episode_seconds: float | None = EPISODE_SECONDS,
    ) -> None:
        self.true_model = SegwayModel(params)
        self.model = SegwayModel(nominal_params)
        self._rhs = self.true_model.rhs_function()
        self._rhs_unread = self.true_model.rhs_unread
        self.obs_names = ("p", "phi")
        self._init_common(
            dt=dt,
            max_substep=max_substep,
            noise_std=noise_std,
            noise_bound=noise_bound,
            render_mode=render_mode,
            u_max=self.model.params.u_max,
            max_episode_seconds=max_episode_seconds,
            effort_weight=effort_weight,
            termination_penalty=termination_penalty,
            n_obs=2,
        )
        self.disturbance_pair = self._families(disturbance)
        b1, b2 = self.disturbance_pair.bounds
        self.disturbance_bounds: dict[str, Bound] = {"d1": b1, "d2": b2}
        #: Declared bound of ``||(d1, d2)||_2`` (:class:`esor_gym.disturbances.DisturbancePair`).
        self.disturbance_norm_bound = self.disturbance_pair.norm_bound
        self.initial_state = self._initial_state(initial_state, 4, "initial_state")
        # Episode state, created here so every attribute exists before the first reset.
        self._x = self.initial_state
        self._d1, self._d2 = self.disturbance_pair.sample(np.random.default_rng(0))
        self._signal = signal_pair(self._d1, self._d2)
        self._u = 0.0
        self._canvas: Canvas | None = None

    @staticmethod
    def _families(
        disturbance: str | tuple[DisturbanceFamily, DisturbanceFamily] | dist.DisturbancePair,
    ) -> dist.DisturbancePair:
        if isinstance(disturbance, dist.DisturbancePair):
            return disturbance
        if isinstance(disturbance, tuple):
            if len(disturbance) != 2 or not all(
                isinstance(f, DisturbanceFamily) for f in disturbance
            ):
                raise TypeError("disturbance must be a name or a (d1, d2) pair of families")
            return dist.IndependentPair(*disturbance)
        if not isinstance(disturbance, str):
            raise TypeError(
                f"disturbance must be one of {sorted(D_SCENARIOS)}, a (d1, d2) pair of "
                f"DisturbanceFamily or a DisturbancePair, got {disturbance!r}"
            )
        if disturbance not in D_SCENARIOS:
            raise ValueError(
                f"unknown disturbance {disturbance!r}; valid names are {sorted(D_SCENARIOS)}"
            )
        return D_SCENARIOS[disturbance]()

    # -- Gymnasium API -------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        super().reset(seed=seed)
        x0 = self._reset_options(options)
        self._d1, self._d2 = self.disturbance_pair.sample(self.np_random)
        self._signal = signal_pair(self._d1, self._d2)
        self._x = (
            self.draw_start(self.np_random)
            if x0 is None
            else self._initial_state(x0, 4, "initial_state")
        )
        self._k = 0
        self._u = 0.0
        h, cost, _, _ = self.outcome(self._x, 0, None)
        return self._observation(self._x[:2]), self._info(h, cost)

    def step(self, action: Any) -> tuple[ObsType, float, bool, bool, dict[str, Any]]:
        a = self._action_to_unit(action)
        self._u = a * self.u_max
        self._x = self._integrate(self._u)
        self._k += 1
        h, cost, terminated, truncated = self.outcome(self._x, self._k, self.max_episode_steps)
        reward = self.reward(self._x[0], self._x[1], a, terminated)
        return self._observation(self._x[:2]), reward, terminated, truncated, self._info(h, cost)

    def control_affine_model(self, *, barrier: str = "pitch", **kwargs: Any) -> Any:
        """This env's plant through the public model API, with the env's declarations:
        :meth:`SegwayModel.as_control_affine` of the nominal model with the declared bounds of
        ``(d1, d2)`` and ``barrier`` (``"pitch"``, the paper's HOCBF, which the generic
        certificate refuses as it refuses the built-in one, or ``"pitch_linear"``, proven at
        the paper's 10 ms under the assumption that the speed stays in its box; see there).
        Other keywords (``alphas``, ``v_max``, ``omega_max``, ``p_max``) go to
        :meth:`SegwayModel.as_control_affine`. The model's state is the env's ``(p, phi, v,
        omega)``, ``info["state"]``, and its outputs the observation ``(p, phi)``.

        Raises ``ValueError`` where a physical parameter of the truth (``params``) differs from
        the nominal one: the model covers the declared disturbances ``d1``, ``d2`` only, and a
        mass, inertia or motor mismatch changes ``f`` and the input gain ``g`` (whose error,
        ``(g - g_nominal) u``, follows the input's jumps: no rate bound covers it). The voltage
        bound and the nominal law's gains are design constants, taken from ``nominal_params``."""
        true, nominal = self.true_model.params, self.model.params
        others = [name for name in PHYSICAL_PARAMS if getattr(nominal, name) != getattr(true, name)]
        if others:
            raise ValueError(
                f"true physical parameters differ from the nominal ones ({', '.join(others)}): "
                "the Segway's model covers the declared disturbances d1, d2 only (a mismatch "
                "changes f and the input gain g, whose error (g - g_nominal) u follows the "
                "input's jumps); use nominal_params=params"
            )
        b = self.disturbance_bounds
        return self.model.as_control_affine(
            disturbance=(b["d1"], b["d2"]), barrier=barrier, **kwargs
        )

    def barrier_and_failure(self, x: Sequence[Any]) -> tuple[Any, Any]:
        """``(h, fallen)`` at ``x = (p, phi, v, omega)``: ``h = pi/10 - phi^2`` [rad^2] and the
        fall ``|phi| >= pi/2`` (floats or columns; the rule is :meth:`PlantEnv.outcome`).

        ``phi * phi``, not ``phi ** 2``: Python's float power (C ``pow``) and numpy's square
        differ in the last bit for some ``phi``; the product is the same on both paths.
        """
        phi = x[1]
        return PHI_SAFE_SQ - phi * phi, abs(phi) >= FALL_PITCH

    def draw_start(self, rng: np.random.Generator) -> tuple[float, ...]:
        """The episode's start state (fixed: ``initial_state``; ``rng`` is not used)."""
        return self.initial_state

    def reward(self, p: Any, phi: Any, a: Any, terminated: Any) -> Any:
        """The documented reward (floats, or arrays for the vector env): bounded tracking loss
        ``-e/(1+e)``, ``e = (p - p_d)^2 + phi^2``, minus the effort and the fall penalty."""
        e = (p - self.model.params.p_d) ** 2 + phi * phi
        return -e / (1.0 + e) - self.effort_weight * a * a - self.termination_penalty * terminated

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._draw()

    # -- internals -----------------------------------------------------------------------------
    def _info(self, h: float, cost: float) -> dict[str, Any]:
        t = self.t
        return {
            "state": np.array(self._x),
            "disturbance": np.array((0.0, 0.0, *self.disturbance_now())),
            "h": h,
            "cost": cost,
            "t": t,
            "u": self._u,
        }

    def _draw(self) -> np.ndarray:
        """Side view centred on the wheel: ground ticks every metre, target ``p_d``, pitch limits.

        The body rod is drawn 0.8 m long (the centre of mass sits at ``L = 0.169 m``) so that the
        pitch is readable.
        """
        if self._canvas is None:
            self._canvas = Canvas(600, 300)
        c = self._canvas
        c.clear(_SKY)
        p, phi = self._x[0], self._x[1]
        scale = 100.0  # px per metre
        cx, ground = 300.0, 250.0
        radius = self.true_model.params.R * scale
        cy = ground - radius
        c.rect(0, ground, 600, 300, _GROUND)
        # Metre ticks move under the wheel so that travel is visible.
        for k in range(math.floor(p - 3.5), math.ceil(p + 3.5) + 1):
            x = cx + (k - p) * scale
            c.rect(x - 1, ground, x + 1, ground + 12, _TICK)
        target = cx + (self.model.params.p_d - p) * scale
        c.line(target, ground, target, ground - 120, 3.0, _TARGET)
        rod = 0.8 * scale
        limit = math.sqrt(PHI_SAFE_SQ)
        for sgn in (-1.0, 1.0):
            c.line(
                cx,
                cy,
                cx + rod * math.sin(sgn * limit),
                cy - rod * math.cos(sgn * limit),
                2.0,
                _LIMIT,
            )
        body = _BODY if phi * phi <= PHI_SAFE_SQ else _BODY_UNSAFE
        c.line(cx, cy, cx + rod * math.sin(phi), cy - rod * math.cos(phi), 8.0, body)
        c.disc(cx, cy, radius, _WHEEL)
        c.disc(cx, cy, 0.3 * radius, _TICK)
        return c.image()
