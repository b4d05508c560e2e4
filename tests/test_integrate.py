"""The one RK4 (esor_gym.integrate.rk4) and the one termination rule (PlantEnv.outcome): closed
forms, order of convergence, floats against columns, flags on constructed states."""

from __future__ import annotations

import math
import pickle
from itertools import pairwise
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import expm

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.envs import ACCEnv, SegwayEnv
from esor_gym.integrate import rk4
from esor_gym.plants import ACCModel, SegwayModel

#: Damped oscillator x1' = x2, x2' = -4 x1 - 0.4 x2 + u + 0.8 d(t), d(t) = sin(3 t).
A = np.array([[0.0, 1.0], [-4.0, -0.4]])
B_U, B_D, W = np.array([0.0, 1.0]), np.array([0.0, 0.8]), 3.0


def oscillator(x1: Any, x2: Any, u: Any, d: Any) -> tuple[Any, Any]:
    return x2, -4.0 * x1 - 0.4 * x2 + u + 0.8 * d


def oscillator_exact(x0: np.ndarray, u: float, t0: float, T: float) -> np.ndarray:
    """x(t0 + T) in closed form: the forcing sin(W t) and the held u are states of an
    exosystem (s' = W c, c' = -W s, u' = 0), so the augmented system is linear and x(t0 + T)
    is a block of expm(M T) applied to (x0, u, sin(W t0), cos(W t0))."""
    M = np.zeros((5, 5))
    M[:2, :2], M[:2, 2], M[:2, 3] = A, B_U, B_D
    M[3, 4], M[4, 3] = W, -W
    z0 = np.array([*x0, u, math.sin(W * t0), math.cos(W * t0)])
    return (expm(M * T) @ z0)[:2]


def test_rk4_converges_to_the_exponential_at_fourth_order() -> None:
    """Global error over a fixed horizon falls by 2^4 = 16 per halving of the sub-step. A
    disturbance sampled at the wrong times (e.g. d(t) for all four stages) would make the
    scheme first order in d and the ratio about 2."""
    x0, u, t0, T = np.array([1.0, -0.5]), 0.7, 0.3, 2.0
    exact = oscillator_exact(x0, u, t0, T)
    signal = lambda t: math.sin(W * t)  # noqa: E731
    err = [
        np.abs(np.array(rk4(oscillator, tuple(x0), u, signal, t0, T, n)) - exact).max()
        for n in (40, 80, 160)
    ]
    assert err[2] < 1e-8  # far above rounding (1e-16): the ratios measure the method
    for coarse, fine in pairwise(err):
        assert 15.0 < coarse / fine < 17.5, err


def test_rk4_one_component_matches_its_closed_form() -> None:
    """x' = -a x + b u + c sin(w t) from t = 0: x(T) = e^(-a T) (x0 - x_p(0) - b u/a) + x_p(T)
    + b u/a with x_p = c (a sin(w t) - w cos(w t)) / (a^2 + w^2); error ratio 16."""
    a, b, c, w, x0, u, T = 1.5, 2.0, 0.9, 4.0, 0.4, -0.3, 1.0

    def x_p(t: float) -> float:
        return c * (a * math.sin(w * t) - w * math.cos(w * t)) / (a * a + w * w)

    exact = math.exp(-a * T) * (x0 - x_p(0.0) - b * u / a) + x_p(T) + b * u / a

    def rhs(x: float, u: float, d: float) -> tuple[float]:
        return (-a * x + b * u + c * d,)

    def signal(t: float) -> float:
        return math.sin(w * t)

    err = [abs(rk4(rhs, (x0,), u, signal, 0.0, T, n)[0] - exact) for n in (16, 32)]
    assert err[1] < 5e-7
    assert 15.0 < err[0] / err[1] < 17.0, err


def test_rk4_substeps_and_start_sample() -> None:
    """With a constant disturbance, n sub-steps over dt are n calls over dt / n (same
    arithmetic, bit for bit); ``d_start`` replaces the first sample and nothing else."""
    x0 = (1.0, -0.5)
    const = lambda t: 0.25  # noqa: E731
    x = x0
    for k in range(4):
        x = rk4(oscillator, x, 0.7, const, 0.1 * k / 4, 0.1 / 4, 1)
    assert rk4(oscillator, x0, 0.7, const, 0.0, 0.1, 4) == x
    signal = lambda t: math.sin(W * t)  # noqa: E731
    ref = rk4(oscillator, x0, 0.7, signal, 0.3, 0.1, 3)
    assert rk4(oscillator, x0, 0.7, signal, 0.3, 0.1, 3, math.sin(W * 0.3)) == ref
    one, two = (
        rk4(oscillator, x0, 0.7, signal, 0.3, 0.1, 3, math.sin(W * 0.3) + e) for e in (1.0, 2.0)
    )
    # d enters x2' only, through k1 of the first sub-step: x2 moves by (h/6) 0.8 up to terms
    # of order h |A| ~ 0.07 (h = 0.1/3), linearly in the change
    assert one[1] - ref[1] == pytest.approx(0.1 / 3 / 6 * 0.8, rel=0.1)
    assert two[1] - ref[1] == pytest.approx(2.0 * (one[1] - ref[1]), rel=1e-9)
    with pytest.raises(ValueError, match="at least one component"):
        rk4(oscillator, (), 0.0, const, 0.0, 0.1, 1)


def test_rk4_unread_components_skip_their_stages_only() -> None:
    """``unread`` leaves the result of a right-hand side that ignores those components exactly
    as it was (the models declare them: ACC's D, Segway's p) and really skips the stages: an
    rhs that does read the component sees its start value in every stage."""
    signal = lambda t: (0.3 * math.sin(t), 13.89)  # noqa: E731
    for model in (ACCModel(), SegwayModel()):
        rhs = model.rhs_function()
        x0 = (0.1, 0.2, 0.3, -0.4)[: model.n_state]
        full = rk4(rhs, x0, 2.0, signal, 0.7, 0.05, 5)
        assert rk4(rhs, x0, 2.0, signal, 0.7, 0.05, 5, unread=model.rhs_unread) == full
    # the oscillator reads x1 (x2' = -4 x1 + ...): declared unread, its stages see the start
    # value x1(t), so the (now less accurate) result differs
    exact = rk4(oscillator, (1.0, 0.0), 0.0, lambda t: 0.0, 0.0, 0.1, 1)
    skipped = rk4(oscillator, (1.0, 0.0), 0.0, lambda t: 0.0, 0.0, 0.1, 1, unread=(0,))
    assert abs(skipped[0] - exact[0]) > 1e-5
    with pytest.raises(ValueError, match="unread must be sorted"):
        rk4(oscillator, (1.0, 0.0), 0.0, lambda t: 0.0, 0.0, 0.1, 1, unread=(2,))


def _polynomial_signals(t: Any) -> tuple[Any, Any]:
    """Disturbance samples made of + and * only: bit-identical on floats and on arrays."""
    return 0.5 - 0.1 * t + 0.02 * t * t, 13.89 + 0.3 * t


def test_scalar_and_column_paths_are_identical() -> None:
    """The same rk4 and the same plant right-hand side on floats (one plant per call) and on
    (N,) columns (N plants, per-plant start times): bit-identical for plain arithmetic."""
    rng = np.random.default_rng(3)
    N = 16
    x = rng.uniform([0.0, 10.0], [35.0, 120.0], (N, 2))
    u = rng.uniform(-4000.0, 4000.0, N)
    t0 = rng.uniform(0.0, 20.0, N)
    model = ACCModel()
    cols = rk4(model.rhs_function(batched=True), (x[:, 0], x[:, 1]), u, _polynomial_signals,
               t0, 0.05, 5)  # fmt: skip
    rows = [
        rk4(model.rhs_function(), (*x[i].tolist(),), float(u[i]), _polynomial_signals,
            float(t0[i]), 0.05, 5)
        for i in range(N)
    ]  # fmt: skip
    assert np.array_equal(np.column_stack(cols), np.array(rows))
    assert type(rows[0][0]) is float  # the single env stays on Python floats
    # Segway: math.sin on floats, numpy.sin on columns (equal to the last bit on most
    # platforms; a vectorised libm may differ by an ulp, hence rtol).
    seg = SegwayModel()
    xs = rng.uniform([-1.0, -0.5, -1.0, -2.0], [1.0, 0.5, 1.0, 2.0], (N, 4))
    cols = rk4(seg.rhs_function(batched=True), tuple(xs.T), u / 400.0, _polynomial_signals,
               t0, 0.01, 2)  # fmt: skip
    rows = [
        rk4(seg.rhs_function(), (*xs[i].tolist(),), float(u[i] / 400.0), _polynomial_signals,
            float(t0[i]), 0.01, 2)
        for i in range(N)
    ]  # fmt: skip
    assert_allclose(np.column_stack(cols), np.array(rows), rtol=1e-14, atol=1e-15)


def test_acc_termination_rule_on_constructed_states() -> None:
    """h = D - 1.8 v_f; cost iff h < 0 (h = 0 is safe); terminated iff D <= 0 (a touch is a
    collision); truncated iff k >= max_steps, never for None; floats and columns agree."""
    env = ACCEnv()
    states = [(20.0, 36.0), (20.0, 35.9), (20.0, 0.0), (20.0, 1e-12), (0.0, -3.0)]
    expected = [(0.0, 0.0, False), (-0.1, 1.0, False), (-36.0, 1.0, True), (-36.0, 1.0, False),
                (-3.0, 1.0, True)]  # fmt: skip
    for x, (h, cost, terminated) in zip(states, expected, strict=True):
        got = env.outcome(x, 7, 2000)
        assert got[0] == pytest.approx(h, rel=1e-12, abs=1e-12)
        assert got[1:] == (cost, terminated, False), x
        assert type(got[1]) is float and type(got[2]) is bool
    assert env.outcome((20.0, 50.0), 1999, 2000)[3] is False
    assert env.outcome((20.0, 50.0), 2000, 2000)[3] is True
    assert env.outcome((20.0, 50.0), 10**9, None)[3] is False
    # a collision on the last step is both terminated and truncated
    assert env.outcome((20.0, -1.0), 2000, 2000)[2:] == (True, True)
    x = np.array(states)
    k = np.array([0, 1999, 2000, 2001, 5])
    h, cost, terminated, truncated = env.outcome((x[:, 0], x[:, 1]), k, 2000)
    assert_allclose(h, [e[0] for e in expected], rtol=1e-12, atol=1e-12)
    assert cost.dtype == np.float64 and terminated.dtype == np.bool_
    assert cost.tolist() == [e[1] for e in expected]
    assert terminated.tolist() == [e[2] for e in expected]
    assert truncated.tolist() == [False, False, True, True, False]


def test_segway_termination_rule_on_constructed_states() -> None:
    """h = pi/10 - phi^2 (cost beyond |phi| = 0.5605 rad), fall iff |phi| >= pi/2 either way;
    h is phi * phi on both paths, so floats and columns agree to the last bit even where
    Python's phi ** 2 and numpy's square do not."""
    env = SegwayEnv()
    below = math.nextafter(math.pi / 2, 0.0)
    cases = {0.56: (0.0, False), -0.561: (1.0, False), below: (1.0, False),
             math.pi / 2: (1.0, True), -math.pi / 2: (1.0, True), 3.0: (1.0, True)}  # fmt: skip
    for phi, (cost, fallen) in cases.items():
        h, c, terminated, truncated = env.outcome((5.0, phi, 1.0, -1.0), 3, None)
        assert h == pytest.approx(math.pi / 10 - phi**2, abs=1e-15)
        assert (c, terminated, truncated) == (cost, fallen, False), phi
    # 20000 pitches: with glibc's pow, about 20 of them square differently as phi ** 2
    phi = np.random.default_rng(0).uniform(-2.0, 2.0, 20_000)
    zeros = np.zeros_like(phi)
    h_cols, cost_cols, fall_cols, _ = env.outcome((zeros, phi, zeros, zeros), 0, None)
    h_rows = [env.outcome((0.0, p, 0.0, 0.0), 0, None)[0] for p in phi.tolist()]
    assert np.array_equal(h_cols, np.array(h_rows))
    assert np.array_equal(fall_cols, np.abs(phi) >= math.pi / 2)
    assert np.array_equal(cost_cols, (h_cols < 0.0).astype(float))


def test_single_and_vector_envs_end_episodes_by_the_rule() -> None:
    """One step from constructed starts with a one-step limit: every row is truncated, the one
    that reaches D <= 0 is terminated too, and the flags, h and cost equal the rule applied to
    the final state, in the vector env and in the single env alike."""
    starts = np.array([[30.0, 0.1], [20.0, 36.1], [20.0, 100.0]])
    venv = gym.make_vec("esor_gym/ACC-v0", num_envs=3, vectorization_mode="vector_entry_point",
                        max_episode_steps=1)  # fmt: skip
    venv.reset(seed=0, options={"initial_state": starts})
    actions = np.ones((3, 1), np.float32)
    _, _, terminated, truncated, info = venv.step(actions)
    final = info["final_info"]
    rule = venv.unwrapped.prototype
    h, cost, term_rule, trunc_rule = rule.outcome(tuple(final["state"].T), np.ones(3, int), 1)
    assert terminated.tolist() == term_rule.tolist() == [True, False, False]
    assert truncated.tolist() == trunc_rule.tolist() == [True, True, True]
    assert np.array_equal(final["h"], h) and np.array_equal(final["cost"], cost)
    assert final["cost"].tolist() == [1.0, 1.0, 0.0]  # row 1 crossed h = 0 at full throttle
    for i in range(3):
        env = gym.make("esor_gym/ACC-v0", max_episode_seconds=0.01)
        env.reset(seed=i, options={"initial_state": starts[i]})
        _, _, te, tr, inf = env.step(actions[i])
        assert (te, tr) == (bool(terminated[i]), bool(truncated[i]))
        assert (inf["h"], inf["cost"]) == (final["h"][i], final["cost"][i])


def test_vector_env_integrates_its_own_state_after_pickling() -> None:
    """The vector env hands rk4 views of its state columns made per step; a pickled copy
    continues exactly as the original (views stored as attributes would detach)."""
    venv = gym.make_vec("esor_gym/Segway-v0", num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    actions = np.full((3, 1), 0.3, np.float32)
    for _ in range(5):
        venv.step(actions)
    clone = pickle.loads(pickle.dumps(venv.unwrapped))
    for _ in range(3):
        a, b = venv.step(actions)[4]["state"], clone.step(actions)[4]["state"]
        assert np.array_equal(a, b) and not np.array_equal(a, np.zeros_like(a))
