"""A shielded SB3 policy in SB3's own evaluate_policy (the shield restarts every episode).

Run: python examples/evaluate_shielded_policy.py  (needs the rl extra)
"""

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import esor_gym  # noqa: F401  (registers the environments)
from shields import ShieldedPolicy, make_shield

env = Monitor(gym.make("esor_gym/ACC-v0", lead_profile="stop_and_go", max_episode_seconds=5.0))
model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, seed=0)  # untrained: random actions
safe = ShieldedPolicy(model, make_shield(env, "esor"))
mean, std = evaluate_policy(safe, env, n_eval_episodes=2)
print(
    f"return {mean:.1f} +- {std:.1f}; interventions in the last episode: "
    f"{safe.shield.n_interventions}, infeasible steps: {safe.shield.n_infeasible}"
)
