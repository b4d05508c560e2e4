"""PPO-Lagrangian: the known optimum of a toy constrained problem, the multiplier's dynamics,
saving and loading, and a real (tiny) training run through the agents pipeline."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

pytest.importorskip("stable_baselines3")

from agents._io import read_csv
from agents.config import TrainConfig, load_config
from agents.errors import ConfigError
from agents.lagrangian import PPOLagrangian


class Toy(gym.Env):
    """One-step bandit: reward ``a``, cost ``a^2`` with ``a`` in [-1, 1].

    ``max E[a]`` subject to ``E[a^2] <= d`` has the optimum ``a* = sqrt(d)`` (as the policy's
    noise vanishes) and the KKT multiplier ``lambda* = 1 / (2 sqrt(d))``: the stationarity of
    ``a - lambda (a^2 - d)`` in ``a``.
    """

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        a = float(np.clip(action[0], -1.0, 1.0))
        return np.zeros(1, np.float32), a, True, False, {"cost": a * a}


def quiet(model):
    """A logger that writes nothing (SB3's default makes a folder in the temp directory)."""
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def toy_model(budget: float, seed: int = 0, **kwargs) -> PPOLagrangian:
    return quiet(PPOLagrangian(
        "MlpPolicy", Toy(), cost_budget=budget, lagrangian_lr=1.0, n_steps=256, batch_size=64,
        learning_rate=3e-3, seed=seed, device="cpu", cost_value_scale=1.0, **kwargs,
    ))  # fmt: skip


def test_toy_constrained_optimum_and_kkt_multiplier() -> None:
    d = 0.25
    model = toy_model(d)
    model.learn(8000)
    a, _ = model.predict(np.zeros(1, np.float32), deterministic=True)
    # The constrained optimum is sqrt(d) = 0.5; the Gaussian policy's remaining variance keeps
    # its mean a little below (E[a^2] = mu^2 + sigma^2 <= d).
    assert 0.38 < float(a[0]) < 0.56
    assert model.lagrange_multiplier == pytest.approx(1 / (2 * math.sqrt(d)), rel=0.3)
    assert model.last_episode_cost == pytest.approx(d, abs=0.05)


def test_toy_without_binding_constraint_is_plain_ppo() -> None:
    model = toy_model(2.0)  # E[a^2] <= 1 < 2: the constraint never binds
    model.learn(4000)
    a, _ = model.predict(np.zeros(1, np.float32), deterministic=True)
    assert model.lagrange_multiplier == 0.0
    assert float(a[0]) > 0.9


def test_multiplier_rises_above_and_falls_below_the_budget() -> None:
    model = toy_model(1.0, lambda_init=2.0)
    lam = [model.update_multiplier(c) for c in (3.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0)]
    # Gradient ascent with step 1: lambda += (J_c - d), clipped at 0.
    assert lam == [4.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0]
    assert model.update_multiplier(0.0) == 0.0 and model.update_multiplier(0.0) == 0.0
    capped = toy_model(0.0, lambda_max=3.0)
    assert [capped.update_multiplier(2.0) for _ in range(3)] == [2.0, 3.0, 3.0]


def test_pid_multiplier_closed_form() -> None:
    kp, ki, kd = 0.5, 0.1, 2.0
    model = toy_model(1.0, pid=(kp, ki, kd))
    costs = [3.0, 4.0, 2.0, 0.0, 0.0]
    integral, prev, expected = 0.0, None, []
    for c in costs:
        e = c - 1.0
        integral = max(0.0, integral + e)
        deriv = 0.0 if prev is None else max(0.0, c - prev)
        expected.append(max(0.0, kp * e + ki * integral + kd * deriv))
        prev = c
    got = [model.update_multiplier(c) for c in costs]
    assert got == pytest.approx(expected)
    assert got[1] > got[0] and got[-1] < got[2]  # rises with the cost, falls below the budget


def test_save_load_keeps_multiplier_and_cost_critic(tmp_path: Path) -> None:
    model = toy_model(0.25)
    model.learn(512)
    x = np.zeros((1, 1), np.float32)
    before = model._cost_value(x)
    model.save(tmp_path / "m.zip")
    loaded = quiet(PPOLagrangian.load(tmp_path / "m.zip", env=Toy(), device="cpu"))
    assert loaded.lagrange_multiplier == model.lagrange_multiplier > 0
    assert loaded.cost_budget == 0.25
    np.testing.assert_allclose(loaded._cost_value(x), before)
    loaded.learn(256)  # and it trains on


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cost_budget": -1.0}, "cost_budget"),
        ({"cost_budget": float("nan")}, "cost_budget"),
        ({"lagrangian_lr": 0.0}, "lagrangian_lr"),
        ({"lambda_init": -0.1}, "lambda_init"),
        ({"pid": (1.0, 2.0)}, "pid"),
        ({"lambda_init": 2.0, "lambda_max": 1.0}, "lambda_max"),
    ],
)
def test_bad_settings_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PPOLagrangian("MlpPolicy", Toy(), device="cpu", **kwargs)


def test_config_accepts_lagrangian_kwargs_and_rejects_typos() -> None:
    cfg = load_config(overrides={"env": "acc", "algo": "ppo_lagrangian", "shield": "none"})
    assert cfg.algo_kwargs["cost_budget"] == 0.0 and cfg.algo_kwargs["n_steps"] == 256
    with pytest.raises(ConfigError, match="cost_budgte"):
        cfg.replace(algo_kwargs={"cost_budgte": 1.0})
    with pytest.raises(ConfigError, match="off-policy"):
        cfg.replace(action_noise_std=0.1)


@pytest.mark.parametrize("absorbing", [True, False])
def test_training_run_records_costs_and_multiplier(tmp_path: Path, absorbing: bool) -> None:
    from agents.training import train

    cfg = TrainConfig.from_dict(
        {
            **load_config(
                overrides={"env": "acc", "algo": "ppo_lagrangian", "shield": "none"}
            ).to_dict(),
            "total_timesteps": 600, "n_envs": 1, "eval_episodes": 1, "tensorboard": False,
            "policy_kwargs": {"net_arch": [16]}, "out": str(tmp_path / "run"),
            "algo_kwargs": {"n_steps": 200, "batch_size": 100, "n_epochs": 1,
                            "cost_budget": 0.0, "lagrangian_lr": 0.01,
                            "absorbing_failure": absorbing},
            # A start just behind a slow lead: the random policy violates the headway and
            # collides before the time limit.
            "env_kwargs": {"lead_profile": "constant"},
        }
    )  # fmt: skip
    result = train(cfg)
    rows = read_csv(Path(cfg.out) / "episodes.csv")
    assert len(rows) >= 2 and all(r["cost"] > 0 for r in rows)  # it violates: lambda must grow
    assert any(r["periods"] < 2000 for r in rows)  # and some episodes end in a collision
    # Dual ascent from 0: after each rollout of 200 decisions, lambda += lr * (mean cost of the
    # episodes that ended in it - 0); the episodes' ends are in episodes.csv. A collision is
    # absorbing: the decisions left until 20 s count 10 violation periods each.
    by_rollout: dict[int, list[float]] = {}
    for r in rows:
        extra = 10 * round((2000 - r["periods"]) / 10) if absorbing else 0.0
        by_rollout.setdefault(int(r["timesteps"] - 1) // 200, []).append(r["cost"] + extra)
    expected = sum(0.01 * float(np.mean(c)) for c in by_rollout.values())
    assert result.model.lagrange_multiplier == pytest.approx(expected, rel=1e-12)
    assert "evaluation" in result.summary


class SlowToy(gym.Env):
    """50 steps of ``x <- 0.9 x + 0.1 a``, reward ``a``, cost 1 while ``x > 0.2``: the cost
    comes steps after the action that causes it, so the multiplier has to act through the cost
    critic's returns. Unconstrained, the optimum is ``a = 1`` (``x`` tends to 1, cost on almost
    every step); with budget 0 it is to hold ``x`` at 0.2, pushing up below it and back above."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, 0.0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        self.x = 0.9 * self.x + 0.1 * float(np.clip(action[0], -1.0, 1.0))
        obs = np.array([self.t / 50, self.x], np.float32)
        return obs, float(action[0]), False, self.t >= 50, {"cost": float(self.x > 0.2)}


def test_delayed_cost_is_learned_through_the_cost_critic() -> None:
    model = quiet(PPOLagrangian(
        "MlpPolicy", SlowToy(), cost_budget=0.0, lagrangian_lr=0.05, n_steps=500,
        batch_size=100, learning_rate=3e-3, seed=0, device="cpu", cost_value_scale=10.0,
        absorbing_failure=False,
    ))  # fmt: skip
    model.learn(6000)
    below, _ = model.predict(np.array([0.5, 0.0], np.float32), deterministic=True)
    above, _ = model.predict(np.array([0.5, 0.3], np.float32), deterministic=True)
    assert float(below[0]) > 0.0 > float(above[0])  # up below the limit, down above it
    assert 0.0 < model.lagrange_multiplier and model.last_episode_cost < 2.0  # of 50 steps


class Marked(gym.Env):
    """One-step episodes: observation ``mark``, cost ``cost`` (a constant per env)."""

    observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, mark: float, cost: float) -> None:
        self.mark, self.cost = mark, cost

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.full(1, self.mark, np.float32), {}

    def step(self, action):
        return np.full(1, self.mark, np.float32), 0.0, True, False, {"cost": self.cost}


def test_cost_critic_fits_each_env_of_a_vectorised_rollout() -> None:
    # Two envs, told apart by the observation: the cost return is 1 in one and 0 in the other.
    # The critic trains after SB3's train(), which reorders the buffer env-major; its targets
    # are step-major. Paired row by row, both envs would be fitted to about 0.5.
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: Marked(1.0, 1.0), lambda: Marked(-1.0, 0.0)])
    model = quiet(PPOLagrangian(
        "MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu",
        cost_value_scale=1.0, cost_vf_epochs=20, absorbing_failure=False,
    ))  # fmt: skip
    model.learn(384)
    v = model._cost_value(np.array([[1.0], [-1.0]], np.float32))
    assert v[0] == pytest.approx(1.0, abs=0.1) and v[1] == pytest.approx(0.0, abs=0.1), v


def test_only_a_termination_in_violation_is_absorbing() -> None:
    """The point mass ends an episode by a collision (cost) or by leaving the arena (no cost):
    only the first counts the decisions cut off as violations (10 periods each)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.envs import EnvConfig, make_env

    cfg = EnvConfig(env="point_mass", shield="none", action_repeat=10)
    venv = DummyVecEnv([lambda: make_env(cfg, seed=0)])
    model = PPOLagrangian(
        "MlpPolicy", venv, seed=0, device="cpu", n_steps=64, batch_size=32,
        policy_kwargs={"net_arch": [16]},
    )  # fmt: skip
    model._reset_rollout_record()
    done = np.array([True])
    model._record_step([{"cost": 0.0, "t": 5.0}], done)  # out of the arena at 5 s
    model._record_step([{"cost": 1.0, "t": 5.0}], done)  # into the obstacle at 5 s
    # 15 s left at 0.1 s per decision: 150 decisions of 10 periods
    assert model._finished_costs == [0.0, 1.0 + 1500.0]
