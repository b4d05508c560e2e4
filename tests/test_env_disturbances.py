"""Disturbance signals and families: paper values, and bounds that hold for every draw."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from numpy.testing import assert_allclose

from esor_gym import disturbances as dist
from esor_gym.disturbances import Bound, DisturbanceFamily, Sinusoid, StopAndGo

G = 9.81
#: Dense grid over two default episodes [s].
T_GRID = np.linspace(0.0, 40.0, 4001)


def _values(signal: dist.Disturbance, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.array([signal.value(float(s)) for s in t]),
        np.array([signal.derivative(float(s)) for s in t]),
    )


def test_paper_signals() -> None:
    d0 = dist.paper_acc_disturbance()
    assert d0.value(2.5) == pytest.approx(0.2 * G)
    assert d0.value(7.5) == pytest.approx(-0.2 * G)
    assert d0.derivative(0.0) == pytest.approx(0.2 * G * 2 * math.pi / 10)
    w = 2 * math.pi / 10
    assert d0.bound == Bound(0.2 * G, 0.2 * G * w, rate2=0.2 * G * w * w)
    d1, d2 = dist.paper_segway_disturbances().sample(np.random.default_rng(0))
    t = np.array([0.0, 1.3, 4.0, 11.7])
    assert_allclose(_values(d1, t)[0], 2 * np.sin(2 * np.pi * t / 10), atol=1e-14)
    assert_allclose(_values(d2, t)[0], 2 * np.cos(2 * np.pi * t / 10), atol=1e-14)
    assert d1.bound == d2.bound == Bound(2.0, 2.0 * w, rate2=2.0 * w * w)
    lead = dist.constant_lead_speed()
    assert lead.value(3.0) == 13.89 and lead.bound == Bound(13.89, 0.0, 13.89, 13.89, 0.0)
    # The paper's stop-and-go lead: [0, 13.89] m/s, 2 m/s^2, curvature 2 * 2^2 / 13.89.
    assert dist.stop_and_go_lead_speed().bound == Bound(13.89, 2.0, 0.0, 13.89, 8.0 / 13.89)


FAMILIES = {
    "acc_random": dist.random_acc_disturbance(),
    "segway_random_d1": dist.RandomSinusoid(amplitude=(0.0, 2.0), period=(10.0, 30.0)),
    "lead_random": dist.random_lead_speed(),
    "lead_stop_and_go": dist.stop_and_go_lead_speed(),
    "paper_d0": dist.paper_acc_disturbance(),
}


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_family_bounds_hold_for_every_draw(name: str) -> None:
    family: DisturbanceFamily = FAMILIES[name]
    bound = family.bound
    b_f, l_f, r2 = bound.magnitude, bound.rate, bound.rate2
    assert math.isfinite(r2)  # every named family declares its curvature
    tol = 1 + 1e-12
    peak_value = peak_rate = peak_curv = 0.0
    lowest, highest = np.inf, -np.inf
    for seed in range(60):
        signal = family.sample(np.random.default_rng(seed))
        value, rate = _values(signal, T_GRID)
        # the bound on a derivative also bounds every finite-difference slope of its integral
        slope = np.diff(value) / np.diff(T_GRID)
        curv = np.diff(rate) / np.diff(T_GRID)
        assert np.all(np.abs(value) <= b_f * tol)
        assert np.all(value >= bound.low - 1e-12 * b_f) and np.all(value <= bound.high * tol)
        assert np.all(np.abs(rate) <= l_f * tol)
        assert np.all(np.abs(slope) <= l_f * tol)
        assert np.all(np.abs(curv) <= r2 * tol + 1e-12)
        peak_value, peak_rate = max(peak_value, np.abs(value).max()), max(peak_rate, rate.max())
        peak_curv = max(peak_curv, np.abs(curv).max())
        lowest, highest = min(lowest, value.min()), max(highest, value.max())
    # and the bounds are not vacuous: draws come close to them
    assert peak_value >= 0.8 * b_f
    assert peak_rate >= 0.6 * l_f
    assert peak_curv >= 0.3 * r2
    assert lowest <= bound.low + 0.2 * (bound.high - bound.low + 1e-9)
    assert highest >= bound.high - 0.2 * (bound.high - bound.low + 1e-9)


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_derivative_is_the_derivative_of_value(name: str) -> None:
    signal = FAMILIES[name].sample(np.random.default_rng(11))
    t = np.linspace(0.013, 39.0, 997)
    eps = 1e-6
    fd = [(signal.value(s + eps) - signal.value(s - eps)) / (2 * eps) for s in t]
    assert_allclose(_values(signal, t)[1], fd, atol=1e-6)


def test_random_families_keep_the_paper_bounds() -> None:
    """The random scenarios are bounded by the paper's constants, so paper shields stay valid."""
    assert dist.random_acc_disturbance().bound == dist.paper_acc_disturbance().bound
    rand, paper = dist.random_segway_disturbances(), dist.paper_segway_disturbances()
    assert rand.bounds == paper.bounds
    assert rand.norm_bound == paper.norm_bound == 2.0
    assert dist.random_lead_speed().rate_bound == dist.LEAD_ACCEL_LIMIT == 4.0


@pytest.mark.parametrize(
    "pair",
    [dist.random_segway_disturbances(), dist.paper_segway_disturbances()],
    ids=["random", "paper"],
)
def test_segway_pairs_obey_their_channel_and_norm_bounds(pair: dist.DisturbancePair) -> None:
    """Every draw stays within each channel's Bound and within ||(d1, d2)|| <= norm_bound."""
    b1, b2 = pair.bounds
    peak_norm = 0.0
    for seed in range(40):
        s1, s2 = pair.sample(np.random.default_rng(seed))
        (v1, r1), (v2, r2) = _values(s1, T_GRID), _values(s2, T_GRID)
        for v, r, b in ((v1, r1, b1), (v2, r2, b2)):
            assert np.all(np.abs(v) <= b.magnitude * (1 + 1e-12))
            assert np.all(np.abs(r) <= b.rate * (1 + 1e-12))
            assert np.all(np.abs(np.diff(r) / np.diff(T_GRID)) <= b.rate2 * (1 + 1e-9))
        norm = np.hypot(v1, v2)
        assert np.all(norm <= pair.norm_bound * (1 + 1e-12))
        peak_norm = max(peak_norm, norm.max())
    assert peak_norm >= 0.9 * pair.norm_bound
    # Independent channels may peak together: their norm bound is the hypotenuse.
    ind = dist.IndependentPair(dist.Sinusoid(2.0, 10.0), dist.Sinusoid(1.0, 10.0))
    assert ind.norm_bound == pytest.approx(math.sqrt(5.0))


def test_stop_and_go_profile() -> None:
    lead = dist.stop_and_go_lead_speed()
    value, rate = _values(lead, T_GRID)
    assert value.min() == pytest.approx(0.0, abs=1e-12)
    assert value.min() >= 0.0 and value.max() == pytest.approx(13.89)
    assert np.abs(rate).max() <= 4.0
    assert np.abs(rate).max() == pytest.approx(2.0, rel=1e-4)  # the peak is the stated accel
    assert lead.value(0.0) == 13.89 and lead.value(lead.period) == pytest.approx(13.89)
    # The lead stops for t_stop seconds each period.
    one_period = np.linspace(0.0, lead.period, 20001)
    stopped = np.array([lead.value(float(s)) < 1e-9 for s in one_period])
    assert lead.period == pytest.approx(3.0 + 2.0 + 2 * math.pi * 13.89 / (2 * 2.0))
    assert np.mean(stopped) == pytest.approx(2.0 / lead.period, abs=1e-3)


def test_random_stop_and_go_speeds_nonnegative() -> None:
    fam = dist.random_lead_speed()
    for seed in range(40):
        value, rate = _values(fam.sample(np.random.default_rng(seed)), T_GRID)
        assert value.min() >= 0.0
        assert np.abs(rate).max() <= 4.0


def test_sampling_is_reproducible_and_varies() -> None:
    fam = dist.random_acc_disturbance()
    a = fam.sample(np.random.default_rng(5))
    b = fam.sample(np.random.default_rng(5))
    c = fam.sample(np.random.default_rng(6))
    assert a.value(3.3) == b.value(3.3) != c.value(3.3)


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: dist.Sinusoid(1.0, 0.0), "period"),
        (lambda: StopAndGo(v_high=5.0, v_low=8.0), "v_low <= v_high"),
        (lambda: StopAndGo(accel=-1.0), "accel"),
        (lambda: dist.RandomSinusoid(amplitude=(2.0, 1.0), period=(1, 2)), "low <= high"),
        (lambda: dist.RandomSinusoid(amplitude=(-1.0, 1.0), period=(1, 2)), "amplitude"),
        (lambda: dist.RandomStopAndGo(v_low_fraction=(0.0, 1.5)), "v_low_fraction"),
        (lambda: Bound(-1.0, 0.0), "magnitude"),
    ],
)
def test_invalid_configuration_raises(build, match: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=match):
        build()


def test_sinusoid_is_one_formula_on_floats_and_columns() -> None:
    """The single envs' ``value`` and the vector envs' columns run the one formula,
    :meth:`Sinusoid.value`, with math.sin on floats and numpy.sin on columns: the columns equal
    the formula written out with numpy, bit for bit, and the floats the formula with math
    (the two sines may differ in the last bit, nothing else)."""
    s = Sinusoid(0.7, 3.3, phase=0.4, offset=-0.2)
    form, params = s.columns()
    offset, amplitude, omega, phase = params
    t = np.linspace(0.0, 40.0, 1001)
    cols = form(t, *(np.full_like(t, p) for p in params), out=np.empty_like(t))
    np.testing.assert_array_equal(cols, offset + amplitude * np.sin(omega * t + phase))
    floats = [s.value(float(v)) for v in t]
    assert floats == [offset + amplitude * math.sin(omega * float(v) + phase) for v in t]
    np.testing.assert_allclose(cols, floats, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "profile",
    [
        {},
        {"v_low": 3.0, "accel": 4.0, "t_offset": 123.4},
        {"t_cruise": 0.0, "t_stop": 0.0},
        {"v_low": 14.0, "v_high": 14.0},  # flat: no ramp segment
    ],
)
def test_stop_and_go_is_one_formula_on_floats_and_columns(profile: dict) -> None:
    """:meth:`StopAndGo.value` runs on floats (single envs) and on columns (vector envs,
    ``columns()``): both equal the profile written out segment by segment, on a fine grid and
    at every segment boundary, and the flat parts (cruise, standstill) exactly."""
    s = dist.StopAndGo(**profile)
    dv = s.v_high - s.v_low
    t_ramp = math.pi * dv / (2.0 * s.accel)
    t1, t2 = s.t_cruise, s.t_cruise + t_ramp
    t3 = t2 + s.t_stop

    def written_out(t: float) -> tuple[float, bool]:
        x = (t + s.t_offset) % s.period
        if x < t1:
            return s.v_high, True
        if x < t2:
            return s.v_high - 0.5 * dv * (1.0 - math.cos(math.pi * (x - t1) / t_ramp)), False
        if x < t3:
            return s.v_low, True
        return s.v_low + 0.5 * dv * (1.0 - math.cos(math.pi * (x - t3) / t_ramp)), False

    edges = [e - s.t_offset + k * s.period for k in range(3) for e in (0.0, t1, t2, t3)]
    t = np.sort(np.concatenate([np.linspace(0.0, 3.0 * s.period, 3001), np.array(edges)]))
    t = t[t >= 0.0]
    form, params = s.columns()
    cols = form(t, *(np.full_like(t, p) for p in params), out=np.empty_like(t))
    ref = [written_out(float(v)) for v in t]
    want = np.array([v for v, _ in ref])
    flat = np.array([f for _, f in ref])
    floats = np.array([s.value(float(v)) for v in t])
    assert flat.any() == (s.t_cruise > 0.0 or s.t_stop > 0.0)
    assert flat.all() == (dv == 0.0)
    np.testing.assert_array_equal(floats[flat], want[flat])
    np.testing.assert_array_equal(cols[flat], want[flat])
    np.testing.assert_allclose(floats, want, rtol=0, atol=1e-13)
    np.testing.assert_allclose(cols, want, rtol=0, atol=1e-13)
    assert ((floats >= s.v_low - 1e-12) & (floats <= s.v_high + 1e-12)).all()


@pytest.mark.parametrize(
    ("env_id", "kwargs", "per_substep"),
    [
        ("esor_gym/Segway-v0", {}, 4),
        ("esor_gym/ACC-v0", {"lead_speed_measured": True}, 4),
        ("esor_gym/PointMass-v0", {}, 4),
    ],
)
def test_each_period_samples_the_disturbance_only_where_rk4_needs_it(
    env_id: str, kwargs: dict, per_substep: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two channels, sampled at the middle and the end of every RK4 sub-step, and once at the
    period's time t = k dt (``disturbance_now``), which the info, an observed lead speed and the
    next period's first RK4 stage share: 4 samples per sub-step and 2 per period."""
    calls = [0]
    for cls in (dist.Sinusoid, dist.StopAndGo, dist.ConstantSignal):
        orig = cls.value

        def counted(self: Any, t: float, orig: Any = orig) -> float:
            calls[0] += 1
            return orig(self, t)

        monkeypatch.setattr(cls, "value", counted)
    env = gym.make(env_id, **kwargs).unwrapped
    env.reset(seed=0)
    calls[0] = 0
    for _ in range(50):
        *_, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert calls[0] == 50 * (per_substep * env.n_substeps + 2)
    monkeypatch.undo()
    expected = env._signal(env.t)
    np.testing.assert_array_equal(info["disturbance"][-2:], expected)
