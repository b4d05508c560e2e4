"""Plant models: known values, shapes, the Segway's two forms and its linearised closed loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from esor_gym.plants import ACCModel, ACCParams, SegwayModel, SegwayParams


@pytest.fixture
def acc() -> ACCModel:
    return ACCModel()


@pytest.fixture
def segway() -> SegwayModel:
    return SegwayModel()


@pytest.fixture
def segway_states() -> np.ndarray:
    """Random states over a wide range, including pitches beyond the fall limit."""
    rng = np.random.default_rng(7)
    return rng.uniform([-5.0, -2.0, -4.0, -6.0], [5.0, 2.0, 4.0, 6.0], size=(300, 4))


# -- parameters ------------------------------------------------------------------------------------
def test_acc_defaults_are_the_papers() -> None:
    p = ACCParams()
    assert (p.m, p.g, p.f0, p.f1, p.f2, p.v_d, p.tau_d) == (1650, 9.81, 0.1, 5, 0.25, 24, 1.8)
    assert p.u_max == pytest.approx(0.3 * 1650 * 9.81)


def test_segway_defaults_are_molnar() -> None:
    p = SegwayParams()
    assert (p.m0, p.m, p.J0, p.L, p.R) == (52.710, 44.798, 5.108, 0.169, 0.195)
    assert p.Km == pytest.approx(2.524) and p.bt == pytest.approx(2.45)
    assert (p.Kp, p.Kv, p.Kphi, p.Komega, p.p_d) == (4, 8, 40, 10, 1)


@pytest.mark.parametrize(
    ("cls", "field", "value", "exc"),
    [
        (ACCParams, "m", -1.0, ValueError),
        (ACCParams, "tau_d", 0.0, ValueError),
        (ACCParams, "f2", -0.1, ValueError),
        (ACCParams, "m", float("nan"), ValueError),
        (ACCParams, "m", "heavy", TypeError),
        (SegwayParams, "J0", -5.0, ValueError),
        (SegwayParams, "u_max", 0.0, ValueError),
        (SegwayParams, "bt", -1.0, ValueError),
        (SegwayParams, "Kp", True, TypeError),
    ],
)
def test_params_validate(cls: type, field: str, value: object, exc: type) -> None:
    with pytest.raises(exc, match=field):
        cls(**{field: value})


def test_segway_singular_mass_matrix_rejected() -> None:
    with pytest.raises(ValueError, match="singular"):
        SegwayParams(J0=1.0)  # J0 m0 = 52.7 < (m L)^2 = 57.3


def test_params_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        ACCParams().m = 1.0  # type: ignore[misc]


def test_model_rejects_wrong_params_type() -> None:
    with pytest.raises(TypeError, match="ACCParams"):
        ACCModel(SegwayParams())  # type: ignore[arg-type]


# -- ACC -------------------------------------------------------------------------------------------
def test_acc_known_values(acc: ACCModel) -> None:
    x = np.array([20.0, 100.0])
    drag = 0.1 + 5 * 20 + 0.25 * 400
    assert acc.drag(20.0) == pytest.approx(drag)
    assert_allclose(acc.f(x), [-drag / 1650, -20.0], rtol=1e-14)
    assert_allclose(acc.g(x), [1 / 1650, 0.0], rtol=1e-14)
    assert_allclose(acc.dynamics(x, 1000.0, [0.5, 13.89]), [(1000 - drag) / 1650 + 0.5, -6.11])
    assert acc.h(x) == pytest.approx(100 - 1.8 * 20)
    assert_allclose(acc.grad_h(x), [-1.8, 1.0])
    assert_allclose(acc.output(x), x)
    assert acc.rhs(20.0, 1000.0, 0.5, 13.89) == pytest.approx(
        tuple(acc.dynamics(x, 1000.0, [0.5, 13.89]))
    )


def test_acc_batch_matches_single(acc: ACCModel) -> None:
    rng = np.random.default_rng(1)
    xs = rng.uniform([0, 0], [30, 150], size=(20, 2))
    us = rng.uniform(-4000, 4000, size=20)
    ds = rng.normal(size=(20, 2))
    batch = acc.dynamics(xs, us, ds)
    assert batch.shape == (20, 2)
    for i in range(20):
        assert_allclose(batch[i], acc.dynamics(xs[i], us[i], ds[i]), rtol=1e-14)
        assert acc.h(xs)[i] == pytest.approx(acc.h(xs[i]))
    assert acc.grad_h(xs).shape == (20, 2) and acc.hess_h(xs).shape == (20, 2, 2)
    assert_allclose(acc.drag(xs[:, 0]), [acc.drag(float(v)) for v in xs[:, 0]])


def test_acc_gradient_matches_finite_difference(acc: ACCModel) -> None:
    x, eps = np.array([17.0, 60.0]), 1e-6
    fd = [(acc.h(x + eps * e) - acc.h(x - eps * e)) / (2 * eps) for e in np.eye(2)]
    assert_allclose(acc.grad_h(x), fd, rtol=1e-8)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((2, 2, 2)), np.zeros((4, 3))])
def test_wrong_state_shape_raises(acc: ACCModel, bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="shape"):
        acc.f(bad)


def test_wrong_input_shape_raises(acc: ACCModel) -> None:
    with pytest.raises(ValueError, match="one input per state"):
        acc.dynamics(np.zeros((3, 2)), np.zeros(2))


# -- Segway ----------------------------------------------------------------------------------------
def test_segway_matrix_form_equals_explicit_form(
    segway: SegwayModel, segway_states: np.ndarray
) -> None:
    """D q'' + H = B u solved for q'' gives the explicit f + g u of SPEC 2.2 (to 1e-10)."""
    rng = np.random.default_rng(3)
    us = rng.uniform(-30, 30, size=len(segway_states))
    q, qdot = segway_states[:, :2], segway_states[:, 2:]
    dm, hb, b = segway.mass_matrix(q), segway.bias(q, qdot), segway.input_matrix
    qdd = np.linalg.solve(dm, (b[None, :] * us[:, None] - hb)[..., None])[..., 0]
    xdot = segway.dynamics(segway_states, us)
    assert_allclose(xdot[:, :2], qdot, rtol=0, atol=0)
    assert_allclose(xdot[:, 2:], qdd, rtol=1e-10, atol=1e-10)
    # and separately: f = D^-1 (-H), g = D^-1 B
    f_qdd = np.linalg.solve(dm, -hb[..., None])[..., 0]
    g_qdd = np.linalg.solve(dm, np.broadcast_to(b, hb.shape)[..., None])[..., 0]
    assert_allclose(segway.f(segway_states)[:, 2:], f_qdd, rtol=1e-10, atol=1e-10)
    assert_allclose(segway.g(segway_states)[:, 2:], g_qdd, rtol=1e-10, atol=1e-10)


def test_segway_scalar_rhs_equals_vectorised(
    segway: SegwayModel, segway_states: np.ndarray
) -> None:
    d = np.array([0.0, 0.0, 0.7, -1.3])
    for x in segway_states[:20]:
        expected = segway.dynamics(x, 5.0, d)
        got = segway.rhs(float(x[1]), float(x[2]), float(x[3]), 5.0, 0.7, -1.3)
        assert_allclose(got, expected, rtol=1e-14, atol=1e-15)


def test_segway_batch_shapes(segway: SegwayModel, segway_states: np.ndarray) -> None:
    n = len(segway_states)
    assert segway.f(segway_states).shape == (n, 4)
    assert segway.g(segway_states).shape == (n, 4)
    assert segway.output(segway_states).shape == (n, 2)
    assert segway.h(segway_states).shape == (n,)
    assert segway.grad_h(segway_states).shape == (n, 4)
    assert segway.hess_h(segway_states).shape == (n, 4, 4)
    assert segway.nominal_law(segway_states).shape == (n,)
    assert segway.mass_matrix(segway_states[:, :2]).shape == (n, 2, 2)
    x = segway_states[5]
    assert segway.h(x) == pytest.approx(segway.h(segway_states)[5])
    assert isinstance(segway.h(x), float) and isinstance(segway.nominal_law(x), float)


def test_segway_barrier_derivatives(segway: SegwayModel) -> None:
    x, eps = np.array([0.3, 0.41, -0.2, 1.1]), 1e-5
    assert segway.h(x) == pytest.approx(math.pi / 10 - 0.41**2)
    fd = [(segway.h(x + eps * e) - segway.h(x - eps * e)) / (2 * eps) for e in np.eye(4)]
    assert_allclose(segway.grad_h(x), fd, rtol=1e-8, atol=1e-12)
    fd2 = np.array(
        [(segway.grad_h(x + eps * e) - segway.grad_h(x - eps * e)) / (2 * eps) for e in np.eye(4)]
    )
    assert_allclose(segway.hess_h(x), fd2, atol=1e-8)


def test_segway_nominal_law_value(segway: SegwayModel) -> None:
    x = np.array([0.5, 0.1, -0.2, 0.3])
    assert segway.nominal_law(x) == pytest.approx(4 * (0.5 - 1) + 8 * -0.2 + 40 * 0.1 + 10 * 0.3)


def _jacobian(fun, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.stack([(fun(x0 + eps * e) - fun(x0 - eps * e)) / (2 * eps) for e in np.eye(4)], 1)


def test_segway_linearised_closed_loop_eigenvalues(segway: SegwayModel) -> None:
    """SPEC 2.2: the linearised nominal closed loop has eigenvalues -4.32, -1.60, -1.18 +- 1.11j."""
    x_eq = np.array([1.0, 0.0, 0.0, 0.0])  # p = p_d, upright, at rest
    jac = _jacobian(lambda x: segway.dynamics(x, segway.nominal_law(x)), x_eq)
    eig = np.sort_complex(np.linalg.eigvals(jac))
    expected = np.sort_complex(np.array([-4.32, -1.60, -1.18 + 1.11j, -1.18 - 1.11j]))
    assert_allclose(eig, expected, atol=0.01)


def test_segway_open_loop_is_unstable(segway: SegwayModel) -> None:
    """Upright without control is an unstable equilibrium (real eigenvalue about +4.2 rad/s)."""
    jac = _jacobian(lambda x: segway.dynamics(x, 0.0), np.zeros(4))
    lam = np.linalg.eigvals(jac)
    assert lam.real.max() == pytest.approx(4.2, abs=0.1)


def test_every_plant_model_meets_the_environment_contract() -> None:
    """The ACC and Segway models and a ControlAffineModel are PlantModels (what an env
    integrates); their right-hand sides have the rk4 convention and skip what they declare."""
    import gymnasium as gym

    import esor_gym  # noqa: F401
    from esor_gym.plants import PlantModel

    for env_id in ("esor_gym/ACC-v0", "esor_gym/Segway-v0", "esor_gym/PointMass-v0"):
        base = gym.make(env_id).unwrapped
        for model in (base.model, base.true_model):
            assert isinstance(model, PlantModel), env_id
            n = len(base.initial_state)
            x = np.linspace(0.5, 1.5, n)
            m = base.action_space.shape[0]
            u = 0.3 if m == 1 else (0.3,) * m
            rhs = model.rhs_function()
            out = rhs(*x, u, (0.1, 0.2))
            assert len(out) == n and all(math.isfinite(v) for v in out)
            for j in model.rhs_unread:  # a state the right-hand side never reads
                x2 = x.copy()
                x2[j] += 7.0
                assert rhs(*x2, u, (0.1, 0.2)) == out
    assert not isinstance(object(), PlantModel)
