"""The built-in shield's method registry: a method added from outside runs through the same
shell; unknown names and incomplete methods are refused with the registered names."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import esor_gym  # noqa: F401  (registers the environments)
from shields import METHODS, SafetyShield, Shield, ShieldError, make_shield
from shields.batch import BatchShield
from shields.methods import SHIELD_METHODS, PrivilegedMethod, ShieldMethod, register

G = 9.81


class WorstCaseD0(PrivilegedMethod):
    """The true state, ``d0`` anywhere in ``|d0| <= b_f``: the nominal estimate (``d0 = 0``, the
    measured lead speed) with the worst case of the disturbance term as margin."""

    name = "worst_case_d0"

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        x = self._state(state)
        return x, [0.0, y[2]], y[2]

    def margin(self, x: tuple[float, ...], terms: Any) -> float:
        return abs(terms.bd0) * self.adapter.bounds["d0"].magnitude


@pytest.fixture
def worst_case_d0() -> Iterator[type[ShieldMethod]]:
    register(WorstCaseD0)
    try:
        yield WorstCaseD0
    finally:
        SHIELD_METHODS.pop(WorstCaseD0.name, None)


def _min_h(method: str) -> tuple[float, dict]:
    """Lowest true h over the paper's ACC episode under full throttle, and the first record."""
    env = gym.make("esor_gym/ACC-v0", lead_speed_measured=True)
    sh = SafetyShield(env, method, certify="off", barrier="headway", alpha=0.25)
    sh.reset(seed=0)
    h_min, first = math.inf, None
    for _ in range(2000):
        _, _, term, trunc, info = sh.step(np.array([1.0], dtype=np.float32))
        first = first or info["shield"]
        h_min = min(h_min, info["h"])
        assert info["shield"]["feasible"]
        if term or trunc:
            break
    return h_min, first


def test_a_method_registered_from_outside_runs_through_the_shield(worst_case_d0) -> None:
    """Only the margin differs from ``nominal``: nominal leaves the safe set, the new method
    keeps it, more conservatively than the oracle (which knows d0)."""
    assert "worst_case_d0" in METHODS  # the live view of the registry
    h_new, rec_new = _min_h("worst_case_d0")
    h_nominal, rec_nominal = _min_h("nominal")
    h_oracle, _ = _min_h("oracle")
    assert h_nominal < 0.0 <= h_oracle < h_new
    # The first decision's margin: the sampled-data part (as nominal's) plus tau_d 0.2 g.
    tau = 1.8
    assert rec_nominal["margin"] > 0.0
    assert rec_new["margin"] == pytest.approx(rec_nominal["margin"] + tau * 0.2 * G, rel=1e-12)
    sh = make_shield(
        gym.make("esor_gym/ACC-v0", lead_speed_measured=True),
        "worst_case_d0",
        certify="off",
        barrier="headway",
    )
    assert sh.method == "worst_case_d0" and sh.privileged
    assert sh.certificate.method == "worst_case_d0"
    with pytest.raises(ShieldError, match="privileged"):
        sh.reset(np.array([20.0, 100.0, 13.89]))  # no true state given


def test_registered_methods_are_refused_where_they_lack_a_piece(worst_case_d0) -> None:
    env = gym.make("esor_gym/ACC-v0", lead_speed_measured=True)
    # The certified barrier needs interval estimates, which the new method does not define.
    with pytest.raises(ShieldError, match="'worst_case_d0' gives no intervals"):
        make_shield(env, "worst_case_d0", certify="off")
    # No batch counterpart; nor would a subclass inherit its parent's (it skips the margin).
    sh = make_shield(env, "worst_case_d0", certify="off", barrier="headway")
    with pytest.raises(ShieldError, match=r"not batched; valid: esor, nominal, oracle$"):
        BatchShield(sh, 4)
    assert BatchShield(make_shield(env, "nominal", certify="off", barrier="headway"), 4)


def test_unknown_method_names_list_the_registry(worst_case_d0) -> None:
    env = gym.make("esor_gym/ACC-v0", lead_speed_measured=True)
    listed = "esor, nominal, oracle, dob, ar, worst_case_d0"
    with pytest.raises(ShieldError, match=f"unknown shield method 'nope'; valid: {listed}"):
        make_shield(env, "nope")
    adapter = make_shield(env, "esor").adapter
    with pytest.raises(ShieldError, match=f"'ESOR'; valid: {listed} .*register"):
        Shield(adapter, "ESOR")
    with pytest.raises(TypeError, match="ShieldMethod subclass"):
        register(object)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="needs a class attribute name"):
        register(type("Unnamed", (ShieldMethod,), {}))
