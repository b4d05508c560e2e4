"""The public model API, the model shield and ``esor_gym/PointMass-v0`` (SPEC section 8)."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import sympy as sp

import esor_gym  # noqa: F401  (registers the envs)
from esor_gym.envs.point_mass import GOAL, WIND_SCENARIOS, PointMassEnv, point_mass_model
from esor_gym.model import Barrier, ControlAffineModel, Disturbance, ModelError
from shields import SafetyShield, UncertifiedError, make_shield
from shields.intervals import Interval
from shields.model_shield import ModelShield, ModelShieldError, interval_function
from shields.wrappers import ModelSafetyShield, ShieldError


@pytest.fixture(scope="module")
def shielded() -> ModelSafetyShield:
    env = gym.make("esor_gym/PointMass-v0")
    return SafetyShield.from_model(env, env.unwrapped.model, start_at_rest=True)


def _greedy(obs: np.ndarray) -> np.ndarray:
    d = np.asarray(GOAL) - obs
    return np.clip(3.0 * d / max(float(np.linalg.norm(d)), 1e-9), -1.0, 1.0).astype(np.float32)


# -- the model ------------------------------------------------------------------------------------
def test_derived_chains_and_hocbf_match_hand_derivation() -> None:
    model = point_mass_model(alphas=(0.5, 1.0))
    assert [c.r for c in model.chains] == [2, 2]
    assert [tuple(float(v) for v in c.a) for c in model.chains] == [(1.0, 0.0), (0.0, 1.0)]
    assert [c.R for c in model.chains] == [(1.0, 0.0), (0.0, 1.0)]
    # chain coordinates z = (px, vx, py, vy): x = T z is a permutation
    z = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(model.state_from_chain(z), [1.0, 3.0, 2.0, 4.0])
    px, py, vx, vy = model.x
    obstacle = model.barrier_chains[0]
    assert obstacle.r == 2
    h = px**2 + py**2 - 1
    psi1 = 2 * px * vx + 2 * py * vy + 0.5 * h
    assert sp.simplify(obstacle.psi[1] - psi1) == 0
    # Psi = L_f psi1 + alpha2 psi1 + L_g psi1 u + L_E psi1 d
    a = 2 * vx**2 + 2 * vy**2 + 0.5 * (2 * px * vx + 2 * py * vy) + 1.0 * psi1
    assert sp.simplify(obstacle.a - a) == 0
    assert [sp.simplify(b - 2 * c) == 0 for b, c in zip(obstacle.b, (px, py), strict=True)] == [
        True,
        True,
    ]
    assert [bc.r for bc in model.barrier_chains[1:]] == [1, 1, 1, 1]


def test_rhs_on_floats_and_columns_is_the_model() -> None:
    model = point_mass_model()
    x, u, d = (1.0, -2.0, 0.3, -0.4), (0.5, -1.0), (0.1, -0.2)
    assert model.rhs(x, u, d) == pytest.approx((0.3, -0.4, 0.6, -1.2))
    rng = np.random.default_rng(0)
    X, U, D = rng.normal(size=(7, 4)), rng.normal(size=(7, 2)), rng.normal(size=(7, 2))
    cols = np.column_stack(
        [np.broadcast_to(np.asarray(c, dtype=float), (7,)) for c in model.rhs_columns(X, U, D)]
    )
    rows = np.array([model.rhs(X[i], U[i], D[i]) for i in range(7)])
    np.testing.assert_allclose(cols, rows, rtol=0, atol=1e-15)


def _model(**overrides: object) -> ControlAffineModel:
    kw: dict[str, object] = dict(
        name="cart",
        states=("p", "v"),
        inputs=("F",),
        f=lambda x: [x[1], 0],
        g=lambda x: [[0], [1]],
        outputs=lambda x: [x[0]],
        disturbances=(Disturbance("w", 1, 0.1, 0.1),),
        input_low=(-1.0,),
        input_high=(1.0,),
        state_low=(-5.0, -1.0),
        state_high=(5.0, 1.0),
        barriers=(Barrier("wall", lambda x: 4.0 - x[0], (1.0, 1.0)),),
    )
    kw.update(overrides)
    return ControlAffineModel(**kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        ({"f": lambda x: [x[1]]}, "f must return 2"),
        ({"relative_degrees": (3,)}, "relative degree 2, not the declared 3.*not longer"),
        ({"relative_degrees": (0,)}, "must be >= 1"),
        ({"relative_degrees": (1,)}, "sum to 1, not to the 2 states.*declared shorter"),
        ({"disturbances": (Disturbance("w", 0, 0.1, 0.1),)}, "below the input"),
        ({"f": lambda x: [x[1] + x[0] ** 2, 0]}, "not linear"),
        ({"outputs": lambda x: [x[1]]}, "sum to 1, not to the 2 states"),
        ({"input_low": (1.0,)}, "input_low < input_high"),
        ({"barriers": (Barrier("wall", lambda x: 4.0 - x[0], (1.0,)),)}, "give 2 rates"),
        ({"state_low": (-5.0, math.nan)}, "finite"),
    ],
)
def test_model_refuses_what_it_cannot_handle(overrides: dict[str, object], needle: str) -> None:
    with pytest.raises(ModelError, match=needle):
        _model(**overrides)


def test_interval_enclosures_contain_sampled_values() -> None:
    model = point_mass_model()
    bc = model.barrier_chains[0]
    exprs = [bc.a, *bc.b, *[sp.diff(bc.a, xi, xj) for xi in model.x for xj in model.x]]
    f_int = interval_function(model.x, exprs)
    f_num = sp.lambdify(model.x, exprs, modules="numpy")
    rng = np.random.default_rng(1)
    lo = rng.uniform(-3, 3, size=(50, 4))
    hi = lo + rng.uniform(0, 1, size=(50, 4))
    encl = f_int(*(Interval(lo[:, j], hi[:, j]) for j in range(4)))
    for _ in range(40):
        pts = lo + rng.random((50, 4)) * (hi - lo)
        vals = f_num(*pts.T)
        for v, e in zip(vals, encl, strict=True):
            v = np.broadcast_to(v, (50,))
            assert np.all(v >= e.lo - 1e-12) and np.all(v <= e.hi + 1e-12)


def test_interval_enclosures_of_square_roots_keep_their_factored_bases() -> None:
    """Real powers of intervals >= 0 (``sqrt`` and its derivatives' ``^(-3/2)``), and the
    factored bases that make them evaluable: ``sympy.expand`` turns ``sqrt((v - w)^2 + 1)`` into
    ``sqrt(v^2 - 2 v w + w^2 + 1)``, whose interval reaches below 0 on a cell; the rewrite
    restores ``(v - w)^2 + 1`` (the same function, sampled). Expressions without a real power
    are left as they are; a real power of an interval below 0 is refused."""
    from shields.intervals import _factored_bases

    v, w = sp.symbols("v w")
    r = sp.sqrt((v - w) ** 2 + 1)
    exprs = [sp.expand(e) for e in (r, sp.diff(r, v, v), v * (v - w) / r**3, 1 / (1 + r))]
    f_int = interval_function((v, w), exprs)
    f_num = sp.lambdify((v, w), exprs, modules="numpy")
    rng = np.random.default_rng(2)
    lo = rng.uniform(0, 30, size=(200, 2))
    hi = lo + rng.uniform(0, 3, size=(200, 2))
    encl = f_int(*(Interval(lo[:, j], hi[:, j]) for j in range(2)))
    for _ in range(40):
        pts = lo + rng.random((200, 2)) * (hi - lo)
        for val, e in zip(f_num(*pts.T), encl, strict=True):
            assert np.all(val >= e.lo - 1e-12) and np.all(val <= e.hi + 1e-12)
    assert (v - w) ** 2 + 1 in {p.base for p in _factored_bases(exprs[0]).atoms(sp.Pow)}
    poly = sp.expand((v - w) ** 2 / (v**2 + 1))
    assert _factored_bases(poly) == poly
    assert (Interval(4.0, 9.0) ** 1.5).lo == 8.0 and (Interval(4.0, 9.0) ** -0.5).hi == 0.5
    with pytest.raises(ValueError, match="non-integer exponent"):
        Interval(-1.0, 4.0) ** 0.5


# -- the certificate ------------------------------------------------------------------------------
def test_default_point_mass_shield_is_certified(shielded: ModelSafetyShield) -> None:
    cert = shielded.certificate
    assert cert.certified, cert.message()
    assert cert.check("invariance").passed
    assert cert.numbers["invariance_cells"] > 1000


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [({"dt": 0.08}, "not proven"), ({"noise_std": 0.005}, "not proven")],
)
def test_uncertifiable_settings_are_refused(kwargs: dict[str, float], needle: str) -> None:
    env = PointMassEnv(**kwargs)
    with pytest.raises(UncertifiedError, match=needle) as err:
        SafetyShield.from_model(env, env.model, start_at_rest=True)
    assert "fix:" in str(err.value)
    # certify="warn" builds it and says so
    with pytest.warns(UserWarning, match="not certified"):
        sh = SafetyShield.from_model(env, env.model, start_at_rest=True, certify="warn")
    assert not sh.certificate.certified


def test_nominal_is_refused_with_wind_and_privileged_needs_the_state() -> None:
    env = PointMassEnv()
    with pytest.raises(UncertifiedError, match="d = 0"):
        SafetyShield.from_model(
            env, env.model, method="nominal", true_state=lambda e, i: i["state"]
        )
    with pytest.raises(Exception, match="privileged"):
        SafetyShield.from_model(env, env.model, method="oracle")
    with pytest.raises(Exception, match="'oracle' reads the true disturbance"):
        SafetyShield.from_model(env, env.model, method="oracle", true_state=lambda e, i: i["state"])


# -- running --------------------------------------------------------------------------------------
def test_eso_error_bounds_hold_on_trajectories(shielded: ModelSafetyShield) -> None:
    sh = shielded.shield
    rng = np.random.default_rng(2)
    worst_x = worst_d = 0.0
    for seed in range(4):
        obs, info = shielded.reset(seed=seed)
        for _ in range(1500):
            k = min(sh._k, len(sh.state_error) - 1)
            ex, ed = sh.observer_state_error[k], sh.disturbance_error[k]
            x_true, d_true = info["state"], info["disturbance"]
            a = _greedy(obs) if seed % 2 else rng.uniform(-1, 1, 2).astype(np.float32)
            obs, _, term, trunc, info = shielded.step(a)
            est = info["shield"]
            rx = np.abs(est["state_estimate"] - x_true) / ex
            rd = np.abs(est["disturbance_estimate"] - d_true) / ed
            worst_x, worst_d = max(worst_x, rx.max()), max(worst_d, rd.max())
            if term or trunc:
                break
    assert worst_x <= 1.0 and worst_d <= 1.0
    assert worst_x > 0.01  # the bounds are not vacuous


def _row_values(model: ControlAffineModel) -> object:
    exprs = [
        bc.a
        + sum(b * u for b, u in zip(bc.b, model.u, strict=True))
        + sum(e * d for e, d in zip(bc.e, model.d, strict=True))
        for bc in model.barrier_chains
    ]
    return sp.lambdify((*model.x, *model.u, *model.d), exprs, modules="math")


@pytest.mark.parametrize("wind", sorted(WIND_SCENARIOS))
def test_shielded_stress_has_no_violation(shielded: ModelSafetyShield, wind: str) -> None:
    """Greedy, random and bang-bang policies against every wind: h >= 0, every HOCBF row >= 0
    with the true state and disturbance at every step, and every QP feasible."""
    env = gym.make("esor_gym/PointMass-v0", wind=wind)
    sh = SafetyShield.from_model(env, env.unwrapped.model, start_at_rest=True)
    rows = _row_values(env.unwrapped.model)
    rng = np.random.default_rng(3)
    h_min, row_min, steps, infeasible = math.inf, math.inf, 0, 0
    for ep in range(6):
        obs, info = sh.reset(seed=100 + ep)
        hold = rng.choice([-1.0, 1.0], 2)
        for k in range(2000):
            if ep % 3 == 0:
                a = _greedy(obs)
            elif ep % 3 == 1:
                a = rng.uniform(-1, 1, 2)
            else:
                if k % 50 == 0:
                    hold = rng.choice([-1.0, 1.0], 2)
                a = hold
            x, d = info["state"], info["disturbance"]
            obs, _, term, trunc, info = sh.step(np.asarray(a, dtype=np.float32))
            u = info["u"]
            row_min = min(row_min, min(rows(*x, *u, *d)))
            h_min = min(h_min, info["h"])
            infeasible += not info["shield"]["feasible"]
            steps += 1
            if term or trunc:
                break
    assert steps > 6000
    assert h_min >= 0.0 and infeasible == 0
    assert row_min >= 0.0


def test_oracle_uses_the_explicit_true_state() -> None:
    env = gym.make("esor_gym/PointMass-v0", wind="gust")
    sh = SafetyShield.from_model(
        env,
        env.unwrapped.model,
        method="oracle",
        true_state=lambda e, info: info["state"],
        true_disturbance=lambda e, info: info["disturbance"],
    )
    assert sh.certificate.certified
    obs, info = sh.reset(seed=0)
    h_min = math.inf
    for _ in range(2000):
        obs, _, term, trunc, info = sh.step(_greedy(obs))
        h_min = min(h_min, info["h"])
        np.testing.assert_array_equal(info["shield"]["margin"] >= 0.0, True)
        if term or trunc:
            break
    assert 0.0 <= h_min < 3.0  # safe, and closer to the obstacle than the output-feedback shield


def test_unshielded_greedy_policy_collides() -> None:
    env = gym.make("esor_gym/PointMass-v0")
    obs, _ = env.reset(seed=0, options={"initial_state": (-6.0, 0.0, 0.0, 0.0)})
    for _ in range(2000):
        obs, _, term, _, info = env.step(_greedy(obs))
        if term:
            break
    assert term and info["cost"] == 1.0 and info["h"] < 0.0


def test_env_passes_the_checker_and_validates_input() -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make("esor_gym/PointMass-v0")
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="2 finite"):
        env.step(np.array([np.nan, 0.0], dtype=np.float32))
    with pytest.raises(ValueError, match="unknown wind"):
        PointMassEnv(wind="storm")


def test_shield_input_checks(shielded: ModelSafetyShield) -> None:
    sh = shielded.shield
    shielded.reset(seed=0)
    with pytest.raises(ModelShieldError, match="2 outputs"):
        sh.filter(np.zeros(3), np.zeros(2))
    with pytest.raises(ModelShieldError, match="finite"):
        sh.filter(np.array([np.nan, 0.0]), np.zeros(2))
    with pytest.raises(ModelShieldError, match="2 entries"):
        sh.filter(np.zeros(2) - 6.0, np.zeros(3))
    with pytest.raises(ModelShieldError, match="unknown method"):
        ModelShield(point_mass_model(), dt=0.01, method="magic")


def test_own_system_guide_runs_as_written(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``docs/own-system.md``: its blocks, run in order in one namespace, shield a user env and
    train agents on it with and without the shield (in a scratch directory)."""
    import re

    doc = Path(__file__).resolve().parents[1] / "docs" / "own-system.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), flags=re.S)
    assert len(blocks) == 6
    monkeypatch.chdir(tmp_path)
    ns: dict[str, object] = {"__name__": "__guide__"}
    try:
        for k, block in enumerate(blocks):
            exec(compile(block, f"{doc}:block{k}", "exec"), ns)
    finally:
        gym.registry.pop("my/PointMass-v0", None)
    out = capsys.readouterr().out
    assert "certified" in out and "closest h" in out
    closest = {
        m: float(v) for m, v in re.findall(r"^\s*(dob|ar|esor): closest h = ([-\d.]+)", out, re.M)
    }
    assert set(closest) == {"dob", "ar", "esor"} and min(closest.values()) >= 0.0
    assert closest["esor"] > max(closest["dob"], closest["ar"])  # it knows the least
    assert ns["h_min"] >= 0.0  # type: ignore[operator]
    assert 0.0 <= ns["closest_batch"] < 5.0  # type: ignore[operator]  # they pass the obstacle
    assert not isinstance(ns["env"], type) and ns["env"].certificate.certified  # type: ignore[attr-defined]
    results = ns["results"]
    assert {k: r.num_timesteps for k, r in results.items()} == {"esor": 512, "none": 512}  # type: ignore[attr-defined]
    shielded = results["esor"].summary  # type: ignore[index]
    assert shielded["training"]["interventions"] > 0  # the shield did work in training
    assert shielded["evaluation"]["esor"]["total_cost"] == 0.0
    assert (tmp_path / "runs" / "my-point-mass-none" / "episodes.csv").is_file()


def test_vector_env_equals_single_envs_across_autoresets() -> None:
    """``gym.make_vec`` of PointMass-v0: the shared RK4 and rule on columns reproduce N single
    envs exactly (noise off: the vector env draws noise from its own generator)."""
    N, kw = 3, {"wind": "random", "noise_std": 0.0, "max_episode_seconds": 3.0}
    venv = gym.make_vec("esor_gym/PointMass-v0", N, vectorization_mode="vector_entry_point", **kw)
    envs = [gym.make("esor_gym/PointMass-v0", **kw) for _ in range(N)]
    obs, info = venv.reset(seed=7)
    for i, env in enumerate(envs):
        o, inf = env.reset(seed=7 + i)
        np.testing.assert_array_equal(obs[i], o)
        np.testing.assert_array_equal(info["state"][i], inf["state"])
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(700):
        a = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
        obs, reward, term, trunc, info = venv.step(a)
        for i, env in enumerate(envs):
            o, r, te, tr, inf = env.step(a[i])
            assert (te, tr, r) == (term[i], trunc[i], reward[i])
            if te or tr:
                ends += 1
                np.testing.assert_array_equal(info["final_obs"][i], o)
                o, inf = env.reset()
            np.testing.assert_array_equal(obs[i], o)
            np.testing.assert_array_equal(info["state"][i], inf["state"])
            np.testing.assert_array_equal(info["disturbance"][i], inf["disturbance"])
    assert ends >= 6  # every sub-env went through autoresets (3 s episodes)


def _cart(
    alphas: tuple[float, float] = (0.3, 1.0),
    f: object = lambda x: [x[1], 0],
    gain: object = lambda x: 0.5,
) -> ControlAffineModel:
    """One-input systems the library has never seen: a cart before a wall at 4 m, speed limited
    to 1 m/s, pushed by a drift of at most 0.1 m/s^2 (rate 0.2), with drift ``f`` and input
    gain ``gain(x)``."""
    return ControlAffineModel(
        name="cart",
        states=("p", "v"),
        inputs=("F",),
        f=f,  # type: ignore[arg-type]
        g=lambda x: [[0], [gain(x)]],  # type: ignore[operator]
        outputs=lambda x: [x[0]],
        disturbances=(Disturbance("w", 1, 0.1, 0.2),),
        input_low=(-1.0,),
        input_high=(1.0,),
        state_low=(-5.0, -1.0),
        state_high=(5.0, 1.0),
        barriers=(
            Barrier("wall", lambda x: 4.0 - x[0], alphas),
            Barrier("v_max", lambda x: 1.0 - x[1], (2.0,)),
            Barrier("v_min", lambda x: 1.0 + x[1], (2.0,)),
        ),
    )


def _run_cart(model: ControlAffineModel, seed: int) -> tuple[float, int, float, float]:
    """Four noisy runs of 15 s behind the model shield, pushing at the wall for 12 s: the
    largest position, the infeasible steps, and the worst ratios of the state and (unclipped)
    disturbance estimation errors to their bounds."""
    from esor_gym.integrate import rk4

    sh = ModelShield(model, dt=0.01, noise_bound=0.0005, start_at_rest=True)
    rhs = model.rhs_function()
    rng = np.random.default_rng(seed)
    p_max, infeasible, worst_x, worst_d = -math.inf, 0, 0.0, 0.0
    for _ in range(4):
        amp, per = rng.uniform(0, 0.1), rng.uniform(4, 10)  # |w'| <= 0.1 2 pi / 4 < 0.2

        def wind(t: float, amp: float = amp, per: float = per) -> tuple[float]:
            return (amp * math.sin(2 * math.pi * t / per),)

        x, t = (float(rng.uniform(-4, 0)), 0.0), 0.0
        sh.reset([x[0] + rng.uniform(-5e-4, 5e-4)])
        for k in range(1500):
            y = [x[0] + rng.uniform(-5e-4, 5e-4)]
            ex = sh.observer_state_error[min(k, len(sh.observer_state_error) - 1)]
            ed = sh.disturbance_error[min(k, len(sh.disturbance_error) - 1)]
            u, info = sh.filter(y, [1.0 if k < 1200 else -rng.uniform(0, 1)])
            worst_x = max(worst_x, float(np.max(np.abs(info["state_estimate"] - x) / ex)))
            d_hat = info["disturbance_estimate"][0]
            if sh.d_low[0] < d_hat < sh.d_high[0]:  # not clipped to the range
                worst_d = max(worst_d, abs(d_hat - wind(t)[0]) / ed[0])
            infeasible += not info["feasible"]
            x = rk4(rhs, x, (float(u[0]),), wind, t, 0.01, 1)
            t += 0.01
            p_max = max(p_max, x[0])
    return p_max, infeasible, worst_x, worst_d


def test_one_input_system_certificate_refuses_a_too_fast_rate() -> None:
    """alpha_1 = 0.5 asks for 0.5 m/s^2 of braking at 1 m/s, more than the 0.4 available: the
    certificate names a state on the boundary ``v = 0.5 (4 - p)`` near the corner
    (p, v) = (2, 1) (within 0.1); alpha_1 = 0.3 is certified."""
    named = r"near \(p = (2|2\.0\d*), v = (1|0\.9\d*)\), where barrier 'wall' fails"
    with pytest.raises(UncertifiedError, match=named):
        ModelShield(_cart((0.5, 1.0)), dt=0.01, noise_bound=0.0005, start_at_rest=True)
    ModelShield(_cart((0.3, 1.0)), dt=0.01, noise_bound=0.0005, start_at_rest=True)


@pytest.mark.parametrize(
    "variant",
    ["plain", "slope_and_drag", "position_dependent_gain"],
)
def test_one_input_systems_stay_safe_from_their_output(variant: str) -> None:
    """The cart as is; on a slope with drag (``v' = -0.2 v - 0.1 sin p + 0.5 F + w``: the drift
    joins the ESO's total disturbance with an interval-bounded rate); and with a gain
    ``0.5 + 0.05 cos p`` (evaluated at the estimate, its error closed by a fixed point). Each is
    certified, never crosses the wall, and keeps its estimates within their bounds."""
    model = {
        "plain": lambda: _cart(),
        "slope_and_drag": lambda: _cart(f=lambda x: [x[1], -0.2 * x[1] - 0.1 * sp.sin(x[0])]),
        "position_dependent_gain": lambda: _cart(
            (0.25, 1.0), gain=lambda x: 0.5 + 0.05 * sp.cos(x[0])
        ),
    }[variant]()
    p_max, infeasible, worst_x, worst_d = _run_cart(model, seed=4)
    assert infeasible == 0 and 3.0 < p_max <= 4.0  # close to the wall, never through it
    assert 0.01 < worst_x <= 1.0 and worst_d <= 1.0


def test_state_dependent_gain_error_is_bounded_and_a_fast_gain_is_refused() -> None:
    sh = ModelShield(
        _cart((0.25, 1.0), gain=lambda x: 0.5 + 0.05 * sp.cos(x[0])),
        dt=0.01,
        noise_bound=0.0005,
        start_at_rest=True,
    )
    delta = sh.certificate.numbers["gain_error[y0]"]
    assert 0.0 < delta < 0.05  # |grad a| <= 0.05 times (e_p + dt |p'|) times |F| <= 1
    # a gain on the estimated speed feeds its own error: the fixed point diverges (one on the
    # measured position does not: its error is the noise)
    with pytest.raises(ModelShieldError, match="do not close"):
        ModelShield(_cart(gain=lambda x: 0.5 + 40.0 * x[1] ** 2), dt=0.01, noise_bound=0.0005)


def test_a_new_method_is_one_registered_class() -> None:
    """A method added from outside (true state, worst-case disturbance) runs through the same
    pipeline: registered, certified, privileged, safe; unknown names list the registry."""
    from shields.model_methods import MODEL_METHODS, NominalMethod, register

    @register
    class WorstCaseDisturbance(NominalMethod):
        name = "worst_case_d"

        def __init__(self, shield: ModelShield, **settings: object) -> None:
            super().__init__(shield)
            self.disturbance_error = shield.d_abs[None, :].copy()  # dhat = 0 +- the whole range

        def checks(self) -> list:
            return []  # robust to every declared disturbance: nothing to refuse

    try:
        env = gym.make("esor_gym/PointMass-v0", wind="gust")
        sh = SafetyShield.from_model(
            env, env.unwrapped.model, method="worst_case_d", true_state=lambda e, i: i["state"]
        )
        assert sh.shield.privileged and sh.certificate.certified
        obs, info = sh.reset(seed=1)
        h_min = math.inf
        for _ in range(1500):
            obs, _, term, trunc, info = sh.step(_greedy(obs))
            h_min = min(h_min, info["h"])
            assert info["shield"]["feasible"]
            if term or trunc:
                break
        assert h_min >= 0.0
        with pytest.raises(ModelShieldError, match="worst_case_d"):
            ModelShield(point_mass_model(), dt=0.01, method="nope")
    finally:
        MODEL_METHODS.pop("worst_case_d", None)


def test_segway_through_the_model_api_is_refused_like_the_builtin() -> None:
    """The Segway re-expressed through the public API (same f and g), from the env's own
    declarations (``SegwayEnv.control_affine_model``): chains of relative degree 2 with a
    state-dependent gain and drift, accepted by the model; the generic certificate refuses it,
    as the built-in one does (the pitch HOCBF set is not control invariant). A mass mismatch,
    which scales the input, is refused by name."""
    from esor_gym.plants.segway import SegwayParams

    env = gym.make("esor_gym/Segway-v0", disturbance="random")
    base: Any = env.unwrapped
    model = base.control_affine_model()
    assert [c.r for c in model.chains] == [2, 2]
    assert [(d.magnitude, d.rate) for d in model.disturbances] == [
        (b.magnitude, b.rate)
        for b in (base.disturbance_bounds["d1"], base.disturbance_bounds["d2"])
    ]
    rng = np.random.default_rng(7)
    for _ in range(50):  # the env's own right-hand side
        x = rng.uniform((-10, -0.6, -2, -3), (10, 0.6, 2, 3))
        u, d = float(rng.uniform(-24, 24)), rng.uniform(-2, 2, 2)
        np.testing.assert_allclose(
            model.rhs(x, (u,), d),
            base.true_model.dynamics(x, u, np.r_[0.0, 0.0, d]),
            rtol=1e-12,
            atol=1e-12,
        )
    heavier = gym.make("esor_gym/Segway-v0", params=SegwayParams(m=1.05 * 44.798))
    with pytest.raises(ValueError, match=r"physical parameters differ from the nominal ones \(m\)"):
        heavier.unwrapped.control_affine_model()  # type: ignore[attr-defined]
    heavier.close()
    # design constants are the nominal ones' to choose: the voltage bound, the nominal law
    stronger = gym.make(
        "esor_gym/Segway-v0", params=SegwayParams(Kp=5.0), nominal_params=SegwayParams(u_max=30.0)
    )
    bounded = stronger.unwrapped.control_affine_model()  # type: ignore[attr-defined]
    assert bounded.input_high.tolist() == [30.0]
    stronger.close()
    with pytest.raises(UncertifiedError, match="not proven"):
        SafetyShield.from_model(env, model, start_at_rest=True, max_refinements=2)


def test_acc_through_the_model_api_is_refused_like_the_builtin_headway_barrier() -> None:
    """The ACC re-expressed through the public API (same f and g; the gap an unactuated chain
    whose ESO estimates the lead speed; the paper's headway barrier). With a braking lead the
    generic certificate refuses it where the built-in one refuses the headway barrier, near a
    fast ego car at the barrier's boundary; behind a constant lead (the paper's episode) the
    shield, run uncertified, keeps h >= 0 under full throttle."""
    import warnings

    def model_of(env: gym.Env) -> ControlAffineModel:
        declared = env.unwrapped.disturbance_bounds
        return env.unwrapped.model.as_control_affine(disturbance=(declared["d0"], declared["v_l"]))

    env = gym.make("esor_gym/ACC-v0", lead_profile="stop_and_go")
    model, acc = model_of(env), env.unwrapped.model
    assert [(c.r, all(a == 0 for a in c.a)) for c in model.chains] == [(1, False), (1, True)]
    rng = np.random.default_rng(3)
    for _ in range(5):  # the same right-hand side as the built-in model
        x = (float(rng.uniform(0, 30)), float(rng.uniform(0, 100)))
        u, d = (
            float(rng.uniform(-4000, 4000)),
            (float(rng.uniform(-2, 2)), float(rng.uniform(0, 14))),
        )
        np.testing.assert_allclose(
            model.rhs(x, (u,), d), acc.rhs_function()(*x, u, d), rtol=1e-12, atol=1e-12
        )
    named = r"not proven, e.g. near \(v_f = (3\d|40)[.\d]*, D = [-\d.e]+\), where barrier 'headway'"
    with pytest.raises(UncertifiedError, match=named) as err:
        ModelShield(model, dt=0.01, start_at_rest=True, max_refinements=2)
    assert "every state of the safe set" in str(err.value)
    builtin = make_shield(env, certify="off", barrier="headway")
    assert not builtin.certificate.check("barrier").passed
    paper = gym.make("esor_gym/ACC-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shielded = SafetyShield.from_model(paper, model_of(paper), certify="off")
    shielded.reset(seed=0)
    h_min, steps = math.inf, 0
    while True:
        *_, terminated, truncated, info = shielded.step(np.array([1.0], np.float32))
        h_min, steps = min(h_min, info["h"]), steps + 1
        if terminated or truncated:
            break
    assert steps == 2000 and 0.5 < h_min < 5.0  # measured 1.17 m
    assert info["shield"]["interventions"] > 1500


@pytest.mark.parametrize("profile", ["stop_and_go", "random"])
def test_acc_through_the_model_api_is_certified_with_the_wall_barrier(profile: str) -> None:
    """The ACC through the public API with ``barrier="wall"`` (``D - tau_d v_f - v_f^2 /
    (2 b_f)``, the lead treated as a wall): the generic certificate proves it for the suite's
    braking-lead profiles, where the headway barrier is refused, and under full throttle the
    true wall barrier, hence the task's h, stays >= 0 in every episode. The price is the gap:
    the smallest task h is tens of metres (measured 46.7 on stop-and-go, 80.2 on random, with
    the ESOs at the automatic 160 rad/s of this noise-free env; 51.8 and 85.9 at 20 rad/s)."""
    from esor_gym.plants.acc import guaranteed_braking

    env = gym.make("esor_gym/ACC-v0", lead_profile=profile)
    acc, b = env.unwrapped.model, env.unwrapped.disturbance_bounds
    model = acc.as_control_affine(disturbance=(b["d0"], b["v_l"]), barrier="wall")
    shielded = SafetyShield.from_model(env, model, max_refinements=4)
    assert shielded.certificate.certified
    b_f, tau = guaranteed_braking(acc.params, b["d0"].high), acc.params.tau_d
    assert 0.9 < b_f < 1.0  # what 0.3 g of braking keeps against the declared d0
    worst_wall, worst_h = math.inf, math.inf
    for ep in range(3):
        _, info = shielded.reset(seed=ep)
        while True:
            *_, terminated, truncated, info = shielded.step(np.array([1.0], np.float32))
            v, gap = info["state"][:2]
            worst_wall = min(worst_wall, gap - tau * v - v * v / (2 * b_f))
            worst_h = min(worst_h, info["h"])
            if terminated or truncated:
                break
    assert worst_wall >= 0.0 and 10.0 < worst_h < 150.0
    with pytest.raises(ValueError, match=r"unknown barrier 'rss'.*'stopping'"):
        acc.as_control_affine(disturbance=(b["d0"], b["v_l"]), barrier="rss")
    no_jerk = dataclasses.replace(b["v_l"], rate2=math.inf)
    with pytest.raises(ValueError, match="declare the lead bound's rate2"):
        acc.as_control_affine(disturbance=(b["d0"], no_jerk), barrier="stopping")


@pytest.mark.parametrize("profile", ["stop_and_go", "random"])
def test_acc_through_the_model_api_is_certified_with_the_lead_aware_stopping_barrier(
    profile: str,
) -> None:
    """The built-in certified shield's stopping-distance barrier (``"rss"`` form) through the
    public API: ``barrier="stopping"`` makes the lead speed a third state driven by the lead's
    acceleration, the gap a relative-degree-2 output, with the same motion of ``(v_f, D)`` as
    the built-in model. The generic certificate proves it for both braking-lead profiles with
    the chain at rest (``v_f(0) = v_l(0)``); from a start anywhere the ESO's start-up error on
    ``v_l`` is refused, with the hint that says so."""
    probe = gym.make("esor_gym/ACC-v0", lead_profile=profile)
    acc, b = probe.unwrapped.model, probe.unwrapped.disturbance_bounds
    model = acc.as_control_affine(disturbance=(b["d0"], b["v_l"]), barrier="stopping")
    assert model.state_names == ("v_f", "D", "v_l")
    assert [c.r for c in model.chains] == [1, 2]
    rng = np.random.default_rng(5)
    for _ in range(5):  # (v_f, D) move as in the built-in model, with v_l the third state
        x = (float(rng.uniform(0, 30)), float(rng.uniform(0, 100)), float(rng.uniform(0, 14)))
        u, d0, a_l = float(rng.uniform(-4000, 4000)), float(rng.uniform(-2, 2)), 0.3
        np.testing.assert_allclose(
            model.rhs(x, (u,), (d0, a_l)),
            (*acc.rhs_function()(x[0], x[1], u, (d0, x[2])), a_l),
            rtol=1e-12,
            atol=1e-12,
        )
    assert SafetyShield.from_model(probe, model, start_at_rest=True).certificate.certified
    with pytest.raises(UncertifiedError, match=r"start-up transient's \(v_l: .*start_at_rest=True"):
        SafetyShield.from_model(probe, model)


@pytest.mark.parametrize(("profile", "settle"), [("stop_and_go", 25), ("random", 17)])
def test_a_certified_backup_covers_the_start_up_transient_from_the_envs_own_start(
    profile: str, settle: int
) -> None:
    """From the env's default start (20 m/s behind a lead whose speed the ESO does not know
    yet) the stopping model is refused: the invariance check budgets the start-up error on
    ``v_l``. With full braking as ``backup_input`` the certificate proves that braking keeps the
    stopping set by itself (no estimation margin), the shield applies it where the rows cannot
    be met, and the invariance check budgets the errors only from the end of the transient on
    (every state error within ``SETTLE_FACTOR`` of its steady bound: 25 and 17 steps here):
    certified. Under full throttle the backup acts on a few of those first steps only (measured
    5 and 3), and no step is infeasible. A backup that does not keep the set (full throttle) is
    refused by its own check. Single and batched shields apply the backup on the same steps."""
    from shields.certificate import UncertifiedWarning
    from shields.model_shield import SETTLE_FACTOR
    from shields.wrappers import ModelShieldedVectorEnv

    env = gym.make("esor_gym/ACC-v0", lead_profile=profile)
    acc, b = env.unwrapped.model, env.unwrapped.disturbance_bounds
    model = acc.as_control_affine(disturbance=(b["d0"], b["v_l"]), barrier="stopping")
    u_max = acc.params.u_max
    shielded = SafetyShield.from_model(env, model, backup_input=-u_max)
    sh, cert = shielded.shield, shielded.certificate
    assert cert.certified and cert.check("backup").passed
    assert sh.settle_steps == settle == cert.numbers["settle_steps"]
    E = sh.state_error
    assert np.all(E[settle:] <= SETTLE_FACTOR * E[-1]) and not np.all(E[settle - 1] <= 2 * E[-1])
    # v_f and D are read from the measurements (their error is the float32 rounding at every
    # step); the lead speed's start-up error is what the backup covers
    np.testing.assert_array_equal(E[:, :2], np.broadcast_to(E[-1, :2], E[:, :2].shape))
    assert sh.certified_state_error[2] < 0.1 * sh.max_state_error[2]
    assert f"first {settle} steps" in cert.assumptions[1]
    assert "push the state through the open box faces v_f >= 0.0," in cert.check("backup").condition
    with pytest.raises(UncertifiedError, match=r"backup input \[4855.95\] meets every row"):
        SafetyShield.from_model(env, model, backup_input=u_max)
    # run anyway, an unproven backup covers nothing: the transient's infeasible steps count
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedWarning)
        unproven = SafetyShield.from_model(env, model, backup_input=u_max, certify="off")
        unproven.reset(seed=0)
        for _ in range(settle):
            *_, uinfo = unproven.step(np.array([1.0], np.float32))
    assert uinfo["shield"]["infeasible"] > 0
    with pytest.raises(ModelShieldError, match="backup_input must be 1 finite number within"):
        SafetyShield.from_model(env, model, backup_input=2 * u_max)
    venv = gym.make_vec(
        "esor_gym/ACC-v0", 2, vectorization_mode="vector_entry_point", lead_profile=profile
    )
    vshield = ModelShieldedVectorEnv(venv, model, backup_input=-u_max)
    _, info = shielded.reset(seed=0)
    _, vinfo = vshield.reset(seed=0)
    assert info["shield"]["start_certified"] and vinfo["shield"]["start_certified"].all()
    backups, vbackups = [], []
    for _ in range(60):
        *_, info = shielded.step(np.array([1.0], np.float32))
        *_, vinfo = vshield.step(np.ones((2, 1), np.float32))
        backups.append(info["shield"]["backup"])
        vbackups.append(vinfo["shield"]["backup"].tolist())
    assert 0 < sum(backups) <= settle and not any(backups[settle:])
    assert [v[0] for v in vbackups] == backups
    assert info["shield"]["infeasible"] == 0


def test_acc_stopping_stress_keeps_both_barriers_closer_than_the_builtin_shield() -> None:
    """``scripts/stress.py --acc-stopping`` (one episode per profile and policy here): behind
    both braking leads, under full throttle, uniform random and bang-bang references, the model
    shield with the stopping barrier (full braking as its backup where its rows cannot be met)
    and the built-in certified shield, from the env's default starts, keep every true task
    h >= 0 with no infeasible step, every certificate and start holding; the generic shield
    lets the car closer to the stopping barrier in every row (measured with 10 episodes:
    smallest stopping h 2.4 to 17.6 m against 9.6 to 42.5 m)."""
    from stress import acc_stopping_stress

    rows = acc_stopping_stress(1)
    assert len(rows) == 12 and all(r["certified"] for r in rows)
    assert sum(r["violations"] + r["infeasible"] for r in rows) == 0
    assert min(r["min_h"] for r in rows) > 0.0 and min(r["min_stop"] for r in rows) >= 0.0
    for model_row, builtin_row in zip(rows[::2], rows[1::2], strict=True):
        assert (model_row["shield"], builtin_row["shield"]) == ("model", "built-in")
        assert model_row["min_stop"] < builtin_row["min_stop"]
        assert model_row["interventions"] > 0 and builtin_row["backup"] == 0
        # the backup acts within the start-up transient only (25 and 17 steps)
        assert model_row["backup"] <= {"stop_and_go": 25, "random": 17}[model_row["profile"]]
        # the env's brakes reverse a stopped car below the model's v_f >= 0 (bang-bang did on
        # 42 of 20,000 steps behind the stop-and-go lead): flagged; full throttle never leaves
        assert builtin_row["outside"] == 0 and (
            model_row["outside"] == 0 or model_row["policy"] != "+1"
        )


def test_a_start_the_model_state_does_not_match_needs_an_explicit_map() -> None:
    """The stopping model's state is ``(v_f, D, v_l)``, the env's start ``(v_f, D)``: with
    ``start_at_rest`` the wrapper refuses to guess what a requested start means for the model
    and names ``start_state=``; with the map (here the claim that the lead starts at the ego's
    speed, or at 13.89 m/s) the start is checked: at rest it is certified, moving it is not."""
    from shields.certificate import UncertifiedWarning

    env = gym.make("esor_gym/ACC-v0", lead_profile="stop_and_go")
    b = env.unwrapped.disturbance_bounds
    model = env.unwrapped.model.as_control_affine(
        disturbance=(b["d0"], b["v_l"]), barrier="stopping"
    )
    start = {"initial_state": (13.89, 254.0)}
    plain = SafetyShield.from_model(env, model, start_at_rest=True)
    with pytest.raises(ShieldError, match=r"has 3 states \(v_f, D, v_l\): pass start_state="):
        plain.reset(seed=0, options=start)
    # a method whose bounds do not use the start never checks it: nothing to map
    oracle = SafetyShield.from_model(
        env,
        model,
        method="oracle",
        start_at_rest=True,
        true_state=lambda env, info: (*info["state"], info["disturbance"][1]),
        true_disturbance=lambda env, info: (info["disturbance"][0], 0.0),
    )
    assert oracle.reset(seed=0, options=start)[1]["shield"]["start_certified"]
    # the vector wrapper's map gets the option's (N, 2) rows
    from shields.wrappers import ModelShieldedVectorEnv

    venv = gym.make_vec(
        "esor_gym/ACC-v0", 2, vectorization_mode="vector_entry_point", lead_profile="stop_and_go"
    )
    rows = {"initial_state": np.array([[13.89, 254.0], [11.89, 254.0]])}
    with pytest.raises(ShieldError, match="one row per sub-env"):
        ModelShieldedVectorEnv(venv, model, start_at_rest=True).reset(seed=0, options=rows)
    vshield = ModelShieldedVectorEnv(
        venv,
        model,
        start_at_rest=True,
        start_state=lambda X: np.column_stack([X[:, 0], X[:, 1], np.full(len(X), 13.89)]),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedWarning)
        _, vinfo = vshield.reset(seed=0, options=rows)
    assert vinfo["shield"]["start_certified"].tolist() == [True, False]
    constant = gym.make("esor_gym/ACC-v0").unwrapped.disturbance_bounds
    with pytest.raises(ValueError, match="a single speed here \\(a constant lead\\)"):
        env.unwrapped.model.as_control_affine(
            disturbance=(constant["d0"], constant["v_l"]), barrier="stopping"
        )
    for lead, certified in ((None, True), (13.89 - 2.0, False)):
        shielded = SafetyShield.from_model(
            gym.make("esor_gym/ACC-v0", lead_profile="stop_and_go"),
            model,
            start_at_rest=True,
            start_state=lambda s, lead=lead: (s[0], s[1], s[0] if lead is None else lead),
        )
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            _, info = shielded.reset(seed=0, options=start)
        assert info["shield"]["start_certified"] is certified
        assert any(issubclass(w.category, UncertifiedWarning) for w in seen) is not certified


@pytest.mark.parametrize("method", ["esor", "oracle", "nominal", "dob", "ar"])
def test_batched_model_shield_makes_the_single_shields_decisions(method: str) -> None:
    """ModelShieldedVectorEnv on PointMassVectorEnv against N SafetyShield.from_model envs, for
    every method (the privileged ones given the true states through ``true_state``): the same
    safe actions (to the QP tolerance and float32), estimates and states, across autoresets."""
    import warnings

    from shields.wrappers import ModelShieldedVectorEnv

    N, kw = 3, {"wind": "random", "noise_std": 0.0, "max_episode_seconds": 3.0}
    truth = {}
    if method in ("oracle", "nominal", "dob", "ar"):
        truth["true_state"] = lambda e, i: i["state"]
    if method == "oracle":
        truth["true_disturbance"] = lambda e, i: i["disturbance"]
    # at 20 rad/s: the automatic bandwidth of this noise-free env climbs to 113 rad/s (the
    # single and the batched shell alike, measured), where the two shells' rounding
    # differences grow in closed loop past the 1e-5 compared here
    settings = {
        "start_at_rest": True,
        "omega_c": 20.0,
        **({"certify": "off"} if method == "nominal" else {}),
    }
    venv = gym.make_vec("esor_gym/PointMass-v0", N, vectorization_mode="vector_entry_point", **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # nominal: uncertified (d != 0), as intended
        sv = ModelShieldedVectorEnv(venv, venv.unwrapped.model, method=method, **truth, **settings)
        singles = []
        for _ in range(N):
            e = gym.make("esor_gym/PointMass-v0", **kw)
            singles.append(
                SafetyShield.from_model(e, e.unwrapped.model, method=method, **truth, **settings)
            )
    assert sv.method == method and sv.certificate.certified == (method != "nominal")
    if method == "esor":  # the default bandwidth: both shells choose the same rung
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            auto = {k: v for k, v in settings.items() if k != "omega_c"}
            v_auto = ModelShieldedVectorEnv(gym.make_vec(
                "esor_gym/PointMass-v0", N, vectorization_mode="vector_entry_point", **kw
            ), venv.unwrapped.model, **auto)  # fmt: skip
            e = gym.make("esor_gym/PointMass-v0", **kw)
            s_auto = SafetyShield.from_model(e, e.unwrapped.model, **auto)
        assert v_auto.certificate.numbers == s_auto.certificate.numbers
        assert s_auto.certificate.numbers["omega_c[px]"] == pytest.approx(113.137, rel=1e-4)
    obs, _ = sv.reset(seed=3)
    for i, s in enumerate(singles):
        np.testing.assert_array_equal(s.reset(seed=3 + i)[0], obs[i])
    rng = np.random.default_rng(0)
    ends, interventions = 0, 0
    for _ in range(700):
        a = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
        a[:, 0] = 1.0  # towards the obstacle
        obs, _, term, trunc, info = sv.step(a)
        interventions += int(info["shield"]["intervened"].sum())
        for i, s in enumerate(singles):
            _, _, te, tr, inf = s.step(a[i])
            np.testing.assert_allclose(
                inf["shield"]["u_safe"], info["shield"]["u_safe"][i], atol=1e-5
            )
            # one step function writes both info records: the same entries, the same rows
            one, many = inf["shield"], info["shield"]
            assert set(one) - {"steps", "nonfinite", "uncertified_starts"} <= set(many)
            assert one["feasible"] == many["feasible"][i]
            assert one["intervened"] == many["intervened"][i]
            np.testing.assert_allclose(one["row_values"], many["row_values"][i], atol=1e-3)
            np.testing.assert_allclose(one["slack"], many["slack"][i], atol=1e-9)
            np.testing.assert_allclose(  # the observers' arithmetic is the same on columns
                inf["shield"]["disturbance_estimate"],
                info["shield"]["disturbance_estimate"][i],
                atol=1e-5 if method == "esor" else 1e-12,
            )
            assert (te, tr) == (term[i], trunc[i])
            for key in ("steps", "nonfinite", "start_certified", "certified"):  # the counters
                assert (
                    inf["shield"][key]
                    == np.asarray(info["shield"][key]).reshape(-1)[
                        i if np.ndim(info["shield"][key]) else 0
                    ]
                )
            if te or tr:
                ends += 1
                s.reset()
            else:
                np.testing.assert_allclose(inf["state"], info["state"][i], atol=1e-6)
    assert ends >= 6 and interventions > 100
    if method == "dob":  # the estimates move (not the starts' middles held)
        assert np.ptp(info["shield"]["disturbance_estimate"]) > 0.01


def test_batched_model_shield_runs_a_trigonometric_model_as_the_single_one() -> None:
    """The Segway through the public API (sin and cos in the drift and the input gain): the
    batched ESOs evaluate them on columns and follow the single shields' estimates (run
    uncertified: the generic certificate refuses this barrier)."""
    import warnings

    from esor_gym.disturbances import paper_segway_disturbances
    from esor_gym.plants.segway import SegwayModel
    from shields.model_shield import BatchModelShield

    model = SegwayModel().as_control_affine(disturbance=paper_segway_disturbances().bounds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batch = BatchModelShield(ModelShield(model, dt=0.01, certify="off", max_refinements=0), 3)
        single = ModelShield(model, dt=0.01, certify="off", max_refinements=0)
    rng = np.random.default_rng(5)
    Y = np.array([[0.0, 0.05], [0.1, -0.1], [0.0, 0.2]])
    refs = rng.uniform(-5.0, 5.0, (30, 3, 1))
    ys = Y + np.cumsum(rng.normal(0.0, 1e-3, (30, 3, 2)), axis=0)
    batch.reset(Y)
    got = [batch.filter(ys[k], refs[k]) for k in range(30)]
    for i in range(3):
        single.reset(Y[i])
        for k in range(30):
            u, info = single.filter(ys[k, i], refs[k, i])
            np.testing.assert_allclose(got[k][0][i], u, atol=1e-6)
            np.testing.assert_allclose(
                got[k][1]["disturbance_estimate"][i], info["disturbance_estimate"], atol=1e-6
            )
    assert np.ptp([g[1]["disturbance_estimate"][:, 1] for g in got]) > 0.1


def test_a_partial_reset_keeps_the_continuing_sub_envs_true_states() -> None:
    """A vector env whose partial-reset info holds only the restarted rows (gymnasium's own
    vector envs leave the others empty, here zeros): the batched dob keeps the continuing
    sub-envs' last true states and matches their single shields, to 1e-12."""
    from shields.wrappers import ModelShieldedVectorEnv

    class RestartedRowsOnly(gym.vector.VectorWrapper):
        def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
            obs, info = self.env.reset(seed=seed, options=options)
            mask = None if options is None else options.get("reset_mask")
            if mask is not None:
                info = {**info, "state": np.where(np.asarray(mask)[:, None], info["state"], 0.0)}
            return obs, info

    N, kw = 2, {"wind": "random", "noise_std": 0.0}
    truth = {"true_state": lambda e, i: i["state"], "start_at_rest": True}
    venv = gym.make_vec("esor_gym/PointMass-v0", N, vectorization_mode="vector_entry_point", **kw)
    sv = ModelShieldedVectorEnv(
        RestartedRowsOnly(venv), venv.unwrapped.model, method="dob", **truth
    )
    singles = [
        SafetyShield.from_model(e, e.unwrapped.model, method="dob", **truth)
        for e in (gym.make("esor_gym/PointMass-v0", **kw) for _ in range(N))
    ]
    sv.reset(seed=3)
    for i, s in enumerate(singles):
        s.reset(seed=3 + i)
    a = np.array([[1.0, 0.3]] * N, dtype=np.float32)
    for _ in range(60):
        sv.step(a)
        for i, s in enumerate(singles):
            s.step(a[i])
    _, info = sv.reset(options={"reset_mask": np.array([True, False])})
    assert not info["state"][1].any()  # the wrapper's info: the continuing row is empty
    singles[0].reset()
    for _ in range(5):
        _, _, _, _, info = sv.step(a)
        for i, s in enumerate(singles):
            _, _, _, _, inf = s.step(a[i])
            for key in ("state_estimate", "disturbance_estimate"):
                np.testing.assert_allclose(info["shield"][key][i], inf["shield"][key], atol=1e-12)


@pytest.mark.parametrize(
    ("method", "vector"), [("esor", "sync"), ("dob", "sync"), ("dob", "async")]
)
def test_gymnasium_vector_envs_behind_the_batched_shield(method: str, vector: str) -> None:
    """A user's env needs no vector form of its own: gymnasium's ``SyncVectorEnv`` or
    ``AsyncVectorEnv`` (SAME_STEP autoreset) behind ``ModelShieldedVectorEnv``, ``dt`` and
    ``noise_bound`` read from the sub-envs, makes the decisions of N single shields across
    autoresets and a partial reset (whose info gymnasium fills for the restarted rows only)."""
    from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

    from shields.wrappers import ModelShieldedVectorEnv

    VectorEnv = SyncVectorEnv if vector == "sync" else AsyncVectorEnv

    N, kw = 3, {"wind": "random", "max_episode_seconds": 2.0}
    truth = {"start_at_rest": True}
    if method == "dob":
        truth["true_state"] = lambda e, i: i["state"]
    venv = VectorEnv(
        [lambda: gym.make("esor_gym/PointMass-v0", **kw)] * N,
        autoreset_mode=AutoresetMode.SAME_STEP,
    )
    model = point_mass_model()
    sv = ModelShieldedVectorEnv(venv, model, method=method, **truth)
    assert sv.shield.single.dt == 0.01
    singles = [
        SafetyShield.from_model(
            gym.make("esor_gym/PointMass-v0", **kw), model, method=method, **truth
        )
        for _ in range(N)
    ]
    sv.reset(seed=5)
    for i, s in enumerate(singles):
        s.reset(seed=5 + i)
    rng = np.random.default_rng(1)
    ends = 0
    for step in range(450):
        if step == 120:
            sv.reset(options={"reset_mask": np.array([False, True, False])})
            singles[1].reset()
        a = rng.uniform(-1, 1, (N, 2)).astype(np.float32)
        _, _, term, trunc, info = sv.step(a)
        for i, s in enumerate(singles):
            _, _, te, tr, inf = s.step(a[i])
            np.testing.assert_allclose(
                inf["shield"]["u_safe"], info["shield"]["u_safe"][i], atol=1e-5
            )
            assert (te, tr) == (term[i], trunc[i])
            if te or tr:
                ends += 1
                s.reset()
    assert ends >= 3
    venv.close()
    with pytest.raises(ShieldError, match=r"declares no dt and no noise_bound: pass dt="):
        ModelShieldedVectorEnv(
            SyncVectorEnv(
                [lambda: gym.make("CartPole-v1")], autoreset_mode=AutoresetMode.SAME_STEP
            ),
            model,
        )


def test_an_output_only_shield_is_never_handed_the_true_state() -> None:
    """``esor`` behind both model wrappers, given ``true_state``/``true_disturbance`` functions
    (as ``agents`` passes them for every method): the functions are never called."""
    from shields.wrappers import ModelShieldedVectorEnv

    def forbidden(env: object, info: dict) -> None:
        raise AssertionError("the output-only shield read the true state")

    truth = {"true_state": forbidden, "true_disturbance": forbidden, "start_at_rest": True}
    env = SafetyShield.from_model(gym.make("esor_gym/PointMass-v0"), point_mass_model(), **truth)
    venv = gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point")
    sv = ModelShieldedVectorEnv(venv, venv.unwrapped.model, **truth)
    env.reset(seed=0)
    sv.reset(seed=0)
    for _ in range(5):
        env.step(np.array([1.0, 0.0], np.float32))
        sv.step(np.ones((2, 2), np.float32))
    sv.reset(options={"reset_mask": np.array([True, False])})
    assert sv.shield.n_steps.tolist() == [0, 5] and env.shield.n_steps == 5


def test_batched_model_shield_refuses_what_it_cannot_run() -> None:
    """A registered method without a batched form of its own (here a subclass of the oracle:
    it would inherit a batch that knows nothing of its changes), a privileged method without
    its true states, and a bad mask are refused by name."""
    from shields.model_methods import MODEL_METHODS, OracleMethod, register
    from shields.model_shield import BatchModelShield

    model = point_mass_model()

    @register
    class Pessimist(OracleMethod):
        name = "pessimist"

    try:
        sh = ModelShield(model, dt=0.01, method="pessimist", start_at_rest=True)
        with pytest.raises(
            ModelShieldError,
            match=r"'pessimist' is not batched; batched "
            r"methods: ar, dob, esor, nominal, oracle$",
        ):
            BatchModelShield(sh, 2)
    finally:
        MODEL_METHODS.pop("pessimist", None)
    batch = BatchModelShield(ModelShield(model, dt=0.01, method="dob", start_at_rest=True), 2)
    y0 = np.array([[-8.0, 0.0], [-8.0, 0.5]])
    with pytest.raises(ModelShieldError, match=r"privileged: pass the true states \(state=, "):
        batch.reset(y0)
    with pytest.raises(ModelShieldError, match=r"filter called before reset"):
        batch.filter(y0, np.zeros((2, 2)), state=np.zeros((2, 4)))
    with pytest.raises(ModelShieldError, match=r"first reset .* must start every sub-env"):
        batch.reset(y0, mask=[True, False], state=np.zeros((2, 4)))
    with pytest.raises(ModelShieldError, match=r"state must have shape \(2, 4\), got \(4,\)"):
        batch.reset(y0, state=np.zeros(4))
    with pytest.raises(ModelShieldError, match=r"state must be finite; sub-env\(s\) \[1\] are"):
        batch.reset(y0, state=[[-8.0, 0.0, 0.0, 0.0], [-8.0, 0.5, np.nan, 0.0]])
    with pytest.raises(ModelShieldError, match=r"mask must have shape \(2,\)"):
        batch.reset(y0, mask=[True])
    venv = gym.make_vec("esor_gym/PointMass-v0", 2, vectorization_mode="vector_entry_point")
    from shields.wrappers import ModelShieldedVectorEnv

    with pytest.raises(ShieldError, match="privileged: pass true_state="):
        ModelShieldedVectorEnv(venv, model, method="ar", start_at_rest=True)
    with pytest.raises(ShieldError, match="reads the true disturbance: pass true_disturbance="):
        ModelShieldedVectorEnv(
            venv, model, method="oracle", true_state=lambda e, i: i["state"], start_at_rest=True
        )


def test_a_second_shield_of_the_same_configuration_reuses_the_derivation() -> None:
    """Two envs of one kind: the second shield reuses the certificate and the tables, with
    observers of its own (filtering with one leaves the other's estimates unchanged)."""
    envs = [PointMassEnv(wind="gust", noise_std=0.0011) for _ in range(2)]
    a = ModelShield(envs[0].model, dt=0.01, noise_bound=envs[0].noise_bound, start_at_rest=True)
    b = ModelShield(envs[1].model, dt=0.01, noise_bound=envs[1].noise_bound, start_at_rest=True)
    assert b.certificate is a.certificate and b._rows is a._rows
    assert b._method is not a._method and b._method.shield is b
    a.reset([-6.0, 0.5])
    b.reset([-6.0, -0.5])
    before = b._method.estimate(None, None)[0].copy()
    for _ in range(50):
        a.filter([-6.0, 0.5], [1.0, 1.0])
    np.testing.assert_array_equal(b._method.estimate(None, None)[0], before)
    c = ModelShield(
        envs[1].model, dt=0.02, noise_bound=envs[1].noise_bound, start_at_rest=True, certify="off"
    )
    assert c.certificate is not a.certificate  # another dt: derived anew


def test_rows_that_fail_on_python_floats_are_evaluated_on_numpy_scalars(
    shielded: ModelSafetyShield,
) -> None:
    """The compiled rows run on Python floats (cheaper); where those raise (a division by an
    exact 0, an overflow, a complex power) the step evaluates them on numpy scalars instead, as
    before, and decides the same."""
    import dataclasses

    sh = shielded.shield
    plain, twin = (
        ModelShield(sh.model, dt=sh.dt, noise_bound=sh.noise_bound, start_at_rest=True)
        for _ in range(2)
    )
    rows = sh._rows
    kinds: list[str] = []

    def picky(*x: float) -> list[float]:
        if all(type(v) is float for v in x):
            kinds.append("float")
            raise ZeroDivisionError("float division by zero")
        kinds.append("numpy")
        return rows.values(*x)

    twin._rows = dataclasses.replace(rows, values=picky)
    env = gym.make("esor_gym/PointMass-v0")
    obs, _ = env.reset(seed=4)
    plain.reset(obs)
    twin.reset(obs)
    for k in range(30):
        u_ref = np.array([0.8, -0.3 + 0.02 * k])
        u, info = plain.filter(obs, u_ref)
        u_twin, info_twin = twin.filter(obs, u_ref)
        assert np.array_equal(u, u_twin)
        assert np.array_equal(info["row_values"], info_twin["row_values"])
        obs, *_ = env.step(u / sh.u_max)
    assert kinds == ["float", "numpy"] * 30


def test_observer_only_use_follows_the_filtered_loop_exactly() -> None:
    """``observe(y, u)`` with the inputs a filtering shield applied gives the estimates that
    shield used, bit for bit (``estimate(y)``: the ESOs' predictions with the measured
    positions); ``estimate`` changes nothing; misuse is refused."""
    env = gym.make("esor_gym/PointMass-v0")
    model, dt = env.unwrapped.model, env.unwrapped.dt
    kw = {"dt": dt, "noise_bound": env.unwrapped.noise_bound, "start_at_rest": True}
    filt, obs_only = ModelShield(model, **kw), ModelShield(model, certify="off", **kw)
    with pytest.raises(ModelShieldError, match="before reset"):
        obs_only.estimate()
    y, _ = env.reset(seed=5)
    filt.reset(y)
    obs_only.reset(y)
    rng = np.random.default_rng(1)
    corrected = 0
    for _ in range(200):
        x1, d1 = obs_only.estimate(y)  # with the step's measurement, as filter reads it
        np.testing.assert_array_equal(obs_only.estimate(y)[0], x1)  # reading does not advance
        predicted, _ = obs_only.estimate()  # the ESOs' prediction: the positions differ
        np.testing.assert_array_equal(predicted[2:], x1[2:])
        assert np.array_equal(x1[:2], y)
        u, info = filt.filter(y, np.array([1.0, 0.0]) + rng.uniform(-1, 1, 2))
        np.testing.assert_array_equal(info["state_estimate"], x1)
        np.testing.assert_array_equal(info["disturbance_estimate"], d1)
        corrected += info["intervened"]
        obs_only.observe(y, u)
        y, *_ = env.step(u / env.unwrapped.u_max)
    assert corrected > 0
    with pytest.raises(ModelShieldError, match="2 finite numbers"):
        obs_only.observe(y, [0.0])
    with pytest.raises(ModelShieldError, match="2 finite numbers"):
        obs_only.observe(y, [np.nan, 0.0])
    oracle = ModelShield(model, method="oracle", **kw)
    with pytest.raises(ModelShieldError, match="output-only"):
        oracle.observe(y, [0.0, 0.0])
    for ragged in ([[1.0, 2.0], [3.0]], "abc"):  # refused by name, not by numpy
        with pytest.raises(ModelShieldError, match="state must be 4 finite numbers"):
            oracle.reset(y, state=ragged, disturbance=[0.0, 0.0])
    with pytest.raises(ModelShieldError, match="disturbance must be 2 finite numbers"):
        oracle.reset(y, state=[-8.0, 0.0, 0.0, 0.0], disturbance=[[0.0], [0.0, 1.0]])


def test_builtin_barrier_rows_are_the_public_derivation() -> None:
    """The built-in shields' hand-written barrier rows (``shields.barriers``: the ACC headway
    CBF, the Segway pitch HOCBF) are the rows the public model API derives symbolically from
    the same plant: ``a(x) = c_psi + kappa``, ``b(x)`` the input coefficient, ``e(x)`` the
    disturbance coefficients, on random states of the box, to 1e-12."""
    from esor_gym.disturbances import paper_segway_disturbances
    from esor_gym.plants.acc import ACCModel
    from esor_gym.plants.segway import SegwayModel
    from shields.barriers import ACCBarrier, SegwayHOCBF

    rng = np.random.default_rng(11)
    acc = ACCModel()
    env = gym.make("esor_gym/ACC-v0")
    bounds = env.unwrapped.disturbance_bounds
    for alpha in (0.25, 1.0):
        model = acc.as_control_affine(disturbance=(bounds["d0"], bounds["v_l"]), alpha=alpha)
        chain = model.barrier_chains[0]
        row = sp.lambdify(model.x, [chain.a, *chain.b, *chain.e], "math")
        hand = ACCBarrier(acc, alpha=alpha, kind="headway")
        for _ in range(20):
            v, gap = float(rng.uniform(0, 40)), float(rng.uniform(0, 150))
            t = hand.terms(v, gap, 0.0)
            np.testing.assert_allclose(
                row(v, gap), [t.c_psi + t.kappa, t.a, t.bd0, t.bd1], rtol=1e-12, atol=1e-12
            )
    seg = SegwayModel()
    for a1, a2 in ((5.0, 5.0), (1.0, 3.0)):
        model = seg.as_control_affine(
            disturbance=paper_segway_disturbances().bounds, alphas=(a1, a2)
        )
        chain = model.barrier_chains[0]
        row = sp.lambdify(model.x, [chain.a, *chain.b, *chain.e], "math")
        hand = SegwayHOCBF(seg, alpha1=a1, alpha2=a2)
        for _ in range(20):
            phi, v, w = rng.uniform(-0.6, 0.6), rng.uniform(-2, 2), rng.uniform(-3, 3)
            t = hand.terms(float(phi), float(v), float(w))
            np.testing.assert_allclose(
                row(0.0, phi, v, w),
                [t.c_psi + t.kappa, t.a, t.bd0, t.bd1],
                rtol=1e-12,
                atol=1e-12,
            )


def test_builtin_factory_points_a_model_api_env_to_from_model() -> None:
    env = gym.make("esor_gym/PointMass-v0")
    with pytest.raises(TypeError, match=r"ControlAffineModel: use SafetyShield\.from_model"):
        SafetyShield(env)
    with pytest.raises(TypeError, match=r"ACC or Segway environment, got CartPoleEnv$"):
        make_shield(gym.make("CartPole-v1"))


def test_a_moving_start_is_refused_by_a_shield_built_for_starts_at_rest() -> None:
    """``start_at_rest=True`` shortens the ESOs' start-up bounds; a start asked for with a speed
    (``options["initial_state"]``) is outside them, and both wrappers report the episode as
    uncertified (with a warning) instead of keeping the assumption silently."""
    import warnings

    from shields.certificate import UncertifiedWarning
    from shields.wrappers import ModelShieldedVectorEnv

    model = point_mass_model()
    env = SafetyShield.from_model(gym.make("esor_gym/PointMass-v0"), model, start_at_rest=True)
    sh = env.shield
    # the chain derivatives of the point mass are its velocities
    np.testing.assert_allclose(
        sh.rest_violation([[-8.0, 0.0, 0.3, -0.7], [-8.0, 1.0, 0.0, 0.0]]), [0.7, 0.0]
    )
    _, info = env.reset(seed=0)
    assert info["shield"]["start_certified"]
    with pytest.warns(UncertifiedWarning, match="start_at_rest=True"):
        _, info = env.reset(seed=0, options={"initial_state": [-8.0, 0.0, 1.0, 0.0]})
    assert not info["shield"]["start_certified"] and info["shield"]["uncertified_starts"] == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, info = env.reset(seed=0, options={"initial_state": [-8.0, 1.0, 0.0, 0.0]})
    assert info["shield"]["start_certified"]
    # without the declaration the start-up bounds cover a moving start: what remains is the
    # check of the first measurement (a wide speed error leaves a HOCBF level unproven here; such
    # a shield is not certified on the point mass at all)
    free = SafetyShield.from_model(gym.make("esor_gym/PointMass-v0"), model, certify="off")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        free.reset(seed=0, options={"initial_state": [-8.0, 0.0, 1.0, 0.0]})
    assert not any("start_at_rest" in str(w.message) for w in caught)

    venv = gym.make_vec("esor_gym/PointMass-v0", 3, vectorization_mode="vector_entry_point")
    sv = ModelShieldedVectorEnv(venv, model, start_at_rest=True)
    starts = np.array([[-8.0, 0.0, 0.0, 0.0], [-8.0, 0.0, 0.5, 0.0], [-8.0, 1.0, 0.0, 0.0]])
    with pytest.warns(UncertifiedWarning, match="start_at_rest=True"):
        _, info = sv.reset(seed=0, options={"initial_state": starts})
    assert info["shield"]["start_certified"].tolist() == [True, False, True]
    with pytest.raises(ModelShieldError, match="initial_state"):
        sh.rest_violation([1.0, 2.0])


def _truth(env: gym.Env, info: dict) -> np.ndarray:
    return info["state"]


@pytest.mark.parametrize("method", ["dob", "ar"])
def test_batched_dob_and_ar_bounds_hold_across_staggered_restarts(method: str) -> None:
    """The batched privileged baselines on 8 sub-envs whose episodes restart at different steps
    (partial resets through ``reset_mask`` and the env's own ends): every sub-env's error
    ``|d - dhat|`` stays within the single shield's bound of its own step count, and the
    restarted rows start again from the bound of step 0 (measured worst ratios 0.988 at the
    starts, 0.975 (dob) and 0.184 (ar) after them, over 40 restarts)."""
    from shields.wrappers import ModelShieldedVectorEnv

    N = 8
    venv = gym.make_vec(
        "esor_gym/PointMass-v0",
        N,
        vectorization_mode="vector_entry_point",
        wind="random",
        max_episode_seconds=4.0,
    )
    sv = ModelShieldedVectorEnv(
        venv,
        venv.unwrapped.model,
        method=method,
        start_at_rest=True,
        true_state=lambda e, i: i["state"],
    )
    sh = sv.shield
    bound = sh.single.disturbance_error
    rng = np.random.default_rng(2)
    _, info = sv.reset(seed=11)
    worst, later, restarts = 0.0, 0.0, 0
    for step in range(900):
        if step % 97 == 50:  # restart a random half of the sub-envs
            mask = rng.random(N) < 0.5
            restarts += int(mask.sum())
            _, info = sv.reset(options={"reset_mask": mask})
            assert (sh._k[mask] == 0).all() and (sh._k[~mask] > 0).all()
        d, k = info["disturbance"].copy(), np.minimum(sh._k, len(bound) - 1)
        a = rng.uniform(-1.0, 1.0, (N, 2)).astype(np.float32)
        _, _, term, trunc, info = sv.step(a)
        err = np.abs(d - info["shield"]["disturbance_estimate"]) / bound[k]
        worst = max(worst, float(err.max()))  # at step 0: |d| against the half range
        later = max(later, float(err[k > 0].max(initial=0.0)))
        restarts += int((term | trunc).sum())
    assert restarts > 20 and 0.05 < worst <= 1.0 and 0.05 < later <= 1.0


@pytest.mark.parametrize("method", ["dob", "ar"])
def test_model_dob_and_ar_bounds_hold_on_simulated_episodes(method: str) -> None:
    """The privileged baselines of the model shield: their per-step error bounds of
    ``|d - dhat|`` hold at every step of random-wind episodes under random inputs and full pushes
    (measured worst ratio of error to bound 0.49 for dob and 0.44 for ar, over 4,800 steps),
    their steady bounds are the closed forms of Das & Murray (D3) and Zhao et al. (A4), and a
    shielded full push into the obstacle never collides."""
    from math import expm1, sqrt

    from shields.observers.adaptive import ar_error_bound

    model = point_mass_model()
    env = SafetyShield.from_model(
        gym.make("esor_gym/PointMass-v0", wind="random", max_episode_seconds=8.0),
        model,
        method=method,
        start_at_rest=True,
        true_state=_truth,
    )
    sh, dt = env.shield, env.shield.dt
    assert sh.privileged and env.certificate.certified
    rate = sh.d_rate  # 0.2 * 2 pi / 5 s per axis
    if method == "dob":
        # F_s = u / m is constant over a held period: no hold error
        np.testing.assert_allclose(
            sh.disturbance_error[-1], rate * dt / expm1(10.0 * dt) + rate * dt / 2
        )
    else:
        # F = (vx, vy, ux, uy): |J|_F = sqrt 2; |x'| <= |(1.5, 1.5, 1.2, 1.2)|
        gamma = ar_error_bound(
            4,
            10.0,
            dt,
            b_d=sqrt(2) * 0.2,
            l_t=sqrt((rate**2).sum()),
            l_x=0.0,
            phi=sqrt(2 * 1.5**2 + 2 * 1.2**2),
            l_known=sqrt(2),
        )
        np.testing.assert_allclose(sh.disturbance_error[1:], gamma, rtol=1e-12)
    np.testing.assert_allclose(sh.disturbance_error[0], 0.2)  # the half range: d0 starts at 0
    rng = np.random.default_rng(0)
    worst, steps = 0.0, 0
    for ep in range(6):
        _, info = env.reset(seed=ep)
        while True:
            _, dhat = sh.estimate(state=info["state"])
            k = min(sh._k, len(sh.disturbance_error) - 1)
            worst = max(
                worst, float(np.max(np.abs(info["disturbance"] - dhat) / sh.disturbance_error[k]))
            )
            push = np.array([1.0, 0.0]) if ep % 2 else rng.uniform(-1, 1, 2)
            _, _, terminated, truncated, info = env.step(push.astype(np.float32))
            steps += 1
            assert info["h"] >= 0.0 and info["shield"]["feasible"]
            if terminated or truncated:
                break
    assert steps >= 2000 and 0.05 < worst <= 1.0


def test_model_baselines_refuse_what_they_cannot_estimate() -> None:
    """dob and ar estimate each channel on its own state equation: two channels on one state
    are refused by name; their gains must be positive."""
    shared = _model(  # the cart with a second channel on the same speed equation
        disturbances=(Disturbance("a", 1, 0.1, 0.1), Disturbance("b", 1, 0.1, 0.1))
    )
    for method in ("dob", "ar"):
        with pytest.raises(ModelShieldError, match=r"share state\(s\) v"):
            ModelShield(shared, dt=0.01, method=method, certify="off")
    model = point_mass_model()
    with pytest.raises(ModelShieldError, match="k_b must be > 0"):
        ModelShield(model, dt=0.01, method="dob", k_b=0.0, start_at_rest=True)
    with pytest.raises(ModelShieldError, match="ar_gain must be a finite number"):
        ModelShield(model, dt=0.01, method="ar", ar_gain="fast", start_at_rest=True)


def test_point_mass_stress_compares_the_model_methods_one_flag_apart() -> None:
    """``scripts/stress.py --point-mass --method M``: the privileged baselines of the model
    shield (one episode per wind and policy here) keep every true h >= 0 with feasible QPs."""
    from stress import point_mass_stress

    for method in ("dob", "ar"):
        rows = point_mass_stress(1, method)
        assert len(rows) == 12 and {r["method"] for r in rows} == {method}
        assert sum(r["violations"] for r in rows) == 0
        assert sum(r["infeasible"] for r in rows) == 0
        assert min(r["min_h"] for r in rows) >= 0.0
        assert sum(r["interventions"] for r in rows) > 0


def test_the_point_mass_at_a_50_ms_period_is_certified_and_stays_safe() -> None:
    """``scripts/stress.py --point-mass --dt 0.05``: at five times the default period the
    certificate holds (the shield is built with ``certify="raise"``; the estimates' cells are
    projected onto the box), and one episode per wind and policy keeps every true h and HOCBF
    row >= 0 with feasible QPs, every episode run at that period (20 s, 400 steps)."""
    from stress import point_mass_stress

    rows = point_mass_stress(1, "esor", dt=0.05)
    assert len(rows) == 12
    assert sum(r["violations"] for r in rows) == 0
    assert sum(r["infeasible"] for r in rows) == 0
    assert min(r["min_h"] for r in rows) >= 0.0 and min(r["min_row"] for r in rows) >= 0.0
    assert max(r["steps"] for r in rows) == 400  # the to-goal episodes run the full 20 s


@pytest.mark.parametrize("method", ["dob", "ar"])
def test_model_baselines_on_a_cart_with_drag_and_slope(method: str) -> None:
    """On the cart with drag and a slope, ``v' = -0.2 v - 0.1 sin p + 0.5 F + w``, the known part
    of the disturbed state equation changes within a held period: dob's bound includes its hold
    error (0.2 |v'| + 0.1 |p'|, times dt / 2) and ar's its Lipschitz constant. Both bounds hold at
    every step of noise-free runs that push at the wall, which is never crossed."""
    from esor_gym.integrate import rk4

    model = _cart(f=lambda x: [x[1], -0.2 * x[1] - 0.1 * sp.sin(x[0])])
    sh = ModelShield(model, dt=0.01, method=method, start_at_rest=True)
    if method == "dob":
        # dF_v/dt = -0.2 v' - 0.1 cos(p) v: between its maximum on a grid of the box, the
        # inputs and the wind, and the triangle bound 0.2 (0.2 + 0.1 + 0.5 + 0.1) + 0.1 * 1
        eps = sh.certificate.numbers["dob_hold_error[w]"]
        p, v, F, w = np.meshgrid(*(np.linspace(-1, 1, 41),) * 4, indexing="ij")
        p, w = 5.0 * p, 0.1 * w
        rate = -0.2 * (-0.2 * v - 0.1 * np.sin(p) + 0.5 * F + w) - 0.1 * np.cos(p) * v
        assert np.abs(rate).max() * 0.01 / 2 <= eps <= (0.2 * 0.9 + 0.1) * 0.01 / 2
    else:
        # F = (v, -0.2 v - 0.1 sin p + 0.5 F): entry-wise |J| <= [[0, 1], [0.1, 0.2]]
        assert sh.certificate.numbers["ar_l_known"] == pytest.approx(math.sqrt(1.05), rel=1e-6)
    rhs = model.rhs_function()
    rng = np.random.default_rng(2)
    p_max, worst = -math.inf, 0.0
    for _ in range(3):
        amp, per = rng.uniform(0, 0.1), rng.uniform(4, 10)  # |w'| <= 0.1 2 pi / 4 < 0.2

        def wind(t: float, amp: float = amp, per: float = per) -> tuple[float]:
            return (amp * math.sin(2 * math.pi * t / per),)

        x, t = (float(rng.uniform(-4, 0)), 0.0), 0.0
        sh.reset([x[0]], state=x)
        for k in range(1200):
            ed = sh.disturbance_error[min(k, len(sh.disturbance_error) - 1)]
            u, info = sh.filter([x[0]], [1.0 if k < 1000 else -1.0], state=x)
            worst = max(worst, abs(info["disturbance_estimate"][0] - wind(t)[0]) / ed[0])
            x = rk4(rhs, x, (float(u[0]),), wind, t, 0.01, 1)
            t += 0.01
            p_max = max(p_max, x[0])
    assert 3.0 < p_max <= 4.0 and 0.01 < worst <= 1.0


def _triangle(amp: float, rate: float, phase: float = 0.0) -> Callable[[float], float]:
    """A triangle wave between -amp and amp with slopes +-rate: the steepest signal a declared
    rate allows, on which Das & Murray's bound (D3) is attained."""
    span = 2.0 * amp
    period = 2.0 * span / rate

    def f(t: float) -> float:
        s = ((t + phase) % period) * rate
        return -amp + (s if s < span else 2.0 * span - s)

    return f


def test_model_dob_bound_is_attained_on_ramps_and_reading_it_changes_nothing() -> None:
    """Triangle winds at the declared rate: the dob error reaches its bound (D3 is tight on a
    ramp) and never exceeds it; ar stays below its own. ``ModelShield.estimate`` read after a
    decision (to log it) leaves the next decision's estimate as it was."""
    from esor_gym.integrate import rk4

    model = point_mass_model()
    rate = model.disturbances[0].rate
    w1, w2 = _triangle(0.2, rate), _triangle(0.2, rate, 0.7)

    def wind(t: float) -> tuple[float, float]:
        return w1(t), w2(t)

    rhs = model.rhs_function()
    worst = {}
    for method, logging in (("dob", False), ("dob", True), ("ar", False)):
        sh = ModelShield(model, dt=0.01, method=method, start_at_rest=True)
        x: tuple[float, ...] = (-6.0, 0.3, 0.0, 0.0)
        sh.reset(x[:2], state=x)
        rng, ratios = np.random.default_rng(1), []
        for k in range(800):
            ed = sh.disturbance_error[min(k, len(sh.disturbance_error) - 1)]
            u, info = sh.filter(x[:2], rng.choice([-1.0, 1.0], 2), state=x)
            if logging:
                sh.estimate(state=x)  # the state of this step, after its decision
            ratios.append(np.max(np.abs(info["disturbance_estimate"] - wind(k * 0.01)) / ed))
            x = rk4(rhs, x, tuple(u), wind, k * 0.01, 0.01, 1)
        worst[method, logging] = ratios
    assert worst["dob", True] == worst["dob", False]
    assert 0.999 < max(worst["dob", False]) <= 1.0 + 1e-9
    assert 0.1 < max(worst["ar", False]) <= 1.0


def test_model_baselines_absorb_the_rounded_action_and_ignore_the_declared_start() -> None:
    """Behind the wrapper the observers absorb the input the env gets from the float32 action:
    with a fast observer (k_b = 1000, bound 6e-4) the dob bound holds on the gust wind (the
    float64 input left up to 2e-5 of it uncovered). A moving start does not make a privileged
    method's episode uncertified (only the ESOs' bounds use the declared start); numpy numbers
    are valid gains, and a gain so fast that k_b dt > 700 is valid too."""
    from esor_gym.envs.point_mass import WIND_SCENARIOS

    gust = WIND_SCENARIOS["gust"]()
    env = SafetyShield.from_model(
        gym.make("esor_gym/PointMass-v0", wind=gust, max_episode_seconds=20.0),
        point_mass_model(gust),
        method="dob",
        k_b=np.float32(1000.0),
        start_at_rest=True,
        true_state=_truth,
    )
    sh = env.shield
    rng, worst = np.random.default_rng(0), 0.0
    _, info = env.reset(seed=0)
    while True:
        _, dhat = sh.estimate(state=info["state"])
        if sh._k:
            ed = sh.disturbance_error[min(sh._k, len(sh.disturbance_error) - 1)]
            worst = max(worst, float(np.max(np.abs(info["disturbance"] - dhat) / ed)))
        *_, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
        if terminated or truncated:
            break
    assert 0.9 < worst <= 1.0  # measured 1 - 3.3e-6; 1 + 2.0e-5 absorbing the float64 input
    _, info = env.reset(seed=1, options={"initial_state": [-6.0, 0.0, 0.5, 0.0]})
    assert info["shield"]["start_certified"]
    fast = ModelShield(point_mass_model(), dt=0.01, method="dob", k_b=1e6, start_at_rest=True)
    assert fast.certificate.certified and np.all(np.isfinite(fast.disturbance_error))


def test_an_envs_control_affine_model_declares_its_drag_mismatch_and_a_constant_leads_spread():
    """``ACCEnv.control_affine_model``: the env's plant through the public API with the env's
    declarations. A drag mismatch (``params`` against ``nominal_params``) widens ``d0`` by
    :func:`drag_mismatch`, whose magnitude is the largest ``|F_nominal(v) - F_true(v)| / m``
    over ``|v| <= 40`` (attained at an end or the vertex: sampled here to 1e-9) and whose rate
    bounds ``|dF/dv| |dv/dt| / m``; the built-in shield's speed channel has the same bound. A
    constant lead's single speed is refused by the stopping barrier unless ``lead_spread``
    declares a range; a parameter that scales the input is refused by name."""
    from esor_gym.disturbances import Bound
    from esor_gym.plants.acc import ACCParams, drag_mismatch

    true = ACCParams(f0=0.2, f1=6.0, f2=0.3)
    env = gym.make("esor_gym/ACC-v0", params=true, lead_profile="stop_and_go").unwrapped
    nominal, d0 = env.model.params, env.disturbance_bounds["d0"]
    mis = drag_mismatch(nominal, true, d0.magnitude)
    v = np.linspace(-40.0, 40.0, 400_001)
    gap = np.abs((true.f0 - nominal.f0) + ((true.f1 - nominal.f1) + (true.f2 - nominal.f2) * v) * v)
    assert np.max(gap) / nominal.m == pytest.approx(mis.magnitude, rel=1e-9)
    slope = np.abs((true.f1 - nominal.f1) + 2.0 * (true.f2 - nominal.f2) * v) / nominal.m
    accel = (nominal.u_max + np.max(np.abs(true.f0 + (true.f1 + true.f2 * v) * v))) / nominal.m
    assert np.max(slope) * (accel + d0.magnitude) == pytest.approx(mis.rate, rel=1e-9)
    model = env.control_affine_model()
    (speed,) = [d for d in model.disturbances if d.name == "d0"]
    assert speed.magnitude == pytest.approx(d0.magnitude + mis.magnitude, rel=1e-15)
    assert speed.rate == pytest.approx(d0.rate + mis.rate, rel=1e-15)
    assert speed.range == pytest.approx((d0.low - mis.magnitude, d0.high + mis.magnitude))
    assert make_shield(env, "esor").adapter.speed_bound.magnitude == speed.magnitude
    assert drag_mismatch(nominal, nominal, 1.0) is None
    assert d0.plus(Bound(1.0, 2.0, -0.5, 1.0, 3.0)) == Bound(
        d0.magnitude + 1.0, d0.rate + 2.0, d0.low - 0.5, d0.high + 1.0, d0.rate2 + 3.0
    )
    with pytest.raises(ValueError, match=r"differ from the nominal ones \(m\)"):
        gym.make("esor_gym/ACC-v0", params=ACCParams(m=1700.0)).unwrapped.control_affine_model()
    constant = gym.make("esor_gym/ACC-v0").unwrapped
    with pytest.raises(ValueError, match=r"a single speed here.*lead_spread"):
        constant.control_affine_model()
    spread = constant.control_affine_model(lead_spread=0.5)
    v_l = constant.disturbance_bounds["v_l"].high
    assert spread.state_low[2] == pytest.approx(v_l - 0.5)
    assert spread.state_high[2] == pytest.approx(v_l + 0.5)
    with pytest.raises(ValueError, match="varies over"):
        env.control_affine_model(lead_spread=0.5)


def test_a_constant_lead_takes_the_smoothed_relative_stopping_barrier_which_braking_keeps():
    """Behind a constant lead (declared with ``lead_spread``, ``b_l = 0 <= b_f / 2``) the
    stopping model takes the relative form, as the built-in shield does, smoothed: ``h = D -
    tau v - s(v - v_l) / (2 b_f)`` with ``s(w) = ((w + sqrt(w^2 + eps^2)) / 2)^2``. The
    closed forms: ``max(w, 0)^2 <= s <= max(w, 0)^2 + eps^2 / 2``, ``h`` below the headway,
    and under full braking ``dh/dt >= tau b_f`` at random states and disturbances (the
    argument of the docstring). The generic certificate proves it behind the paper's lead
    with its 0.2 g ``d0``, and the env's own start lies inside it (the RSS form's did not)."""
    from esor_gym.plants.acc import RELATIVE_SMOOTHING, guaranteed_braking

    env = gym.make("esor_gym/ACC-v0").unwrapped
    model = env.control_affine_model(lead_spread=0.5)
    assert [bc.name for bc in model.barrier_chains] == ["stopping"]
    p, b = env.model.params, env.disturbance_bounds
    b_f, eps = guaranteed_braking(p, b["d0"].high), RELATIVE_SMOOTHING
    w = np.linspace(-40.0, 40.0, 100_001)
    s = ((w + np.sqrt(w * w + eps * eps)) / 2.0) ** 2
    plus = np.maximum(w, 0.0) ** 2
    assert np.all(s >= plus) and np.all(s <= plus + eps * eps / 2.0 + 1e-9)
    assert eps * eps / (4.0 * b_f) < 10.0  # the smoothing's largest cost in gap [m]
    h = sp.lambdify(model.x, model.barrier_chains[0].psi[0])
    grad = sp.lambdify(model.x, [sp.diff(model.barrier_chains[0].psi[0], xi) for xi in model.x])
    rng = np.random.default_rng(3)
    for _ in range(2000):
        x = (rng.uniform(0, 40), rng.uniform(0, 300), rng.uniform(13.39, 14.39))
        assert h(*x) <= x[1] - p.tau_d * x[0]
        d = (rng.uniform(b["d0"].low, b["d0"].high), 0.0)
        dh = float(np.dot(grad(*x), model.rhs(x, (-p.u_max,), d)))
        assert dh >= p.tau_d * b_f - 1e-9
    shielded = SafetyShield.from_model(env, model, backup_input=-p.u_max)
    assert shielded.certificate.certified
    _, info = shielded.reset(seed=0)
    assert info["shield"]["start_certified"]


def test_interval_enclosures_take_both_forms_where_factoring_is_looser() -> None:
    """Factoring is not always tighter (``x (x - 1) (x + 1)`` against ``x^3 - x``) and may
    produce ``Abs``: both forms are evaluated and intersected, the one that evaluates is kept
    where the other raises, and ``Abs`` has an interval form. Every enclosure holds samples."""
    x, y = sp.symbols("x y", real=True)
    exprs = [
        sp.sqrt(x**3 - x + 1),
        sp.sqrt(x**2 - y**2 + 3),
        sp.sqrt(x**2 + 1) + 1 / (x**3 - x + 1),
        sp.sqrt(x**2 * y + x**2),
        sp.sqrt(x**2 - 2 * x * y + y**2 + 1),
    ]
    boxes = [((-0.5, 0.5), (0.0, 0.5)), ((-2.0, 2.0), (0.0, 0.5)), ((-0.5, 0.5), (0.0, 0.5))]
    boxes += [((1.0, 2.0), (0.0, 1.0)), ((0.0, 4.0), (3.0, 5.0))]
    rng = np.random.default_rng(4)
    for expr, (bx, by) in zip(exprs, boxes, strict=True):
        (e,) = interval_function((x, y), [expr])(Interval(*bx), Interval(*by))
        f = sp.lambdify((x, y), expr, modules="numpy")
        vals = f(rng.uniform(*bx, 2000), rng.uniform(*by, 2000))
        assert np.all(vals >= e.lo - 1e-9) and np.all(vals <= e.hi + 1e-9)
    assert abs(Interval(-1.0, 2.0)).lo == 0.0 and abs(Interval(-3.0, -1.0)).hi == 3.0


def test_interval_alternatives_intersect_and_refuse_a_form_of_another_length() -> None:
    """``alternatives``: ``(v - w)^2`` over ``v, w in [0, 1]`` encloses ``[0, 1]`` as written
    where its expansion ``v^2 - 2 v w + w^2`` gives ``[-2, 2]``; with both, the intersection
    ``[0, 1]``, whichever comes first. A form that raises (``v^2 / v`` over an interval holding
    0) leaves the other's enclosure (``v``); a form of another length is refused."""
    v, w = sp.symbols("v w", real=True)
    written, expanded = (v - w) ** 2, sp.expand((v - w) ** 2)
    box = (Interval(0.0, 1.0), Interval(0.0, 1.0))
    (alone,) = interval_function((v, w), [expanded])(*box)
    assert (alone.lo, alone.hi) == (-2.0, 2.0)
    for first, second in ((expanded, written), (written, expanded)):
        (both,) = interval_function((v, w), [first], alternatives=[[second]])(*box)
        assert (both.lo, both.hi) == (0.0, 1.0)
    # v^2 / v divides by [0, 1] and raises; its other form v evaluates: its enclosure stands
    quotient = sp.Mul(v**2, sp.Pow(v, -1, evaluate=False), evaluate=False)
    with pytest.raises(ZeroDivisionError):
        interval_function((v, w), [quotient])(*box)
    (kept,) = interval_function((v, w), [quotient], alternatives=[[v]])(*box)
    assert (kept.lo, kept.hi) == (0.0, 1.0)
    with pytest.raises(ValueError, match="an alternative form has 2 expressions, not 1"):
        interval_function((v, w), [written], alternatives=[[written, expanded]])


def test_a_barriers_written_chain_equals_its_expanded_one_and_bounds_tighter() -> None:
    """The ACC's smoothed relative stopping barrier: ``BarrierChain.written`` (the HOCBF chain
    of ``h`` as written) agrees with the expanded chain at random states to 1e-9 relative,
    and its enclosure of ``h`` over a cell is inside the expanded one's and narrower by more
    than half (the expansion splits ``v_f - v_l``)."""
    env = gym.make("esor_gym/ACC-v0").unwrapped
    model = env.control_affine_model(lead_spread=0.5)
    (bc,) = model.barrier_chains
    assert bc.written is not None and bc.forms() == (bc, bc.written)
    pairs = [(bc.a, bc.written.a)]
    pairs += list(zip((*bc.b, *bc.e), (*bc.written.b, *bc.written.e), strict=True))
    pairs += list(zip(bc.psi, bc.written.psi, strict=True))
    rng = np.random.default_rng(7)
    X = np.column_stack(
        [rng.uniform(lo, hi, 500) for lo, hi in zip(model.state_low, model.state_high, strict=True)]
    )
    for exp_form, wr_form in pairs:
        a = np.broadcast_to(sp.lambdify(model.x, exp_form)(*X.T), (500,))
        b = np.broadcast_to(sp.lambdify(model.x, wr_form)(*X.T), (500,))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * np.abs(a).max())
    cell = (Interval(19.0, 20.0), Interval(55.0, 57.0), Interval(13.9, 14.4))
    (loose,) = interval_function(model.x, [bc.psi[0]])(*cell)
    (tight,) = interval_function(model.x, [bc.written.psi[0]])(*cell)
    assert loose.lo <= tight.lo and tight.hi <= loose.hi
    assert tight.hi - tight.lo < 0.5 * (loose.hi - loose.lo)


@pytest.mark.slow
def test_a_constant_lead_under_noise_is_certified_through_its_narrow_declared_speed() -> None:
    """Behind the paper's constant lead with output noise, the lead speed is the gap's
    derivative and its ESO bound at 5 ms (0.44 m/s) is wider than the range a 0.05 m/s spread
    declares: the rows evaluate at the estimate projected onto the box, so the margins budget
    the box's width (0.1 m/s) and the certificate holds; declared within 0.5 m/s it is
    refused, by name. The box check keeps the unprojected bound."""
    env = gym.make("esor_gym/ACC-v0", dt=0.005, noise_std=(0.005, 0.01)).unwrapped
    p = env.model.params
    kw: dict[str, Any] = dict(backup_input=-p.u_max)
    narrow = SafetyShield.from_model(env, env.control_affine_model(lead_spread=0.05), **kw)
    assert narrow.certificate.certified, narrow.certificate.message()
    sh = narrow.shield
    width = sh.model.state_high - sh.model.state_low
    assert np.all(sh.state_error <= width) and sh.state_error[-1, 2] == pytest.approx(0.1)
    assert sh.observer_state_error[-1, 2] > 0.4  # the ESO's own bound, 0.44
    np.testing.assert_array_equal(sh._box_high, sh.model.state_high + sh.observer_state_error)
    with pytest.raises(UncertifiedError, match=r"not proven.*barrier 'stopping' fails"):
        SafetyShield.from_model(env, env.control_affine_model(lead_spread=0.5), **kw)
