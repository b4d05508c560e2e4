"""DOB on a CBF derivative: error bound (D3) on exact sampled plants, closed forms, batching."""

from __future__ import annotations

import inspect
from math import exp, expm1

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from shields.observers.dob import CBFDisturbanceObserver, dob_error_bound

K_B = 10.0  # SPEC section 5
DT = 0.01


class SineSum:
    """b_e(t) = c0 + sum_i A_i sin(w_i t + p_i): rate bound sum |A_i| w_i, exact integral."""

    def __init__(self, c0: float, A: np.ndarray, w: np.ndarray, p: np.ndarray) -> None:
        self.c0, self.A, self.w, self.p = c0, A, w, p

    @property
    def rate_bound(self) -> float:
        return float(np.sum(np.abs(self.A) * self.w))

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.c0 + np.sin(np.multiply.outer(t, self.w) + self.p) @ self.A

    def integral(self, t: np.ndarray) -> np.ndarray:
        """int_0^t b_e."""
        phase = np.multiply.outer(t, self.w) + self.p
        return self.c0 * t + (np.cos(self.p) - np.cos(phase)) @ (self.A / self.w)


def random_signals(rng: np.random.Generator, count: int) -> list[SineSum]:
    out = []
    for j in range(count):
        # Single slow sines make the bound nearly tight; sums of sines test the general case.
        m = 1 if j % 2 == 0 else int(rng.integers(2, 5))
        out.append(
            SineSum(
                c0=float(rng.uniform(-3.0, 3.0)),
                A=rng.uniform(0.2, 3.0, m) * rng.choice([-1.0, 1.0], m),
                w=rng.uniform(0.05, 3.0, m),
                p=rng.uniform(0.0, 2 * np.pi, m),
            )
        )
    return out


def sampled_psi(b_e: SineSum, a_e: np.ndarray, dt: float, psi0: float) -> np.ndarray:
    """psi(t_k), k = 0..K, of psi' = a_e + b_e with a_e held over each period (exact)."""
    t = dt * np.arange(a_e.size + 1)
    known = np.concatenate([[0.0], np.cumsum(a_e) * dt])
    return psi0 + known + b_e.integral(t)


def run(obs: CBFDisturbanceObserver, psi: np.ndarray, a_e: np.ndarray, dhat0: float) -> np.ndarray:
    """dhat(k), k = 0..K, with the documented timing: update(psi(k), a_e(k-1))."""
    obs.reset(psi[0], dhat0)
    out = [obs.dhat]
    for k in range(1, psi.size):
        obs.update(psi[k], a_e[k - 1])
        out.append(obs.dhat)
    return np.array(out)


def test_bound_holds_and_is_nearly_attained_on_random_smooth_disturbances() -> None:
    rng = np.random.default_rng(20220405)
    signals = random_signals(rng, 60)
    K = 2000
    t = DT * np.arange(K + 1)
    ratios = []
    for b_e in signals:
        a_e = rng.uniform(-20.0, 20.0, K)  # arbitrary known part, held over each period
        psi = sampled_psi(b_e, a_e, DT, psi0=float(rng.uniform(-5, 5)))
        dhat = run(CBFDisturbanceObserver(K_B, DT), psi, a_e, dhat0=float(b_e(t[:1])[0]))
        bound = dob_error_bound(K_B, DT, b_e.rate_bound)
        ratios.append(np.max(np.abs(b_e(t) - dhat)) / bound)
    ratios_arr = np.array(ratios)
    assert ratios_arr.max() <= 1.0
    # Not vacuous: a slow single sine sits at its peak rate for long enough.
    assert ratios_arr.max() >= 0.99
    assert np.median(ratios_arr) >= 0.3


def test_transient_from_wrong_initial_estimate_is_lam_to_the_k() -> None:
    rng = np.random.default_rng(7)
    b_e = random_signals(rng, 1)[0]
    K = 600
    a_e = rng.uniform(-5.0, 5.0, K)
    psi = sampled_psi(b_e, a_e, DT, 0.0)
    t = DT * np.arange(K + 1)
    e0 = 4.0
    dhat = run(CBFDisturbanceObserver(K_B, DT), psi, a_e, dhat0=float(b_e(t[:1])[0]) - e0)
    lam = exp(-K_B * DT)
    B = dob_error_bound(K_B, DT, b_e.rate_bound)
    k = np.arange(K + 1)
    assert np.all(np.abs(b_e(t) - dhat) <= lam**k * e0 + (1 - lam**k) * B + 1e-12)


def test_hold_error_of_a_continuous_known_part_is_covered() -> None:
    rng = np.random.default_rng(11)
    b_e = random_signals(rng, 1)[0]
    K = 1500
    alpha, nu = 8.0, 2.0  # a_e(t) = alpha sin(nu t), given to the observer at the samples only
    t = DT * np.arange(K + 1)
    psi = b_e.integral(t) + alpha / nu * (1 - np.cos(nu * t))
    a_e_samples = alpha * np.sin(nu * t[:-1])
    dhat = run(CBFDisturbanceObserver(K_B, DT), psi, a_e_samples, dhat0=float(b_e(t[:1])[0]))
    err = np.max(np.abs(b_e(t) - dhat))
    eps_a = alpha * nu * DT / 2  # |mean of a_e over a period - a_e(t_k)| <= |a_e'| dt / 2
    assert err <= dob_error_bound(K_B, DT, b_e.rate_bound, a_e_hold_error=eps_a)
    # the hold error matters: without it this signal would break the bound
    assert err > dob_error_bound(K_B, DT, b_e.rate_bound)


@pytest.mark.parametrize("b0", [-3.0, 0.5, 40.0])
def test_constant_disturbance_error_decays_as_lam_to_the_k(b0: float) -> None:
    rng = np.random.default_rng(3)
    K = 400
    a_e = rng.uniform(-10.0, 10.0, K)
    psi = 2.0 + np.concatenate([[0.0], np.cumsum(a_e + b0) * DT])
    dhat = run(CBFDisturbanceObserver(K_B, DT), psi, a_e, dhat0=0.0)
    lam = exp(-K_B * DT)
    assert_allclose(b0 - dhat, b0 * lam ** np.arange(K + 1), rtol=1e-9, atol=1e-11 * abs(b0))
    assert abs(b0 - dhat[-1]) < 1e-12 * abs(b0) + 1e-13


@pytest.mark.parametrize(("k_b", "dt"), [(10.0, 0.01), (10.0, 0.001), (3.0, 0.05)])
def test_ramp_steady_error_equals_the_bound(k_b: float, dt: float) -> None:
    s = 2.5  # b_e = s t, rate s
    K = int(40.0 / (k_b * dt))  # lam**K = exp(-40)
    t = dt * np.arange(K + 1)
    psi = s * t**2 / 2
    dhat = run(CBFDisturbanceObserver(k_b, dt), psi, np.zeros(K), dhat0=0.0)
    steady = s * t[-1] - dhat[-1]
    B = dob_error_bound(k_b, dt, s)
    assert_allclose(steady, B, rtol=1e-7)
    # main term alone, and the continuous-time value b_h / k_b, within 1 %
    assert_allclose(steady - s * dt / 2, s * dt / expm1(k_b * dt), rtol=1e-6)
    assert_allclose(steady, s / k_b, rtol=1e-2)


def test_bound_formula_and_limit() -> None:
    # hand computation: 2 * 0.01 / (e^0.1 - 1) + 2 * 0.01 / 2
    assert_allclose(dob_error_bound(10.0, 0.01, 2.0), 0.1901666389 + 0.01, rtol=1e-8)
    assert_allclose(
        dob_error_bound(10.0, 0.01, 2.0, b_e_rate_in_period=0.5, a_e_hold_error=0.1),
        0.1901666389 + 0.0025 + 0.1,
        rtol=1e-8,
    )
    for dt in [1e-3, 1e-5, 1e-8]:
        assert_allclose(dob_error_bound(10.0, dt, 2.0), 0.2, rtol=2 * dt)
    assert dob_error_bound(10.0, 0.01, 0.0) == 0.0


def test_batch_equals_single_observers() -> None:
    rng = np.random.default_rng(5)
    N, K = 6, 300
    signals = random_signals(rng, N)
    a_e = rng.uniform(-5, 5, (N, K))
    psi = np.array([sampled_psi(b, a, DT, 1.0) for b, a in zip(signals, a_e, strict=True)])
    dhat0 = rng.normal(size=N)
    singles = np.array(
        [run(CBFDisturbanceObserver(K_B, DT), psi[i], a_e[i], dhat0[i]) for i in range(N)]
    )
    batch = CBFDisturbanceObserver(K_B, DT, batch_size=N)
    batch.reset(psi[:, 0], dhat0)
    out = [batch.dhat]
    for k in range(1, K + 1):
        batch.update(psi[:, k], a_e[:, k - 1])
        out.append(batch.dhat)
    assert_array_equal(np.array(out).T, singles)
    assert np.shape(batch.dhat) == (N,)
    assert_allclose(batch.xi, batch.c * psi[:, -1] - singles[:, -1], rtol=1e-13)


def test_a_masked_reset_restarts_only_its_rows() -> None:
    """``reset(..., mask=)`` restarts the masked observers (a sub-env's new episode) and leaves
    the others' estimates bit for bit; the first reset must start the whole batch."""
    rng = np.random.default_rng(8)
    N = 4
    obs = CBFDisturbanceObserver(K_B, DT, batch_size=N)
    with pytest.raises(ValueError, match="first reset of a batch must start every observer"):
        obs.reset(np.zeros(N), mask=np.array([True, False, True, True]))
    obs.reset(rng.normal(size=N), 0.3)
    for _ in range(20):
        obs.update(rng.normal(size=N), rng.normal(size=N))
    before = obs.dhat
    mask = np.array([False, True, False, True])
    psi0 = rng.normal(size=N)
    obs.reset(psi0, -0.7, mask=mask)
    after = obs.dhat
    assert_array_equal(after[~mask], before[~mask])
    assert_array_equal(after[mask], [-0.7, -0.7])
    assert_allclose(obs.xi[mask], obs.c * psi0[mask] + 0.7, rtol=1e-15)
    psi1, ae = rng.normal(size=N), rng.normal(size=N)
    obs.update(psi1, ae)  # the restarted rows run as fresh single observers do
    fresh = CBFDisturbanceObserver(K_B, DT)
    fresh.reset(psi0[1], -0.7)
    fresh.update(psi1[1], ae[1])
    assert obs.dhat[1] == fresh.dhat
    with pytest.raises(ValueError, match="mask must be 4 bools"):
        obs.reset(psi0, mask=[1, 0, 0, 1])


def test_xi_form_matches_das_murray_recursion() -> None:
    """xi(k+1) = lam xi(k) + (1 - lam)(a_e(k) + c psi(k)), dhat = c psi - xi."""
    rng = np.random.default_rng(9)
    obs = CBFDisturbanceObserver(K_B, DT)
    psi = rng.normal(size=50)
    a_e = rng.normal(size=50)
    obs.reset(psi[0], 0.7)
    xi = obs.c * psi[0] - 0.7
    for k in range(1, 50):
        xi = obs.lam * xi + (1 - obs.lam) * (a_e[k - 1] + obs.c * psi[k - 1])
        obs.update(psi[k], a_e[k - 1])
        assert_allclose(obs.dhat, obs.c * psi[k] - xi, rtol=1e-12, atol=1e-12)
        assert_allclose(obs.xi, xi, rtol=1e-12, atol=1e-12)
    assert_allclose(obs.c, (1 - exp(-K_B * DT)) / DT, rtol=1e-15)


@pytest.mark.parametrize(
    ("k_b", "dt", "match"),
    [
        (0.0, 0.01, "k_b"),
        (-1.0, 0.01, "k_b"),
        (float("nan"), 0.01, "k_b"),
        (10.0, 0.0, "dt"),
        (10.0, float("inf"), "dt"),
        (10.0, "x", "dt"),
    ],
)
def test_bad_parameters_raise(k_b: float, dt: float, match: str) -> None:
    # A value that is no number is a TypeError; a NaN, inf or out-of-range one a ValueError.
    error = TypeError if isinstance(dt, str) else ValueError
    with pytest.raises(error, match=match):
        CBFDisturbanceObserver(k_b, dt)
    with pytest.raises(error, match=match):
        dob_error_bound(k_b, dt, 1.0)


def test_bad_bound_arguments_and_batch_size_raise() -> None:
    with pytest.raises(ValueError, match="b_h"):
        dob_error_bound(10.0, 0.01, -1.0)
    with pytest.raises(ValueError, match="b_e_rate_in_period"):
        dob_error_bound(10.0, 0.01, 1.0, b_e_rate_in_period=float("nan"))
    with pytest.raises(ValueError, match="a_e_hold_error"):
        dob_error_bound(10.0, 0.01, 1.0, a_e_hold_error=-0.1)
    for bad in [0, -2, 2.5, True]:
        with pytest.raises(ValueError, match="batch_size"):
            CBFDisturbanceObserver(10.0, 0.01, batch_size=bad)  # type: ignore[arg-type]


def test_non_finite_update_raises_and_leaves_state_untouched() -> None:
    obs = CBFDisturbanceObserver(K_B, DT, batch_size=3)
    with pytest.raises(RuntimeError, match="reset"):
        obs.update(0.0, 0.0)
    obs.reset([1.0, 2.0, 3.0], [0.1, 0.2, 0.3])
    obs.update([1.1, 2.1, 3.1], 0.5)
    before = (obs.dhat, obs.xi)
    for psi, a_e in [
        ([1.2, np.nan, 3.2], 0.0),
        ([1.2, 2.2, 3.2], [0.0, np.inf, 0.0]),
        ([1.2, 2.2], 0.0),
        ([1.2, 2.2, 3.2], [0.0, 1.0]),
    ]:
        with pytest.raises(ValueError, match="update"):
            obs.update(psi, a_e)
        assert_array_equal(obs.dhat, before[0])
        assert_array_equal(obs.xi, before[1])
    with pytest.raises(ValueError, match="psi0"):
        obs.reset([1.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="dhat0"):
        obs.reset(0.0, [1.0, 2.0])


def test_public_api_documents_its_arguments() -> None:
    for obj in [dob_error_bound, CBFDisturbanceObserver]:
        doc = inspect.getdoc(obj) or ""
        params = inspect.signature(obj).parameters
        for name in params:
            assert f"{name}:" in doc, f"{obj.__name__} does not document {name}"
