"""ESOR-Gym plants and Gymnasium environments.

Importing the package registers ``esor_gym/ACC-v0``, ``esor_gym/Segway-v0`` and
``esor_gym/PointMass-v0`` (a plant defined only through the public model API,
:mod:`esor_gym.model`). Episodes last 20 s: the envs truncate after ``max_episode_seconds``,
2000 steps at the default ``dt = 0.01`` s, 400 at ``dt = 0.05``;
``gym.make("esor_gym:esor_gym/ACC-v0")`` imports it on demand. ``gym.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`` builds the natively vectorised versions
(:mod:`esor_gym.vector`).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from esor_gym.disturbances import Bound
from esor_gym.envs import ACCEnv, SegwayEnv
from esor_gym.plants import ACCModel, ACCParams, SegwayModel, SegwayParams

__all__ = [
    "EPISODE_STEPS",
    "ACCEnv",
    "ACCModel",
    "ACCParams",
    "Bound",
    "SegwayEnv",
    "SegwayModel",
    "SegwayParams",
]

#: Episode length at the default dt = 0.01 s (the envs' limit is the time, 20 s).
EPISODE_STEPS = 2000

for _id, _entry, _vector_entry in (
    ("esor_gym/ACC-v0", "esor_gym.envs.acc:ACCEnv", "esor_gym.vector:ACCVectorEnv"),
    ("esor_gym/Segway-v0", "esor_gym.envs.segway:SegwayEnv", "esor_gym.vector:SegwayVectorEnv"),
    (
        "esor_gym/PointMass-v0",
        "esor_gym.envs.point_mass:PointMassEnv",
        "esor_gym.envs.point_mass:PointMassVectorEnv",
    ),
):
    if _id not in registry:  # re-import (e.g. importlib.reload) must not warn
        register(
            id=_id,
            entry_point=_entry,
            vector_entry_point=_vector_entry,
            # The envs truncate at max_episode_seconds themselves (a time, not a step count).
            max_episode_steps=None,
        )
