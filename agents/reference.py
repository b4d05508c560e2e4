"""The paper's nominal controllers as policies: the reference row of an RL comparison.

A :class:`ReferenceController` answers SB3's ``predict`` on the observation of
:func:`agents.envs.make_env` (``features="estimates"``), so it runs through the same
:func:`agents.evaluation.evaluate` as a trained policy, on the same episodes, with and without a
shield. It reads only what a policy reads (the outputs and the ESO's estimates), never the true
state:

* ACC: the paper's CLF-QP reference, the speed-tracking CLF ``V = (v_f - v_d)^2`` relaxed by a
  slack, around the force that holds the measured speed (closed form
  :func:`shields.core.clf_argmin`, the shield's own CLF row and weights), with the estimated
  ``d0``;
* Segway: the nominal law ``k(x_hat)`` (paper eq_segway2) on the ESO state estimate (it needs
  the full state, of which only ``p`` and ``phi`` are measured);
* a plant of the model API: the env's ``nominal_control(x_hat)`` on the ESO state estimate, if
  it declares one (the point mass: a PD law to the goal that ignores the obstacle).

It is evaluated at its design rate, one action per control period (``action_repeat=1``): the
return sums the same per-period reward as the RL arms', whose decisions are held for
``action_repeat`` periods.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import replace
from typing import Any

import numpy as np

import esor_gym
from agents.envs import EnvConfig, EstimateObservation, make_env, plant_model
from agents.errors import ConfigError, NoReferenceController
from shields.barriers import ACCSpeedCLF
from shields.core import clf_argmin

__all__ = ["ReferenceController", "evaluate_reference"]


class ReferenceController:
    """The nominal controller of ``env_config``'s plant, with SB3's ``predict`` signature.

    Args:
        env_config: the env the controller will act on; its ``features`` must be
            ``"estimates"`` (the controller needs the ESO's estimates).
    """

    def __init__(self, env_config: EnvConfig) -> None:
        if env_config.features != "estimates":
            raise ConfigError(
                "the reference controller needs features='estimates' (it acts on the ESO's "
                f"state and disturbance estimates), got {env_config.features!r}"
            )
        env = make_env(
            replace(env_config, shield="none", shield_kwargs={}, intervention_penalty=0.0),
            monitor=False,
        )
        try:
            e: Any = env
            while not isinstance(e, EstimateObservation):
                e = e.env
            names = list(e.obs_names)
            self._centre = np.array(e._centre, dtype=np.float64)
            self._scale = np.array(e._scale, dtype=np.float64)
            base: Any = env.unwrapped
            self.model = base.model
            model = plant_model(env)
            action_space: Any = env.action_space
        finally:
            env.close()
        self.env_id = env_config.env
        self._law: Any = None
        if model is not None:
            # a user's plant: its own law, and the affine map of the model's input bounds onto
            # the env's actions (the shield's map; the bounds need not be symmetric)
            law = getattr(base, "nominal_control", None)
            if law is None:
                raise NoReferenceController(
                    f"no reference controller for {type(base).__name__}: the env declares no "
                    "nominal_control(x) method"
                )
            from shields.wrappers import _affine_maps

            self._idx = np.array([names.index(f"x_hat.{n}") for n in model.state_names])
            self._law = law
            self._to_action = _affine_maps(action_space, model.input_low, model.input_high)[1]
            self._a_low = np.asarray(action_space.low, dtype=np.float32)
            self._a_high = np.asarray(action_space.high, dtype=np.float32)
        elif isinstance(base, esor_gym.ACCEnv):
            self.u_max = float(base.u_max)
            self._idx = np.array([names.index("x_hat.v_f"), names.index("d_hat.d0")])
            self._clf = ACCSpeedCLF(self.model)
            self._w = 1.0 / (self.u_max * self.u_max)
            self._p = 1e-3  # the shield's default clf_weight
        elif isinstance(base, esor_gym.SegwayEnv):
            self.u_max = float(base.u_max)
            self._idx = np.array([names.index(f"x_hat.{n}") for n in ("p", "phi", "v", "omega")])
        else:  # pragma: no cover - make_env accepts only these
            raise ConfigError(f"no reference controller for {type(base).__name__}")
        self._acc = isinstance(base, esor_gym.ACCEnv)

    def control(self, features: np.ndarray) -> Any:
        """The input [N or V] for one unscaled feature vector (an array for several inputs)."""
        x = features[self._idx]
        if self._law is not None:
            return np.asarray(self._law(x), dtype=np.float64)
        if self._acc:
            v, d0 = float(x[0]), float(x[1])
            cu, c0, cd0 = self._clf.row(v)
            return float(clf_argmin(self.model.drag(v), cu, -(c0 + cd0 * d0), self._w, self._p))
        return float(self.model.nominal_law(x))

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3's ``predict``: the normalised action in ``[-1, 1]`` for one observation."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != self._centre.shape:
            raise ValueError(
                f"the reference controller takes one observation of shape {self._centre.shape}, "
                f"got {obs.shape}"
            )
        u = self.control(obs * self._scale + self._centre)
        if self._law is not None:
            return np.clip(self._to_action(u), self._a_low, self._a_high), None
        return np.array([np.clip(u / self.u_max, -1.0, 1.0)], dtype=np.float32), None


def evaluate_reference(
    env_config: EnvConfig,
    *,
    shields: Iterable[str] = ("esor", "none"),
    episodes: int = 10,
    seed: int = 10_000,
    env_kwargs: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """:func:`agents.evaluation.evaluate_settings` of the reference controller, one action per
    period, on the episodes a run with ``env_config`` is evaluated on (same seeds, same env)."""
    from agents.evaluation import evaluate_settings

    cfg = replace(env_config, action_repeat=1, intervention_penalty=0.0)
    return evaluate_settings(
        ReferenceController(cfg),
        cfg,
        shields=shields,
        episodes=episodes,
        seed=seed,
        env_kwargs=env_kwargs,
    )
