"""aR-QP piecewise-constant estimator: closed-form period update, bounds (A4)/(A5), batching."""

from __future__ import annotations

import inspect
from math import exp, sqrt

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.integrate import solve_ivp

from shields.observers.adaptive import (
    PiecewiseConstantEstimator,
    ar_error_bound,
    ar_sampled_error_bound,
)

A_GAIN = 10.0
TS = 0.01


class SineSum:
    """One component d_j(t) = c0 + sum_i A_i sin(w_i t + p_i), with the plant's exact solutions."""

    def __init__(self, rng: np.random.Generator) -> None:
        m = int(rng.integers(1, 4))
        self.c0 = float(rng.uniform(-1.5, 1.5))
        self.A = rng.uniform(0.2, 2.0, m) * rng.choice([-1.0, 1.0], m)
        self.w = rng.uniform(0.1, 4.0, m)
        self.p = rng.uniform(0.0, 2 * np.pi, m)

    @property
    def magnitude_bound(self) -> float:
        return abs(self.c0) + float(np.sum(np.abs(self.A)))

    @property
    def rate_bound(self) -> float:
        return float(np.sum(np.abs(self.A) * self.w))

    @property
    def forced_bound(self) -> float:
        """Bound of |y_p|, the forced response of y' = -y + d."""
        return abs(self.c0) + float(np.sum(np.abs(self.A) / np.sqrt(1 + self.w**2)))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.c0 + np.sin(np.multiply.outer(t, self.w) + self.p) @ self.A

    def integral(self, t: np.ndarray) -> np.ndarray:
        phase = np.multiply.outer(t, self.w) + self.p
        return self.c0 * t + (np.cos(self.p) - np.cos(phase)) @ (self.A / self.w)

    def forced(self, t: np.ndarray) -> np.ndarray:
        """Particular solution y_p of y' = -y + d (checked by substitution)."""
        phase = np.multiply.outer(t, self.w) + self.p
        return self.c0 + (np.sin(phase) - self.w * np.cos(phase)) @ (self.A / (1 + self.w**2))


def simulate(
    ds: list[SineSum], u: np.ndarray, x0: np.ndarray, T: float, stable: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Exact samples x(k), k = 0..K, and F(k) = f(x(k)) + u(k) for x' = f(x) + u + d(t).

    ``stable``: f(x) = -x (solved as forced response plus x_h' = -x_h + u); else f = 0.
    """
    K = u.shape[0]
    t = T * np.arange(K + 1)
    x = np.empty((K + 1, len(ds)))
    for j, d in enumerate(ds):
        if stable:
            yp = d.forced(t)
            xh = np.empty(K + 1)
            xh[0] = x0[j] - yp[0]
            e = exp(-T)
            for k in range(K):
                xh[k + 1] = e * xh[k] + (1 - e) * u[k, j]
            x[:, j] = yp + xh
        else:
            x[:, j] = x0[j] + np.concatenate([[0.0], np.cumsum(u[:, j]) * T]) + d.integral(t)
    F = (-x[:-1] if stable else 0.0) + u
    return x, F


def run(est: PiecewiseConstantEstimator, x: np.ndarray, F: np.ndarray) -> np.ndarray:
    """dhat(k), k = 0..K, with the documented timing: update(x(k), F(k-1))."""
    est.reset(x[0])
    out = [est.dhat]
    for k in range(1, x.shape[0]):
        est.update(x[k], F[k - 1])
        out.append(est.dhat)
    return np.array(out)


def worst_error_over_periods(ds: list[SineSum], dhat: np.ndarray, T: float) -> np.ndarray:
    """max over t in [t_k, t_k+1) of ||d(t) - dhat(k)||, for k = 1..K-1."""
    K = dhat.shape[0] - 1
    frac = np.linspace(0.0, 1.0, 11)[:-1]
    t = T * (np.arange(1, K)[:, None] + frac[None, :])
    d = np.stack([dj(t.ravel()).reshape(t.shape) for dj in ds], axis=-1)
    return np.linalg.norm(d - dhat[1:K, None, :], axis=-1).max(axis=1)


@pytest.mark.parametrize("n", [1, 2])
def test_paper_bound_holds_on_stable_plant_with_random_disturbances(n: int) -> None:
    rng = np.random.default_rng(2010_04699 + n)
    K, U = 1200, 2.0
    worst_paper, worst_sampled = 0.0, 0.0
    for _ in range(25):
        ds = [SineSum(rng) for _ in range(n)]
        x0 = rng.uniform(-1.0, 1.0, n)
        u = rng.uniform(-U, U, (K, n))
        x, F = simulate(ds, u, x0, TS, stable=True)
        dhat = run(PiecewiseConstantEstimator(n, A_GAIN, TS), x, F)
        err = worst_error_over_periods(ds, dhat, TS)
        bd = np.array([d.magnitude_bound for d in ds])
        # |x_j| <= |y_p| + max(|x_h(0)|, U), so |x_j'| <= |x_j| + U + b_dj
        X = np.array(
            [d.forced_bound + max(abs(x0[j]) + d.forced_bound, U) for j, d in enumerate(ds)]
        )
        kw = {
            "b_d": float(np.linalg.norm(bd)),
            "l_t": float(np.linalg.norm([d.rate_bound for d in ds])),
            "l_x": 0.0,
            "phi": float(np.linalg.norm(X + U + bd)),
            "l_known": 1.0,  # f(x) = -x
        }
        paper = ar_error_bound(n, A_GAIN, TS, **kw)
        sampled = ar_sampled_error_bound(A_GAIN, TS, **kw)
        assert err.max() <= sampled <= paper
        worst_paper = max(worst_paper, err.max() / paper)
        worst_sampled = max(worst_sampled, err.max() / sampled)
    # the bound is informative, not orders of magnitude above the error
    assert worst_sampled >= 0.75
    assert worst_paper >= 0.75 / sqrt(n)


def test_paper_form_without_hold_term_holds_when_f_is_zero_and_sampled_bound_is_tight() -> None:
    rng = np.random.default_rng(17)
    K = 1200
    ratios = []
    for _ in range(25):
        ds = [SineSum(rng) for _ in range(2)]
        u = rng.uniform(-2.0, 2.0, (K, 2))
        x, F = simulate(ds, u, np.zeros(2), TS, stable=False)
        dhat = run(PiecewiseConstantEstimator(2, A_GAIN, TS), x, F)
        kw = {
            "b_d": float(np.linalg.norm([d.magnitude_bound for d in ds])),
            "l_t": float(np.linalg.norm([d.rate_bound for d in ds])),
            "l_x": 0.0,
            "phi": 10.0,  # irrelevant: l_x = 0 and no hold term
        }
        err = worst_error_over_periods(ds, dhat, TS)
        assert err.max() <= ar_error_bound(2, A_GAIN, TS, **kw)
        t = TS * np.arange(1, K + 1)
        at_samples = np.linalg.norm(np.stack([d(t) for d in ds], -1) - dhat[1:], axis=-1)
        assert at_samples.max() <= ar_sampled_error_bound(A_GAIN, TS, at_samples=True, **kw)
        ratios.append(err.max() / ar_sampled_error_bound(A_GAIN, TS, **kw))
    assert max(ratios) >= 0.9


def test_ramp_attains_the_sampled_bound_at_samples() -> None:
    c0, s, K = 0.4, 1.5, 300  # d = c0 + s t, f = 0
    t = TS * np.arange(K + 1)
    x = c0 * t + s * t**2 / 2
    dhat = run(PiecewiseConstantEstimator(1, A_GAIN, TS), x[:, None], np.zeros((K, 1)))[:, 0]
    mu = exp(-A_GAIN * TS)
    expected = (1 - mu) * (c0 + s * t[1:]) + mu * s * TS / 2
    assert_allclose(c0 + s * t[1:] - dhat[1:], expected, rtol=1e-7)
    b_d = c0 + s * t[-1]
    assert_allclose(
        c0 + s * t[-1] - dhat[-1],
        ar_sampled_error_bound(A_GAIN, TS, b_d=b_d, l_t=s, l_x=0.0, phi=0.0, at_samples=True),
        rtol=1e-7,
    )


@pytest.mark.parametrize("T", [0.01, 0.002])
def test_constant_disturbance_is_recovered_up_to_the_factor_mu(T: float) -> None:
    d = np.array([2.0, -0.7])
    K = 50
    rng = np.random.default_rng(1)
    u = rng.uniform(-3, 3, (K, 2))
    x = np.vstack([np.zeros(2), np.cumsum((u + d) * T, axis=0)])
    est = PiecewiseConstantEstimator(2, A_GAIN, T)
    dhat = run(est, x, u)
    assert_array_equal(dhat[0], 0.0)
    assert_allclose(dhat[1:], np.broadcast_to(exp(-A_GAIN * T) * d, (K, 2)), rtol=1e-9)
    assert_allclose(est.mu, exp(-A_GAIN * T), rtol=1e-15)


def test_period_update_is_the_closed_form_of_the_predictor_ode() -> None:
    """(A1) with x(t) the line between samples, integrated numerically, and identity (A3)."""
    rng = np.random.default_rng(23)
    n, a, T = 3, 7.0, 0.05
    est = PiecewiseConstantEstimator(n, a, T)
    x_prev = rng.normal(size=n)
    est.reset(x_prev, dhat0=rng.normal(size=n))
    for _ in range(5):
        xhat0, dhat0 = est.xhat, est.dhat
        x_next = x_prev + rng.normal(size=n) * 0.3
        F = rng.normal(size=n) * 2

        def rhs(tau: float, xh: np.ndarray, xp=x_prev, xn=x_next, F=F, d=dhat0) -> np.ndarray:
            x_line = xp + (xn - xp) * tau / T
            return F + d - a * (xh - x_line)

        sol = solve_ivp(rhs, (0.0, T), xhat0, rtol=1e-12, atol=1e-13)
        est.update(x_next, F)
        assert_allclose(est.xhat, sol.y[:, -1], rtol=1e-9, atol=1e-11)
        assert_allclose(est.dhat, -est.rho * (sol.y[:, -1] - x_next), rtol=1e-8, atol=1e-10)
        assert_allclose(est.dhat, exp(-a * T) * ((x_next - x_prev) / T - F), rtol=1e-9)
        x_prev = x_next
    assert_allclose(est.rho, a / (exp(a * T) - 1), rtol=1e-14)
    assert_allclose(est.rho * est.Phi, est.mu, rtol=1e-14)


def test_reset_sets_the_initial_estimate_and_a_consistent_predictor() -> None:
    est = PiecewiseConstantEstimator(2, A_GAIN, TS)
    est.reset([1.0, 2.0], dhat0=[0.3, -0.1])
    assert_array_equal(est.dhat, [0.3, -0.1])
    assert_allclose(-est.rho * (est.xhat - [1.0, 2.0]), [0.3, -0.1], rtol=1e-11)


def test_bound_formulas_by_hand_and_limit() -> None:
    kw = {"b_d": 2.0, "l_t": 1.3, "l_x": 0.5, "phi": 4.0}
    # l = 1.3 + 0.5 * 4 = 3.3; gamma = sqrt(2) (2 * 3.3 * 0.01 + (1 - e^-0.1) * 2)
    gamma = sqrt(2) * (0.066 + 2 * 0.09516258196404048)
    assert_allclose(ar_error_bound(2, 10.0, 0.01, **kw), gamma, rtol=1e-12)
    hold = sqrt(2) * 0.9048374180359595 * 1.0 * 4.0 * 0.01 / 2
    assert_allclose(ar_error_bound(2, 10.0, 0.01, l_known=1.0, **kw), gamma + hold, rtol=1e-12)
    assert_allclose(
        ar_sampled_error_bound(10.0, 0.01, **kw),
        0.09516258196404048 * 2 + 0.9048374180359595 * 1.5 * 0.033,
        rtol=1e-12,
    )
    previous = np.inf
    for T in [1e-1, 1e-2, 1e-3, 1e-5, 1e-8]:
        g = ar_error_bound(3, 10.0, T, l_known=2.0, **kw)
        assert g < previous
        previous = g
        assert ar_sampled_error_bound(10.0, T, l_known=2.0, **kw) <= g
    assert previous < 1e-5
    for n in [1, 2, 5]:
        assert ar_sampled_error_bound(10.0, 0.05, l_known=1.0, **kw) <= ar_error_bound(
            n, 10.0, 0.05, l_known=1.0, **kw
        )


def test_batch_equals_single_estimators() -> None:
    rng = np.random.default_rng(4)
    N, n, K = 5, 2, 200
    xs, Fs = [], []
    for _ in range(N):
        ds = [SineSum(rng) for _ in range(n)]
        x, F = simulate(ds, rng.uniform(-1, 1, (K, n)), rng.normal(size=n), TS, stable=True)
        xs.append(x)
        Fs.append(F)
    X, FF = np.stack(xs, axis=1), np.stack(Fs, axis=1)  # (K+1, N, n), (K, N, n)
    singles = np.stack(
        [run(PiecewiseConstantEstimator(n, A_GAIN, TS), xs[i], Fs[i]) for i in range(N)], axis=1
    )
    batch = PiecewiseConstantEstimator(n, A_GAIN, TS, batch_size=N)
    out = run(batch, X, FF)
    assert out.shape == (K + 1, N, n)
    assert_array_equal(out, singles)


def test_a_masked_reset_restarts_only_its_rows() -> None:
    """``reset(..., mask=)`` restarts the masked estimators (predictor at ``x0 - dhat0 / rho``)
    and leaves the others bit for bit; the first reset must start the whole batch."""
    rng = np.random.default_rng(6)
    N, n = 3, 2
    est = PiecewiseConstantEstimator(n, A_GAIN, TS, batch_size=N)
    with pytest.raises(ValueError, match="first reset of a batch must start every observer"):
        est.reset(np.zeros((N, n)), mask=np.array([True, False, False]))
    est.reset(rng.normal(size=(N, n)))
    for _ in range(10):
        est.update(rng.normal(size=(N, n)), rng.normal(size=(N, n)))
    before_d, before_x = est.dhat, est.xhat
    mask = np.array([False, True, False])
    x0, d0 = rng.normal(size=(N, n)), rng.normal(size=(N, n))
    est.reset(x0, d0, mask=mask)
    assert_array_equal(est.dhat[~mask], before_d[~mask])
    assert_array_equal(est.xhat[~mask], before_x[~mask])
    single = PiecewiseConstantEstimator(n, A_GAIN, TS)
    single.reset(x0[1], d0[1])
    assert_array_equal(est.dhat[1], single.dhat)
    assert_array_equal(est.xhat[1], single.xhat)
    x1, F = rng.normal(size=(N, n)), rng.normal(size=(N, n))
    est.update(x1, F)
    single.update(x1[1], F[1])
    assert_array_equal(est.dhat[1], single.dhat)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0, 10.0, 0.01), "n"),
        ((1.5, 10.0, 0.01), "n"),
        ((True, 10.0, 0.01), "n"),
        ((2, 0.0, 0.01), "a"),
        ((2, -1.0, 0.01), "a"),
        ((2, float("nan"), 0.01), "a"),
        ((2, 10.0, 0.0), "T_s"),
        ((2, 10.0, float("inf")), "T_s"),
    ],
)
def test_bad_parameters_raise(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PiecewiseConstantEstimator(*args)
    with pytest.raises(ValueError, match=match):
        ar_error_bound(*args, b_d=1.0, l_t=1.0, l_x=0.0, phi=1.0)


def test_bad_bound_arguments_and_batch_size_raise() -> None:
    base = {"b_d": 1.0, "l_t": 1.0, "l_x": 0.0, "phi": 1.0}
    for key in ["b_d", "l_t", "l_x", "phi"]:
        with pytest.raises(ValueError, match=key):
            ar_error_bound(2, 10.0, 0.01, **{**base, key: -1.0})
        with pytest.raises(ValueError, match=key):
            ar_sampled_error_bound(10.0, 0.01, **{**base, key: float("nan")})
    with pytest.raises(ValueError, match="l_known"):
        ar_error_bound(2, 10.0, 0.01, l_known=-1.0, **base)
    for bad in [0, -1, 1.0, False]:
        with pytest.raises(ValueError, match="batch_size"):
            PiecewiseConstantEstimator(2, 10.0, 0.01, batch_size=bad)  # type: ignore[arg-type]


def test_bad_updates_raise_and_leave_state_untouched() -> None:
    est = PiecewiseConstantEstimator(2, A_GAIN, TS, batch_size=2)
    with pytest.raises(RuntimeError, match="reset"):
        est.update([0.0, 0.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="x0"):
        est.reset([[0.0, np.nan], [0.0, 0.0]])
    with pytest.raises(ValueError, match="x0"):
        est.reset([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="x0"):
        est.reset(1.0)
    est.reset([[0.0, 1.0], [2.0, 3.0]])
    est.update([[0.01, 1.0], [2.0, 3.02]], [[1.0, 0.0], [0.0, 1.0]])
    before = (est.dhat, est.xhat)
    for x, F in [
        ([[0.1, np.nan], [0.0, 0.0]], [0.0, 0.0]),
        ([0.0, 0.0], [np.inf, 0.0]),
        ([0.0, 0.0, 0.0], [0.0, 0.0]),
        (0.5, [0.0, 0.0]),
        ([0.0, 0.0], "F"),
    ]:
        with pytest.raises(ValueError, match="update"):
            est.update(x, F)
        assert_array_equal(est.dhat, before[0])
        assert_array_equal(est.xhat, before[1])


def test_public_api_documents_its_arguments() -> None:
    for obj in [ar_error_bound, ar_sampled_error_bound, PiecewiseConstantEstimator]:
        doc = inspect.getdoc(obj) or ""
        for name in inspect.signature(obj).parameters:
            assert f"{name}:" in doc, f"{obj.__name__} does not document {name}"
