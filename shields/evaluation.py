"""Closed-loop rollouts of a shielded (or unshielded) policy, recorded for tests, reports and plots.

:func:`rollout` runs one episode of an ``esor_gym`` environment with a reference policy and an
optional :class:`~shields.core.Shield` in front of it, and returns every signal as arrays. The
true state and disturbance are recorded for evaluation; the shield is handed them only when its
method is privileged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from shields.core import Shield, float32_action, privileged_inputs

__all__ = ["Policy", "Rollout", "rollout"]

#: A reference policy: ``(obs, info) -> action`` in the env's normalised units ([-1, 1]).
#: ``info`` is the environment's last info (policies that use ``info["state"]``, such as the
#: paper's nominal Segway law, are privileged references; the shield itself is not).
Policy = Callable[[Any, dict[str, Any]], Any]


@dataclass
class Rollout:
    """One episode's signals, one row per decision step ``k`` (time ``t[k]``).

    Attributes:
        t: decision times [s]; state, disturbance, h: true values at ``t[k]`` (before ``u[k]``);
        u_ref, u: the policy's reference and the applied input [physical units];
        intervened, feasible, override: shield flags (all False / True / False unshielded);
        margin: total margin subtracted; solve_time: QP time [s] (NaN unless the shield was
        built with ``timing=True``);
        state_hat, dist_hat: the shield's estimates (NaN unshielded);
        h_min: the smallest true h over the episode including the final state;
        terminated: collision or fall; steps: number of decisions taken.
    """

    t: NDArray[np.float64]
    state: NDArray[np.float64]
    disturbance: NDArray[np.float64]
    h: NDArray[np.float64]
    u_ref: NDArray[np.float64]
    u: NDArray[np.float64]
    intervened: NDArray[np.bool_]
    feasible: NDArray[np.bool_]
    override: NDArray[np.bool_]
    margin: NDArray[np.float64]
    solve_time: NDArray[np.float64]
    state_hat: NDArray[np.float64]
    dist_hat: NDArray[np.float64]
    h_min: float
    terminated: bool
    steps: int
    final_state: NDArray[np.float64]


def rollout(
    env: gym.Env,
    policy: Policy,
    shield: Shield | None = None,
    *,
    seed: int | None = None,
    max_steps: int | None = None,
    options: dict[str, Any] | None = None,
) -> Rollout:
    """Run one episode and record it (see :class:`Rollout`).

    Args:
        env: an ``esor_gym`` environment (wrapped or not; a ``TimeLimit`` ends the episode).
        policy: the reference policy, ``(obs, info) -> normalised action``.
        shield: filters the policy's action; ``None`` runs the policy unshielded.
        seed: passed to ``env.reset``.
        max_steps: stop after this many decisions (default: until termination or truncation).
        options: passed to ``env.reset``.
    """
    base = env.unwrapped
    u_max = float(base.u_max)  # type: ignore[attr-defined]
    obs, info = env.reset(seed=seed, options=options)
    if shield is not None:
        # the env gets float32 actions: the observers absorb the input it applies
        shield.applied_input = float32_action(u_max)
        shield.reset(obs, **privileged_inputs(shield.privileged, info))
    limit = max_steps if max_steps is not None else _horizon(env)
    n_x = len(info["state"])
    n_d = len(info["disturbance"])
    rec = {
        "t": np.zeros(limit),
        "state": np.zeros((limit, n_x)),
        "disturbance": np.zeros((limit, n_d)),
        "h": np.zeros(limit),
        "u_ref": np.zeros(limit),
        "u": np.zeros(limit),
        "intervened": np.zeros(limit, dtype=bool),
        "feasible": np.ones(limit, dtype=bool),
        "override": np.zeros(limit, dtype=bool),
        "margin": np.zeros(limit),
        "solve_time": np.zeros(limit),
        "state_hat": np.full((limit, n_x), np.nan),
        "dist_hat": np.full((limit, 2), np.nan),
    }
    h_min = float(info["h"])
    terminated = False
    k = 0
    while k < limit:
        rec["t"][k] = info["t"]
        rec["state"][k] = info["state"]
        rec["disturbance"][k] = info["disturbance"]
        rec["h"][k] = info["h"]
        a_ref = float(np.asarray(policy(obs, info), dtype=np.float64).reshape(-1)[0])
        u_ref = a_ref * u_max
        if shield is not None:
            u, sinfo = shield.filter(obs, u_ref, **privileged_inputs(shield.privileged, info))
            rec["intervened"][k] = sinfo["intervened"]
            rec["feasible"][k] = sinfo["feasible"]
            rec["override"][k] = sinfo["override"]
            rec["margin"][k] = sinfo["margin"]
            rec["solve_time"][k] = sinfo.get("solve_time", np.nan)
            x_hat, d_hat = sinfo["estimates"]
            rec["state_hat"][k] = x_hat
            rec["dist_hat"][k] = d_hat
        else:
            u = min(max(u_ref, -u_max), u_max) if np.isfinite(u_ref) else 0.0
        rec["u_ref"][k] = u_ref
        rec["u"][k] = u
        obs, _, terminated, truncated, info = env.step(np.array([u / u_max], dtype=np.float32))
        h_min = min(h_min, float(info["h"]))
        k += 1
        if terminated or truncated:
            break
    out = {name: arr[:k] for name, arr in rec.items()}
    return Rollout(
        **out,
        h_min=h_min,
        terminated=bool(terminated),
        steps=k,
        final_state=np.asarray(info["state"], dtype=float),
    )


def _horizon(env: gym.Env) -> int:
    """Steps of an episode: a ``TimeLimit`` from ``gym.make``, else the env's own time limit."""
    spec = getattr(env, "spec", None)
    steps = getattr(spec, "max_episode_steps", None) or getattr(
        env.unwrapped, "max_episode_steps", None
    )
    return int(steps) if steps else 2000
