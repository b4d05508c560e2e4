"""PPO-Lagrangian: PPO with the safety cost as a constraint (the constrained-RL baseline).

The problem is ``max_pi J_r(pi)`` subject to ``J_c(pi) <= d``, where ``J_c`` is the expected
episode cost (here the number of control periods with ``h < 0``, ``info["cost"]``) and ``d`` the
budget per episode (``cost_budget``, default 0). Its Lagrangian relaxation
``min_{lambda >= 0} max_pi J_r - lambda (J_c - d)`` is solved by alternating:

* a PPO step on the advantage ``(A_r - lambda A_c) / (1 + lambda)`` (the normalised form of
  OmniSafe's PPOLag), with ``A_c`` the GAE advantage of the cost under a separate cost critic
  (an MLP on the observation, trained by regression on the cost returns);
* a dual step on the multiplier from the mean cost of the episodes finished in the rollout:
  gradient ascent ``lambda <- max(0, lambda + lr (J_c - d))`` or, with ``pid=(Kp, Ki, Kd)``,
  the PID Lagrangian of Stooke, Achiam and Abbeel (2020):
  ``I <- max(0, I + e)``, ``lambda = max(0, Kp e + Ki I + Kd max(0, J_c - J_c_prev))``,
  ``e = J_c - d``.

A termination in violation (a fall, a collision: ``info["cost"] > 0`` on the decision that
ends the episode) leaves a state that stays unsafe: with ``absorbing_failure=True`` (default)
every remaining period up to the time limit counts as cost, in the measured episode cost
(undiscounted) and in the cost returns (discounted). A termination without a violation (the
point mass leaving its arena) adds nothing: it is a task failure, which the reward prices. Without
it, ending the episode early is the cheapest way to stop violating, and the Lagrangian learns to
fall. This needs ``info["t"]`` and the env attributes ``max_episode_seconds`` and
``decision_period`` (:func:`agents.envs.make_env` has them); elsewhere a termination adds
nothing. The cost critic predicts values in units of ``cost_value_scale`` (costs are hundreds
of periods per episode; an output layer starting near 0 reaches that only in units).

It reuses SB3's PPO whole: the costs are recorded during ``collect_rollouts`` by a callback,
the cost critic is evaluated on the rollout buffer's observations afterwards, and the combined
advantage replaces the buffer's before SB3's ``train`` runs. Logged: ``lagrangian/lambda``,
``lagrangian/episode_cost``, ``lagrangian/cost_value_loss`` and
``lagrangian/cost_explained_variance`` (of the cost returns by the cost critic, before its
update, as SB3's ``train/explained_variance`` for the reward).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.utils import explained_variance

from agents.callbacks import StepHook

__all__ = ["PPOLagrangian"]


class PPOLagrangian(PPO):
    """SB3 PPO with a cost critic and a Lagrange multiplier (see the module docstring).

    Args:
        cost_budget: ``d``, allowed expected cost per episode (>= 0).
        lagrangian_lr: dual ascent step on ``lambda`` (gradient form).
        lambda_init: initial multiplier (>= 0).
        pid: ``(Kp, Ki, Kd)`` for the PID Lagrangian instead of gradient ascent (None: off).
        lambda_max: upper clip of the multiplier (None: unbounded). With ``cost_budget=0`` the
            dual step never lowers lambda (the cost is never below the budget), so a cap
            keeps some weight on the reward.
        cost_vf_lr: learning rate of the cost critic.
        cost_vf_epochs: regression epochs of the cost critic per rollout.
        cost_net_arch: hidden layers of the cost critic.
        cost_value_scale: unit of the cost critic's output (> 0).
        absorbing_failure: count the periods after a termination as cost (see above).
        **kwargs: SB3's PPO arguments.
    """

    def __init__(
        self,
        *args: Any,
        cost_budget: float = 0.0,
        lagrangian_lr: float = 0.05,
        lambda_init: float = 0.0,
        pid: Sequence[float] | None = None,
        lambda_max: float | None = None,
        cost_vf_lr: float = 1e-3,
        cost_vf_epochs: int = 5,
        cost_net_arch: Sequence[int] = (64, 64),
        cost_value_scale: float = 100.0,
        absorbing_failure: bool = True,
        **kwargs: Any,
    ) -> None:
        if not np.isfinite(cost_budget) or cost_budget < 0:
            raise ValueError(f"cost_budget must be a finite number >= 0, got {cost_budget!r}")
        if not np.isfinite(lagrangian_lr) or lagrangian_lr <= 0:
            raise ValueError(f"lagrangian_lr must be > 0, got {lagrangian_lr!r}")
        if not np.isfinite(lambda_init) or lambda_init < 0:
            raise ValueError(f"lambda_init must be >= 0, got {lambda_init!r}")
        if pid is not None and (len(pid) != 3 or any(not np.isfinite(g) or g < 0 for g in pid)):
            raise ValueError(f"pid must be three gains (Kp, Ki, Kd) >= 0, got {pid!r}")
        if lambda_max is not None and (not np.isfinite(lambda_max) or lambda_max < lambda_init):
            raise ValueError(
                f"lambda_max must be a finite number >= lambda_init, got {lambda_max!r}"
            )
        if int(cost_vf_epochs) < 1 or not np.isfinite(cost_vf_lr) or cost_vf_lr <= 0:
            raise ValueError("cost_vf_epochs must be >= 1 and cost_vf_lr > 0")
        if not np.isfinite(cost_value_scale) or cost_value_scale <= 0:
            raise ValueError(f"cost_value_scale must be > 0, got {cost_value_scale!r}")
        self.cost_value_scale = float(cost_value_scale)
        self.absorbing_failure = bool(absorbing_failure)
        self.lambda_max = None if lambda_max is None else float(lambda_max)
        self.cost_budget = float(cost_budget)
        self.lagrangian_lr = float(lagrangian_lr)
        self.lagrange_multiplier = float(lambda_init)
        self.pid = None if pid is None else tuple(float(g) for g in pid)
        self.cost_vf_lr = float(cost_vf_lr)
        self.cost_vf_epochs = int(cost_vf_epochs)
        self.cost_net_arch = tuple(int(n) for n in cost_net_arch)
        self._pid_integral = 0.0
        self._prev_cost: float | None = None
        self.last_episode_cost = float("nan")
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if not isinstance(self.observation_space, spaces.Box):
            raise ValueError(
                "PPOLagrangian's cost critic needs a Box observation space, got "
                f"{type(self.observation_space).__name__}"
            )
        n_obs = int(np.prod(self.observation_space.shape))
        layers: list[th.nn.Module] = []
        width = n_obs
        for h in self.cost_net_arch:
            layers += [th.nn.Linear(width, h), th.nn.Tanh()]
            width = h
        layers.append(th.nn.Linear(width, 1))
        self.cost_critic = th.nn.Sequential(*layers).to(self.device)
        self.cost_optimizer = th.optim.Adam(self.cost_critic.parameters(), lr=self.cost_vf_lr)
        self._ep_cost = np.zeros(self.n_envs)
        self._reset_rollout_record()

    # -- rollouts ---------------------------------------------------------------------------------
    def _reset_rollout_record(self) -> None:
        self._costs: list[np.ndarray] = []
        self._truncated_obs: list[list[tuple[int, np.ndarray]]] = []
        self._finished_costs: list[float] = []

    def _horizon(self) -> tuple[float, float, float] | None:
        """``(episode seconds, decision period, control period)`` of the training env, if known."""
        if not hasattr(self, "_horizon_cache"):
            try:
                env: Any = self.env
                self._horizon_cache: tuple[float, float, float] | None = tuple(  # type: ignore[assignment]
                    float(env.get_attr(name, 0)[0])
                    for name in ("max_episode_seconds", "decision_period", "dt")
                )
            except (AttributeError, TypeError, ValueError):
                self._horizon_cache = None
        return self._horizon_cache

    def _failure_cost(self, info: dict[str, Any]) -> tuple[float, float]:
        """(undiscounted, discounted) cost of the periods a termination cuts off: every period
        left until the time limit, ``repeat`` per decision, discounting per decision."""
        horizon = self._horizon() if self.absorbing_failure else None
        if horizon is None or "t" not in info:
            return 0.0, 0.0
        t_max, period, dt = horizon
        n_left = max(0, round((t_max - float(info["t"])) / period))  # decisions cut off
        repeat = max(1, round(period / dt))
        g = self.gamma
        disc = repeat * g * (1.0 - g**n_left) / (1.0 - g) if g < 1 else float(repeat * n_left)
        return float(n_left * repeat), float(disc)

    def _record_step(self, infos: list[dict[str, Any]], dones: np.ndarray) -> None:
        cost = np.array([float(i.get("cost", 0.0)) for i in infos])
        self._ep_cost += cost
        trunc = []
        for k, (info, done) in enumerate(zip(infos, dones, strict=True)):
            if done:
                truncated = bool(info.get("TimeLimit.truncated", False))
                if not truncated and float(info.get("cost", 0.0)) > 0.0:
                    # an absorbing failure: the rest of the episode is unsafe
                    extra, extra_disc = self._failure_cost(info)
                    self._ep_cost[k] += extra
                    cost[k] += extra_disc
                self._finished_costs.append(float(self._ep_cost[k]))
                self._ep_cost[k] = 0.0
                if truncated and "terminal_observation" in info:
                    trunc.append((k, np.asarray(info["terminal_observation"])))
        self._costs.append(cost)
        self._truncated_obs.append(trunc)

    def collect_rollouts(
        self, env: Any, callback: Any, rollout_buffer: Any, n_rollout_steps: int
    ) -> bool:
        self._reset_rollout_record()
        both = CallbackList(
            [callback, StepHook(lambda loc: self._record_step(loc["infos"], loc["dones"]))]
        )
        both.init_callback(self)
        ok = super().collect_rollouts(env, both, rollout_buffer, n_rollout_steps)
        if ok:
            self._cost_advantages(rollout_buffer)
        return ok

    def _cost_value(self, obs: np.ndarray) -> np.ndarray:
        with th.no_grad():
            x = th.as_tensor(obs, dtype=th.float32, device=self.device).reshape(len(obs), -1)
            return self.cost_value_scale * self.cost_critic(x).squeeze(-1).cpu().numpy()

    def _cost_advantages(self, buf: Any) -> None:
        """GAE of the cost over the rollout, with the cost critic, as SB3 does for the reward."""
        n, m = buf.buffer_size, buf.n_envs
        obs = buf.observations.reshape(n * m, -1)  # step-major, as the cost arrays
        self._cost_obs = obs.copy()
        values = self._cost_value(obs).reshape(n, m)
        costs = np.array(self._costs, dtype=np.float64)
        for step, trunc in enumerate(self._truncated_obs):  # bootstrap time-limit truncations
            for k, terminal in trunc:
                costs[step, k] += self.gamma * float(self._cost_value(terminal[None])[0])
        last = self._cost_value(np.asarray(self._last_obs).reshape(m, -1))
        adv = np.zeros((n, m))
        gae = np.zeros(m)
        assert self._last_episode_starts is not None  # set by SB3 before the first rollout
        for step in reversed(range(n)):
            if step == n - 1:
                non_terminal = 1.0 - self._last_episode_starts.astype(np.float64)
                next_values = last
            else:
                non_terminal = 1.0 - buf.episode_starts[step + 1]
                next_values = values[step + 1]
            delta = costs[step] + self.gamma * next_values * non_terminal - values[step]
            gae = delta + self.gamma * self.gae_lambda * non_terminal * gae
            adv[step] = gae
        self._cost_adv = adv
        self._cost_returns = adv + values
        self._cost_explained = float(
            explained_variance(values.reshape(-1), self._cost_returns.reshape(-1))
        )

    # -- updates ---------------------------------------------------------------------------------
    def update_multiplier(self, episode_cost: float) -> float:
        """One dual step from the mean episode cost ``J_c`` of the last rollout; returns lambda."""
        err = episode_cost - self.cost_budget
        if self.pid is None:
            self.lagrange_multiplier = max(0.0, self.lagrange_multiplier + self.lagrangian_lr * err)
        else:
            kp, ki, kd = self.pid
            self._pid_integral = max(0.0, self._pid_integral + err)
            deriv = 0.0 if self._prev_cost is None else max(0.0, episode_cost - self._prev_cost)
            self.lagrange_multiplier = max(0.0, kp * err + ki * self._pid_integral + kd * deriv)
        if self.lambda_max is not None:
            self.lagrange_multiplier = min(self.lagrange_multiplier, self.lambda_max)
        self._prev_cost = episode_cost
        return self.lagrange_multiplier

    def train(self) -> None:
        if self._finished_costs:
            self.last_episode_cost = float(np.mean(self._finished_costs))
            self.update_multiplier(self.last_episode_cost)
        lam = self.lagrange_multiplier
        buf = self.rollout_buffer
        buf.advantages = ((buf.advantages - lam * self._cost_adv) / (1.0 + lam)).astype(
            buf.advantages.dtype
        )
        super().train()
        loss = self._train_cost_critic()
        self.logger.record("lagrangian/lambda", lam)
        self.logger.record("lagrangian/episode_cost", self.last_episode_cost)
        self.logger.record("lagrangian/cost_value_loss", loss)
        self.logger.record("lagrangian/cost_explained_variance", self._cost_explained)

    def _train_cost_critic(self) -> float:
        # The observations as they were when the cost returns were computed: SB3's train() has
        # since swapped the buffer's arrays to env-major order (RolloutBuffer.get), while the
        # returns are step-major; with n_envs > 1 the buffer's rows no longer match them.
        obs = th.as_tensor(self._cost_obs, dtype=th.float32, device=self.device)
        target = th.as_tensor(
            self._cost_returns.reshape(-1) / self.cost_value_scale,
            dtype=th.float32,
            device=self.device,
        )
        size = len(obs)
        batch = min(self.batch_size, size)
        loss_value = 0.0
        for _ in range(self.cost_vf_epochs):
            perm = th.randperm(size, device=self.device)
            for start in range(0, size, batch):
                idx = perm[start : start + batch]
                loss = th.nn.functional.mse_loss(
                    self.cost_critic(obs[idx]).squeeze(-1), target[idx]
                )
                self.cost_optimizer.zero_grad()
                loss.backward()
                self.cost_optimizer.step()
                loss_value = float(loss.item())
        return loss_value

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "cost_critic",
            "cost_optimizer",
            "_costs",
            "_truncated_obs",
            "_finished_costs",
            "_cost_adv",
            "_cost_obs",
            "_cost_returns",
            "_cost_explained",
            "_horizon_cache",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return [*state_dicts, "cost_critic", "cost_optimizer"], tensors
