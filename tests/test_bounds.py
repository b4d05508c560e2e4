"""Lemma 1-3 bounds: closed forms, limits, and bounds that must hold on simulated trajectories."""

from __future__ import annotations

from math import exp

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from shields import (
    ContinuousESO,
    DiscreteESO,
    cbf_margin,
    discrete_error_bounds,
    disturbance_error_bound,
    disturbance_error_bound_continuous,
    eso_error_bounds,
    p_sequence,
    state_derivative_bound,
    state_error_gains,
)
from shields.bounds import eq_33_margin, steady_state_margin

# --- closed forms and limits -------------------------------------------------------------------


@pytest.mark.parametrize("r", [1, 2, 3, 4])
@pytest.mark.parametrize(("omega_c", "T"), [(20.0, 1e-4), (20.0, 1e-2), (5.0, 0.05), (80.0, 1e-3)])
def test_gamma_equals_closed_form(r: int, omega_c: float, T: float) -> None:
    # sum p = (r+1)/(1 - omega_o): derived in shields/bounds.py from (I - Phi + L C)^{-1}.
    l_f = 1.7
    expected = (r + 1) * l_f * T / (1.0 - exp(-omega_c * T))
    assert disturbance_error_bound(r, omega_c, T, l_f) == pytest.approx(expected, rel=1e-11)


@pytest.mark.parametrize("r", [1, 2, 3])
def test_gamma_tends_to_continuous_limit(r: int) -> None:
    omega_c, l_f = 20.0, 0.2 * 9.81 * 2 * np.pi / 10
    limit = disturbance_error_bound_continuous(r, omega_c, l_f)
    assert limit == pytest.approx((r + 1) * l_f / omega_c, rel=1e-15)
    Ts = np.array([1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6])
    gammas = np.array([disturbance_error_bound(r, omega_c, T, l_f) for T in Ts])
    assert np.all(np.diff(gammas) < 0)  # decreases as T shrinks ...
    assert np.all(gammas > limit)  # ... from above ...
    x = omega_c * Ts
    # ... as x / (1 - e^-x) = 1 + x/2 + x^2/12 - x^4/720 + ...
    series = 1 + x / 2 + x**2 / 12
    assert np.all(np.abs(gammas / limit - series) <= x**4 / 500 + 1e-11)
    assert gammas[-1] / limit - 1 < 1.1e-5


def test_p_sequence_sums_to_closed_form_and_is_summable() -> None:
    for r, wo in [(1, 0.5), (2, 0.9), (3, 0.99)]:
        p = p_sequence(r, wo, 20000)
        assert p.sum() == pytest.approx((r + 1) / (1 - wo), rel=1e-10)
        assert np.all(p >= 0)


def test_l1_norms_closed_forms_r1() -> None:
    # r = 1: A0 - L0 C0 = -2w. G B0 = 1/(s + 2w) -> 1/(2w); H B0 = s/(s + 2w) = 1 - 2w/(s + 2w)
    # -> |feedthrough| + integral 2w e^{-2wt} = 2; L0 C0 G B0 = 2w/(s + 2w) -> 1.
    for w in (1.0, 20.0, 300.0):
        gains = state_error_gains(1, w)
        assert_allclose(gains.G, [1 / (2 * w)], rtol=1e-12)
        assert_allclose(gains.H, [2.0], rtol=1e-12)
        assert_allclose(gains.LCG, [1.0], rtol=1e-12)


@pytest.mark.parametrize("r", [2, 3])
def test_l1_norms_match_brute_force_quadrature(r: int) -> None:
    w = 20.0
    gains = state_error_gains(r, w)
    L0 = ContinuousESO(r, w).L0
    Ae = np.eye(r, k=1)
    Ae[:, 0] -= L0
    B0 = np.eye(r)[-1]
    t = np.linspace(0.0, 60.0 / w, 400001)
    step = expm(Ae * (t[1] - t[0]))
    resp = np.empty((t.size, r))
    v = B0.copy()
    for k in range(t.size):
        resp[k] = v
        v = step @ v
    g_l1 = np.trapezoid(np.abs(resp), t, axis=0)
    h_l1 = np.trapezoid(np.abs(resp @ Ae.T), t, axis=0) + np.abs(B0)
    assert_allclose(gains.G, g_l1, rtol=1e-6)
    assert_allclose(gains.H, h_l1, rtol=1e-6)
    assert_allclose(gains.LCG, np.abs(L0) * g_l1[0], rtol=1e-6)


# --- bounds on simulated trajectories ----------------------------------------------------------


def rate_bounded_disturbances(
    rng: np.random.Generator, n: int, t: np.ndarray, l_f: float
) -> np.ndarray:
    """``n`` signals on the grid ``t`` with |f(t_{k+1}) - f(t_k)| <= l_f (t_{k+1} - t_k).

    A third each: sums of sinusoids scaled to the rate bound, bang-bang slopes +-l_f switching at
    random times (the extreme case of Lemma 1), and random slopes drawn per step.
    """
    out = np.empty((n, t.size))
    dt = np.diff(t)
    for i in range(n):
        kind = i % 3
        if kind == 0:
            m = rng.integers(1, 5)
            w = rng.uniform(0.1, 15.0, m)
            a = rng.uniform(0.1, 1.0, m)
            a *= l_f / np.sum(a * w)
            ph = rng.uniform(0, 2 * np.pi, m)
            out[i] = np.sum(a[:, None] * np.sin(np.outer(w, t) + ph[:, None]), axis=0)
        elif kind == 1:
            switch = rng.random(t.size - 1) < rng.uniform(0.002, 0.05)
            sign = np.where(np.cumsum(switch) % 2 == 0, 1.0, -1.0)
            out[i] = np.concatenate([[0.0], np.cumsum(sign * l_f * dt)])
        else:
            out[i] = np.concatenate([[0.0], np.cumsum(rng.uniform(-l_f, l_f, t.size - 1) * dt)])
        out[i] += rng.uniform(-2, 2)
    return out


def run_euler_plant(
    r: int, omega_c: float, T: float, f: np.ndarray, u: np.ndarray, *, all_states: bool = False
) -> np.ndarray:
    """Batch of Euler plants eq_16 (z_r' = a u + f, a = 0.5) with a batch DiscreteESO.

    The observer starts at the true extended state (the initial condition Lemma 1 needs) and knows
    the input gain exactly, so f is the whole total disturbance. Returns f - fhat, shape (N, K),
    or with ``all_states`` the whole error (z - zhat, f - fhat), shape (N, K, r + 1).
    """
    N, K = f.shape
    eso = DiscreteESO(r, omega_c, T, batch_size=N, known=lambda z, uu: 0.5 * uu)
    rng = np.random.default_rng(1)
    z = rng.normal(size=(N, r))
    eso.reset(z[:, 0], z0=z, f0=f[:, 0])
    err = np.empty((N, K, r + 1))
    for k in range(K):
        err[:, k, :r] = z - eso.xhat[:, :r]
        err[:, k, r] = f[:, k] - eso.xhat[:, r]
        eso.update(z[:, 0], u[:, k])
        znew = z.copy()
        znew[:, :-1] += T * z[:, 1:]
        znew[:, -1] += T * (0.5 * u[:, k] + f[:, k])
        z = znew
    return err if all_states else err[:, :, r]


@pytest.mark.parametrize("r", [1, 2, 3])
@pytest.mark.parametrize("T", [1e-2, 1e-3])
def test_lemma1_ramp_attains_gamma(r: int, T: float) -> None:
    omega_c, l_f = 20.0, 1.3
    K = round(3.0 / T)
    t = np.arange(K) * T
    f = (l_f * t)[None, :]
    err = run_euler_plant(r, omega_c, T, f, np.zeros((1, K)))
    gamma = disturbance_error_bound(r, omega_c, T, l_f)
    assert np.all(np.abs(err) <= gamma * (1 + 1e-9))
    assert err[0, -1] == pytest.approx(gamma, rel=1e-2)


@pytest.mark.parametrize("r", [1, 2, 3])
def test_lemma1_holds_for_many_rate_bounded_disturbances(r: int) -> None:
    rng = np.random.default_rng(1234 + r)
    omega_c, T, l_f = 20.0, 0.01, 4.0
    t = np.arange(1500) * T
    f = rate_bounded_disturbances(rng, 150, t, l_f)
    u = rng.normal(size=f.shape) * 10.0
    err = np.abs(run_euler_plant(r, omega_c, T, f, u))
    gamma = disturbance_error_bound(r, omega_c, T, l_f)
    # Exact arithmetic cannot exceed gamma; for r = 3 the chain state reaches ~3e4 and the gain
    # L_4 ~ 1e3, so float roundoff in f - fhat is a few 1e-9 of gamma.
    assert err.max() <= gamma * (1 + 1e-8)
    # The bang-bang signals come close to the bound: it is not vacuous.
    assert err.max() >= 0.9 * gamma


@pytest.mark.parametrize("r", [1, 2])
def test_discrete_state_bounds_hold_and_are_nearly_attained(r: int) -> None:
    rng = np.random.default_rng(99 + r)
    omega_c, T, l_f = 20.0, 0.01, 4.0
    bounds = discrete_error_bounds(r, omega_c, T, l_f)
    assert bounds[-1] == pytest.approx(disturbance_error_bound(r, omega_c, T, l_f), rel=1e-10)
    t = np.arange(1500) * T
    f = rate_bounded_disturbances(rng, 150, t, l_f)
    err = np.abs(run_euler_plant(r, omega_c, T, f, np.zeros_like(f), all_states=True))
    worst = err.reshape(-1, r + 1).max(axis=0)
    assert np.all(worst <= bounds * (1 + 1e-8))
    assert np.all(worst >= 0.5 * bounds)
    # r = 1: the state bound tends to Lemma 2's ||G B0|| gamma_c = l_f / omega_c^2 as T -> 0.
    if r == 1:
        fine = discrete_error_bounds(1, omega_c, 1e-5, l_f)
        assert fine[0] == pytest.approx(l_f / omega_c**2, rel=1e-3)


def test_lemma1_on_exactly_sampled_continuous_plant_r1() -> None:
    # For r = 1 the exact samples of z' = f obey the Euler chain with f replaced by its average
    # over each period, fbar; |Delta fbar| <= l_f T still, so |fbar - fhat| <= gamma, and
    # |f(kT) - fhat| <= gamma + l_f T / 2.
    rng = np.random.default_rng(7)
    omega_c, T, l_f = 20.0, 0.01, 2.0
    gamma = disturbance_error_bound(1, omega_c, T, l_f)
    K = 2000
    t = np.arange(K + 1) * T
    worst = 0.0
    for _ in range(40):
        m = rng.integers(1, 4)
        w = rng.uniform(0.2, 20.0, m)
        a = rng.uniform(0.1, 1, m)
        a *= l_f / np.sum(a * w)
        ph = rng.uniform(0, 2 * np.pi, m)
        f = np.sum(a[:, None] * np.sin(np.outer(w, t) + ph[:, None]), axis=0)
        z = np.sum(-a[:, None] / w[:, None] * np.cos(np.outer(w, t) + ph[:, None]), axis=0)
        eso = DiscreteESO(1, omega_c, T)
        eso.reset(z[0], f0=(z[1] - z[0]) / T)
        for k in range(K):
            worst = max(worst, abs(f[k] - eso.fhat))
            eso.update(z[k])
    assert worst <= gamma + l_f * T / 2
    assert worst >= 0.5 * gamma


@pytest.mark.parametrize("r", [1, 2])
def test_lemma2_state_bounds_hold_for_continuous_eso(r: int) -> None:
    # Continuous chain z' = shift(z) + B0 (u + f) with the continuous ESO knowing u exactly,
    # started at the true extended state. Then |f - fhat| <= (r+1) l_f / w (the impulse response
    # from f' to f - fhat is 1 - Gamma(r+1, w) CDF >= 0), and Lemma 2 bounds z - zhat.
    omega_c, l_f = 20.0, 1.5
    eso = ContinuousESO(r, omega_c)
    gains = state_error_gains(r, omega_c)
    gamma_c = disturbance_error_bound_continuous(r, omega_c, l_f)
    rng = np.random.default_rng(11 + r)
    worst = np.zeros(2 * r + 1)
    for _ in range(5):
        m = 3
        w = rng.uniform(0.5, 25.0, m)
        a = rng.uniform(0.1, 1, m)
        a *= l_f / np.sum(a * w)
        ph = rng.uniform(0, 2 * np.pi, m)

        def f(t: float, a=a, w=w, ph=ph) -> float:
            return float(np.sum(a * np.sin(w * t + ph)))

        def u(t: float) -> float:
            return 3.0 * np.sin(1.3 * t)

        def rhs(t: float, s: np.ndarray) -> np.ndarray:
            z, xh = s[:r], s[r:]
            dz = np.append(z[1:], u(t) + f(t))
            return np.concatenate([dz, eso.rhs(xh, z[0], u(t))])

        z0 = rng.normal(size=r)
        s0 = np.concatenate([z0, z0, [f(0.0)]])
        sol = solve_ivp(rhs, (0.0, 3.0), s0, rtol=1e-11, atol=1e-12, max_step=0.005)
        for k in range(sol.t.size):
            tk, s = sol.t[k], sol.y[:, k]
            z, xh = s[:r], s[r:]
            dz = np.append(z[1:], u(tk) + f(tk))
            dxh = eso.rhs(xh, z[0], u(tk))[:r]
            errs = np.concatenate([[f(tk) - xh[r]], z - xh[:r], dz - dxh])
            worst = np.maximum(worst, np.abs(errs))
    tol = 1 + 1e-6
    assert worst[0] <= gamma_c * tol
    assert np.all(worst[1 : r + 1] <= gains.G * gamma_c * tol)
    assert np.all(worst[r + 1 :] <= gains.H * gamma_c * tol)
    # The paper's gamma(T = 1e-4) is the larger, so the bounds hold with it too.
    assert disturbance_error_bound(r, omega_c, 1e-4, l_f) > gamma_c
    assert worst[0] >= 0.3 * gamma_c


# --- Lemma 3 and margins -----------------------------------------------------------------------


def test_state_derivative_bound_linear_and_acc() -> None:
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    b = np.array([0.0, 1.0])
    lo, hi = np.array([-1.0, -2.0]), np.array([3.0, 1.0])
    phi = state_derivative_bound(
        lambda X: X @ A.T, lambda X: np.broadcast_to(b, X.shape), lo, hi, -4.0, 4.0, b_f=0.25
    )
    # ||A x + b u|| is convex: its maximum over the box is at one of the 8 vertices.
    verts = [
        np.linalg.norm(A @ np.array([x1, x2]) + b * uu)
        for x1 in (lo[0], hi[0])
        for x2 in (lo[1], hi[1])
        for uu in (-4.0, 4.0)
    ]
    assert phi == pytest.approx(max(verts) + 0.25, rel=1e-9)

    m, g = 1650.0, 9.81

    def drag(v: np.ndarray) -> np.ndarray:
        return 0.1 + 5.0 * v + 0.25 * v**2

    phi_acc = state_derivative_bound(
        lambda X: (-drag(X[:, 0]) / m)[:, None],
        lambda X: np.full((X.shape[0], 1), 1 / m),
        0.0,
        30.0,
        -0.3 * m * g,
        0.3 * m * g,
        b_f=0.2 * g,
    )
    assert phi_acc == pytest.approx((drag(30.0) + 0.3 * m * g) / m + 0.2 * g, rel=1e-12)


def test_cbf_margin_modes_acc_speed_channel() -> None:
    tau = 1.8
    b = eso_error_bounds(1, 20.0, 1e-4, 0.2 * 9.81 * 2 * np.pi / 10)
    assert cbf_margin([-tau], b, "steady_state") == pytest.approx(tau * b.gamma, rel=1e-14)
    # rigorous: |h_x| (||H B0|| + ||L0 C0 G B0||) gamma = tau (2 + 1) gamma for r = 1
    assert cbf_margin([-tau], b, "rigorous") == pytest.approx(3 * tau * b.gamma, rel=1e-12)
    seg = eso_error_bounds(2, 20.0, 1e-4, 2 * 2 * np.pi / 10)
    grad = np.array([0.3, -1.1])
    with_lip = cbf_margin(grad, seg, "rigorous", grad_lipschitz=2.0, phi=5.0)
    expected = (
        np.linalg.norm(grad)
        * (np.linalg.norm(seg.gains.H) + np.linalg.norm(seg.gains.LCG))
        * seg.gamma
        + 2.0 * np.linalg.norm(seg.gains.G) * seg.gamma * 5.0
    )
    assert with_lip == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="margin mode"):
        cbf_margin([-tau], b, "optimistic")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="entries"):
        cbf_margin([1.0, 2.0], b)


def test_eq_33_is_one_function_for_floats_and_batches() -> None:
    """The shields' eq_33 margin: the closed form for r = 1 (norm sum 2 + 1), the sum over two
    channels, cbf_margin's value, and the same numbers bit for bit on columns of a batch."""
    tau = 1.8
    acc = eso_error_bounds(1, 20.0, 0.01, 0.2 * 9.81 * 2 * np.pi / 10)
    seg = eso_error_bounds(2, 20.0, 0.01, 2 * 2 * np.pi / 10)
    sums = [float(np.linalg.norm(b.gains.H) + np.linalg.norm(b.gains.LCG)) for b in (acc, seg)]
    assert sums[0] == pytest.approx(3.0, rel=1e-12)
    gammas = [acc.gamma, seg.gamma]
    grads = [[-tau], [0.3, -0.4]]
    m = eq_33_margin(grads, sums, gammas)
    assert m == pytest.approx(tau * 3.0 * acc.gamma + 0.5 * sums[1] * seg.gamma, rel=1e-12)
    assert m == pytest.approx(cbf_margin([-tau], acc) + cbf_margin([0.3, -0.4], seg), rel=1e-12)
    cols = [[np.array([-tau, 0.0])], [np.array([0.3, 3.0]), np.array([-0.4, 4.0])]]
    batch = eq_33_margin(cols, sums, gammas)
    assert batch[0] == m
    assert batch[1] == pytest.approx(5.0 * sums[1] * seg.gamma, rel=1e-12)
    # The steady-state remark: |bd| of each ESO's disturbance channel times its gamma.
    bd = (-tau, 1.0)
    steady = steady_state_margin(bd, [(0, acc.gamma), (1, 0.5)])
    assert steady == tau * acc.gamma + 0.5
    assert steady_state_margin(bd, [(0, acc.gamma)]) == cbf_margin([-tau], acc, "steady_state")
    cols_bd = (np.array([-tau, 2.0]), np.array([1.0, -3.0]))
    assert_allclose(
        steady_state_margin(cols_bd, [(0, acc.gamma), (1, 0.5)]),
        [steady, 2.0 * acc.gamma + 1.5],
        rtol=0,
        atol=0,
    )


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: p_sequence(0, 0.5, 10), "relative degree"),
        (lambda: p_sequence(1, 1.0, 10), "omega_o"),
        (lambda: p_sequence(1, -0.2, 10), "omega_o"),
        (lambda: p_sequence(1, float("nan"), 10), "omega_o"),
        (lambda: p_sequence(1, 0.5, 0), "n must"),
        (lambda: disturbance_error_bound(0, 20.0, 1e-4, 1.0), "relative degree"),
        (lambda: disturbance_error_bound(1, 0.0, 1e-4, 1.0), "omega_c"),
        (lambda: disturbance_error_bound(1, 20.0, 0.0, 1.0), "T "),
        (lambda: disturbance_error_bound(1, 20.0, -1e-4, 1.0), "T "),
        (lambda: disturbance_error_bound(1, 20.0, 1e-4, -1.0), "l_f"),
        (lambda: disturbance_error_bound(1, float("nan"), 1e-4, 1.0), "omega_c"),
        (lambda: disturbance_error_bound(1, 20.0, float("nan"), 1.0), "T "),
        (lambda: disturbance_error_bound(1, 20.0, 1e-4, float("nan")), "l_f"),
        (lambda: state_error_gains(-1, 20.0), "relative degree"),
        (lambda: state_error_gains(2, -20.0), "omega_c"),
        (lambda: state_derivative_bound(np.sin, np.cos, [1.0], [0.0], -1, 1, 0.0), "exceed"),
        (lambda: state_derivative_bound(np.sin, np.cos, [0.0], [np.nan], -1, 1, 0.0), "finite"),
    ],
)
def test_bad_input_raises_value_error(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_bounds_script_table_numbers(tmp_path) -> None:
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "bounds.json"
    script = Path(__file__).resolve().parents[1] / "scripts" / "bounds.py"
    res = subprocess.run(
        [sys.executable, str(script), "--json", str(out)],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "ACC v_f (d0)" in res.stdout
    rows = {(r["channel"], r["T"]): r for r in json.loads(out.read_text())}
    acc = rows[("ACC v_f (d0)", 1e-4)]
    l_f = 0.2 * 9.81 * 2 * np.pi / 10
    gamma = 2 * l_f * 1e-4 / (1 - exp(-20 * 1e-4))
    assert acc["gamma"] == pytest.approx(gamma, rel=1e-10)
    assert acc["margin_steady_state"] == pytest.approx(1.8 * gamma, rel=1e-10)
    assert acc["margin_rigorous"] == pytest.approx(3 * 1.8 * gamma, rel=1e-10)
    seg = rows[("Segway phi (d2)", 1e-2)]
    assert seg["gamma"] == pytest.approx(3 * 0.4 * np.pi * 1e-2 / (1 - exp(-0.2)), rel=1e-10)
    assert len(rows) == 8
