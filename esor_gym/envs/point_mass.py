"""``esor_gym/PointMass-v0``: a planar point mass in the wind, defined only through the public
model API (:class:`esor_gym.model.ControlAffineModel`); it shows what a user writes for a system
of their own (``docs/own-system.md``).

==============  ==================================================================================
state           ``(px, py, vx, vy)`` [m, m, m/s, m/s]
input           force ``(Fx, Fy)``, ``|F_i| <= 1`` N (action in ``[-1, 1]^2``, times ``force_max``)
outputs         ``(px, py)`` plus Gaussian noise (std 1 mm) truncated at ``noise_bound`` (3 sigma)
disturbance     wind acceleration ``(wx, wy)`` on the velocities [m/s^2]; scenarios ``none``,
                ``gust`` (a vector of 0.2 turning in 10 s) and ``random`` (independent sinusoids,
                amplitude <= 0.2, period 5-20 s); each declares magnitude and rate bounds
barriers        obstacle ``|p - c|^2 - r^2 >= 0`` (relative degree 2: a HOCBF and a 2-input QP);
                speed ``v_max -+ v_i >= 0`` (relative degree 1), which keep the state in the box
reward          ``-dt |p - goal|`` minus ``effort_weight |a|^2 dt``, minus ``termination_penalty``
                (400) on the step that ends in the obstacle or out of the arena; the straight
                line to the goal crosses the obstacle
cost            ``info["cost"] = 1.0`` when inside the obstacle (``h < 0``)
termination     inside the obstacle, or out of the arena ``|p_i| > arena``; truncation at 20 s
start           ``(-6, U(-1, 1))`` at rest; goal ``(6, 0)``; obstacle radius 1 m at the origin
==============  ==================================================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from esor_gym.disturbances import (
    ConstantSignal,
    DisturbancePair,
    FixedPair,
    IndependentPair,
    RandomSinusoid,
    Sinusoid,
)
from esor_gym.envs._base import EPISODE_SECONDS, ObsType, PlantEnv, signal_pair
from esor_gym.model import Barrier, ControlAffineModel, Disturbance
from esor_gym.vector import SignalBank, _PlantVectorEnv

__all__ = ["WIND_SCENARIOS", "PointMassEnv", "PointMassVectorEnv", "point_mass_model"]

MASS, FORCE_MAX, SPEED_MAX, ARENA = 1.0, 1.0, 1.5, 10.0
OBSTACLE, RADIUS, GOAL, START_X = (0.0, 0.0), 1.0, (6.0, 0.0), -6.0
#: Exceeds what ending an episode early can save: in the arena ``|p - goal| <= |(-10, 10) -
#: (6, 0)| = 18.9`` m, so a 20 s episode loses at most 377 to the distance term.
TERMINATION_PENALTY = 400.0

WIND_SCENARIOS = {
    "none": lambda: IndependentPair(ConstantSignal(0.0), ConstantSignal(0.0)),
    "gust": lambda: FixedPair(Sinusoid(0.2, 10.0), Sinusoid(0.2, 10.0, phase=0.5 * math.pi), 0.2),
    "random": lambda: IndependentPair(
        RandomSinusoid((0.0, 0.2), (5.0, 20.0)), RandomSinusoid((0.0, 0.2), (5.0, 20.0))
    ),
}


def point_mass_model(
    wind: DisturbancePair | None = None,
    *,
    mass: float = MASS,
    force_max: float = FORCE_MAX,
    speed_max: float = SPEED_MAX,
    arena: float = ARENA,
    obstacle: tuple[float, float] = OBSTACLE,
    radius: float = RADIUS,
    alphas: tuple[float, float] = (0.5, 1.0),
    speed_alpha: float = 2.0,
) -> ControlAffineModel:
    """The point mass as a control-affine model, with the wind bounds of ``wind``."""
    bx, by = (wind or WIND_SCENARIOS["random"]()).bounds
    cx, cy = obstacle
    return ControlAffineModel(
        name="PointMass",
        states=("px", "py", "vx", "vy"),
        inputs=("Fx", "Fy"),
        f=lambda x: [x[2], x[3], 0, 0],
        g=lambda x: [[0, 0], [0, 0], [1 / mass, 0], [0, 1 / mass]],
        outputs=lambda x: [x[0], x[1]],
        output_names=("px", "py"),
        relative_degrees=(2, 2),
        disturbances=(Disturbance.from_bound("wx", 2, bx), Disturbance.from_bound("wy", 3, by)),
        input_low=(-force_max, -force_max),
        input_high=(force_max, force_max),
        barriers=(
            Barrier("obstacle", lambda x: (x[0] - cx) ** 2 + (x[1] - cy) ** 2 - radius**2, alphas),
            Barrier("vx_max", lambda x: speed_max - x[2], (speed_alpha,)),
            Barrier("vx_min", lambda x: speed_max + x[2], (speed_alpha,)),
            Barrier("vy_max", lambda x: speed_max - x[3], (speed_alpha,)),
            Barrier("vy_min", lambda x: speed_max + x[3], (speed_alpha,)),
        ),
        state_low=(-arena, -arena, -speed_max, -speed_max),
        state_high=(arena, arena, speed_max, speed_max),
    )


class PointMassEnv(PlantEnv):
    """The point mass of :func:`point_mass_model` (table in the module docstring).

    The truth is the model's own right-hand side, integrated by :func:`esor_gym.integrate.rk4`;
    episodes end by :meth:`PlantEnv.outcome` with :meth:`barrier_and_failure`.

    Args:
        wind: a scenario name of :data:`WIND_SCENARIOS` or a ``DisturbancePair``.
        dt: control period [s]; RK4 sub-steps of at most ``max_substep``.
        noise_std, noise_bound: per-output measurement noise and its truncation.
        effort_weight: weight of ``|a|^2`` in the reward.
        termination_penalty: subtracted on the step that ends in the obstacle or out of the
            arena (the default exceeds what ending a 20 s episode early saves).
        max_episode_seconds: truncation time.
    """

    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 50}  # noqa: RUF012
    model: ControlAffineModel
    true_model: ControlAffineModel
    obs_names = ("px", "py")
    initial_state = (START_X, 0.0, 0.0, 0.0)
    #: For a shield built by ``agents``: every drawn start is at rest (:meth:`draw_start`),
    #: which the certificate needs (a start anywhere in the speed box widens the ESOs'
    #: start-up transient too much). A start given in ``reset(options=...)`` must be at rest.
    shield_defaults: dict[str, Any] = {"start_at_rest": True}  # noqa: RUF012

    def __init__(
        self,
        wind: str | DisturbancePair = "random",
        *,
        dt: float = 0.01,
        max_substep: float = 0.01,
        noise_std: float | tuple[float, float] = 0.001,
        noise_bound: float | tuple[float, float] | None = None,
        effort_weight: float = 0.0,
        termination_penalty: float = TERMINATION_PENALTY,
        max_episode_seconds: float | None = EPISODE_SECONDS,
        render_mode: str | None = None,
    ) -> None:
        if isinstance(wind, str):
            if wind not in WIND_SCENARIOS:
                raise ValueError(f"unknown wind {wind!r}; valid: {', '.join(WIND_SCENARIOS)}")
            wind = WIND_SCENARIOS[wind]()
        if not isinstance(wind, DisturbancePair):
            raise TypeError(f"wind must be a scenario name or a DisturbancePair, got {wind!r}")
        self.wind_family = wind
        self.disturbance_bounds = wind.bounds
        self.model = self.true_model = point_mass_model(wind)
        self._init_common(
            dt=dt,
            max_substep=max_substep,
            noise_std=noise_std,
            noise_bound=noise_bound,
            render_mode=render_mode,
            u_max=FORCE_MAX,
            n_obs=2,
            max_episode_seconds=max_episode_seconds,
            effort_weight=effort_weight,
            termination_penalty=termination_penalty,
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._rhs = self.model.rhs_function()
        self._rhs_unread = self.model.rhs_unread
        self._x: tuple[float, ...] = self.initial_state
        self._u = (0.0, 0.0)
        self._wind = wind.sample(np.random.default_rng(0))
        self._signal = signal_pair(*self._wind)

    def draw_start(self, rng: np.random.Generator) -> tuple[float, ...]:
        """``(-6, U(-1, 1), 0, 0)``: at rest, the height drawn from ``rng``."""
        return (START_X, float(rng.uniform(-1.0, 1.0)), 0.0, 0.0)

    def nominal_control(self, x: Any, kp: float = 1.0, kd: float = 2.0) -> NDArray[np.float64]:
        """A task controller that ignores the obstacle: the force ``kp (goal - p) - kd v``
        (critically damped), clipped to the input bounds [N]. Behind a shield it is the
        reference of an RL comparison (:mod:`agents.reference`); alone it hits the obstacle."""
        px, py, vx, vy = (float(v) for v in x)
        fx = kp * (GOAL[0] - px) - kd * vx
        fy = kp * (GOAL[1] - py) - kd * vy
        f = self.u_max
        return np.array((min(max(fx, -f), f), min(max(fy, -f), f)))

    def barrier_and_failure(self, x: Any) -> tuple[Any, Any]:
        """``h = |p - c|^2 - r^2`` and the failure: inside the obstacle or out of the arena
        (floats or columns; the rule is :meth:`PlantEnv.outcome`)."""
        dx, dy = x[0] - OBSTACLE[0], x[1] - OBSTACLE[1]
        h = dx * dx + dy * dy - RADIUS * RADIUS
        return h, (h < 0.0) | (abs(x[0]) > ARENA) | (abs(x[1]) > ARENA)

    def reward(self, px: Any, py: Any, effort: Any, terminated: Any) -> Any:
        """``-dt |p - goal| - effort_weight |a|^2 dt - termination_penalty terminated`` (floats
        or columns)."""
        dx, dy = px - GOAL[0], py - GOAL[1]
        # sqrt is correctly rounded in math and numpy alike (a ** 0.5 is not): one number.
        dist = (math.sqrt if isinstance(dx, float) else np.sqrt)(dx * dx + dy * dy)
        return (
            -self.dt * dist
            - self.effort_weight * effort * self.dt
            - self.termination_penalty * terminated
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        super().reset(seed=seed)
        start = self._reset_options(options)
        self._wind = self.wind_family.sample(self.np_random)
        self._signal = signal_pair(*self._wind)
        # The start after the wind, drawn only when not given (the vector env's order).
        if start is None:
            self._x = self.draw_start(self.np_random)
        else:
            self._x = self._initial_state(start, 4, "initial_state")
        self._k, self._u = 0, (0.0, 0.0)
        h, cost, _, _ = self.outcome(self._x, 0, self.max_episode_steps)
        return self._observation(self._x[:2]), self._info(h, cost)

    def step(self, action: Any) -> tuple[ObsType, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite numbers, got {action!r}")
        a0 = min(max(float(a[0]), -1.0), 1.0)
        a1 = min(max(float(a[1]), -1.0), 1.0)
        self._u = (a0 * self.u_max, a1 * self.u_max)
        self._x = self._integrate(self._u)  # type: ignore[arg-type]
        self._k += 1
        h, cost, terminated, truncated = self.outcome(self._x, self._k, self.max_episode_steps)
        reward = self.reward(self._x[0], self._x[1], a0 * a0 + a1 * a1, terminated)
        info = self._info(h, cost)
        return self._observation(self._x[:2]), reward, bool(terminated), truncated, info

    def _info(self, h: float, cost: float) -> dict[str, Any]:
        t = self.t
        return {
            "state": np.array(self._x),
            "disturbance": np.array(self.disturbance_now()),
            "h": h,
            "cost": cost,
            "t": t,
            "u": np.array(self._u),
        }


class PointMassVectorEnv(_PlantVectorEnv[PointMassEnv]):
    """N ``esor_gym/PointMass-v0`` environments stepped together (see :mod:`esor_gym.vector`):
    the same RK4 on columns, the same rule, the same seeding and draw order; actions of shape
    ``(N, 2)``, ``info["disturbance"]`` of shape ``(N, 2)`` (the wind), ``info["u"]`` (N, 2)."""

    _single_cls = PointMassEnv
    n_state = 4
    _signal_columns = (0, 1)

    def _setup(self, num_envs: int) -> None:
        self._w1 = SignalBank(num_envs)
        self._w2 = SignalBank(num_envs)
        self._d = np.zeros((num_envs, 2))
        self._a = np.zeros((num_envs, 2))
        self._u = np.zeros((num_envs, 2))

    def _action_to_unit(self, actions: Any) -> NDArray[np.float64]:
        arr = np.asarray(actions, dtype=np.float64)
        if arr.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ValueError("actions must be finite; the state was not changed")
        return np.clip(arr, -1.0, 1.0, out=self._a)

    def _sample(self, i: int, rng: np.random.Generator) -> None:
        w1, w2 = self.prototype.wind_family.sample(rng)
        self._w1.set(i, w1)
        self._w2.set(i, w2)

    def _signal(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n = self.num_envs
        return self._w1.value(t, np.empty(n)), self._w2.value(t, np.empty(n))

    def _write_reward(self, a: NDArray[np.float64]) -> None:
        env = self.prototype
        effort = np.einsum("ij,ij->i", a, a)
        self._reward[...] = env.reward(self._x[:, 0], self._x[:, 1], effort, self._terminated)

    def _write_plant_outputs(self) -> None:
        self._w1.value(self._t, self._d[:, 0])
        self._w2.value(self._t, self._d[:, 1])
        self._y[...] = self._x[:, :2]
