"""Certified safety (SPEC section 7): certificates, refusals, and the guarantee on trajectories.

Every refusal names the violated condition and the fix; every certified configuration keeps
the true barrier non-negative at and between decisions on simulated episodes; the bounds the
certificate rests on (ESO error schedules, sampled-data margin, estimation gap) hold on
trajectories and are nearly attained.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import esor_gym
from esor_gym import disturbances as dist
from esor_gym.envs.acc import ACCEnv
from esor_gym.plants.acc import ACCModel, ACCParams, certified_gap, guaranteed_braking
from shields import SafetyShield, ShieldError, make_shield
from shields.acc_certified import ACCStoppingConstraint
from shields.bounds import best_bandwidth, eso_error_schedule, eso_gains
from shields.certificate import Certificate, UncertifiedError, UncertifiedWarning
from shields.evaluation import rollout
from shields.observers.eso import DiscreteESO

ACC = "esor_gym/ACC-v0"
SEGWAY = "esor_gym/Segway-v0"
G = 9.81


def acc(**kw) -> gym.Env:
    return gym.make(ACC, **kw)


# -- refusals ----------------------------------------------------------------------------------
def test_default_shields_of_the_named_scenarios_are_certified() -> None:
    for kw in (
        {},
        {"lead_speed_measured": True},
        {"lead_profile": "stop_and_go"},
        {"lead_profile": "random", "disturbance": "random"},
        {"disturbance": "none", "lead_profile": "random"},
    ):
        sh = make_shield(acc(**kw), "esor")
        assert isinstance(sh.certificate, Certificate) and sh.certificate.certified, kw
        assert sh.certificate.reasons == ()
        assert sh.start_certified


@pytest.mark.parametrize("name", ["paper", "random", "none"])
def test_segway_shield_is_refused_with_the_evidence(name: str) -> None:
    """The paper's HOCBF set holds states from which no input keeps the pitch: refused, with
    a counterexample; the necessary conditions (balance, the period at rest) do hold."""
    with pytest.raises(UncertifiedError, match="not control invariant") as err:
        make_shield(gym.make(SEGWAY, disturbance=name), "esor")
    cert = err.value.certificate
    assert cert.reasons and all("invariant" in r for r in cert.reasons)
    assert cert.check("balance").passed and cert.check("dt").passed
    assert 0.05 < cert.numbers["infeasible_fraction"] < 0.5
    # The counterexample is real: at that state even the oracle's row cannot be met.
    sh = make_shield(gym.make(SEGWAY, disturbance=name), "oracle", certify="off")
    frac, _, (phi, v, w) = sh.adapter.invariance_grid(None, None, 0.0)
    t = sh.adapter.barrier.terms(phi, v, w)
    best = abs(t.a) * sh.u_max + t.c_psi + t.kappa - 2 * abs(phi) * 2.0
    assert frac > 0.05 and best < 0.0
    assert -2 * phi * w + 5.0 * (math.pi / 10 - phi * phi) >= 0.0  # inside {psi1 >= 0}


def test_segway_long_period_is_refused_by_the_necessary_condition() -> None:
    """dt = 0.05 s: even the upright Segway at rest cannot meet the row with its margin."""
    with pytest.raises(UncertifiedError, match=r"use dt <= 0\.0\d+ s"):
        make_shield(gym.make(SEGWAY, dt=0.05), "esor")
    cert = make_shield(gym.make(SEGWAY, dt=0.05), "esor", certify="off").certificate
    assert not cert.check("dt").passed
    assert cert.numbers["sd_margin_rest"] > 5.0  # M dt / 2 beyond alpha1 alpha2 pi/10


def test_headway_barrier_is_refused_with_the_fix() -> None:
    with pytest.raises(UncertifiedError, match="not control invariant") as err:
        make_shield(acc(), "esor", barrier="headway")
    assert "barrier='certified'" in str(err.value)
    assert not err.value.certificate.certified


def test_too_long_period_is_refused_with_the_largest_certified_one() -> None:
    with pytest.raises(UncertifiedError, match=r"largest certified period 0\.04\d* s") as err:
        make_shield(acc(dt=0.05), "esor")
    dt_max = err.value.certificate.numbers["dt_max"]
    assert f"use dt <= {dt_max:.4g} s" in str(err.value)
    # Just below the limit the shield is certified; the limit shrinks with a braking lead.
    assert make_shield(acc(dt=0.9 * dt_max), "esor").certificate.certified
    sng = make_shield(acc(lead_profile="stop_and_go"), "esor").certificate.numbers["dt_max"]
    assert sng < dt_max


def test_too_fast_class_k_rate_is_refused() -> None:
    env = acc(lead_profile="random", disturbance="random")
    auto = make_shield(env, "esor")
    a_max = auto.certificate.numbers["alpha_max"]
    assert auto.alpha == pytest.approx(0.9 * a_max)
    with pytest.raises(UncertifiedError, match=rf"use alpha <= {a_max:.4g}"):
        make_shield(env, "esor", alpha=1.1 * a_max)


def test_lead_without_declared_jerk_is_refused() -> None:
    lead = dist.RandomStopAndGo(v_low_fraction=(0.0, 1.0))  # the speed drop can vanish
    assert math.isinf(lead.rate2_bound)
    with pytest.raises(UncertifiedError, match="rate2"):
        make_shield(acc(lead_profile=lead), "esor")


def test_disturbance_stronger_than_the_brakes_is_refused() -> None:
    d0 = dist.Sinusoid(0.32 * G, 10.0)  # pushes harder than 0.3 g of braking
    with pytest.raises(UncertifiedError, match="guaranteed braking"):
        make_shield(acc(disturbance=d0), "esor")


def test_model_mismatch_refused_in_the_mass_certified_in_the_drag() -> None:
    heavy = ACCParams(m=1.1 * 1650.0)
    with pytest.raises(UncertifiedError, match="true parameters must equal") as err:
        make_shield(acc(params=heavy), "esor")
    assert "m: 1815" in str(err.value)
    draggy = ACCParams(f1=6.0, f2=0.3)
    sh = make_shield(acc(params=draggy), "esor")
    assert sh.certificate.certified
    assert sh.adapter.internal is not None and sh.adapter.internal.magnitude > 0.0
    # The declared mismatch widens the speed channel's range beyond d0's.
    assert sh.adapter.speed_bound.high > 0.2 * G
    with pytest.raises(UncertifiedError, match="true parameters"):
        make_shield(gym.make(SEGWAY, params=esor_gym.SegwayParams(m=50.0)), "esor")
    cert = make_shield(
        gym.make(SEGWAY, params=esor_gym.SegwayParams(m=50.0)), "esor", certify="off"
    ).certificate
    assert not cert.check("model_mismatch").passed


def test_segway_independent_peaks_are_refused_as_unbalanceable() -> None:
    pair = (dist.Sinusoid(2.0, 10.0), dist.Sinusoid(2.0, 10.0))  # both peak together
    with pytest.raises(UncertifiedError, match="balanceable") as err:
        make_shield(gym.make(SEGWAY, disturbance=pair), "esor")
    n = err.value.certificate.numbers
    assert n["balance_demand"] > n["balance_capacity"]
    # The same peak magnitudes on the paper's turning vector balance.
    paper = make_shield(gym.make(SEGWAY), "esor", certify="off").certificate.numbers
    assert paper["balance_demand"] < paper["balance_capacity"] < n["balance_demand"]


def test_baselines_and_paper_modes_need_certify_warn() -> None:
    with pytest.raises(UncertifiedError, match="method 'dob'"):
        make_shield(acc(), "dob", barrier="headway")
    with pytest.raises(ShieldError, match="barrier='headway'"):
        make_shield(acc(), "dob", certify="off")  # dob cannot bound the certified rows
    cert = make_shield(gym.make(SEGWAY), "esor", margin="steady_state", certify="off").certificate
    assert not cert.check("margin").passed
    with pytest.warns(UncertifiedWarning, match="not certified"):
        sh = make_shield(acc(), "ar", barrier="headway", certify="warn")
    assert not sh.certificate.certified
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_shield(acc(), "ar", barrier="headway", certify="off")
    with pytest.raises(ShieldError, match="certify mode"):
        make_shield(acc(), "esor", certify="maybe")
    # The oracle is certified; the nominal CBF-QP only where d0 is declared zero.
    assert make_shield(acc(), "oracle").certificate.certified
    with pytest.raises(UncertifiedError, match="assumes d = 0"):
        make_shield(acc(lead_speed_measured=True), "nominal")
    quiet = acc(lead_speed_measured=True, disturbance="none")
    assert make_shield(quiet, "nominal").certificate.certified


def test_certificate_is_reported_in_info() -> None:
    env = SafetyShield(acc(), "esor")
    _, info = env.reset(seed=0)
    assert info["shield"] == {"certified": True, "start_certified": True, "uncertified_starts": 0}
    _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert info["shield"]["certified"] and info["shield"]["start_certified"]
    with pytest.warns(UncertifiedWarning, match="outside the shield's certified set"):
        _, info = env.reset(seed=0, options={"initial_state": (30.0, 50.0)})
    assert info["shield"]["start_certified"] is False and info["shield"]["uncertified_starts"] == 1
    with warnings.catch_warnings():  # warned once; later unsafe starts are only counted
        warnings.simplefilter("error")
        _, info = env.reset(seed=0, options={"initial_state": (30.0, 50.0)})
    assert info["shield"]["uncertified_starts"] == 2


# -- the barrier -------------------------------------------------------------------------------
@pytest.mark.parametrize("b_l", [0.0, 0.3, 2.0, 4.0])
def test_certified_gap_rises_under_full_braking(b_l: float) -> None:
    """``h_c`` grows at >= tau b_f under full braking, the worst d0 and any lead braking."""
    p = ACCParams()
    model = ACCModel(p)
    d0 = 0.2 * G
    b_f = guaranteed_braking(p, d0)
    rng = np.random.default_rng(0)
    eps = 1e-6
    worst = math.inf
    for k in range(400):
        v, v_l = rng.uniform(0.5, 40.0), rng.uniform(0.0, 25.0)
        worst_case = k % 2 == 0  # the lead brakes fully and d0 pushes forward fully
        a_l = -b_l * (1.0 if worst_case else rng.uniform(0.0, 1.0))
        a_f = (-p.u_max - model.drag(v)) / p.m + d0 * (1.0 if worst_case else rng.uniform(-1, 1))
        gap = certified_gap(v, v_l, tau=p.tau_d, b_f=b_f, b_l=b_l) + 1.0
        h = [
            (gap + s * (v_l - v))
            - certified_gap(v + s * a_f, v_l + s * a_l, tau=p.tau_d, b_f=b_f, b_l=b_l)
            for s in (-eps, eps)
        ]
        worst = min(worst, (h[1] - h[0]) / (2 * eps))
        # the certified gap never falls below the headway gap: h_c <= D - tau v
        assert certified_gap(v, v_l, tau=p.tau_d, b_f=b_f, b_l=b_l) >= p.tau_d * v - 1e-12
    assert worst >= p.tau_d * b_f * (1 - 1e-6)
    assert worst <= p.tau_d * b_f * 1.2  # nearly attained in the worst case: not vacuous


def test_constraint_rows_are_a_lower_bound_of_the_true_rows() -> None:
    """For any true state in the intervals, full braking satisfies every row the interval
    evaluation says it does (the bounds are one-sided: the true rows are at least as loose)."""
    model = ACCModel()
    lead = dist.random_lead_speed().bound
    cons = ACCStoppingConstraint(model, dist.paper_acc_disturbance().bound, lead, 0.01, alpha=0.2)
    rng = np.random.default_rng(3)
    for _ in range(300):
        v, vl = rng.uniform(0, 35), rng.uniform(0, 20)
        D = certified_gap(v, vl, tau=1.8, b_f=cons.b_f, b_l=cons.b_l) + rng.uniform(0, 30)
        f = rng.uniform(-0.2 * G, 0.2 * G)
        wv, wl, wf = rng.uniform(0, 0.5, 3)
        exact = cons.bounds(v, v, D, f, f, vl, vl)
        loose = cons.bounds(
            v - wv,
            v + wv,
            D - wv,
            max(f - wf, -0.2 * G),
            min(f + wf, 0.2 * G),
            max(vl - wl, 0.0),
            min(vl + wl, 20.0),
        )
        assert loose.hi <= exact.hi + 1e-9 and loose.lo >= exact.lo - 1e-9
        assert loose.h_lo <= exact.h_lo + 1e-12
        assert exact.h_lo == pytest.approx(cons.value(v, D, vl), abs=1e-9)
        # inside the set, full braking is always allowed by the exact rows
        assert exact.hi >= -model.params.u_max


# -- the guarantee on trajectories -------------------------------------------------------------
def _fine_rollout(kw: dict, policy, seed: int, repeat: int = 10, seconds: float = 12.0):
    """The env at dt/repeat, the shield deciding every ``repeat`` steps (u held): the true h at
    every sub-period, i.e. between decisions too. Returns (h_min, infeasible, start_ok)."""
    dt = 0.01
    env = gym.make(ACC, dt=dt / repeat, max_substep=dt / repeat, **kw)
    sh = make_shield(env, "esor", dt=dt)
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    sh.reset(obs)
    h_min, infeasible = info["h"], 0
    hc = sh.adapter.constraint
    rng = np.random.default_rng(seed)
    for k in range(round(seconds / dt)):
        u, si = sh.filter(obs, policy(rng, k) * base.u_max)
        infeasible += not si["feasible"]
        for _ in range(repeat):
            obs, _, term, _, info = env.step(np.array([u / base.u_max], np.float32))
            x, vl = info["state"], info["disturbance"][1]
            h_min = min(h_min, hc.value(x[0], x[1], vl))  # the certified barrier itself
            assert not term
    return h_min, infeasible, sh.start_certified


POLICIES = {
    "full": lambda rng, k: 1.0,
    "random": lambda rng, k: rng.uniform(-1, 1),
    "bang": lambda rng, k: 1.0 if (k // 37) % 2 == 0 else -1.0,
}


@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"lead_profile": "stop_and_go"},
        {"lead_profile": "random", "disturbance": "random"},
        {"lead_profile": "random", "lead_speed_measured": True, "noise_std": (0.02, 0.05, 0.02)},
    ],
    ids=["paper", "stop_and_go", "random", "noisy_measured"],
)
def test_certified_barrier_holds_between_decisions(kw: dict, policy: str) -> None:
    for seed in range(2):
        h_min, infeasible, start_ok = _fine_rollout(kw, POLICIES[policy], seed)
        assert start_ok
        assert h_min >= 0.0, (kw, policy, seed, h_min)
        assert infeasible == 0


def test_sampled_data_bound_holds_along_trajectories() -> None:
    """|d^2 h_c/dt^2| <= M (the bound behind the sampled-data margin) with u held."""
    env = ACCEnv(lead_profile="random", disturbance="random", dt=0.001, max_substep=0.001)
    sh = make_shield(env, "esor", dt=0.01)
    hc = sh.adapter.constraint
    worst_ratio = 0.0
    for seed in range(4):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        hs = []
        for k in range(3000):
            if k % 10 == 0:
                u = rng.choice([-1.0, 1.0])
                hs = []
            *_, info = env.step(np.array([u], np.float32))
            x, vl = info["state"], info["disturbance"][1]
            hs.append(hc.value(x[0], x[1], vl))
            if len(hs) == 10:  # a whole held period: second differences
                h = np.array(hs)
                dd = np.abs(np.diff(h, 2)) / 0.001**2
                M = 2.0 * hc.max_sd_margin() / hc.dt
                worst_ratio = max(worst_ratio, float(dd.max()) / M)
    assert worst_ratio <= 1.0
    assert worst_ratio > 0.01  # the bound is conservative, but it is a bound on this quantity


def test_estimation_gap_bounds_the_true_minus_the_lower_estimate() -> None:
    """``h_true - h_lo`` stays within the certificate's estimation gap once the start-up
    transient has decayed, and the lower estimate is never above the truth."""
    env = acc(lead_profile="stop_and_go")
    sh = make_shield(env, "esor")
    gap = sh.certificate.numbers["estimation_gap"]
    hc = sh.adapter.constraint
    u_max = env.unwrapped.u_max
    worst = 0.0
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        sh.reset(obs)
        rng = np.random.default_rng(seed)
        for k in range(2000):
            u, si = sh.filter(obs, rng.uniform(-1, 1) * u_max)
            x, vl = info["state"], info["disturbance"][1]
            h_true = hc.value(x[0], x[1], vl)
            assert si["h_hat"] <= h_true + 1e-9
            if k >= 100:
                worst = max(worst, h_true - si["h_hat"])
            obs, *_, info = env.step(np.array([u / u_max], np.float32))
    assert worst <= gap
    assert worst > 0.05 * gap


def test_no_braking_at_the_start_of_the_default_episode() -> None:
    env = acc()
    sh = make_shield(env, "esor")
    model = env.unwrapped.model
    hold = lambda obs, info: model.drag(float(obs[0])) / env.unwrapped.u_max  # noqa: E731
    ro = rollout(env, hold, sh, seed=0, max_steps=100)
    assert not ro.intervened.any()  # the ESOs start from the declared ranges, not at 0


# -- bounds the certificate rests on ------------------------------------------------------------
@pytest.mark.parametrize("r", [1, 2])
def test_eso_error_schedule_holds_with_noise_and_initial_error(r: int) -> None:
    T, w, l_f, nu = 0.01, 15.0, 1.5, 0.02
    gains = eso_gains(r, w, T)
    e0 = np.array([nu] + [0.3] * (r - 1) + [2.0])
    sched = eso_error_schedule(gains, rate=l_f, noise=nu, initial=e0)
    rng = np.random.default_rng(r)
    worst = np.zeros(r + 1)
    for trial in range(60):
        eso = DiscreteESO(r, w, T, discretization="zoh")
        # chain z^(r) = f with f a random held-slope signal, |df/dt| <= l_f
        z = np.zeros(r)
        z[1:] = rng.uniform(-0.3, 0.3, r - 1)
        f = rng.uniform(-2.0, 2.0)
        eso.reset(z[0] + rng.uniform(-nu, nu), f0=0.0)
        xh0 = eso.xhat.copy()
        xh0[1:r] = 0.0
        eso._s = xh0.tolist()  # derivative estimates start at 0: initial error within e0
        slope = rng.choice([-l_f, l_f]) * (1 if trial % 2 else rng.uniform(0, 1))
        for k in range(800):
            err = np.abs(np.append(z, f) - eso.xhat)
            worst = np.maximum(worst, err / sched.at(k))
            assert np.all(err <= sched.at(k) * (1 + 1e-9) + 1e-12), (k, err, sched.at(k))
            y = z[0] + rng.uniform(-nu, nu)
            eso.update(y, known=0.0)
            # exact ZOH step of the chain with f held over the period
            Phi = eso.Phi[:r, :r]
            z = Phi @ z + eso.Phi[:r, r] * f
            if rng.random() < 0.02:
                slope = -slope
            f += slope * T
    assert worst.max() > 0.3  # the schedule is nearly attained somewhere


def test_best_bandwidth_minimises_the_bound() -> None:
    T = 0.01
    for r, l_f, nu in ((1, 4.0, 3.0), (1, 1.23, 0.3), (2, 1.26, 0.01)):
        w = best_bandwidth(r, l_f, nu, T)

        def bound(om: float, r: int = r, l_f: float = l_f, nu: float = nu) -> float:
            g = eso_gains(r, om, T)
            return float(g.rate[-1] * l_f * T + g.noise[-1] * nu)

        assert 0.1 <= w <= 20.0
        assert bound(w) <= min(bound(0.8 * w), bound(1.25 * w), bound(20.0)) * (1 + 1e-9)
    assert best_bandwidth(1, 4.0, 0.0, T) == 20.0  # no noise: the bound falls with omega_c


def test_truncated_noise_stays_within_its_bound() -> None:
    env = ACCEnv(noise_std=(0.5, 1.0), disturbance="none")
    assert np.allclose(env.noise_bound, (1.5, 3.0))
    env.reset(seed=0)
    errs = []
    for _ in range(3000):
        obs, *_, info = env.step(np.zeros(1, np.float32))
        errs.append(obs - info["state"])
    errs = np.array(errs)
    assert np.all(np.abs(errs) <= env.noise_bound * (1 + 1e-6) + 1e-5)
    assert np.abs(errs).max(axis=0) @ (1 / env.noise_bound) > 1.5  # the tails are reached
    # std of a Gaussian truncated at 3 sigma: 0.9866 sigma
    assert np.allclose(errs.std(axis=0), [0.5 * 0.9866, 0.9866], rtol=0.06)
    with pytest.raises(ValueError, match="noise_bound"):
        ACCEnv(noise_std=0.1, noise_bound=0.0)
    with pytest.raises(ValueError, match="noise_bound"):
        ACCEnv(noise_bound=(1.0, -1.0))


def test_noisy_speed_is_certified_but_cautious() -> None:
    """Large noise is inside the guarantee: the bandwidth drops, the rate falls, no violation."""
    env = acc(noise_std=(0.5, 1.0))
    sh = make_shield(env, "esor")
    assert sh.certificate.certified
    assert sh.eso_omegas[0] < 20.0  # the best bandwidth under this noise
    assert sh.alpha < 0.1
    ro = rollout(env, lambda o, i: 1.0, sh, seed=0)
    assert ro.h_min >= 0.0 and ro.feasible.all()


@pytest.mark.parametrize("lead", ["stop_and_go", "random"])
def test_certified_oracle_keeps_the_headway_where_the_paper_oracle_collided(lead: str) -> None:
    """The issue's table: even the true-d oracle violated behind a braking lead with the
    headway barrier; with the certified barrier it keeps h >= 0 with a feasible QP."""
    env = acc(lead_profile=lead, disturbance="random")
    sh = make_shield(env, "oracle")
    assert sh.certificate.certified and sh.privileged
    for seed in range(4):
        ro = rollout(env, lambda o, i: 1.0, sh, seed=seed)
        assert ro.h_min >= 0.0 and ro.feasible.all() and not ro.terminated


def test_interval_arithmetic_encloses_every_sample() -> None:
    from shields.intervals import Interval

    rng = np.random.default_rng(5)
    lo = rng.uniform(-1.5, 1.0, 500)
    hi = lo + rng.uniform(0.0, 0.5, 500)
    lo2 = rng.uniform(0.2, 2.0, 500)
    hi2 = lo2 + rng.uniform(0.0, 1.0, 500)
    X, Y = Interval(lo, hi), Interval(lo2, hi2)
    expr = ((X * Y - X.sqr()) / Y + X.sin() * X.cos() - 3.0 * X).abs_max()
    for _ in range(200):
        x = rng.uniform(lo, hi)
        y = rng.uniform(lo2, hi2)
        val = np.abs((x * y - x * x) / y + np.sin(x) * np.cos(x) - 3.0 * x)
        assert np.all(val <= expr + 1e-12)
    with pytest.raises(ZeroDivisionError):
        Interval(1.0, 2.0) / Interval(-1.0, 1.0)


def test_segway_sampled_data_table_is_a_certified_bound() -> None:
    """The interval-arithmetic table of |d^2 psi1/dt^2| is above every sampled value (the
    sampled maxima of 200,000 points stay below it) and above finite differences along
    trajectories; it is not vacuous (the samples reach 80 % of it somewhere)."""
    sh = make_shield(gym.make(SEGWAY, disturbance="random"), "esor", certify="off")
    ad = sh.adapter
    assert 0.8 < ad.sd_sampled_ratio <= 1.0
    env = gym.make(SEGWAY, disturbance="random", dt=0.001, max_substep=0.001)
    bar = ad.barrier
    worst = 0.0
    for seed in range(3):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        psi = []
        for k in range(3000):
            if k % 10 == 0:
                u = rng.uniform(-1.0, 1.0)
                psi = []
            *_, info = env.step(np.array([u], np.float32))
            x = info["state"]
            if abs(x[1]) > ad.phi_max or abs(x[3]) > 2 * ad.omega_max or abs(x[2]) > ad.v_max:
                break
            psi.append(bar.psi1(x[1], x[3]))
            if len(psi) == 10:
                dd = np.abs(np.diff(psi, 2)).max() / 0.001**2
                worst = max(worst, dd / ad.sd_bound_at((0.0, x[1], x[2], x[3])))
    assert worst <= 1.0
