"""What a model shield derives, it derives once: the SymPy derivations per model
(``shields.model_methods.derive_once``), the compiled interval functions per expression set
(``shields.intervals.interval_function``), and the ESO's L1 gains by doubling the powers of its
error matrix, which must equal the step-by-step sums."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import sympy as sp

import esor_gym  # noqa: F401  (registers the envs)
import shields.intervals as intervals
import shields.model_shield as model_shield
from esor_gym.disturbances import paper_segway_disturbances
from esor_gym.envs.point_mass import point_mass_model
from esor_gym.plants.segway import SegwayModel
from shields.bounds import SERIES_RTOL, discrete_error_bounds, eso_gains
from shields.intervals import Interval, interval_function
from shields.model_methods import MODEL_METHODS
from shields.model_shield import ModelShield
from shields.observers.eso import DiscreteESO


def test_interval_function_compiles_each_expression_set_once() -> None:
    x, y = sp.symbols("x y", real=True)
    exprs = [sp.sin(x) * sp.cos(y) + sp.cos(y) ** 2, sp.sqrt(x**2 + 1)]
    f = interval_function((x, y), exprs)
    assert interval_function([x, y], list(exprs)) is f  # equal expressions: the same function
    assert interval_function((y, x), exprs) is not f
    assert interval_function((x, y), exprs, alternatives=[[e.expand() for e in exprs]]) is not f
    assert interval_function((x, y), exprs[:1]) is not f
    # a generator is read once, for the key and the compile alike: the as-written form
    # (w - 1)^2 keeps the enclosure of w^2 - 2 w + 1 on [-1, 1] at [0, 4], not [-1, 4]
    w = sp.Symbol("w", real=True)
    W = Interval(-1.0, 1.0)
    expanded = [w**2 - 2 * w + 1]
    first = interval_function((w,), expanded, alternatives=([(w - 1) ** 2] for _ in range(1)))
    assert (first(W)[0].lo, first(W)[0].hi) == (0.0, 4.0)
    assert interval_function((w,), expanded, alternatives=[[(w - 1) ** 2]])(W)[0].lo == 0.0
    assert interval_function((w,), expanded)(W)[0].lo == -1.0
    # the cached function is the one a fresh compile gives
    X, Y = Interval(np.array([-0.5, 1.0]), np.array([0.5, 2.0])), Interval(-1.0, 0.25)
    fresh = intervals._compile((x, y), exprs, ())
    for a, b in zip(f(X, Y), fresh(X, Y), strict=True):
        np.testing.assert_array_equal(a.lo, b.lo)
        np.testing.assert_array_equal(a.hi, b.hi)


def test_segway_enclosures_with_shared_subexpressions_contain_sampled_values() -> None:
    """The compiled enclosures evaluate each common subexpression (the Segway's ``sin``,
    ``cos`` and its mass matrix's determinant) once: the enclosure of every right-hand side
    and of every derivative of it must still hold its values at points of the cells."""
    model = SegwayModel().as_control_affine(disturbance=paper_segway_disturbances().bounds)
    args = (*model.x, *model.u, *model.d)
    exprs = list(model.rhs_exprs) + [sp.diff(e, xi) for e in model.rhs_exprs for xi in model.x]
    f_int = interval_function(args, exprs)
    f_num = sp.lambdify(args, exprs, modules="numpy")
    rng = np.random.default_rng(2)
    k = len(args)
    low, high = np.array([-10, -0.6, -2, -3, -24, -2, -2]), np.array([10, 0.6, 2, 3, 24, 2, 2])
    lo = low + rng.random((60, k)) * (high - low)
    hi = np.minimum(lo + rng.random((60, k)) * 0.2 * (high - low), high)
    encl = f_int(*(Interval(lo[:, j], hi[:, j]) for j in range(k)))
    for _ in range(30):
        pts = lo + rng.random((60, k)) * (hi - lo)
        for v, e in zip(f_num(*pts.T), encl, strict=True):
            v = np.broadcast_to(v, (60,))
            assert np.all(v >= e.lo - 1e-9 * (1 + np.abs(v)))
            assert np.all(v <= e.hi + 1e-9 * (1 + np.abs(v)))


#: a coarse certificate: the derivations, not the proof, are under test here
_QUICK: dict[str, Any] = {
    "certify": "off",
    "start_at_rest": True,
    "cells": 4096,
    "max_refinements": 0,
}


def test_enclosures_of_one_builder_over_different_values_are_kept_apart() -> None:
    """The derivations of ``_enclosures`` are keyed by the builder's code and the values it
    closes over: two closures of one code must not share a result."""
    model = point_mass_model()

    def scaled(scale: float) -> Callable[..., list[Any]]:
        return lambda chains, _: [scale * chains[0].psi[0]]

    X = [Interval(v, v) for v in (0.5, 0.25, 0.0, 0.0)]
    one = model_shield._enclosures(model, model.x, scaled(1.0))(*X)[0]
    hundred = model_shield._enclosures(model, model.x, scaled(100.0))(*X)[0]
    assert one.lo != 0.0
    assert hundred.lo == pytest.approx(100.0 * one.lo) and hundred.hi == pytest.approx(
        100.0 * one.hi
    )


def _point_mass() -> Any:
    return point_mass_model()


def _segway() -> Any:
    """State-dependent gains and drifts (trigonometric), two HOCBFs."""
    env = gym.make("esor_gym/Segway-v0")
    return env.unwrapped.control_affine_model(  # type: ignore[attr-defined]
        barrier="pitch_linear", alphas=(3.0, 12.0), omega_max=3.6
    )


def _acc() -> Any:
    """A barrier with a square root whose as-written form differs from the expanded one."""
    return gym.make("esor_gym/ACC-v0").unwrapped.control_affine_model(  # type: ignore[attr-defined]
        lead_spread=0.05
    )


@pytest.mark.filterwarnings("ignore")  # certify="off": the derivations are under test
@pytest.mark.parametrize(
    ("make", "methods"),
    [(_point_mass, MODEL_METHODS), (_segway, ("esor",)), (_acc, ("esor",))],
    ids=["point_mass", "segway", "acc"],
)
def test_a_second_shield_of_a_model_differentiates_and_compiles_nothing(
    monkeypatch: pytest.MonkeyPatch, make: Callable[[], Any], methods: tuple[str, ...]
) -> None:
    """The shields of one model (other periods, bandwidths; each method after its first)
    share its derivations: no ``sympy.diff``, ``lambdify`` or ``simplify`` call, and the same
    numbers as a shield built from nothing shared (a fresh model, the compile cache and the
    whole-shield cache emptied)."""
    model = make()
    for method in methods:
        ModelShield(model, dt=0.01, method=method, **_QUICK)
    calls: Counter[str] = Counter()

    def counting(name: str, fn: Any) -> Any:
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            calls[name] += 1
            return fn(*args, **kwargs)

        return wrapped

    for name in ("diff", "lambdify", "simplify"):
        monkeypatch.setattr(sp, name, counting(name, getattr(sp, name)))
    second = {method: ModelShield(model, dt=0.02, method=method, **_QUICK) for method in methods}
    again = ModelShield(model, dt=0.01, omega_c=15.0, **_QUICK)
    assert calls == Counter()
    assert again._method.omegas == [15.0] * len(model.chains)
    monkeypatch.undo()
    monkeypatch.setattr(intervals, "_COMPILED", {})
    monkeypatch.setattr(model_shield, "_BUILT", {})
    for method, shield in second.items():
        fresh = ModelShield(make(), dt=0.02, method=method, **_QUICK)
        assert fresh._rows is not shield._rows
        assert fresh.certificate.numbers == shield.certificate.numbers, method
        np.testing.assert_array_equal(fresh.state_error, shield.state_error)
        np.testing.assert_array_equal(fresh._rows.hess, shield._rows.hess)
        np.testing.assert_array_equal(fresh._rows.sd_table, shield._rows.sd_table)


def _gains_step_by_step(r: int, omega_c: float, T: float) -> tuple[Any, Any, Any]:
    """The L1 gains of :func:`eso_gains` summed one power of ``M`` at a time."""
    eso = DiscreteESO(r, omega_c, T, discretization="zoh")
    M, n = eso.error_matrix, r + 1
    P = np.eye(n)
    rate, noise, absolute = np.zeros(n), np.zeros(n), np.zeros((n, n))
    for _ in range(200_000):
        rate += np.abs(P @ eso.D)
        noise += np.abs(P @ eso.L)
        absolute += np.abs(P)
        if np.abs(P).max() <= 1e-3 * SERIES_RTOL:
            break
        P = M @ P
    return rate, noise, absolute @ np.abs(eso.Gamma)


@pytest.mark.parametrize(
    ("r", "omega_c", "T"), [(1, 0.1, 0.01), (1, 7.7, 0.02), (2, 8.06, 0.01), (3, 20.0, 0.005)]
)
def test_eso_gains_by_doubling_equal_the_step_by_step_sums(
    r: int, omega_c: float, T: float
) -> None:
    g = eso_gains(r, omega_c, T)
    rate, noise, known = _gains_step_by_step(r, omega_c, T)
    np.testing.assert_allclose(g.rate, rate, rtol=1e-9)
    np.testing.assert_allclose(g.noise, noise, rtol=1e-9)
    np.testing.assert_allclose(g.known, known, rtol=1e-9)
    # Lemma 1's rate term: the same series of the disturbance column, times l_f T
    np.testing.assert_allclose(
        discrete_error_bounds(r, omega_c, T, 2.0, discretization="zoh"), 2.0 * T * rate, rtol=1e-9
    )
