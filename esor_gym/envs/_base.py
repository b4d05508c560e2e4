"""Machinery shared by the plant environments: time grid, integration, termination rule, action
checks, noise, rendering mode.

The subclasses keep ``step`` and ``reset`` short. The truth is integrated on plain floats by
:func:`esor_gym.integrate.rk4` (numpy overhead on 2-4 element arrays would dominate the step
time) through the plant model's ``rhs_function``, the single source of the equations; the vector
environments run the same RK4 on columns. :meth:`PlantEnv.outcome` is the one termination rule
of both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from esor_gym import validation as check
from esor_gym.disturbances import Disturbance, DisturbanceFamily
from esor_gym.integrate import rk4
from esor_gym.plants._common import PlantModel

ObsType = NDArray[np.float32]
ActType = NDArray[np.float32]

#: Default control/measurement period [s].
DEFAULT_DT = 0.01
#: Default episode length [s] (``max_episode_seconds``): the paper's horizon.
EPISODE_SECONDS = 20.0
#: Smallest supported control period [s] (the paper's estimation sample time).
MIN_DT = 1e-4
#: Observation bound (units of each output). The checkers reject infinite Box bounds; this range
#: is far beyond any physical value, and observations are clipped into it so they always lie in
#: the space.
OBS_LIMIT = 1e6


#: Default truncation of the measurement noise, in standard deviations (``noise_bound``).
NOISE_SIGMAS = 3.0


def truncated_normal(
    rng: np.random.Generator, cut: NDArray[np.float64], shape: tuple[int, ...]
) -> NDArray[np.float64]:
    """Standard normal samples of ``shape`` with entries beyond ``+-cut`` (broadcast over the
    last axis) redrawn: a Gaussian truncated at ``cut`` sigmas. At 3 sigmas 0.27 % of the
    entries are redrawn, so the loop almost never runs twice."""
    z = rng.standard_normal(shape)
    bad = np.abs(z) > cut
    while bad.any():
        z[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(z) > cut
    return z


def signal_pair(first: Disturbance, second: Disturbance) -> Callable[[float], tuple[float, float]]:
    """``t -> (first(t), second(t))``: the disturbance sample :func:`esor_gym.integrate.rk4` passes
    to the plant's right-hand side (a new tuple per call, as it requires). A
    ``functools.partial`` (not a lambda) so that the environment pickles."""
    return partial(_values_at, first.value, second.value)


def _values_at(a: Callable[[float], float], b: Callable[[float], float], t: float) -> Any:
    return a(t), b(t)


def time_limit_reached(k: Any, max_steps: int | None) -> Any:
    """Truncation after ``k`` control periods: ``k >= max_steps`` (a bool, or a bool array for
    an ``(N,)`` array ``k``); never for ``max_steps = None``."""
    return False if max_steps is None else k >= max_steps


def resolve_family(
    name: str, value: str | DisturbanceFamily, named: dict[str, Any], *build_args: Any
) -> DisturbanceFamily:
    """Return ``value`` if it is a family, else build the named one: ``named[value](*build_args)``.

    Raises ``ValueError`` listing the valid names for an unknown one.
    """
    if isinstance(value, DisturbanceFamily):
        return value
    return named[check.choice(name, value, named)](*build_args)


class PlantEnv(gym.Env[ObsType, ActType]):
    """Base class: one scalar input scaled from ``[-1, 1]`` and outputs-only observations."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 100}  # noqa: RUF012

    #: Names of the observation entries, set by subclasses.
    obs_names: tuple[str, ...] = ()
    #: Set by subclasses: the true state (a tuple of floats), the true model's right-hand side
    #: ``rhs(*x, u, d)`` and the disturbance sample ``t -> d`` of the episode.
    _x: tuple[float, ...]
    _rhs: Callable[..., tuple[Any, ...]]
    _rhs_unread: tuple[int, ...] = ()
    _signal: Callable[[float], Any]
    #: Set by subclasses: the nominal model (what a shield is built on), the true one (what is
    #: integrated), the declared bounds of each disturbance channel and the default start.
    model: PlantModel
    true_model: PlantModel
    disturbance_bounds: Any
    initial_state: tuple[float, ...]

    def draw_start(self, rng: np.random.Generator) -> tuple[float, ...]:
        """The state an episode starts from (the vector env draws it with its own ``rng``)."""
        return self.initial_state

    def _init_common(
        self,
        *,
        dt: float,
        max_substep: float,
        noise_std: float | Sequence[float],
        noise_bound: float | Sequence[float] | None,
        render_mode: str | None,
        u_max: float,
        n_obs: int,
        max_episode_seconds: float | None = EPISODE_SECONDS,
        effort_weight: float = 0.0,
        termination_penalty: float = 0.0,
    ) -> None:
        self.dt = check.positive("dt", dt)
        if self.dt < MIN_DT * (1.0 - 1e-9):
            raise ValueError(f"dt must be >= {MIN_DT} s, got {self.dt!r}")
        #: Episode length [s] (None: no limit) and the matching number of steps: the limit is a
        #: time, so a coarser dt does not lengthen the episodes.
        self.max_episode_seconds: float | None = (
            None
            if max_episode_seconds is None
            else check.positive("max_episode_seconds", max_episode_seconds)
        )
        self.max_episode_steps: int | None = (
            None
            if self.max_episode_seconds is None
            else max(1, round(self.max_episode_seconds / self.dt))
        )
        self.effort_weight = check.nonnegative("effort_weight", effort_weight)
        self.termination_penalty = check.nonnegative("termination_penalty", termination_penalty)
        max_substep = check.positive("max_substep", max_substep)
        # Sub-steps of equal length <= max_substep; the tolerance avoids an extra sub-step when
        # dt is a multiple of max_substep up to rounding.
        self.n_substeps = max(1, math.ceil(self.dt / max_substep - 1e-9))
        self.substep = self.dt / self.n_substeps
        self.max_substep = max_substep
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid modes are "
                f"{self.metadata['render_modes']} or None"
            )
        self.render_mode = render_mode
        # The frame rate of a recorded video is real time: one frame per control period.
        self.metadata = {**type(self).metadata, "render_fps": round(1.0 / self.dt)}
        self.u_max = float(u_max)
        try:
            std = np.broadcast_to(np.asarray(noise_std, dtype=np.float64), (n_obs,)).copy()
        except (TypeError, ValueError):
            raise ValueError(
                f"noise_std must be a float or {n_obs} floats (one per output), got {noise_std!r}"
            ) from None
        if not np.all(np.isfinite(std)) or np.any(std < 0.0):
            raise ValueError(f"noise_std must be >= 0 and finite per output, got {noise_std!r}")
        self.noise_std = std
        self._noisy = bool(np.any(std > 0.0))
        if noise_bound is None:
            bound = NOISE_SIGMAS * std
        else:
            try:
                bound = np.broadcast_to(np.asarray(noise_bound, dtype=np.float64), (n_obs,)).copy()
            except (TypeError, ValueError):
                raise ValueError(
                    f"noise_bound must be a float or {n_obs} floats (one per output), "
                    f"got {noise_bound!r}"
                ) from None
            if not np.all(np.isfinite(bound)) or np.any(bound < 0.0):
                raise ValueError(f"noise_bound must be >= 0 and finite, got {noise_bound!r}")
            if np.any((bound == 0.0) & (std > 0.0)):
                raise ValueError(
                    "noise_bound must be > 0 where noise_std > 0 (a Gaussian truncated at 0 "
                    f"is no noise), got noise_bound={noise_bound!r}, noise_std={noise_std!r}"
                )
        #: Declared bound of each output's noise: the noise is a Gaussian of standard deviation
        #: ``noise_std`` truncated at ``+-noise_bound`` (so the shields can bound its effect).
        self.noise_bound = bound
        # Truncation in units of sigma (inf where there is no noise).
        with np.errstate(divide="ignore", invalid="ignore"):
            self._noise_cut = np.where(std > 0.0, bound / np.where(std > 0, std, 1.0), np.inf)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(n_obs,), dtype=np.float32)
        self._k = 0  # number of control periods since reset; t = k dt avoids summing rounding
        self._d_now: tuple[int, Any, Any] = (-1, None, None)  # see disturbance_now

    @property
    def t(self) -> float:
        """Time since the last reset [s]."""
        return self._k * self.dt

    def _truncated(self) -> bool:
        """Whether the episode has reached ``max_episode_seconds`` (the truncation of
        :meth:`outcome`, for subclasses that do not use the whole rule)."""
        return bool(time_limit_reached(self._k, self.max_episode_steps))

    def disturbance_now(self) -> Any:
        """The episode's disturbance sample ``self._signal(t)`` at the current time: evaluated
        once per control period and kept, so that the info, an observed lead speed and the next
        period's first RK4 stage read the same values without evaluating the signals again."""
        cached = self._d_now
        if cached[0] == self._k and cached[1] is self._signal:
            return cached[2]
        d = self._signal(self.t)
        self._d_now = (self._k, self._signal, d)
        return d

    def _integrate(self, u: float) -> tuple[float, ...]:
        """The true state after one control period from ``self._x`` at ``t``, ``u`` held: RK4
        with ``n_substeps`` sub-steps (:func:`esor_gym.integrate.rk4`), starting from
        :meth:`disturbance_now`."""
        steps, unread = self.n_substeps, self._rhs_unread
        d = self.disturbance_now()
        return rk4(self._rhs, self._x, u, self._signal, self.t, self.dt, steps, d, unread=unread)

    # -- the termination rule (single and vector envs) ------------------------------------------
    def barrier_and_failure(self, x: Sequence[Any]) -> tuple[Any, Any]:
        """``(h, failed)`` at the state ``x`` (a tuple of floats or of ``(N,)`` columns): the
        true barrier value and whether the plant has failed (collision, fall). Set by
        subclasses."""
        raise NotImplementedError

    def outcome(self, x: Sequence[Any], k: Any, max_steps: int | None) -> tuple[Any, Any, Any, Any]:
        """``(h, cost, terminated, truncated)`` of the state ``x`` after ``k`` control periods:
        the one rule of the single env (floats, ``k`` an int) and the vector env (``x`` the
        columns of the ``(N, n)`` state, ``k`` an ``(N,)`` array).

        * ``h``: the true barrier value of :meth:`barrier_and_failure`;
        * ``cost``: 1.0 where ``h < 0`` else 0.0 (a NaN ``h`` is no cost), as a float or a float
          array (safety-gymnasium's convention);
        * ``terminated``: the plant failed (:meth:`barrier_and_failure`), a bool or bool array;
        * ``truncated``: ``k >= max_steps`` (the time limit, ``max_episode_steps``); never for
          ``max_steps = None``. Termination and truncation can both hold on the same step.
        """
        h, failed = self.barrier_and_failure(x)
        return h, 1.0 * (h < 0.0), failed, time_limit_reached(k, max_steps)

    def _action_to_unit(self, action: Any) -> float:
        """The normalised action as a float clipped to [-1, 1]; raises ``ValueError`` if bad.

        Called before anything is changed, so a rejected action leaves the state untouched.
        """
        if type(action) is np.ndarray and action.shape == (1,):
            a = float(action[0])
        else:
            try:
                arr = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(
                    f"action must be a float array of shape (1,), got {action!r}"
                ) from None
            if arr.shape != (1,):
                raise ValueError(f"action must have shape (1,), got shape {arr.shape}")
            a = float(arr[0])
        if not math.isfinite(a):
            raise ValueError(f"action must be finite, got {a!r}; the state was not changed")
        # Out-of-range actions are clipped to the actuator range, as a saturating motor would.
        return 1.0 if a > 1.0 else (-1.0 if a < -1.0 else a)

    def _observation(self, y: tuple[float, ...]) -> ObsType:
        """``y`` plus truncated Gaussian noise from ``np_random`` (if configured), clipped."""
        if self._noisy:
            z = truncated_normal(self.np_random, self._noise_cut, (len(y),))
            noisy = np.array(y) + self.noise_std * z
            return np.clip(noisy, -OBS_LIMIT, OBS_LIMIT).astype(np.float32)
        lim = OBS_LIMIT
        if any(not -lim <= v <= lim for v in y):  # rare: only for nonsense states (or NaN)
            return np.clip(np.array(y), -lim, lim).astype(np.float32)
        return np.array(y, dtype=np.float32)

    @staticmethod
    def _initial_state(value: Any, n: int, name: str) -> tuple[float, ...]:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be {n} finite numbers, got {value!r}")
        return tuple(float(v) for v in arr)

    def _reset_options(self, options: dict[str, Any] | None) -> Any:
        """The ``initial_state`` override from reset options (None if absent)."""
        if not options:
            return None
        unknown = set(options) - {"initial_state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; valid: ['initial_state']")
        return options.get("initial_state")
