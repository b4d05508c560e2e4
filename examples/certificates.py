"""Certificates: what is certified, and the refusals that name the broken condition and the fix.

Run: python examples/certificates.py
"""

import gymnasium as gym

import esor_gym  # noqa: F401  (registers the environments)
from shields import UncertifiedError, make_shield

shield = make_shield(gym.make("esor_gym/ACC-v0", lead_profile="random"), "esor")
numbers = shield.certificate.numbers
print(f"certified: {shield.certificate.certified}; largest certified dt {numbers['dt_max']:.3f} s")

for env_id, kwargs in (("esor_gym/ACC-v0", {"dt": 0.05}), ("esor_gym/Segway-v0", {})):
    try:
        make_shield(gym.make(env_id, **kwargs), "esor")
    except UncertifiedError as err:
        print(f"{env_id} {kwargs}: refused\n{err}\n")

# The paper's settings run anyway when asked to, without the guarantee:
paper = make_shield(gym.make("esor_gym/ACC-v0"), "esor", barrier="headway", certify="off")
print("paper barrier certified:", paper.certificate.certified)
