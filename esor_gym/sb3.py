"""Stable-Baselines3 adapter: an ``esor_gym`` vector env (or any SAME_STEP gymnasium VectorEnv)
as an SB3 ``VecEnv``, so that SB3 algorithms train on the natively vectorised environments.

Example::

    venv = gym.make_vec("esor_gym/ACC-v0", num_envs=16, vectorization_mode="vector_entry_point")
    model = PPO("MlpPolicy", VecMonitor(SB3VecEnv(venv)))

Semantics follow SB3's ``DummyVecEnv``: ``step_wait`` returns ``(obs, rewards, dones, infos)``
with ``dones = terminated | truncated``; on a done step the observation already starts the next
episode (gymnasium's ``AutoresetMode.SAME_STEP``, which the adapter requires) and
``infos[i]["terminal_observation"]`` holds the last one, ``infos[i]["TimeLimit.truncated"]``
whether the episode was cut by the time limit. ``seed(s)`` seeds sub-env i with ``s + i`` at the
next reset, as ``DummyVecEnv`` does.

SB3 wants one info dict per sub-env; building N dicts is the one per-env Python loop of the step,
so only the keys in ``info_keys`` (default: ``cost``) are copied into them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

__all__ = ["SB3VecEnv"]


class SB3VecEnv(VecEnv):
    """A gymnasium ``VectorEnv`` with SAME_STEP autoreset, seen through SB3's ``VecEnv`` API.

    Args:
        venv: the vector env (e.g. from ``gym.make_vec(..., vectorization_mode=
            "vector_entry_point")``, optionally a :class:`shields.batch.ShieldedVectorEnv`).
        info_keys: keys of the vector info (arrays with one row per sub-env) copied into each
            sub-env's info dict every step.
    """

    def __init__(self, venv: VectorEnv, info_keys: Iterable[str] = ("cost",)) -> None:
        if venv.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError(
                "SB3VecEnv needs AutoresetMode.SAME_STEP (SB3's convention); got "
                f"{venv.metadata.get('autoreset_mode')!r}"
            )
        self.venv = venv
        self.info_keys = tuple(info_keys)
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        seeds = self._seeds if any(s is not None for s in self._seeds) else None
        options = self._options[0] if self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=options)  # type: ignore[arg-type]  # a seed per sub-env; gymnasium types one
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._split(info, self.info_keys)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos = self._split(info, self.info_keys)
        if dones.any():
            final_obs = info["final_obs"]
            done_rows = np.flatnonzero(dones).tolist()
            # A finished sub-env's row of ``info`` is its next episode's reset; SB3 (as
            # DummyVecEnv) reports the step that ended the episode: its values are in
            # final_info (the cost of a collision, for one).
            final = info.get("final_info") or {}
            for key in self.info_keys:
                if key in final:
                    rows = self._rows(final[key])
                    mask = final.get("_" + key, dones)
                    for i in done_rows:
                        if mask[i]:
                            infos[i][key] = rows[i]
            for i in done_rows:
                infos[i]["terminal_observation"] = final_obs[i]
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), dones, infos

    def _split(self, info: dict[str, Any], keys: Sequence[str]) -> list[dict[str, Any]]:
        """One dict per sub-env with the rows of ``keys`` (the loop SB3's API requires)."""
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key in keys:
            if key in info:
                for d, v in zip(infos, self._rows(info[key]), strict=True):
                    d[key] = v
        return infos

    def _rows(self, value: Any) -> list[Any]:
        """A vector-info value as one entry per sub-env: an array's rows (as Python values), a
        dict of them (``info["shield"]`` of the shielded vector envs) as one dict per sub-env
        without its ``_key`` masks, anything else (a flag shared by all) repeated."""
        N = self.num_envs
        if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == N:
            return value.tolist() if value.dtype != object else list(value)
        if isinstance(value, dict):
            cols = {k: self._rows(v) for k, v in value.items() if not str(k).startswith("_")}
            # a key a sub-env did not report (its "_key" mask False) is left out of its dict
            masks = {k: value["_" + str(k)] for k in cols if "_" + str(k) in value}
            return [
                {k: c[i] for k, c in cols.items() if k not in masks or masks[k][i]}
                for i in range(N)
            ]
        return [value] * N

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """The vector env's attribute, once per requested sub-env (they share it)."""
        return [getattr(self.venv.unwrapped, attr_name)] * len(list(self._get_indices(indices)))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call the vector env's method once; its result is returned for each sub-env."""
        result = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [result] * len(list(self._get_indices(indices)))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """No sub-env is a wrapped single env (SB3 asks this for ``Monitor``)."""
        return [False] * len(list(self._get_indices(indices)))
