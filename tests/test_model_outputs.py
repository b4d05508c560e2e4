"""Measured outputs in the model API beyond one chain per output.

* A chain declared shorter than its output's relative degree (``relative_degrees``) ends where
  it was declared: its top is driven by drift alone, which its ESO estimates. That is how a
  measured position and velocity, or the ACC's gap next to a measured lead speed, join the
  other outputs.
* Where outputs outnumber the disturbances, ``dhat`` reads each one through the left inverse of
  ``R`` with the smallest error bound (:func:`shields.model_methods.left_inverse`).
* Every output's first chain level is read from the step's measurement: its error is the
  noise bound, which the ESO's prediction can never beat in the worst case.

The bounds must hold on simulated trajectories, step by step.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.model import Barrier, ControlAffineModel, Disturbance, ModelError
from shields.bounds import best_bandwidth, eso_gains
from shields.model_methods import left_inverse
from shields.model_shield import ModelShield
from shields.wrappers import ModelShieldedVectorEnv, SafetyShield, with_rounding

W_MAX, W_RATE = 0.5, 1.0


def _cart(measure_velocity: bool) -> ControlAffineModel:
    """``p'' = u + w``, ``|u| <= 2``, ``|w| <= 0.5``, ``|w'| <= 1``; the position measured,
    and the velocity too where asked (both of degree 1: the position's chain truncated)."""
    return ControlAffineModel(
        name="cart",
        states=("p", "v"),
        inputs=("u",),
        f=lambda x: [x[1], 0],
        g=lambda x: [[0], [1]],
        outputs=(lambda x: [x[0], x[1]]) if measure_velocity else (lambda x: [x[0]]),
        relative_degrees=(1, 1) if measure_velocity else None,
        disturbances=(Disturbance("w", 1, W_MAX, W_RATE),),
        input_low=(-2.0,),
        input_high=(2.0,),
        state_low=(-5.0, -3.0),
        state_high=(5.0, 3.0),
        barriers=(Barrier("wall", lambda x: 4.0 - x[0], (1.0, 1.0)),),
    )


def _shield(model: ControlAffineModel, noise: float, **kw: Any) -> ModelShield:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # only the estimates are under test here
        return ModelShield(
            model,
            dt=0.01,
            noise_bound=[noise] * len(model.output_exprs),
            certify="off",
            max_refinements=0,
            **kw,
        )


def test_a_chain_declared_shorter_than_its_relative_degree_is_driven_by_drift_alone() -> None:
    model = _cart(measure_velocity=True)
    p, v = model.chains
    assert (p.r, p.a, p.R, p.b) == (1, (0,), (0.0,), model.x[1])  # p' = v: drift, no input
    assert (v.r, v.a, v.R) == (1, (1,), (1.0,))
    np.testing.assert_array_equal(model.chain_to_state, np.eye(2))
    with pytest.raises(ModelError, match=r"declared 3 \(a chain can be declared shorter"):
        ControlAffineModel(
            **{**_cart_kwargs(), "outputs": lambda x: [x[0]], "relative_degrees": (3,)}
        )
    with pytest.raises(ModelError, match=r"sum to 1, not to the 2 states.*; 'y0' declared shorter"):
        ControlAffineModel(
            **{**_cart_kwargs(), "outputs": lambda x: [x[0]], "relative_degrees": (1,)}
        )


def _cart_kwargs() -> dict[str, Any]:
    m = _cart(measure_velocity=False)
    return dict(
        name="cart",
        states=m.state_names,
        inputs=m.input_names,
        f=lambda x: [x[1], 0],
        g=lambda x: [[0], [1]],
        disturbances=m.disturbances,
        input_low=m.input_low,
        input_high=m.input_high,
        state_low=m.state_low,
        state_high=m.state_high,
    )


def test_the_left_inverse_reads_each_disturbance_where_its_error_is_smallest() -> None:
    R = np.array([[2.0, 1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(left_inverse(R, np.ones(2)), np.linalg.inv(R))
    # one disturbance, three estimates of it: f = (d0, d1, d0 + d1)
    R = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    L = left_inverse(R, np.array([1.0, 1.0, 10.0]))
    np.testing.assert_allclose(L, [[1, 0, 0], [0, 1, 0]], atol=1e-12)
    # d0 = f2 - f1 costs 1 + 1 against 10 for f0: every left inverse is (1 - c, -c, c) for d0
    weights = np.array([10.0, 1.0, 1.0])
    L = left_inverse(R, weights)
    np.testing.assert_allclose(L @ R, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(L[0], [0.0, -1.0, 1.0], atol=1e-12)
    c = np.linspace(-3.0, 3.0, 6001)
    brute = np.min(10 * np.abs(1 - c) + 2 * np.abs(c))
    assert np.abs(L[0]) @ weights == pytest.approx(brute, abs=1e-9)
    # a zero row (a truncated chain) is never read
    L = left_inverse(np.array([[0.0], [1.0]]), np.array([1e-6, 5.0]))
    np.testing.assert_array_equal(L, [[0.0, 1.0]])
    # whatever the scale of R (an output in other units): still a left inverse
    for scale in (1e-12, 2e9, 1e15):
        R = np.array([[0.0, 1.0], [scale, 0.0], [scale, 1.0]])
        L = left_inverse(R, np.array([1.0, 1.0, 1.0]))
        np.testing.assert_allclose(L @ R, np.eye(2), atol=1e-9)


def test_shields_of_models_that_differ_in_their_chain_lengths_are_built_apart() -> None:
    """Built derivations are shared by model fingerprint: two models with the same
    expressions and the outputs' chains declared differently must not share them."""

    def model(degrees: tuple[int, int]) -> ControlAffineModel:
        return ControlAffineModel(
            name="twins",
            states=("a", "v", "b"),
            inputs=("u",),
            f=lambda x: [x[1], 0, x[1]],
            g=lambda x: [[0], [1], [0]],
            outputs=lambda x: [x[0], x[2]],
            relative_degrees=degrees,
            disturbances=(Disturbance("w", 1, W_MAX, W_RATE),),
            input_low=(-2.0,),
            input_high=(2.0,),
            state_low=(-5.0, -3.0, -5.0),
            state_high=(5.0, 3.0, 5.0),
            barriers=(Barrier("wall", lambda x: 4.0 - x[0], (1.0, 1.0)),),
        )

    first, second = _shield(model((1, 2)), 0.01), _shield(model((2, 1)), 0.01)
    assert [e.r for e in first._method.esos] == [1, 2]
    assert [e.r for e in second._method.esos] == [2, 1]
    np.testing.assert_array_equal(first._method._Rinv, [[0.0, 1.0]])
    np.testing.assert_array_equal(second._method._Rinv, [[1.0, 0.0]])


def test_best_bandwidth_can_target_the_chain_states() -> None:
    args = (2, 3.0, 0.01, 0.01)
    w = best_bandwidth(*args, target="state")
    grid = np.geomspace(0.1, 20.0, 400)

    def states(omega: float) -> float:  # the second level (the first is measured)
        g = eso_gains(2, omega, 0.01, "zoh")
        return float(g.rate[1] * 3.0 * 0.01 + g.noise[1] * 0.01)

    assert states(w) <= min(states(v) for v in grid) * (1 + 1e-3)
    assert w != pytest.approx(best_bandwidth(*args), rel=1e-3)  # not the disturbance's
    with pytest.raises(ValueError, match="target must be"):
        best_bandwidth(*args, target="gap")
    # degree 1: nothing of the ESO is read (its level is the measurement): the fastest
    assert best_bandwidth(1, 3.0, 0.01, 0.01, target="state") == 20.0


def _simulate(
    sh: ModelShield, seed: int, steps: int = 800
) -> tuple[float, float, list[np.ndarray]]:
    """A random-input episode of the cart with ``w = 0.5 sin(t + phase)`` (rate 0.5) and noise
    uniform within the bound; the largest ``|x - xhat| / e_x`` and ``|d - dhat| / e_d``."""
    rng = np.random.default_rng(seed)
    model, dt = sh.model, sh.dt
    nu = np.asarray(sh.noise_bound)
    phase = rng.uniform(0, 2 * math.pi)
    x = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5)])
    t = 0.0

    def measure() -> np.ndarray:
        y = np.array(model.output(x))
        return np.asarray(y + rng.uniform(-1, 1, y.shape) * nu)

    sh.reset(measure())
    worst_x = worst_d = 0.0
    first = []
    sub = 20
    for k in range(steps):
        y = measure()
        xhat, dhat = sh.estimate(y)
        e_x = sh.observer_state_error[min(k, len(sh.observer_state_error) - 1)]
        e_d = sh.disturbance_error[min(k, len(sh.disturbance_error) - 1)]
        w = W_MAX * math.sin(t + phase)
        worst_x = max(worst_x, float(np.max(np.abs(xhat - x) / e_x)))
        worst_d = max(worst_d, float(np.max(np.abs(dhat - w) / e_d)))
        first.append(xhat - np.array([y[0], xhat[1]]))
        u, _ = sh.filter(y, [rng.uniform(-2, 2)])
        force = float(u[0])

        def rhs(s: np.ndarray, tt: float, force: float = force) -> np.ndarray:
            return np.array([s[1], force + W_MAX * math.sin(tt + phase)])

        h = dt / sub
        for _ in range(sub):  # RK4 with the input held
            k1 = rhs(x, t)
            k2 = rhs(x + h / 2 * k1, t + h / 2)
            k3 = rhs(x + h / 2 * k2, t + h / 2)
            k4 = rhs(x + h * k3, t + h)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
        if abs(x[0]) > 4.5 or abs(x[1]) > 2.5:  # keep to the box, the bounds' premise
            break
    return worst_x, worst_d, first


def test_measuring_the_velocity_too_tightens_the_bounds_and_they_hold_on_trajectories() -> None:
    noise = 0.01
    pos = _shield(_cart(measure_velocity=False), noise)
    both = _shield(_cart(measure_velocity=True), noise)
    # the first levels are the measurements: their error is the noise bound at every step
    np.testing.assert_array_equal(pos.state_error[:, 0], noise)
    np.testing.assert_array_equal(both.state_error, noise)
    # measured: the velocity within the noise (0.01 against 0.19 from the position's ESO),
    # the wind within 0.26 against 0.74 (the velocity's ESO reads it; the position's is unread)
    assert pos.state_error[-1, 1] > 15 * both.state_error[-1, 1]
    assert pos.disturbance_error[-1, 0] > 2.5 * both.disturbance_error[-1, 0]
    np.testing.assert_array_equal(both._method._Rinv, [[0.0, 1.0]])
    for sh in (pos, both):
        worst = np.zeros(2)
        for seed in range(6):
            wx, wd, first = _simulate(sh, seed)
            worst = np.maximum(worst, (wx, wd))
            assert all(abs(f[0]) == 0.0 for f in first)  # xhat's position is the measurement
        assert np.all(worst <= 1.0), worst
        assert np.all(worst > 0.05), worst  # the bounds are not vacuous


def test_the_estimate_without_a_measurement_is_the_prediction() -> None:
    sh = _shield(_cart(measure_velocity=False), 0.01)
    sh.reset([0.3])
    sh.filter([0.3], [1.0])
    predicted, _ = sh.estimate()
    measured, _ = sh.estimate([0.35])
    assert measured[0] == 0.35 and predicted[0] != 0.35
    assert measured[1] == predicted[1]  # the higher level stays the ESO's prediction
    again, _ = sh.estimate()
    np.testing.assert_array_equal(again, predicted)  # reading changes nothing
    with pytest.raises(Exception, match="expected 1 outputs"):
        sh.estimate([0.1, 0.2])


def _acc_env(dt: float = 0.01, **kw: Any) -> Any:
    return gym.make(
        "esor_gym/ACC-v0",
        dt=dt,
        disturbance="none",
        lead_profile="stop_and_go",
        lead_speed_measured=True,
        noise_std=(0.02, 0.05, 0.02),
        **kw,
    )


def test_the_acc_with_its_lead_speed_measured_has_it_as_a_third_output() -> None:
    """``ACCEnv.control_affine_model`` on an env that measures the lead speed: outputs
    ``(v_f, D, v_l)``, each of degree 1 (the gap's chain truncated). With the campaign's
    noisier outputs (3 sigma: 6, 15, 6 cm(/s)) the generic certificate proves it behind the
    stop-and-go lead with full braking as the backup; the model of the same env that reads
    ``(v_f, D)`` only is refused (its gap ESO's estimate of the lead speed is too coarse)."""
    env = _acc_env()
    base = env.unwrapped
    model = base.control_affine_model()
    assert model.output_names == ("v_f", "D", "v_l")
    assert [c.r for c in model.chains] == [1, 1, 1]
    u_max = base.model.params.u_max
    shielded = SafetyShield.from_model(env, model, backup_input=-u_max)
    assert shielded.certificate.certified
    two = base.model.as_control_affine(
        disturbance=(base.disturbance_bounds["d0"], base.disturbance_bounds["v_l"]),
        barrier="stopping",
    )
    noise = with_rounding(np.asarray(base.noise_bound[:2]), two, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        refused = ModelShield(two, dt=0.01, noise_bound=noise, backup_input=-u_max, certify="off")
    assert not refused.certificate.certified
    with pytest.raises(ValueError, match="lead_speed_measured=True needs barrier='stopping'"):
        base.model.as_control_affine(
            disturbance=(base.disturbance_bounds["d0"], base.disturbance_bounds["v_l"]),
            barrier="wall",
            lead_speed_measured=True,
        )
    assert len(base.control_affine_model(barrier="wall").output_exprs) == 2
    with pytest.raises(ValueError, match=r"one rate or a pair \(headway, stopping\)"):
        base.control_affine_model(alpha=(0.5, 0.3, 0.1))


def test_the_acc_shield_with_a_measured_lead_speed_keeps_the_car_safe() -> None:
    """Behind that shield, full throttle and bang-bang references on the vector env: no
    collision, the true headway ``h >= 0`` at every step, no infeasible step."""
    dt, n = 0.01, 6
    venv = gym.make_vec(
        "esor_gym/ACC-v0",
        n,
        vectorization_mode="vector_entry_point",
        dt=dt,
        disturbance="none",
        lead_profile="stop_and_go",
        lead_speed_measured=True,
        noise_std=(0.02, 0.05, 0.02),
    )
    proto = venv.prototype
    model = proto.control_affine_model()
    shielded = ModelShieldedVectorEnv(venv, model, backup_input=-proto.model.params.u_max)
    assert shielded.shield.certificate.certified
    rng = np.random.default_rng(0)
    _, info = shielded.reset(seed=3)
    assert info["shield"]["start_certified"].all()
    worst, infeasible = math.inf, 0
    sign = rng.choice([-1.0, 1.0], n)
    for _ in range(int(20.0 / dt) - 1):  # one episode each (the last step would reset)
        flip = rng.random(n) < dt / 0.5
        sign[flip] *= -1.0
        actions = np.where(np.arange(n) < n // 2, 1.0, sign).astype(np.float32)[:, None]
        _, _, term, trunc, info = shielded.step(actions)
        assert not term.any() and not trunc.any()
        worst = min(worst, float(np.min(info["h"])))
        infeasible = int(np.sum(info["shield"]["infeasible"]))  # per-episode counters
    assert worst >= 0.0
    assert infeasible == 0
