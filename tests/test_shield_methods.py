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


@pytest.mark.parametrize(
    ("env_kw", "settings", "match"),
    [
        ({}, {"margin": "rigorous"}, "margin 'rigorous' belongs to the paper's barriers"),
        (
            {},
            {"barrier": "headway", "margin": "certified"},
            "the headway barrier takes margin 'steady_state' or 'rigorous', not 'certified' "
            r"\(margin 'certified' needs barrier='certified' on the ACC\)",
        ),
        ({}, {"margin": "exact"}, "unknown margin mode 'exact'"),
        ({"lead_speed_measured": False}, {"method": "nominal"}, "exogenous channel 'v_l'"),
    ],
)
def test_the_adapter_declares_what_the_shield_refuses(env_kw, settings, match) -> None:
    """Margin modes, the CLF row and the nominal method's measured lead speed are refused from
    the adapter's declarations (``margin_modes``, ``clf``, ``exogenous_channel``)."""
    env = gym.make("esor_gym/ACC-v0", **env_kw)
    method = settings.pop("method", "esor")
    with pytest.raises(ShieldError, match=match):
        make_shield(env, method, certify="off", **settings)


def test_segway_has_no_clf_row_and_defaults_to_the_certified_margin() -> None:
    env = gym.make("esor_gym/Segway-v0")
    with pytest.raises(ShieldError, match="clf=True is available for the ACC only"):
        make_shield(env, certify="off", clf=True)
    sh = make_shield(env, certify="off")
    assert sh.margin_mode == "certified" == sh.adapter.margin_modes[0]
    assert sh.adapter.channel_states == (2, 3)  # d1, d2 act on v' and omega'


@pytest.mark.parametrize("measured", [False, True])
def test_oracle_and_ar_read_the_channels_where_the_adapter_puts_them(measured) -> None:
    """The privileged methods read each channel at ``channel_states`` of the true disturbance
    and a measured channel at its output: the oracle's estimate is the true value exactly."""
    env = gym.make("esor_gym/ACC-v0", lead_speed_measured=measured, disturbance="random")
    sh = make_shield(env, "oracle", certify="off")
    y, info = env.reset(seed=3)
    sh.reset(y, state=info["state"])
    for _ in range(20):
        u, si = sh.filter(y, 0.0, state=info["state"], disturbance=info["disturbance"])
        d = np.asarray(info["disturbance"])
        assert si["estimates"][1] == (d[0], d[1])
        y, _, _, _, info = env.step(np.array([u / sh.u_max], dtype=np.float32))
    seg = gym.make("esor_gym/Segway-v0")
    ar = make_shield(seg, "ar", certify="off")
    assert ar.adapter.channel_states == (2, 3)
    y, info = seg.reset(seed=0)
    ar.reset(y, state=info["state"])
    for _ in range(200):
        u, si = ar.filter(y, 0.0, state=info["state"])
        y, _, _, _, info = seg.step(np.array([u / ar.u_max], dtype=np.float32))
    # after 2 s the piecewise-constant estimator follows d1 = 1.90 and d2 = 0.62 (measured
    # 1.72 and 0.56); a swapped layout would be off by about 1.3
    d_hat = si["estimates"][1]
    d_true = np.asarray(info["disturbance"])
    assert abs(d_hat[0] - d_true[2]) < 0.3
    assert abs(d_hat[1] - d_true[3]) < 0.1
