"""PPO with the shield's corrections as a supervised target for the policy's mean action.

Behind a shield, the intervention penalty ``w ((u_safe - u_ref) / u_max)^2`` reaches the policy
only through PPO's score-function gradient: where the shield's bound binds, the applied action
(and so the task reward and the next state) does not depend on the proposal, the penalty is the
only term of the advantage that does, and its share of the advantage is of the order of
``w * gap * sigma`` (``gap`` the correction, ``sigma`` the exploration noise) against the
return's noise. On the Segway the trained policies' means stay about 0.3-0.6 (normalised) past
the shield's bound in the states the shield corrects, in every episode's start-up transient;
without the shield those proposals tip the body over the pitch limit.

:class:`ShieldImitationPPO` adds the same objective with its pathwise gradient: after each PPO
update, ``imitation_epochs`` passes of minibatch gradient steps on

    imitation_coef * sum_i w_i max(0, c_i . (clip(mu(o_i)) - u_safe_i))^2 / sum_i w_i

over the rollout's decisions that the shield corrected, with ``mu`` the policy's mean action
(clipped to the action box), ``u_safe_i`` the mean applied action over the decision's corrected
periods (``info["u_safe_corrected"]`` from :class:`agents.envs.ActionRepeat`), ``c_i`` the unit
vector from ``u_safe_i`` towards the sampled proposal (the direction the shield cut it from;
for a 1-D action the sign of ``u_ref_i - u_safe_i``) and ``w_i`` the fraction of the decision's
periods that were corrected. The loss is one-sided: only the mean's part past the correction,
along the cut, is pulled back; a sample that the
exploration noise carried past the bound says nothing against a mean inside it (a two-sided
target pulled such means onto the boundary, and with ``imitation_coef = 1`` the Segway seeds
fell in 7 and 10 of 10 episodes without the shield). Where the bound binds this is the
intervention penalty of the mean action; it is zero for a policy that needs no correction, and
it leaves the uncorrected decisions to PPO. Logged: ``imitation/loss`` (before the update) and
``imitation/fraction`` (share of the rollout's decisions corrected). With several inputs (the
point mass) the cut is the normal of the constraints the shield met, and motion of the mean
along them is left to PPO.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList

from agents.callbacks import StepHook

__all__ = ["ShieldImitationPPO"]


class ShieldImitationPPO(PPO):
    """SB3 PPO plus a supervised step towards the shield's corrections (module docstring).

    Args:
        imitation_coef: weight of the supervised loss (> 0).
        imitation_epochs: passes over the corrected decisions per update (>= 1; default: PPO's
            ``n_epochs``).
        **kwargs: SB3's PPO arguments.
    """

    def __init__(
        self,
        *args: Any,
        imitation_coef: float = 1.0,
        imitation_epochs: int | None = None,
        **kwargs: Any,
    ) -> None:
        if not np.isfinite(imitation_coef) or imitation_coef <= 0:
            raise ValueError(f"imitation_coef must be a finite number > 0, got {imitation_coef!r}")
        if imitation_epochs is not None and int(imitation_epochs) < 1:
            raise ValueError(f"imitation_epochs must be >= 1, got {imitation_epochs!r}")
        self.imitation_coef = float(imitation_coef)
        self.imitation_epochs = None if imitation_epochs is None else int(imitation_epochs)
        #: ``(before, after)`` the last supervised step, on the rollout's corrected decisions.
        self.last_imitation_loss = (float("nan"), float("nan"))
        self._obs: list[np.ndarray] = []
        self._targets: list[np.ndarray] = []
        self._weights: list[np.ndarray] = []
        self._dirs: list[np.ndarray] = []
        super().__init__(*args, **kwargs)
        shape = getattr(self.action_space, "shape", None)
        if not isinstance(self.action_space, spaces.Box) or shape is None or len(shape) != 1:
            raise ValueError(
                f"ShieldImitationPPO needs a Box action of one dimension, got {self.action_space}"
            )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_obs", "_targets", "_weights", "_dirs"]

    def _record_step(self, infos: list[dict[str, Any]], actions: np.ndarray) -> None:
        n_act = len(infos)
        proposal = np.asarray(actions, dtype=np.float64).reshape(n_act, -1)
        target = np.zeros_like(proposal)
        direction = np.zeros_like(proposal)
        weight = np.zeros(n_act)
        for k, info in enumerate(infos):
            n = float(info.get("period_interventions", 0))
            if n > 0 and "u_safe_corrected" in info:
                target[k] = np.asarray(info["u_safe_corrected"], dtype=np.float64).reshape(-1)
                weight[k] = n / max(float(info.get("periods", 1)), 1.0)
                cut = proposal[k] - target[k]
                norm = float(np.sqrt(cut @ cut))
                if norm > 0.0:
                    direction[k] = cut / norm
        # Called before SB3 stores the step: ``_last_obs`` is the decision's observation.
        self._obs.append(np.array(self._last_obs, dtype=np.float32, copy=True))
        self._targets.append(target)
        self._weights.append(weight)
        self._dirs.append(direction)

    def collect_rollouts(
        self, env: Any, callback: Any, rollout_buffer: Any, n_rollout_steps: int
    ) -> bool:
        self._obs, self._targets, self._weights, self._dirs = [], [], [], []
        both = CallbackList(
            [
                callback,
                StepHook(lambda loc: self._record_step(loc["infos"], loc["clipped_actions"])),
            ]
        )
        both.init_callback(self)
        return super().collect_rollouts(env, both, rollout_buffer, n_rollout_steps)

    def train(self) -> None:
        super().train()
        self._imitation_step()

    def _imitation_step(self) -> None:
        if not self._targets:
            return
        obs = np.concatenate(self._obs).reshape(-1, int(np.prod(self._obs[0].shape[1:])))
        n_dim = self._targets[0].shape[1]
        target = np.stack(self._targets).reshape(-1, n_dim)
        weight = np.stack(self._weights).reshape(-1)
        direction = np.stack(self._dirs).reshape(-1, n_dim)
        idx = np.flatnonzero(weight > 0)
        self.logger.record("imitation/fraction", idx.size / max(weight.size, 1))
        if idx.size == 0:
            return
        obs_t = th.as_tensor(obs[idx], dtype=th.float32, device=self.device)
        tgt_t = th.as_tensor(target[idx], dtype=th.float32, device=self.device)
        w_t = th.as_tensor(weight[idx], dtype=th.float32, device=self.device)
        dir_t = th.as_tensor(direction[idx], dtype=th.float32, device=self.device)
        box: Any = self.action_space  # a Box (checked at construction)
        low = th.as_tensor(box.low, dtype=th.float32, device=self.device)
        high = th.as_tensor(box.high, dtype=th.float32, device=self.device)

        def loss_of(sel: np.ndarray) -> th.Tensor:
            dist: Any = self.policy.get_distribution(obs_t[sel]).distribution
            mu = th.clamp(dist.mean, low, high)
            w = w_t[sel]
            # One-sided: only the mean's part past the correction, along the cut, is pulled back.
            gap = th.relu(((mu - tgt_t[sel]) * dir_t[sel]).sum(dim=1))
            return self.imitation_coef * (w * gap**2).sum() / w.sum()

        self.policy.set_training_mode(True)
        every = np.arange(idx.size)
        with th.no_grad():
            before = float(loss_of(every))
        self.logger.record("imitation/loss", before)
        epochs = self.n_epochs if self.imitation_epochs is None else self.imitation_epochs
        for _ in range(epochs):
            order = th.randperm(idx.size).numpy()
            for start in range(0, idx.size, self.batch_size):
                loss = loss_of(order[start : start + self.batch_size])
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
        with th.no_grad():
            self.last_imitation_loss = (before, float(loss_of(every)))
