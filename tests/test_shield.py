"""The shield: true safety on simulated episodes, estimate bounds, QP cross-checks, bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from numpy.testing import assert_allclose

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.disturbances import RandomStopAndGo
from shields import METHODS, SafetyShield, ShieldedPolicy, ShieldError, make_shield
from shields.barriers import ACCBarrier, SegwayHOCBF
from shields.certificate import UncertifiedWarning
from shields.evaluation import rollout
from shields.qp import solve_with_qpsolvers

# Lead decelerations the ego car can always match: braking 0.3 g against d0 up to 0.2 g leaves
# 0.1 g = 0.98 m/s^2, so stop-and-go profiles up to 0.9 m/s^2 are admissible for the headway CBF.
ADMISSIBLE_LEAD = RandomStopAndGo(accel=(0.2, 0.9))
# (method, margin): the certified default first, then the paper's modes and baselines (which
# run uncertified, on the ACC with the paper's headway barrier).
ROBUST = [
    ("esor", None),
    ("esor", "steady_state"),
    ("esor", "rigorous"),
    ("dob", None),
    ("oracle", None),
]
PAPER_ACC = {"barrier": "headway", "alpha": 0.25}


def acc_env(lead_measured: bool = True, **kw) -> gym.Env:
    return gym.make("esor_gym/ACC-v0", lead_speed_measured=lead_measured, **kw)


def paper_settings(env: gym.Env, method: str, margin: str | None) -> dict:
    """Settings of the uncertified rows: certify off, and the headway barrier for the paper's
    ACC rows. Every Segway shield is uncertified (its HOCBF set is not control invariant)."""
    acc = "ACC" in type(env.unwrapped).__name__
    if not acc:
        return {"certify": "off"}
    if margin is None and method != "dob":
        return {}
    return {"certify": "off", **PAPER_ACC}


def shield_for(env: gym.Env, method: str, margin: str | None, **kw):
    settings = {**paper_settings(env, method, margin), **kw}
    return make_shield(env, method, **({"margin": margin} if margin else {}), **settings)


def full_throttle(obs, info) -> float:
    return 1.0


def constant(value: float):
    return lambda obs, info: value


def random_actions(seed: int):
    rng = np.random.default_rng(seed)
    return lambda obs, info: rng.uniform(-1.0, 1.0)


def segway_nominal(env: gym.Env):
    base = env.unwrapped
    return lambda obs, info: base.model.nominal_law(info["state"]) / base.u_max


# --- true safety ---------------------------------------------------------------------------------


@pytest.mark.parametrize("lead_measured", [True, False])
@pytest.mark.parametrize(("method", "margin"), ROBUST)
def test_acc_paper_scenario_full_throttle_stays_safe(lead_measured, method, margin) -> None:
    env = acc_env(lead_measured)
    ro = rollout(env, full_throttle, shield_for(env, method, margin), seed=0)
    assert ro.steps == 2000 and not ro.terminated
    assert ro.h_min >= 0.0
    assert ro.intervened.mean() > 0.5  # full throttle is unsafe: the shield must act


@pytest.mark.parametrize(("method", "margin"), ROBUST)
@pytest.mark.parametrize("policy", ["plus", "minus", "random", "nominal"])
def test_segway_aggressive_policies_stay_safe(method, margin, policy) -> None:
    env = gym.make("esor_gym/Segway-v0")
    pol = {
        "plus": constant(1.0),
        "minus": constant(-1.0),
        "random": random_actions(3),
        "nominal": segway_nominal(env),
    }[policy]
    ro = rollout(env, pol, shield_for(env, method, margin), seed=0)
    assert ro.steps == 2000 and not ro.terminated
    assert ro.h_min >= 0.0


@pytest.mark.parametrize(("method", "margin"), ROBUST)
def test_acc_fifty_random_admissible_disturbances(method, margin) -> None:
    worst = math.inf
    # The paper's rows start from the paper's gap: the headway barrier is not invariant, and from
    # a larger gap full throttle reaches speeds at which it can no longer be kept.
    start = {} if not paper_settings(acc_env(), method, margin) else {"initial_state": (20, 100)}
    for seed in range(50):
        env = acc_env(seed % 2 == 0, disturbance="random", lead_profile=ADMISSIBLE_LEAD, **start)
        ro = rollout(env, full_throttle, shield_for(env, method, margin), seed=seed)
        assert not ro.terminated
        worst = min(worst, ro.h_min)
    assert worst >= 0.0


@pytest.mark.parametrize(("method", "margin"), ROBUST)
def test_segway_fifty_random_admissible_disturbances(method, margin) -> None:
    worst = math.inf
    for seed in range(50):
        env = gym.make("esor_gym/Segway-v0", disturbance="random")
        pol = [segway_nominal(env), random_actions(seed), constant(1.0), constant(-1.0)][seed % 4]
        ro = rollout(env, pol, shield_for(env, method, margin), seed=seed)
        assert not ro.terminated
        worst = min(worst, ro.h_min)
    assert worst >= 0.0


def test_nominal_cbf_qp_violates_on_segway_and_dob_is_more_conservative() -> None:
    env = gym.make("esor_gym/Segway-v0")
    pol = segway_nominal(env)
    paper = {"certify": "off", "margin": "steady_state"}
    nominal = rollout(env, pol, make_shield(env, "nominal", certify="off"), seed=0)
    esor = rollout(env, pol, make_shield(env, "esor", **paper), seed=0)
    dob = rollout(env, pol, make_shield(env, "dob", certify="off"), seed=0)
    assert not make_shield(env, "esor", certify="off").certificate.certified
    assert nominal.h_min < 0.0
    assert esor.h_min >= 0.0 and dob.h_min >= 0.0
    assert dob.h.mean() > esor.h.mean()


def test_unshielded_policies_violate() -> None:
    # The shield is what keeps these episodes safe: without it both plants violate.
    env = acc_env(True)
    assert rollout(env, full_throttle, None, seed=0).h_min < 0.0
    env = gym.make("esor_gym/Segway-v0")
    assert rollout(env, random_actions(3), None, seed=0).h_min < 0.0


# --- estimates inside their bounds ---------------------------------------------------------------


def test_acc_eso_estimates_stay_inside_bounds_on_shielded_trajectories() -> None:
    for lead_measured, lead in ((True, "constant"), (False, ADMISSIBLE_LEAD)):
        env = acc_env(lead_measured, disturbance="random", lead_profile=lead)
        sh = make_shield(env, "esor")
        worst = np.zeros(2)
        for seed in range(8):
            ro = rollout(env, full_throttle, sh, seed=seed)
            late = ro.t >= 1.0  # after the initial transient (the observer starts at fhat = 0)
            err = np.abs(ro.disturbance[late] - ro.dist_hat[late]).max(axis=0)
            worst = np.maximum(worst, err)
        assert worst[0] <= sh.eso_gamma[0]
        assert worst[0] > 0.2 * sh.eso_gamma[0]  # the bound is not vacuous
        if not lead_measured:
            assert worst[1] <= sh.eso_gamma[1]
            assert worst[1] > 0.2 * sh.eso_gamma[1]


def test_segway_eso_estimates_stay_inside_bounds_on_shielded_trajectories() -> None:
    worst_f, worst_v = np.zeros(2), np.zeros(2)
    for seed in range(8):
        env = gym.make("esor_gym/Segway-v0", disturbance="paper" if seed < 2 else "random")
        sh = make_shield(env, "esor", certify="off")
        model = env.unwrapped.model
        pol = segway_nominal(env) if seed % 2 else random_actions(seed)
        ro = rollout(env, pol, sh, seed=seed)
        late = ro.t >= 1.0  # after the initial transient
        x, xh, u = ro.state[late], ro.state_hat[late], ro.u[late]
        # True total disturbance of each ESO at the sample: the plant's acceleration minus the
        # known part the observer used (nominal model at the estimate, same input).
        true_acc = model.dynamics(x, u) + ro.disturbance[late]
        known = model.dynamics(xh, u)
        f_true = true_acc[:, 2:] - known[:, 2:]
        worst_f = np.maximum(worst_f, np.abs(f_true - ro.dist_hat[late]).max(axis=0))
        worst_v = np.maximum(worst_v, np.abs(x[:, 2:] - xh[:, 2:]).max(axis=0))  # v, omega
    gamma = np.asarray(sh.eso_gamma)
    state_bounds = np.array([sh.eso_state_error[0][1], sh.eso_state_error[1][1]])
    assert np.all(worst_f <= gamma)
    assert np.all(worst_v <= state_bounds)
    assert np.all(worst_f >= 0.3 * gamma)  # not vacuous


# --- barrier derivatives -------------------------------------------------------------------------


def test_acc_barrier_terms_match_finite_differences() -> None:
    env = acc_env(True)
    model = env.unwrapped.model
    rng = np.random.default_rng(0)
    for kind in ("headway", "braking"):
        bar = ACCBarrier(model, alpha=0.7, kind=kind)
        for _ in range(200):
            x = np.array([rng.uniform(0, 35), rng.uniform(1, 120)])
            u, d0, v_l, a_l = rng.uniform(-4000, 4000), rng.uniform(-2, 2), rng.uniform(0, 30), 0.7
            xdot = model.dynamics(x, u, np.array([d0, v_l]))
            eps = 1e-6
            hp = bar.value(x[0] + eps * xdot[0], x[1] + eps * xdot[1], v_l + eps * a_l)
            hm = bar.value(x[0] - eps * xdot[0], x[1] - eps * xdot[1], v_l - eps * a_l)
            t = bar.terms(float(x[0]), float(x[1]), v_l)
            hdot = t.a * u + t.c_psi + t.bd0 * d0 + t.bd1 * v_l
            hdot += bar.lead_coefficient(float(x[0]), v_l) * a_l
            assert hdot == pytest.approx((hp - hm) / (2 * eps), rel=1e-6, abs=1e-6)
            assert t.h == pytest.approx(float(bar.value(x[0], x[1], v_l)))
            assert t.kappa == pytest.approx(0.7 * t.h)


def test_segway_hocbf_terms_match_finite_differences() -> None:
    env = gym.make("esor_gym/Segway-v0")
    model = env.unwrapped.model
    bar = SegwayHOCBF(model, alpha1=3.0, alpha2=4.0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = np.array([0.0, rng.uniform(-0.6, 0.6), rng.uniform(-3, 3), rng.uniform(-3, 3)])
        u, d = rng.uniform(-24, 24), np.array([0, 0, rng.uniform(-2, 2), rng.uniform(-2, 2)])
        xdot = model.dynamics(x, u, d)
        t = bar.terms(float(x[1]), float(x[2]), float(x[3]))
        eps = 1e-6
        # psi = dh/dt = grad h . xdot; d psi/dt by differencing psi along the flow.
        assert t.psi == pytest.approx(float(model.grad_h(x) @ xdot), rel=1e-12, abs=1e-12)

        def psi(z):
            return -2.0 * z[1] * z[3]

        psidot = (psi(x + eps * xdot) - psi(x - eps * xdot)) / (2 * eps)
        assert t.a * u + t.c_psi + t.bd1 * d[3] == pytest.approx(psidot, rel=1e-6, abs=1e-6)
        psi1 = bar.psi1(float(x[1]), float(x[3]))
        assert psi1 == pytest.approx(t.psi + 3.0 * t.h)
        # kappa = (a1 + a2) psi + a1 a2 h, so c = dpsi1/dt + a2 psi1.
        assert t.kappa == pytest.approx(7.0 * t.psi + 12.0 * t.h)


# --- QP layer cross-checks -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env_id", "clf"),
    [("esor_gym/ACC-v0", False), ("esor_gym/ACC-v0", True), ("esor_gym/Segway-v0", False)],
)
def test_recorded_qps_agree_across_solvers(env_id, clf) -> None:
    env = gym.make(env_id)
    kw = {"record": True, "clf": clf} if clf else {"record": True}
    if "Segway" in env_id:
        kw["certify"] = "off"
    exact = make_shield(env, "esor", **kw)
    pol = full_throttle if "ACC" in env_id else random_actions(0)
    rollout(env, pol, exact, seed=0, max_steps=600)
    prox = make_shield(env, "esor", qp_backend="proxsuite", **kw)
    checked = 0
    for rec in exact.records[::7]:
        if not rec["feasible"]:
            continue
        # Normalised units (u / u_max): the solvers see a well-scaled problem.
        mats = exact.record_matrices(rec)
        x_qps = solve_with_qpsolvers(**mats, eps_abs=1e-9, eps_rel=0.0).x[0]  # default: 1e-5
        res = prox._qp.solve(**mats)
        assert res.found
        assert abs(res.x[0] - x_qps) <= 1e-6
        assert abs(rec["u"] / exact.u_max - x_qps) <= 1e-6
        checked += 1
    assert checked > 40


def test_proxsuite_backend_reproduces_the_exact_rollout() -> None:
    env = acc_env(True)
    a = rollout(env, full_throttle, make_shield(env, "esor"), seed=0, max_steps=800)
    b = rollout(
        env, full_throttle, make_shield(env, "esor", qp_backend="proxsuite"), seed=0, max_steps=800
    )
    assert_allclose(a.u, b.u, rtol=0, atol=1e-5 * env.unwrapped.u_max)


# --- faults and bad input ------------------------------------------------------------------------


def test_infeasible_qp_applies_backup_and_flags() -> None:
    # Start inside the unsafe set at speed: no input satisfies the CBF row; full braking.
    env = acc_env(True, initial_state=(30.0, 40.0))
    sh = make_shield(env, "esor")
    obs, info = env.reset(seed=0)
    with pytest.warns(UncertifiedWarning, match="outside the shield's certified set"):
        sh.reset(obs)
    assert not sh.start_certified and sh.n_uncertified_starts == 1
    u, si = sh.filter(obs, env.unwrapped.u_max)
    assert not si["feasible"] and u == -env.unwrapped.u_max and si["slack"] > 0
    assert sh.n_infeasible == 1 and math.isfinite(u)
    # Segway: pitched past the limit and falling: the least-violating input, finite.
    env = gym.make("esor_gym/Segway-v0", initial_state=(0.0, 0.58, 0.0, 2.5))
    sh = make_shield(env, "oracle", certify="off")
    obs, info = env.reset(seed=0)
    sh.reset(obs, state=info["state"], disturbance=info["disturbance"])
    u, si = sh.filter(obs, 0.0, state=info["state"], disturbance=info["disturbance"])
    assert not si["feasible"] and math.isfinite(u) and abs(u) <= env.unwrapped.u_max
    # the backup pushes the pitch back: a u is as large as the box allows
    assert u == pytest.approx(env.unwrapped.u_max, rel=0.05)


def test_nonfinite_action_is_no_reference_and_counted() -> None:
    env = SafetyShield(acc_env(True), "esor")
    env.reset(seed=0)
    for bad in (np.nan, np.inf, -np.inf):
        _, _, _, _, info = env.step(np.array([bad], dtype=np.float32))
        s = info["shield"]
        assert s["nonfinite_ref"] and math.isfinite(s["u_safe"]) and s["u_ref"] == 0.0
    assert info["shield"]["nonfinite"] == 3
    assert np.isfinite(info["state"]).all()


def test_wrong_shapes_and_unknown_settings_raise() -> None:
    env = SafetyShield(acc_env(True), "esor")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.array([0.1, 0.2], dtype=np.float32))
    with pytest.raises(ShieldError, match="valid: esor, nominal, oracle, dob, ar"):
        make_shield(acc_env(), "magic")
    with pytest.raises(TypeError, match=r"unknown shield setting.*valid"):
        make_shield(acc_env(), "esor", omega=3.0)
    with pytest.raises(ShieldError, match="margin mode"):
        make_shield(acc_env(), "esor", margin="loose")
    with pytest.raises(ShieldError, match="qp_backend"):
        make_shield(acc_env(), "esor", qp_backend="cvx")
    sh = make_shield(acc_env(), "dob", certify="off", barrier="headway")
    obs, _info = acc_env().reset(seed=0)
    with pytest.raises(ShieldError, match="privileged"):
        sh.reset(obs)
    sh = make_shield(acc_env(), "esor")
    with pytest.raises(ShieldError, match="before reset"):
        sh.filter(obs, 0.0)
    sh.reset(obs)
    with pytest.raises(ShieldError, match="shape"):
        sh.filter(obs[:2], 0.0)
    with pytest.raises(ShieldError, match="finite"):
        sh.filter(np.array([np.nan, 1.0, 1.0]), 0.0)
    with pytest.raises(TypeError, match="esor_gym"):
        make_shield(gym.make("CartPole-v1"), "esor")
    assert set(METHODS) == {"esor", "nominal", "oracle", "dob", "ar"}


def test_esor_never_receives_the_true_state() -> None:
    env = SafetyShield(gym.make("esor_gym/Segway-v0"), "esor", certify="off")
    calls = []
    original = env.shield.filter

    def spy(y, u_ref, **kw):
        calls.append(kw)
        return original(y, u_ref, **kw)

    env.shield.filter = spy  # type: ignore[method-assign]
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.3], dtype=np.float32))
    assert calls and all(kw == {} for kw in calls)
    assert not env.shield.privileged and make_shield(env, "oracle", certify="off").privileged


def test_wrapper_is_deterministic_and_policy_filter_matches_wrapper() -> None:
    # (gymnasium's check_env compares whole infos, and info["shield"]["solve_time"] is a clock.)
    env = SafetyShield(acc_env(True), "esor")
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        traj = [obs]
        for k in range(200):
            obs, *_ = env.step(np.array([np.sin(0.1 * k)], dtype=np.float32))
            traj.append(obs)
        runs.append(np.array(traj))
    assert_allclose(runs[0], runs[1], rtol=0, atol=0)
    assert env.observation_space.contains(runs[0][-1])
    # The same policy through the wrapper and through ShieldedPolicy gives the same actions.
    env_a = SafetyShield(acc_env(True), "esor")
    env_b = acc_env(True)
    safe = ShieldedPolicy(lambda o: np.array([1.0], dtype=np.float32), make_shield(env_b, "esor"))
    obs_a, _ = env_a.reset(seed=0)
    obs_b, _ = env_b.reset(seed=0)
    safe.reset(obs_b)
    for _ in range(300):
        obs_a, _, _, _, info_a = env_a.step(np.array([1.0], dtype=np.float32))
        obs_b, _, _, _, _ = env_b.step(safe.act(obs_b))
        assert_allclose(obs_a, obs_b, rtol=0, atol=0)
    assert info_a["shield"]["interventions"] > 0


def test_observe_tracks_an_unshielded_loop_like_the_filter_does() -> None:
    env = acc_env(False)
    filt, obs_only = make_shield(env, "esor"), make_shield(env, "esor")
    obs, _ = env.reset(seed=0)
    filt.reset(obs)
    obs_only.reset(obs)
    for k in range(300):
        u, _ = filt.filter(obs, 0.2 * env.unwrapped.u_max * np.sin(0.05 * k))
        obs_only.observe(obs, u)  # same measurements and inputs: same estimates
        assert filt.estimate(obs) == obs_only.estimate(obs)
        obs, *_ = env.step(np.array([u / env.unwrapped.u_max], dtype=np.float32))
    _, d_hat = obs_only.estimate(obs)
    assert abs(d_hat[1] - 13.89) < 0.5  # the gap ESO has found the lead speed


def test_paper_bound_setting_uses_lemma1_at_fine_T() -> None:
    from shields import disturbance_error_bound

    env = acc_env(True)
    paper = make_shield(env, "esor", bound_T=1e-4)
    ch = paper.adapter.eso_channels[0]
    assert ch.rate == env.unwrapped.disturbance_bounds["d0"].rate and 0 < ch.internal_rate < 0.1
    l_f = ch.rate + ch.internal_rate
    assert paper.eso_gamma[0] == pytest.approx(disturbance_error_bound(1, 20.0, 1e-4, l_f))
    assert make_shield(env, "esor").eso_gamma[0] > paper.eso_gamma[0]


def test_braking_distance_barrier_keeps_the_oracle_feasible_where_headway_saturates() -> None:
    # SPEC section 5: with rate 1 s^-1 the headway barrier saturates the brakes under full
    # throttle and even the true-d QP violates; the braking-distance barrier starts earlier.
    env = acc_env(True)
    paper = {"certify": "off", "alpha": 1.0}
    headway = rollout(
        env, full_throttle, make_shield(env, "oracle", barrier="headway", **paper), seed=0
    )
    braking = make_shield(env, "oracle", barrier="braking", **paper)
    ro = rollout(env, full_throttle, braking, seed=0)
    assert headway.h_min < 0.0 and not headway.feasible.all()
    assert ro.h_min >= 0.0 and ro.feasible.all()
    for method in ("esor", "dob"):
        sh = make_shield(env, method, barrier="braking", **paper)
        assert rollout(env, full_throttle, sh, seed=0).h_min >= 0.0


def test_shielded_policy_wraps_an_sb3_model() -> None:
    from stable_baselines3 import PPO

    env = acc_env(True)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, policy_kwargs={"net_arch": [8]})
    safe = ShieldedPolicy(model, make_shield(env, "esor"))
    obs, _ = env.reset(seed=0)
    safe.reset(obs)
    worst = math.inf
    for _ in range(400):
        action, state = safe.predict(obs)
        assert action.shape == (1,) and state is None and abs(float(action[0])) <= 1.0
        obs, _, terminated, _, info = env.step(action)
        worst = min(worst, info["h"])
        assert not terminated
    assert worst >= 0.0 and safe.last_info["u_safe"] == pytest.approx(
        float(action[0]) * env.unwrapped.u_max, rel=1e-6
    )


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [("esor_gym/ACC-v0", {"disturbance": "random"}), ("esor_gym/Segway-v0", {})],
)
def test_the_observers_absorb_the_input_the_env_applies(env_id: str, kwargs: dict) -> None:
    """The env gets the action float32(u / u_max) and applies it times u_max: with
    ``applied_input = float32_action(u_max)`` (set by every wrapper) the shield returns, and its
    observers absorb, exactly that input, single and batched; without it they would absorb the
    float64 decision, up to 6e-8 of u_max away (on 245 of these 300 ACC steps)."""
    from shields.batch import BatchShield, ShieldedVectorEnv
    from shields.core import float32_action

    env = gym.make(env_id, **kwargs)
    u_max = float(env.unwrapped.u_max)
    import pickle

    wrapped = SafetyShield(gym.make(env_id, **kwargs), certify="off").shield
    assert wrapped.applied_input is not None
    copy = pickle.loads(pickle.dumps(wrapped))  # the shield still pickles with its hook
    assert copy.applied_input(0.123456789 * u_max) == wrapped.applied_input(0.123456789 * u_max)
    sh = make_shield(env, certify="off")  # the Segway has no certified barrier
    sh.applied_input = float32_action(u_max)
    obs, info = env.reset(seed=3)
    sh.reset(obs)
    rng = np.random.default_rng(0)
    for _ in range(300):
        u_ref = float(rng.uniform(-1.2, 1.2)) * u_max
        u, _ = sh.filter(obs, u_ref)
        obs, *_, info = env.step(np.array([u / u_max], dtype=np.float32))
        assert info["u"] == u  # bit for bit
    N = 4
    venv = gym.make_vec(env_id, N, vectorization_mode="vector_entry_point", **kwargs)
    assert ShieldedVectorEnv(venv, certify="off").shield.applied_input is not None
    bs = BatchShield(make_shield(env, certify="off"), N)
    bs.applied_input = float32_action(u_max)
    obs, _ = venv.reset(seed=0)
    bs.reset(obs)
    for _ in range(50):
        U, _ = bs.filter(obs, rng.uniform(-1.2, 1.2, N) * u_max)
        obs, *_, vinfo = venv.step((U / u_max).astype(np.float32)[:, None])
        np.testing.assert_array_equal(vinfo["u"], U)
