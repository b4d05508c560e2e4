"""Adaptive cruise control environment ``esor_gym/ACC-v0`` (paper eq_38)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from esor_gym import disturbances as dist
from esor_gym import validation as check
from esor_gym.disturbances import Bound, DisturbanceFamily
from esor_gym.envs._base import (
    DEFAULT_DT,
    EPISODE_SECONDS,
    ObsType,
    PlantEnv,
    resolve_family,
    signal_pair,
)
from esor_gym.envs._raster import Canvas
from esor_gym.plants.acc import (
    SPEED_LIMIT,
    ACCModel,
    ACCParams,
    certified_gap,
    drag_mismatch,
    guaranteed_braking,
)

__all__ = ["ACCEnv"]

#: Named ``d0`` scenarios (``disturbance=``); each is built from the true gravity g [m/s^2].
D0_SCENARIOS: dict[str, Any] = {
    "paper": dist.paper_acc_disturbance,
    "random": dist.random_acc_disturbance,
    "none": lambda g: dist.zero_disturbance(),
}
#: Named lead-speed profiles (``lead_profile=``).
LEAD_PROFILES: dict[str, Any] = {
    "constant": dist.constant_lead_speed,
    "stop_and_go": dist.stop_and_go_lead_speed,
    "random": dist.random_lead_speed,
}

#: Default start: ego speed [m/s], the paper's gap [m], margin added to a required gap [m].
START_SPEED = 20.0
PAPER_GAP = 100.0
START_BUFFER = 10.0

_SKY = (235, 242, 250)
_ROAD = (90, 90, 95)
_EGO = (40, 110, 220)
_LEAD = (200, 60, 50)
_SAFE = (40, 170, 80)
_UNSAFE = (230, 40, 40)
_MARK = (250, 250, 250)


class ACCEnv(PlantEnv):
    """
    ## Description

    Adaptive cruise control after Ames et al. (2014) as used in the ESOR-QP paper (eq_38): an ego
    car cruises at the desired speed `v_d` while keeping the headway `tau_d` to a lead car. The
    state `x = (v_f, D)` obeys

        dv_f/dt = (-F_r(v_f) + u)/m + d0(t),   F_r(v) = f0 + f1 v + f2 v^2
        dD/dt   = v_l(t) - v_f

    with an unknown acceleration disturbance `d0` (paper: `0.2 g sin(2 pi t/10)`) and the lead
    speed `v_l` (paper: 13.89 m/s). In the control-affine form `x' = f(x) + g(x) u + d` the
    disturbance vector is `d = (d0, v_l)`. The safety function is `h(x) = D - tau_d v_f` (safe iff
    `h >= 0`). Only outputs are observed: the ego speed and the gap (and `v_l` if measured).

    ## Action Space

    `ndarray` of shape `(1,)`, float32 in `[-1, 1]`: the wheel force as a fraction of `u_max`,
    `u = action * u_max` [N], `u_max = 0.3 m g = 4855.95 N` by default. Out-of-range actions are
    clipped; a non-finite or wrongly shaped action raises `ValueError`.

    | Num | Action      | Min | Max | Unit          |
    |-----|-------------|-----|-----|---------------|
    | 0   | wheel force | -1  | 1   | `u_max` (N)   |

    ## Observation Space

    `ndarray` of shape `(2,)` (or `(3,)` with `lead_speed_measured=True`), float32, the measured
    outputs plus optional Gaussian noise of standard deviation `noise_std`, truncated at
    `+-noise_bound` (default `3 noise_std`; the shields' guarantee covers noise up to that bound):

    | Num | Observation                 | Min  | Max | Unit |
    |-----|-----------------------------|------|-----|------|
    | 0   | ego speed `v_f`             | -1e6 | 1e6 | m/s  |
    | 1   | gap to the lead car `D`     | -1e6 | 1e6 | m    |
    | 2   | lead speed `v_l` (optional) | -1e6 | 1e6 | m/s  |

    ## Rewards

    `r = -((v_f - v_d)/v_d)^2 - effort_weight * action^2`, evaluated at the true state after the
    step, minus `termination_penalty` on the step that ends in a collision. With the defaults
    (`effort_weight = 0.01`, `termination_penalty = 2000`) the per-step loss is about 1 at most
    for `0 <= v_f <= 2 v_d`, so the penalty exceeds what ending a default episode early saves.
    Safety is not in the reward: `info["cost"]` is 1.0 on every step with `h(x) < 0`.

    ## Starting State

    `v_f = 20 m/s` and a gap inside the default certified shield's safe set (SPEC section 7):
    `D = 100 m` when that suffices (the paper's start; every constant lead), else the worst-case
    stopping gap `esor_gym.plants.acc.certified_gap` at the lead's slowest declared speed (a
    lead that may be stopped already, since the ego car cannot yet tell) plus the noise bounds
    and 10 m, and, for a random lead family, plus a uniform draw in `[0, 50]` m. Override with
    `initial_state=` or `reset(options={"initial_state": (v_f, D)})`; a start outside the
    certified set is reported by the shield (`info["shield"]["start_certified"]`). At reset the
    disturbance signals are drawn from their families with `np_random` (the named `"paper"`,
    `"constant"`, `"stop_and_go"` scenarios are deterministic), then the gap.

    ## Episode End

    1. Termination: collision, `D <= 0`.
    2. Truncation: after `max_episode_seconds` (default 20 s, i.e. `max_episode_steps = 2000` at
       `dt = 0.01` and 400 at `dt = 0.05`); `None`: never. `gym.make(..., max_episode_steps=N)`
       adds gymnasium's step-count `TimeLimit` on top.

    ## Info

    `info` is for evaluation only (the observation never contains it), all at time `info["t"]`:
    `state` (true `(v_f, D)`, float64 copy), `disturbance` (true `(d0, v_l)`), `h` (true barrier
    value, m), `cost` (1.0 if `h < 0` else 0.0), `t` (s), `u` (the physical input applied over the
    last step, N; 0 at reset).

    ## Arguments

    | Parameter             | Type                  | Default      | Description                  |
    |-----------------------|-----------------------|--------------|------------------------------|
    | `dt`                  | float                 | 0.01         | control period [s], >= 1e-4  |
    | `max_substep`         | float                 | 0.01         | longest RK4 sub-step [s]     |
    | `disturbance`         | str or family         | `"paper"`    | `d0`: paper, random, none    |
    | `lead_profile`        | str or family         | `"constant"` | constant, stop_and_go, random|
    | `lead_speed_measured` | bool                  | False        | append `v_l` to observation  |
    | `initial_state`       | (v_f, D) or None      | None         | start state [m/s, m]         |
    | `params`              | `ACCParams`           | defaults     | true plant parameters        |
    | `nominal_params`      | `ACCParams`           | defaults     | known to the controller      |
    | `noise_std`           | float or sequence     | 0.0          | noise std per output         |
    | `noise_bound`         | float, sequence, None | `3 noise_std`| noise truncation per output  |
    | `effort_weight`       | float                 | 0.01         | weight of `action^2`         |
    | `termination_penalty` | float                 | 2000.0       | subtracted on collision      |
    | `max_episode_seconds` | float or None         | 20.0         | truncation time [s]          |
    | `render_mode`         | None or `"rgb_array"` | None         | numpy-rasterised frames      |

    A family is a `esor_gym.disturbances.DisturbanceFamily` (a fixed signal is one too).

    Physical parameters (masses, drag) of the truth come from `params`; design constants (`v_d`,
    `tau_d`) and the actuator bound `u_max` come from `nominal_params`, since the controller
    designer sets them. `disturbance_bounds` maps `"d0"` and `"v_l"` to a
    `Bound(magnitude, rate, low, high, rate2)` valid for every episode (for `v_l`: speed range,
    lead acceleration and jerk), `noise_bound` holds the per-output noise bound.

    ## Version History

    * v0: Initial version.
    """

    model: ACCModel
    true_model: ACCModel

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        dt: float = DEFAULT_DT,
        max_substep: float = 0.01,
        disturbance: str | DisturbanceFamily = "paper",
        lead_profile: str | DisturbanceFamily = "constant",
        lead_speed_measured: bool = False,
        initial_state: Sequence[float] | None = None,
        params: ACCParams | None = None,
        nominal_params: ACCParams | None = None,
        noise_std: float | Sequence[float] = 0.0,
        noise_bound: float | Sequence[float] | None = None,
        effort_weight: float = 0.01,
        termination_penalty: float = 2000.0,
        max_episode_seconds: float | None = EPISODE_SECONDS,
    ) -> None:
        self.true_model = ACCModel(params)
        self.model = ACCModel(nominal_params)
        self._rhs = self.true_model.rhs_function()
        self._rhs_unread = self.true_model.rhs_unread
        if not isinstance(lead_speed_measured, bool):
            raise TypeError(f"lead_speed_measured must be a bool, got {lead_speed_measured!r}")
        self.lead_speed_measured = lead_speed_measured
        self.obs_names = ("v_f", "D", "v_l") if lead_speed_measured else ("v_f", "D")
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
            n_obs=len(self.obs_names),
        )
        g_true = self.true_model.params.g
        self.d0_family = resolve_family("disturbance", disturbance, D0_SCENARIOS, g_true)
        self.lead_family = resolve_family("lead_profile", lead_profile, LEAD_PROFILES)
        self.disturbance_bounds: dict[str, Bound] = {
            "d0": self.d0_family.bound,
            "v_l": self.lead_family.bound,
        }
        self._start_gap, self._start_spread = self._default_start()
        if initial_state is None:
            self.initial_state: tuple[float, ...] = (START_SPEED, self._start_gap)
            self._random_start = self._start_spread > 0.0
        else:
            self.initial_state = self._initial_state(initial_state, 2, "initial_state")
            self._random_start = False
        # Episode state, created here so every attribute exists before the first reset.
        self._x = self.initial_state
        self._d0 = self.d0_family.sample(np.random.default_rng(0))
        self._vl = self.lead_family.sample(np.random.default_rng(0))
        self._signal = signal_pair(self._d0, self._vl)
        self._u = 0.0
        self._canvas: Canvas | None = None

    # -- Gymnasium API -------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        super().reset(seed=seed)
        x0 = self._reset_options(options)
        self._d0 = self.d0_family.sample(self.np_random)
        self._vl = self.lead_family.sample(self.np_random)
        self._signal = signal_pair(self._d0, self._vl)
        if x0 is not None:
            self._x = self._initial_state(x0, 2, "initial_state")
        else:
            self._x = self.draw_start(self.np_random)
        self._k = 0
        self._u = 0.0
        h, cost, _, _ = self.outcome(self._x, 0, None)
        return self._observe(), self._info(h, cost)

    def step(self, action: Any) -> tuple[ObsType, float, bool, bool, dict[str, Any]]:
        a = self._action_to_unit(action)
        self._u = a * self.u_max
        self._x = self._integrate(self._u)
        self._k += 1
        h, cost, terminated, truncated = self.outcome(self._x, self._k, self.max_episode_steps)
        reward = self.reward(self._x[0], a, terminated)
        return self._observe(), reward, terminated, truncated, self._info(h, cost)

    def control_affine_model(
        self, *, barrier: str = "stopping", lead_spread: float | None = None, **kwargs: Any
    ) -> Any:
        """This env's plant through the public model API, with the env's declarations:
        :meth:`ACCModel.as_control_affine` of the nominal model with ``d0`` widened by the
        declared drag mismatch of ``params`` against ``nominal_params``
        (:func:`~esor_gym.plants.acc.drag_mismatch`) and the lead's bound.

        ``lead_spread`` (m/s, ``barrier="stopping"`` with a constant lead): that barrier makes
        the lead speed a state, and a constant lead's declared range is a single speed, which
        would make the model's box degenerate. With it, the lead speed's range is widened by
        ``lead_spread`` on both sides (clipped at 0), a wider bound than the truth, and its
        acceleration stays the declared 0; the barrier is then the relative form (see
        :meth:`ACCModel.as_control_affine`).
        With ``barrier="stopping"`` a measured lead speed (``lead_speed_measured=True``) is the
        model's third output, in the observation's order ``(v_f, D, v_l)``; the other barriers
        have the lead speed as a disturbance, and their models read ``(v_f, D)`` only.
        Other keywords go to :meth:`ACCModel.as_control_affine`. Raises ``ValueError`` where
        a parameter other than drag differs from the nominal one (it scales the input)."""
        b0, bl = self.disturbance_bounds["d0"], self.disturbance_bounds["v_l"]
        internal = drag_mismatch(
            self.model.params,
            self.true_model.params,
            b0.magnitude,
            kwargs.get("v_max", SPEED_LIMIT),
        )
        if internal is not None:
            b0 = b0.plus(internal)
        if lead_spread is not None:
            spread = check.positive("lead_spread", lead_spread)
            if bl.low < bl.high:
                raise ValueError(
                    "lead_spread declares a range for a constant lead; this env's lead "
                    f"varies over [{bl.low:g}, {bl.high:g}] m/s already"
                )
            bl = Bound(bl.high + spread, 0.0, max(bl.low - spread, 0.0), bl.high + spread, 0.0)
        return self.model.as_control_affine(
            disturbance=(b0, bl),
            barrier=barrier,
            lead_speed_measured=self.lead_speed_measured and barrier == "stopping",
            **kwargs,
        )

    def barrier_and_failure(self, x: Sequence[Any]) -> tuple[Any, Any]:
        """``(h, collided)`` at ``x = (v_f, D)``: ``h = D - tau_d v_f`` [m] and the collision
        ``D <= 0`` (floats or columns; the termination rule is :meth:`PlantEnv.outcome`)."""
        v_f, gap = x
        return self.model.headway(v_f, gap), gap <= 0.0

    def reward(self, v_f: Any, a: Any, terminated: Any) -> Any:
        """The documented reward (floats, or arrays for the vector env): speed tracking
        ``-((v_f - v_d)/v_d)^2`` minus the effort and the collision penalty."""
        v_d = self.model.params.v_d
        return (
            -(((v_f - v_d) / v_d) ** 2)
            - self.effort_weight * a * a
            - self.termination_penalty * terminated
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._draw()

    # -- internals -----------------------------------------------------------------------------
    def _default_start(self) -> tuple[float, float]:
        """``(gap, spread)`` of the default start: inside the certified set (class docstring).

        Every term is a declared bound: ``b_f`` from the nominal input limit and the ``d0``
        family, the lead's braking and slowest speed from its family, the noise bounds.
        """
        p = self.model.params
        nb = self.noise_bound
        b_f = guaranteed_braking(p, self.d0_family.high_bound, SPEED_LIMIT)
        v0 = START_SPEED + nb[0]
        slowest = max(0.0, self.lead_family.low_bound)
        if self.lead_speed_measured and not self._lead_is_random():
            # the shield reads v_l(0) (up to its noise) at the first decision
            v_lead = self.lead_family.sample(np.random.default_rng(0)).value(0.0)
            slowest = max(slowest, v_lead - nb[2])
        if b_f > 0.0:
            need = (
                certified_gap(v0, slowest, tau=p.tau_d, b_f=b_f, b_l=self.lead_family.rate_bound)
                + nb[1]
            )
        else:  # no certificate exists; keep the paper's start
            need = 0.0
        spread = 50.0 if self._lead_is_random() else 0.0
        if need + START_BUFFER <= PAPER_GAP and spread == 0.0:
            return PAPER_GAP, 0.0
        return float(math.ceil(need + START_BUFFER)), spread

    def draw_start(self, rng: np.random.Generator) -> tuple[float, ...]:
        """The episode's start state (drawn from ``rng`` only for a random default start)."""
        if self._random_start:
            return (START_SPEED, self._start_gap + self._start_spread * float(rng.random()))
        return self.initial_state

    def _lead_is_random(self) -> bool:
        return not isinstance(self.lead_family, dist.Disturbance)

    def _observe(self) -> ObsType:
        if self.lead_speed_measured:
            return self._observation((*self._x, self.disturbance_now()[1]))
        return self._observation(self._x)

    def _info(self, h: float, cost: float) -> dict[str, Any]:
        t = self.t
        return {
            "state": np.array(self._x),
            "disturbance": np.array(self.disturbance_now()),
            "h": h,
            "cost": cost,
            "t": t,
            "u": self._u,
        }

    def _draw(self) -> np.ndarray:
        """Side view: ego car at the left, lead car ``D`` ahead, headway marker at ``tau_d v_f``."""
        if self._canvas is None:
            self._canvas = Canvas(600, 160)
        c = self._canvas
        c.clear(_SKY)
        v_f, gap = self._x
        scale = 600.0 / 160.0  # px per metre: 160 m of road across the frame
        road_y, car_h, car_l = 110.0, 18.0, 4.5 * scale
        c.rect(0, road_y, 600, 160, _ROAD)
        for k in range(0, 600, 40):
            c.rect(k, road_y + 24, k + 20, road_y + 27, _MARK)
        ego_front = 20.0 + car_l
        c.rect(20.0, road_y - car_h, ego_front, road_y, _EGO)
        lead_rear = ego_front + gap * scale
        c.rect(lead_rear, road_y - car_h, lead_rear + car_l, road_y, _LEAD)
        h, _ = self.barrier_and_failure((v_f, gap))
        marker = ego_front + self.model.params.tau_d * v_f * scale
        color = _SAFE if h >= 0.0 else _UNSAFE
        c.line(ego_front, road_y - 30, min(lead_rear, 600.0), road_y - 30, 2.0, color)
        c.rect(marker - 1.5, road_y - 45, marker + 1.5, road_y, color)
        return c.image()
