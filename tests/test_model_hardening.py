"""The public model path refuses bad input by name and never runs silently outside its guarantee.

Each case here was a bare numpy/sympy traceback, a silent wrong setting or a silent pass before:
model functions written with numpy or math, settings of the wrong type or length, a control
period that differs from the env's, unknown options, actions of the wrong shape, a state outside
the declared box, error schedules of different lengths, arrays handed out in the info that the
caller's buffers rewrote, and QP rows no point can be shown to meet.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from test_point_mass import _model

from esor_gym.envs.point_mass import PointMassEnv, point_mass_model
from esor_gym.model import Barrier, ControlAffineModel, ModelError
from shields import SafetyShield
from shields.certificate import UncertifiedWarning
from shields.core import ShieldError
from shields.model_methods import MODEL_METHODS, OracleMethod, _BatchOracle, register
from shields.model_shield import BatchModelShield, ModelShield, ModelShieldError
from shields.qp import DenseQP, solve_small_qp_batch
from shields.wrappers import ModelShieldedVectorEnv


def _cart(**overrides: Any) -> ControlAffineModel:
    """test_point_mass's double integrator ``p'' = F + w`` (wall at ``p = 4``, no speed
    barrier) at wall rates the certificate proves."""
    wall = Barrier("wall", lambda x: 4.0 - x[0], (0.3, 1.0))
    return _model(**{"barriers": (wall,), **overrides})


# -- the model's own functions --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"f": lambda x: [x[1], np.sin(x[0])]}, r"f\(x\) failed .*sympy\.sin"),
        ({"f": lambda x: [x[1], math.sin(x[0])]}, r"f\(x\) failed .*not numpy\.sin or math\.sin"),
        (
            {"barriers": (Barrier("wall", lambda x: np.maximum(4.0 - x[0], 0.0), (1.0, 1.0)),)},
            r"barrier 'wall': h\(x\) failed .*no branches",
        ),
        (
            {"barriers": (Barrier("wall", lambda x: max(4.0 - x[0], x[1]), (1.0, 1.0)),)},
            r"barrier 'wall': h\(x\) failed",
        ),
        ({"g": lambda x: [0, 1]}, r"g must return 2 rows \(one per state\) of 1 entries"),
        ({"g": lambda x: [[0, 1], [1]]}, r"its rows have \[2, 1\] entries"),
    ],
)
def test_model_functions_written_wrongly_name_the_fix(
    overrides: dict[str, Any], needle: str
) -> None:
    with pytest.raises(ModelError, match=needle):
        _cart(**overrides)


# -- the shield's settings ------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        # a negative count used to check no cell at all, and certified the model
        ({"max_refinements": -1}, "max_refinements must be an integer >= 0, got -1"),
        ({"max_refinements": 2.5}, "max_refinements must be an integer"),
        ({"cells": 0}, "cells must be an integer >= 1"),
        ({"start_at_rest": "no"}, "start_at_rest must be True or False, got 'no'"),
        ({"noise_bound": (0.001, 0.002)}, r"noise_bound must be one number, got shape \(2,\) \("),
        ({"omega_c": (5.0, 6.0)}, r"omega_c must be one number, got shape \(2,\)"),
        ({"dt": True}, "dt must be a finite number > 0"),
        ({"input_rounding": -1e-9}, "input_rounding must be finite and >= 0 per input"),
        ({"input_rounding": (0.0, 0.0)}, r"input_rounding must be one number.*\(inputs: F\)"),
    ],
)
def test_bad_shield_settings_are_refused_by_name(kwargs: dict[str, Any], needle: str) -> None:
    settings: dict[str, Any] = {"dt": 0.01, "noise_bound": 0.0005, "start_at_rest": True}
    settings.update(kwargs)
    with pytest.raises(ModelShieldError, match=needle):
        ModelShield(_cart(), **settings)


def test_per_output_settings_name_the_outputs_and_numpy_floats_pass() -> None:
    with pytest.raises(
        ModelShieldError, match=r"one per output\), got shape \(3,\) \(outputs: px, py\)"
    ):
        ModelShield(point_mass_model(), dt=0.01, noise_bound=(0.001, 0.001, 0.001))
    sh = ModelShield(_cart(), dt=np.float32(0.01), noise_bound=0.0005, start_at_rest=True)
    assert sh.dt == pytest.approx(0.01)
    assert sh.certificate.message().endswith("(2 conditions hold)")  # alpha_dt, invariance


def test_max_refinements_zero_still_checks_the_first_grid() -> None:
    """0 rounds is the first grid alone: cells are checked, and the verdict is a real one
    (this rate is refused with every refinement budget)."""
    fast = _cart(barriers=(Barrier("wall", lambda x: 4.0 - x[0], (1.0, 1.0)),))
    sh = ModelShield(
        fast, dt=0.01, noise_bound=0.0005, start_at_rest=True, certify="off", max_refinements=0
    )
    assert sh.certificate.numbers["invariance_cells"] > 0
    assert not sh.certificate.check("invariance").passed


def test_a_last_rate_beyond_one_over_dt_is_refused_by_name() -> None:
    """The sampled-data margin ``M dt / 2`` keeps the top HOCBF level >= 0 between decisions
    only for ``alpha_r dt <= 1``: a last rate of 150 /s at 10 ms is refused by that check (and
    passes it at 5 ms), whatever the invariance check says."""
    from shields.certificate import UncertifiedError

    fast = _cart(barriers=(Barrier("wall", lambda x: 4.0 - x[0], (0.3, 150.0)),))
    with pytest.raises(UncertifiedError, match=r"alpha_r dt <= 1 .*alpha_r <= 100 /s"):
        ModelShield(fast, dt=0.01, noise_bound=0.0005, start_at_rest=True, max_refinements=0)
    finer = ModelShield(
        fast, dt=0.005, noise_bound=0.0005, start_at_rest=True, certify="off", max_refinements=0
    )
    assert finer.certificate.check("alpha_dt").passed
    assert finer.certificate.check("alpha_dt").value == pytest.approx(0.75)


def test_the_rows_hold_at_the_float32_input_the_env_applies() -> None:
    """Where the other margins vanish (the point mass's speed barrier ``v <= v_max`` without
    wind: no estimation error for the oracle, and ``d^2 psi/dt^2 = 0`` with the input held),
    the QP's active row has no slack, and the env's float32 action moves the input off it. The
    wrapper budgets that rounding (``input_rounding``, half an ulp of the action times the
    map's scale): the true row at the applied input stays >= 0 over the episode; without it
    (``input_rounding=0``) it goes below 0 (measured -3e-8)."""
    worst = {}
    for label, kw in (("budgeted", {}), ("zero", {"input_rounding": 0.0})):
        env = gym.make("esor_gym/PointMass-v0", wind="none")
        model = env.unwrapped.model
        shielded = SafetyShield.from_model(
            env,
            model,
            method="oracle",
            start_at_rest=True,
            true_state=lambda env, info: info["state"],
            true_disturbance=lambda env, info: info["disturbance"],
            **kw,
        )
        if label == "budgeted":
            assert np.all(shielded.shield.input_rounding > 0.0)
            u_max = model.input_high
            assert shielded.shield.input_rounding == pytest.approx(u_max * 2.0**-24, rel=1e-6)
        _, info = shielded.reset(seed=0)
        low = np.inf
        while True:
            x, d = info["state"], info["disturbance"]
            *_, terminated, truncated, info = shielded.step(np.array([1.0, 0.0], np.float32))
            low = min(low, min(model.row_values(x, info["u"], d)))
            if terminated or truncated:
                break
        worst[label] = low
    assert worst["budgeted"] >= 0.0 > worst["zero"]


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
def test_the_default_action_maps_round_trip_within_their_rounding_bound(dtype: Any) -> None:
    """``input_rounding`` for the wrappers' default affine maps bounds the round trip
    ``to_input(to_action(u))`` for float Boxes (half an ulp of the action) and integer ones
    (whose cast truncates: up to one action step, 0.2 here)."""
    from shields.wrappers import _action_rounding, _affine_maps

    space = gym.spaces.Box(-10, 10, (1,), dtype=dtype)
    low, high = np.array([-2.0]), np.array([2.0])
    to_input, to_action = _affine_maps(space, low, high)
    bound = _action_rounding(space, low, high)
    u = np.random.default_rng(0).uniform(-2.0, 2.0, (2000, 1))
    err = np.abs(np.array([to_input(to_action(v)) for v in u]) - u).max()
    assert err <= bound[0]
    if dtype is np.int64:
        assert 0.1 < err and bound[0] == pytest.approx(0.2)
    else:
        assert bound[0] < 1e-5


# -- the wrappers ---------------------------------------------------------------------------------
def test_a_control_period_other_than_the_envs_is_refused() -> None:
    env = PointMassEnv()
    with pytest.raises(ShieldError, match=r"dt=0\.02 differs from the env's control period 0\.01"):
        SafetyShield.from_model(env, env.model, start_at_rest=True, dt=0.02)
    same = SafetyShield.from_model(env, env.model, start_at_rest=True, dt=0.01)  # no TypeError
    assert same.shield.dt == 0.01
    venv = gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point")
    with pytest.raises(ShieldError, match="differs from the vector env's control period"):
        ModelShieldedVectorEnv(venv, venv.unwrapped.model, start_at_rest=True, dt=0.02)


def test_unknown_settings_list_the_valid_ones() -> None:
    env = PointMassEnv()
    with pytest.raises(
        ShieldError, match=r"unknown setting\(s\) 'start_at_reset'; valid: .*start_at_rest"
    ):
        SafetyShield.from_model(env, env.model, start_at_reset=True)
    venv = gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point")
    with pytest.raises(ShieldError, match=r"unknown setting\(s\) 'omega'"):
        ModelShieldedVectorEnv(venv, venv.unwrapped.model, omega=5.0)


def test_actions_of_the_wrong_shape_or_type_are_refused() -> None:
    env = PointMassEnv()
    sh = SafetyShield.from_model(env, env.model, start_at_rest=True)
    sh.reset(seed=0)
    with pytest.raises(
        ValueError, match=r"action must have shape \(2,\) \(the env's action space\), got \(3,\)"
    ):
        sh.step(np.zeros(3))
    with pytest.raises(TypeError, match="action is None"):
        sh.step(None)
    with pytest.raises(TypeError, match=r"action must be numbers of shape \(2,\)"):
        sh.step(["a", "b"])
    sh.step(np.zeros(2, dtype=np.float32))  # the right one still passes
    venv = ModelShieldedVectorEnv(
        gym.make_vec("esor_gym/PointMass-v0", 3, vectorization_mode="vector_entry_point"),
        point_mass_model(),
        start_at_rest=True,
    )
    venv.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((4, 2)), np.zeros((3, 2, 1))):
        with pytest.raises(ValueError, match=r"action must have shape \(3, 2\)"):
            venv.step(bad)
    with pytest.raises(TypeError, match="actions is None"):
        venv.step(None)


def test_vector_wrapper_takes_explicit_output_and_action_maps() -> None:
    """The maps of the single wrapper, on batches: an env whose observation carries an extra
    column and whose actions are in newtons (the model's units) decides as the default
    wrapper does on the plain env."""
    model = point_mass_model()

    def make(**kw: Any) -> ModelShieldedVectorEnv:
        venv = gym.make_vec("esor_gym/PointMass-v0", 3, vectorization_mode="vector_entry_point")
        return ModelShieldedVectorEnv(venv, model, start_at_rest=True, **kw)

    plain = make()
    lo, hi = model.input_low, model.input_high
    mapped = make(
        outputs=lambda obs: np.asarray(obs)[:, :2],
        # an outputs= map owns its rounding: the plain wrapper's bound, float32 rounding included
        noise_bound=plain.shield.single.noise_bound,
        action_to_input=lambda a: lo + (np.asarray(a, dtype=np.float64) + 1.0) * (hi - lo) / 2.0,
        input_to_action=lambda u: (2.0 * (u - lo) / (hi - lo) - 1.0).astype(np.float32),
    )
    plain.reset(seed=4)
    mapped.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(150):
        a = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        *_, i1 = plain.step(a)
        *_, i2 = mapped.step(a)
        np.testing.assert_allclose(i2["shield"]["u_safe"], i1["shield"]["u_safe"], atol=1e-6)
    with pytest.raises(ShieldError, match="give both action_to_input= and input_to_action="):
        make(action_to_input=lambda a: a)


def test_the_observations_float32_rounding_joins_the_noise_bound() -> None:
    """The point mass's observations are float32: each output may be off by half an ulp,
    2^-24 of at most 10 m (the box) plus the noise, on top of the declared 3 mm. Both wrappers
    add it where the observation is the output; an ``outputs=`` map, and float64 observations,
    keep the bound given."""
    env = PointMassEnv()
    declared = np.asarray(env.noise_bound, dtype=np.float64)
    expected = declared + 2.0**-24 * (10.0 + declared)
    shielded = SafetyShield.from_model(env, env.model, start_at_rest=True)
    np.testing.assert_allclose(shielded.shield.noise_bound, expected, rtol=1e-12)
    assert np.all(shielded.shield.noise_bound > declared)
    mapped = SafetyShield.from_model(env, env.model, start_at_rest=True, outputs=lambda o: o)
    np.testing.assert_array_equal(mapped.shield.noise_bound, declared)
    venv = gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point")
    vec = ModelShieldedVectorEnv(venv, venv.unwrapped.model, start_at_rest=True)
    np.testing.assert_allclose(vec.shield.single.noise_bound, expected, rtol=1e-12)

    from shields.wrappers import with_rounding

    box64 = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    np.testing.assert_array_equal(with_rounding(declared, env.model, box64, None), declared)


def test_the_certificate_names_the_box_faces_no_barrier_keeps() -> None:
    """The certificate assumes the state stays in the box; it names the faces the safe set
    reaches, where only that assumption keeps the state inside. The point mass's speed
    barriers keep its speed faces (there the barrier's own boundary lies on the face); its
    positions are open (the env ends an episode that leaves the box). The cart without a speed
    barrier leaves its speed faces open too, and the position face away from its wall; the
    wall at p = 4 closes the face p = 5."""
    env = PointMassEnv()
    cert = SafetyShield.from_model(env, env.model, start_at_rest=True).certificate
    assert cert.numbers["open_box_faces"] == 4.0
    assert cert.assumptions[0].startswith(
        "the state stays in the declared box where the safe set reaches its faces: "
        "px >= -10.0, px <= 10.0, py >= -10.0, py <= 10.0 (no barrier keeps it there"
    )
    cart = ModelShield(_cart(), dt=0.01, noise_bound=0.003, start_at_rest=True, max_refinements=4)
    assert cart.certificate.certified
    faces = cart.certificate.assumptions[0]
    assert cart.certificate.numbers["open_box_faces"] == 3.0, faces
    assert "faces: p >= -5.0, v >= -1.0, v <= 1.0 (no barrier" in faces  # not p <= 5: the wall


def test_a_safe_set_touching_a_face_at_a_point_leaves_it_open() -> None:
    """``h = (p - 1)^2 - q^2`` (a double cone whose vertex lies on the face ``p = 1`` and which
    goes on beyond it): h is 0 at the vertex, but not falling outward, so the state can slide
    through it and out of the box inside the safe set; the face is open. A level that is 0 on
    a face with a negative outward slope (``4 - p`` on ``p = 4``) closes it."""
    cone = ControlAffineModel(
        name="cone",
        states=("p", "q"),
        inputs=("w", "u"),
        f=lambda x: [0, 0],
        g=lambda x: [[1, 0], [0, 1]],
        outputs=lambda x: [x[0], x[1]],
        input_low=(0.5, -1.0),
        input_high=(1.0, 1.0),
        state_low=(-1.0, -1.0),
        state_high=(1.0, 1.0),
        barriers=(Barrier("cone", lambda x: (x[0] - 1) ** 2 - x[1] ** 2, (1.0,)),),
    )
    sh = ModelShield(cone, dt=0.01, certify="off", max_refinements=0)
    assert "p <= 1.0" in sh.certificate.assumptions[0]
    flat = _cart(state_high=(4.0, 1.0))  # the wall's boundary on the face p = 4
    faces = ModelShield(flat, dt=0.01, noise_bound=0.003, start_at_rest=True, certify="off",
                        max_refinements=0).certificate.assumptions[0]  # fmt: skip
    assert "p <= 4.0" not in faces and "p >= -5.0" in faces


def test_a_drift_pole_within_reach_of_the_estimate_is_refused_by_name() -> None:
    """``0.01 / (v + c)`` in a stiff spring's drift, the pole outside the box (``|v| <= 1``).
    With c = 3 the velocity's estimation error (1.4 m/s at 20 rad/s) brings the pole within
    reach of the box: every drift mode says so by name instead of raising ZeroDivisionError, at
    20 rad/s and with the automatic bandwidth. With c = 10 it does not: the automatic bandwidth
    closes the estimated drift's bounds at 57 rad/s (v within 0.81 m/s), and ``None`` keeps
    them. A pole on the measured position 5 cm outside the box is refused too: the enclosure of
    the drift's rate over the box's own cells reaches it (SymPy expands the square of
    ``p + c`` in the denominator)."""

    def spring(c: float, state: int) -> ControlAffineModel:
        return _model(
            f=lambda x: [x[1], -300.0 * x[0] + 0.01 / (x[state] + c)],
            state_low=(-1.0, -1.0),
            state_high=(1.0, 1.0),
            barriers=(Barrier("wall", lambda x: 0.9 - x[0], (0.3, 1.0)),),
        )

    kw: dict[str, Any] = {"dt": 0.01, "noise_bound": 0.003, "certify": "off", "max_refinements": 0}
    near = spring(3.0, 1)
    for drift in ("estimated", "known", None):
        for omega_c in (20.0, None):
            with pytest.raises(
                ModelShieldError, match=r"drift's slope is unbounded|do not close|within reach"
            ):
                ModelShield(near, drift=drift, omega_c=omega_c, **kw)
    auto = ModelShield(spring(10.0, 1), **kw)._method
    assert auto.drift_mode == "estimated" and auto.omegas == [pytest.approx(56.5685, rel=1e-4)]
    assert auto.state_error[-1][1] < 0.9
    with pytest.raises(ModelShieldError, match="no finite bound over the declared box"):
        ModelShield(spring(1.05, 0), **kw)


# -- the box, the schedules, the info -------------------------------------------------------------
def test_leaving_the_declared_box_is_flagged_and_warned_once() -> None:
    """The cart has no speed barrier: pushed away from the wall, its speed leaves the box
    (|v| <= 1). Every step whose estimate is out by more than its error bound is flagged; the
    warning comes once; no step inside is flagged."""
    sh = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    sh.reset(np.array([0.0]))
    p, v, flagged_inside, flagged_outside, steps_outside = 0.0, 0.0, 0, 0, 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(300):
            u, info = sh.filter(np.array([p]), np.array([-1.0]))
            outside = v < -1.0 - 0.05  # beyond any error bound of this episode's estimate
            inside = -1.0 + 0.05 < v
            flagged_inside += bool(info["outside_box"]) and inside
            flagged_outside += bool(info["outside_box"]) and outside
            steps_outside += outside
            p, v = p + 0.01 * v + 0.5e-4 * float(u[0]), v + 0.01 * float(u[0])
    box = [w for w in caught if "left the declared box" in str(w.message)]
    assert steps_outside > 100 and flagged_outside == steps_outside
    assert flagged_inside == 0
    assert len(box) == 1 and issubclass(box[0].category, UncertifiedWarning)
    assert "v = " in str(box[0].message) and "outside [-1, 1]" in str(box[0].message)


@pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")
def test_error_schedules_of_different_lengths_are_each_read_at_their_own_row() -> None:
    """A registered method whose disturbance schedule (3 rows) is longer than its state
    schedule (1 row): the margin grows with the disturbance rows, in the single and the
    batched shield alike (both used to stay on row 0)."""

    class Growing(OracleMethod):
        name = "growing_schedule"

        def __init__(self, shield: ModelShield, **settings: Any) -> None:
            super().__init__(shield)
            self.disturbance_error = np.array([[0.0, 0.0], [0.1, 0.1], [0.2, 0.2]])

        def batch(self, num_envs: int) -> _BatchOracle:
            return _BatchOracle(self, num_envs)

    register(Growing)
    try:
        model = point_mass_model()
        x, d = np.array([-1.0, 0.0, 0.9, 0.0]), np.zeros(2)  # heading for the obstacle
        kw: dict[str, Any] = dict(dt=0.01, method="growing_schedule", certify="off")
        sh = ModelShield(model, **kw)
        batch = BatchModelShield(ModelShield(model, **kw), 1)
        sh.reset(x[:2], state=x, disturbance=d)
        batch.reset(x[None, :2], state=x[None], disturbance=d[None])
        single_u, batch_u = [], []
        for _ in range(4):
            u, _ = sh.filter(x[:2], [1.0, 0.0], state=x, disturbance=d)
            U, _ = batch.filter(
                x[None, :2], np.array([[1.0, 0.0]]), state=x[None], disturbance=d[None]
            )
            single_u.append(float(u[0]))
            batch_u.append(float(U[0, 0]))
        # each row of the schedule asks for 0.1 of braking more, then the last row holds
        assert np.diff(single_u) == pytest.approx([-0.1, -0.1, 0.0], abs=1e-9)
        np.testing.assert_allclose(batch_u, single_u, atol=1e-9)
    finally:
        MODEL_METHODS.pop("growing_schedule")


def test_filter_before_reset_is_refused() -> None:
    sh = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    with pytest.raises(ModelShieldError, match="filter called before reset"):
        sh.filter([0.0], [1.0])


def test_info_arrays_are_copies_of_the_callers_buffers() -> None:
    """The caller's action, state and disturbance buffers may be refilled after the step
    (SB3 reuses its action array): the info of the single shields and of the vector wrapper
    keeps what they held when the step was taken."""
    model = point_mass_model()
    sh = ModelShield(model, dt=0.01, method="oracle")
    state, dist, ref = (
        np.array([-6.0, 0.2, 0.0, 0.0]),
        np.array([0.05, -0.05]),
        np.array([0.5, 0.0]),
    )
    sh.reset(state[:2], state=state, disturbance=dist)
    _, info = sh.filter(state[:2], ref, state=state, disturbance=dist)
    state[:], dist[:], ref[:] = 9.0, 9.0, 9.0
    np.testing.assert_array_equal(info["state_estimate"], [-6.0, 0.2, 0.0, 0.0])
    np.testing.assert_array_equal(info["disturbance_estimate"], [0.05, -0.05])
    np.testing.assert_array_equal(info["u_ref"], [0.5, 0.0])
    venv = ModelShieldedVectorEnv(
        gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point"),
        model,
        start_at_rest=True,
    )
    venv.reset(seed=0)
    buf = np.array([[0.3, -0.2], [0.1, 0.4]])
    *_, vinfo = venv.step(buf)
    buf[:] = 0.9
    np.testing.assert_array_equal(vinfo["shield"]["u_ref"], [[0.3, -0.2], [0.1, 0.4]])


# -- the QP layer ---------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [math.inf, math.nan])
def test_rows_no_point_can_meet_are_infeasible_in_both_backends(bad: float) -> None:
    """``u0 + u1 >= +inf`` or ``>= nan``: both used to count as met (``found`` True at the
    reference), the exact solver dropping the row as absent and proxsuite reporting solved."""
    P, lb, ub = np.eye(2), -np.ones(2), np.ones(2)
    C = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    l, u = np.array([-5.0, -5.0, bad]), np.full(3, np.inf)
    x, found = solve_small_qp_batch(
        P[None], -np.array([[0.5, 0.5]]), C[None], l[None], u[None], lb[None], ub[None], check=False
    )
    assert not found[0] and np.all(np.isfinite(x))
    qp = DenseQP(2, 3, box=True, check=False)
    qp.solve(P=P, q=np.zeros(2), C=C, l=np.full(3, -5.0), u=u, lb=lb, ub=ub)
    res = qp.solve(q=-np.array([0.5, 0.5]), C=C, l=l)
    assert not res.found
    # the same problem with a finite bound is solved by both, to the same point
    l[2] = 1.5
    x, found = solve_small_qp_batch(
        P[None], -np.array([[0.5, 0.5]]), C[None], l[None], u[None], lb[None], ub[None], check=False
    )
    res = qp.solve(q=-np.array([0.5, 0.5]), C=C, l=l)
    assert found[0] and res.found
    np.testing.assert_allclose(res.x, [0.75, 0.75], atol=1e-8)
    np.testing.assert_allclose(x[0], [0.75, 0.75], atol=1e-12)


def test_a_row_without_bounds_does_not_make_the_problem_infeasible() -> None:
    """Only rows that bind count: ``-inf <= inf * u <= inf`` constrains nothing."""
    P, lb, ub = np.eye(2)[None], -np.ones((1, 2)), np.ones((1, 2))
    C = np.array([[[1.0, 0.0], [np.inf, 1.0]]])
    l, u = np.array([[-5.0, -np.inf]]), np.array([[np.inf, np.inf]])
    x, found = solve_small_qp_batch(P, -np.array([[0.5, 0.5]]), C, l, u, lb, ub, check=False)
    assert found[0]
    np.testing.assert_allclose(x[0], [0.5, 0.5])


def test_the_certificate_reports_the_steady_disturbance_error_against_the_range() -> None:
    """The numbers say how much the estimate narrows each declared range: the steady error
    bound (the schedule's last row) next to the half range. On the point mass in random wind
    the ESO's steady bound nearly equals it (the rows then budget almost the whole range);
    the privileged DOB's is far below it."""
    env = PointMassEnv(wind="random")
    nums = {}
    for method in ("esor", "dob"):
        kw: dict[str, Any] = {"start_at_rest": True, "method": method}
        if method == "dob":
            kw["true_state"] = lambda e, i: i["state"]
        nums[method] = SafetyShield.from_model(env, env.model, **kw).certificate.numbers
    for n in nums.values():
        assert n["disturbance_half_range[wx]"] == pytest.approx(0.2)
        assert 0.0 < n["steady_disturbance_error[wx]"] <= n["max_disturbance_error[wx]"]
    assert 0.15 < nums["esor"]["steady_disturbance_error[wx]"] <= 0.2
    assert nums["dob"]["steady_disturbance_error[wx]"] < 0.05


def test_the_batched_shield_flags_the_sub_env_that_left_the_box() -> None:
    """The same cart, 3 columns, only the middle one pushed out of ``|v| <= 1``: only its
    rows are flagged, and the one warning names its speed."""
    sh = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    batch = BatchModelShield(sh, 3)
    p, v = np.zeros(3), np.zeros(3)
    batch.reset(p[:, None])
    push = np.array([[0.0], [-1.0], [0.0]])
    flags = np.zeros(3, dtype=int)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(300):
            u, info = batch.filter(p[:, None], push)
            flags += info["outside_box"]
            p, v = p + 0.01 * v + 0.5e-4 * u[:, 0], v + 0.01 * u[:, 0]
    box = [w for w in caught if "left the declared box" in str(w.message)]
    assert flags[0] == flags[2] == 0 and flags[1] > 100
    assert len(box) == 1 and "v = -1.0" in str(box[0].message)


def test_rows_the_model_cannot_evaluate_are_infeasible_in_the_single_and_the_batch() -> None:
    """Rows that come out nan at an estimate (a model's 0/0 there) admit no provably safe
    input: the single and the batched shield both pass the reference clipped to the box on,
    flagged infeasible, and the other sub-envs decide as without it."""
    import dataclasses

    sh = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    clean, batch = BatchModelShield(sh, 3), BatchModelShield(sh, 3)
    values = batch._values

    def nan_for_the_middle(*cols: Any) -> list[Any]:
        out = [np.array(np.broadcast_to(c, (3,)), dtype=float) for c in values(*cols)]
        for c in out:
            c[1] = np.nan
        return out

    batch._values = nan_for_the_middle
    y = np.array([[3.0], [3.0], [3.0]])  # near the wall at 4: pushing on must be cut
    push = np.array([[5.0], [5.0], [-0.5]])
    for b in (clean, batch):
        b.reset(y)
    u_clean, info_clean = clean.filter(y, push)
    u, info = batch.filter(y, push)
    assert info_clean["feasible"].all() and info_clean["intervened"][:2].all()
    np.testing.assert_array_equal(info["feasible"], [True, False, True])
    np.testing.assert_array_equal(u[[0, 2]], u_clean[[0, 2]])
    np.testing.assert_array_equal(u[1], np.clip(push[1], sh.u_low, sh.u_high))
    np.testing.assert_array_equal(batch.n_infeasible, [0, 1, 0])
    assert set(info) == set(info_clean)
    # the single shield on the same rows
    single = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    rows = single._rows
    single._rows = dataclasses.replace(rows, values=lambda *x: [math.nan] * len(rows.values(*x)))
    single.reset(y[1])
    u_single, info_single = single.filter(y[1], push[1])
    np.testing.assert_array_equal(u_single, u[1])
    assert not info_single["feasible"] and single.n_infeasible == 1
    assert set(info_single) == set(info)


def test_the_batched_shields_requested_starts_are_checked_like_the_single_ones() -> None:
    """``initial_state`` as one start for every sub-env or one row per sub-env; a moving start
    under ``start_at_rest`` is uncertified for its sub-env only, and wrong shapes or values are
    refused by name."""
    sh = ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    batch = BatchModelShield(sh, 3)
    y = np.zeros((3, 1))
    batch.reset(y, initial_state=np.zeros(2))
    assert batch.start_certified.all()
    with pytest.warns(UncertifiedWarning, match="asked to start moving"):
        batch.reset(y, initial_state=np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 0.0]]))
    np.testing.assert_array_equal(batch.start_certified, [True, False, True])
    for bad in (np.zeros((4, 2)), np.zeros(3), np.zeros((3, 2, 1)), np.full(2, np.nan)):
        with pytest.raises(ModelShieldError, match="initial_state must"):
            batch.reset(y, initial_state=bad)


@pytest.mark.parametrize("where", ["estimate", "box check"])
def test_a_failed_filter_step_leaves_no_measurement_behind(where: str) -> None:
    """A step that raises after the measurement was handed over (in the method's estimate, or
    later, in the box check, as warnings turned into errors would) must not leave it set:
    ``estimate()`` without ``y`` is then the ESOs' prediction, as on a twin shield that never
    saw the failed step (it returned the failed step's 0.7 before). The batched shield too."""

    def broken(*args: Any) -> Any:
        raise RuntimeError("step failed")

    def shield() -> ModelShield:
        return ModelShield(_cart(), dt=0.01, noise_bound=0.0005, start_at_rest=True)

    sh, twin = shield(), shield()
    for s in (sh, twin):
        s.reset(np.array([0.0]))
    target = sh._method if where == "estimate" else sh
    name = "estimate" if where == "estimate" else "_outside_box"
    setattr(target, name, broken)
    with pytest.raises(RuntimeError, match="step failed"):
        sh.filter(np.array([0.7]), np.array([0.0]))
    delattr(target, name)  # the class's method again
    xhat, _ = sh.estimate()
    expected, _ = twin.estimate()
    np.testing.assert_array_equal(xhat, expected)
    assert xhat[0] != pytest.approx(0.7)
    batch = BatchModelShield(shield(), 2)
    batch.reset(np.zeros((2, 1)))
    target = batch._method if where == "estimate" else batch.single
    setattr(target, name, broken)
    with pytest.raises(RuntimeError, match="step failed"):
        batch.filter(np.full((2, 1), 0.7), np.zeros((2, 1)))
    assert batch._method._Y is None


def test_the_rows_read_the_estimate_projected_onto_the_box() -> None:
    """The cart pushed out of ``|v| <= 1`` (single and batched shield): where the estimate has
    left the box, the reported rows plus their margin are the model's rows at the estimate
    clipped to the box (to 1e-9), not at the estimate itself, and the margins budget each
    state error capped at the box's width; the box check keeps the uncapped bound."""
    model = _cart()
    sh = ModelShield(model, dt=0.01, noise_bound=0.0005, start_at_rest=True)
    batch = BatchModelShield(ModelShield(model, dt=0.01, noise_bound=0.0005, start_at_rest=True), 1)
    width = model.state_high - model.state_low
    assert np.all(sh.state_error <= width)
    sh.reset(np.array([0.0]))
    batch.reset(np.zeros((1, 1)))
    p, v, checked = 0.0, 0.0, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedWarning)
        for _ in range(300):
            u, info = sh.filter(np.array([p]), np.array([-1.0]))
            U, binfo = batch.filter(np.array([[p]]), np.array([[-1.0]]))
            np.testing.assert_allclose(U[0], u, atol=1e-12)
            xhat, dhat = info["state_estimate"], info["disturbance_estimate"]
            if xhat[1] < -1.01:  # out of the box by more than rounding
                xc = np.clip(xhat, model.state_low, model.state_high)
                rows = np.array(model.row_values(xc, u, dhat))
                np.testing.assert_allclose(info["row_values"] + info["margin"], rows, atol=1e-9)
                np.testing.assert_allclose(binfo["row_values"][0], info["row_values"], atol=1e-9)
                unclipped = np.array(model.row_values(xhat, u, dhat))
                assert np.abs(unclipped - rows).max() > 1e-3
                checked += 1
            p, v = p + 0.01 * v + 0.5e-4 * float(u[0]), v + 0.01 * float(u[0])
    assert checked > 100
