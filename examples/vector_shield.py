"""256 ACC plants behind one batched shield, stepped in one numpy call.

Run: python examples/vector_shield.py
"""

import gymnasium as gym
import numpy as np

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.vector import step_values
from shields.batch import ShieldedVectorEnv

venv = gym.make_vec(
    "esor_gym/ACC-v0",
    num_envs=256,
    vectorization_mode="vector_entry_point",
    disturbance="random",
    lead_profile="random",
)
env = ShieldedVectorEnv(venv, "esor")
obs, info = env.reset(seed=0)
rng = np.random.default_rng(0)
worst = np.inf
for _ in range(500):
    obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, (256, 1)))
    # the step that ended an episode is in info["final_info"] (same-step autoreset)
    worst = min(worst, float(step_values(info, "h").min()))
print(f"certified: {env.shield.certificate.certified}; worst h over 256 plants: {worst:.2f} m")
