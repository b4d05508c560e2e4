"""Shield any policy: the ACC from its outputs only, a policy that always accelerates.

Run: python examples/shield_any_policy.py
"""

import gymnasium as gym
import numpy as np

import esor_gym  # noqa: F401  (registers the environments)
from shields import SafetyShield


def my_policy(obs: np.ndarray) -> np.ndarray:
    """Any policy: here, full throttle whatever the gap."""
    return np.array([1.0], dtype=np.float32)


env = SafetyShield(gym.make("esor_gym/ACC-v0", lead_profile="stop_and_go"), method="esor")
print(env.shield.certificate)  # what is promised, and the numbers it rests on
obs, info = env.reset(seed=0)
worst_h = info["h"]
for _ in range(2000):
    obs, reward, terminated, truncated, info = env.step(my_policy(obs))
    worst_h = min(worst_h, info["h"])
    if terminated or truncated:
        break
print(f"worst headway h = {worst_h:.2f} m, interventions: {info['shield']['interventions']}")
