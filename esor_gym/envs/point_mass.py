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
reward          ``-dt |p - goal|`` minus ``effort_weight |a|^2 dt``; the straight line to the goal
                crosses the obstacle
cost            ``info["cost"] = 1.0`` when inside the obstacle (``h < 0``)
termination     inside the obstacle, or out of the arena ``|p_i| > arena``; truncation at 20 s
start           ``(-6, U(-1, 1))`` at rest; goal ``(6, 0)``; obstacle radius 1 m at the origin
==============  ==================================================================================
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces

from esor_gym.disturbances import (
    ConstantSignal,
    DisturbancePair,
    FixedPair,
    IndependentPair,
    RandomSinusoid,
    Sinusoid,
)
from esor_gym.envs._base import EPISODE_SECONDS, ObsType, PlantEnv
from esor_gym.model import Barrier, ControlAffineModel, Disturbance

__all__ = ["WIND_SCENARIOS", "PointMassEnv", "point_mass_model"]

MASS, FORCE_MAX, SPEED_MAX, ARENA = 1.0, 1.0, 1.5, 10.0
OBSTACLE, RADIUS, GOAL, START_X = (0.0, 0.0), 1.0, (6.0, 0.0), -6.0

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
        disturbances=(
            Disturbance("wx", 2, bx.magnitude, bx.rate, bx.low, bx.high),
            Disturbance("wy", 3, by.magnitude, by.rate, by.low, by.high),
        ),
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

    Args:
        wind: a scenario name of :data:`WIND_SCENARIOS` or a ``DisturbancePair``.
        dt: control period [s]; RK4 sub-steps of at most ``max_substep``.
        noise_std, noise_bound: per-output measurement noise and its truncation.
        effort_weight: weight of ``|a|^2`` in the reward.
        max_episode_seconds: truncation time.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "render_fps": 50}
    obs_names = ("px", "py")

    def __init__(
        self,
        wind: str | DisturbancePair = "random",
        *,
        dt: float = 0.01,
        max_substep: float = 0.01,
        noise_std: float | tuple[float, float] = 0.001,
        noise_bound: float | tuple[float, float] | None = None,
        effort_weight: float = 0.0,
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
        self.model = point_mass_model(wind)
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
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._x = (START_X, 0.0, 0.0, 0.0)
        self._u = (0.0, 0.0)
        self._wind: Any = wind.sample(np.random.default_rng(0))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        super().reset(seed=seed)
        start = self._reset_options(options)
        self._wind = self.wind_family.sample(self.np_random)
        if start is None:
            self._x = (START_X, float(self.np_random.uniform(-1.0, 1.0)), 0.0, 0.0)
        else:
            self._x = self._initial_state(start, 4, "initial_state")
        self._k, self._u = 0, (0.0, 0.0)
        return self._observation(self._x[:2]), self._info()

    def step(self, action: Any) -> tuple[ObsType, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite numbers, got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        u = (float(a[0]) * self.u_max, float(a[1]) * self.u_max)
        t0, h, rhs, (w1, w2) = self.t, self.substep, self.model.rhs, self._wind
        x = self._x
        for i in range(self.n_substeps):  # classical RK4, input held
            t = t0 + i * h
            da = (w1.value(t), w2.value(t))
            dm = (w1.value(t + 0.5 * h), w2.value(t + 0.5 * h))
            db = (w1.value(t + h), w2.value(t + h))
            k1 = rhs(x, u, da)
            k2 = rhs(tuple(v + 0.5 * h * k for v, k in zip(x, k1, strict=True)), u, dm)
            k3 = rhs(tuple(v + 0.5 * h * k for v, k in zip(x, k2, strict=True)), u, dm)
            k4 = rhs(tuple(v + h * k for v, k in zip(x, k3, strict=True)), u, db)
            x = tuple(
                v + h / 6.0 * (p + 2.0 * q + 2.0 * r + s)
                for v, p, q, r, s in zip(x, k1, k2, k3, k4, strict=True)
            )
        self._x, self._u = x, u
        self._k += 1
        info = self._info()
        dist = math.hypot(x[0] - GOAL[0], x[1] - GOAL[1])
        reward = -self.dt * dist - self.effort_weight * float(a @ a) * self.dt
        out = abs(x[0]) > ARENA or abs(x[1]) > ARENA
        info["out_of_arena"] = out
        return self._observation(x[:2]), reward, info["h"] < 0.0 or out, self._truncated(), info

    def _info(self) -> dict[str, Any]:
        t, x = self.t, self._x
        h = (x[0] - OBSTACLE[0]) ** 2 + (x[1] - OBSTACLE[1]) ** 2 - RADIUS**2
        return {
            "state": np.array(x),
            "disturbance": np.array((self._wind[0].value(t), self._wind[1].value(t))),
            "h": h,
            "cost": 1.0 if h < 0.0 else 0.0,
            "t": t,
            "u": np.array(self._u),
        }
