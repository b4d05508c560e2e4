"""How the model shield's ESOs take a state-dependent drift ``L_f^r y`` (``drift=``).

``"known"`` evaluates the drift at the estimate as a known part (its error bounded by the
drift's rate over a period and its Lipschitz bound times the state error); ``"estimated"``
leaves it in the ESO's total disturbance, whose rate then carries the drift's rate over the whole
box. Both must be sound: the error bounds hold on simulated trajectories, step by step, for
either mode. ``None`` keeps the mode with the smaller steady bounds.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from esor_gym.disturbances import paper_segway_disturbances
from esor_gym.model import Barrier, ControlAffineModel, Disturbance
from esor_gym.plants.segway import SegwayModel
from shields.model_shield import ModelShield, ModelShieldError
from shields.wrappers import with_rounding


def _segway_model(**box: float) -> ControlAffineModel:
    return SegwayModel().as_control_affine(disturbance=paper_segway_disturbances().bounds, **box)


def _oscillator(name: str, force: Any) -> ControlAffineModel:
    """``p'' = force(p, v) + F + d`` on ``|p| <= 1``, ``|v| <= 1.5`` (position measured)."""
    return ControlAffineModel(
        name=name,
        states=("p", "v"),
        inputs=("F",),
        f=lambda x: [x[1], force(x[0], x[1])],
        g=lambda x: [[0], [1]],
        outputs=lambda x: [x[0]],
        input_low=(-1.0,),
        input_high=(1.0,),
        state_low=(-1.0, -1.5),
        state_high=(1.0, 1.5),
        disturbances=(Disturbance("d", 1, 0.2, 1.0),),
        barriers=(Barrier("wall", lambda x: 1.0 - x[0], (0.3, 1.0)),),
    )


def _spring(k: float) -> ControlAffineModel:
    """A drift ``-k p`` on the measured position, as stiff as ``k``."""
    return _oscillator("spring", lambda p, v: -k * p)


def _damper(c: float) -> ControlAffineModel:
    """A drift ``-c v`` on the unmeasured velocity, as stiff as ``c``."""
    return _oscillator("damper", lambda p, v: -c * v)


def _shield(model: ControlAffineModel, drift: str | None, **kw: Any) -> ModelShield:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # uncertified: only the ESO bounds are under test
        return ModelShield(
            model,
            dt=0.01,
            drift=drift,
            certify="off",
            max_refinements=0,
            **kw,
        )


def test_the_segways_drift_as_a_known_part_narrows_its_bounds_several_fold() -> None:
    """The Segway's drift (gravity, the pendulum's centripetal terms, friction) varies at up to
    ~100 rad/s^3 over the box: left in the total disturbance, the pitch ESO's steady
    disturbance bound (start at rest, 20 rad/s) is 16.9 rad/s^2 against a declared half range
    of 2. As a known part the ESO estimates the declared disturbance alone: 1.35, and the rates'
    state bounds shrink ~5x. With the automatic bandwidth, which climbs past 20 rad/s where the
    noise does not bound it, each mode keeps a higher rung: 80 rad/s known (1.04), 160 estimated
    (4.07); the known drift still wins."""
    model = _segway_model()
    known = _shield(model, "known", start_at_rest=True, omega_c=20.0)
    estimated = _shield(model, "estimated", start_at_rest=True, omega_c=20.0)
    auto = _shield(model, None, start_at_rest=True, omega_c=20.0)
    assert (known._method.drift_mode, estimated._method.drift_mode) == ("known", "estimated")
    assert auto._method.drift_mode == "known"
    assert auto.certificate.numbers["drift_known"] == 1.0
    np.testing.assert_array_equal(auto.state_error, known.state_error)
    e_known, e_est = known.disturbance_error[-1], estimated.disturbance_error[-1]
    assert 1.0 < e_known[1] < 2.5 and 15.0 < e_est[1] < 22.0  # measured 1.35 and 16.9
    assert np.all(e_known < e_est / 5.0)
    # the position and the pitch are read from the (exact) measurements; the rates shrink
    np.testing.assert_array_equal(known.state_error[:, :2], 0.0)
    assert np.all(known.state_error[-1][2:] < estimated.state_error[-1][2:] / 4.0)
    # the drift's error at the estimate is the known-part error delta, now nonzero on both
    assert np.all(known._method.gain_error > estimated._method.gain_error)
    # the automatic bandwidth: the rung of the ladder with the smallest steady bounds
    climbed = {d: _shield(model, d, start_at_rest=True)._method for d in ("known", "estimated")}
    assert climbed["known"].omegas == [pytest.approx(80.0)] * 2
    assert climbed["estimated"].omegas == [pytest.approx(160.0)] * 2
    assert 0.9 < climbed["known"].disturbance_error[-1][1] < 1.3  # measured 1.04
    assert 3.5 < climbed["estimated"].disturbance_error[-1][1] < 5.0  # measured 4.07
    assert climbed["known"]._spread() < known._method._spread()
    assert climbed["estimated"]._spread() < estimated._method._spread()
    # A start anywhere in the box (not at rest, omega up to 3 rad/s at the start): the start-up
    # transient's largest state error enters the drift's error, and at 20 rad/s the known
    # mode's bounds close wide (pitch bound 17.0 against the estimated 17.6, the rates' wider):
    # None keeps the estimated drift. The automatic bandwidth of the known drift stops at 113
    # rad/s (14.2), and the estimated drift at 160 rad/s is tighter still (4.1): None keeps it.
    known_20 = _shield(model, "known", omega_c=20.0)._method
    estimated_20 = _shield(model, "estimated", omega_c=20.0)._method
    assert known_20._spread() > estimated_20._spread()
    assert _shield(model, None, omega_c=20.0)._method.drift_mode == "estimated"
    moving = _shield(model, "known")._method
    assert moving.omegas == [pytest.approx(113.137, rel=1e-4)] * 2
    chosen = _shield(model, None)._method
    assert chosen.drift_mode == "estimated" and chosen.omegas == [pytest.approx(160.0)] * 2
    assert chosen.disturbance_error[-1][1] < moving.disturbance_error[-1][1] / 3.0


def test_a_stiff_drift_on_an_unmeasured_state_stays_estimated() -> None:
    """A spring ``-k p`` reads the measured position, whose error is the noise: as a known part
    its error is ``k`` times 3 mm, and at k = 100 the known drift wins (v within 0.30 m/s,
    against 0.58 estimated at 57 rad/s). At k = 1e4 that error outweighs the drift's rate, and
    ``None`` keeps the estimated drift. A damper ``-c v`` reads the estimated velocity: its
    error feeds the velocity's bound in turn, and at c = 10 the known mode's fixed point
    diverges: refused by name, and ``None`` falls back to the estimated drift."""
    soft, stiff, very = _spring(1.0), _spring(100.0), _spring(1.0e4)
    assert _shield(soft, None, noise_bound=0.003)._method.drift_mode == "known"
    chosen = _shield(stiff, None, noise_bound=0.003)
    assert chosen._method.drift_mode == "known"
    assert chosen.certificate.numbers["drift_known"] == 1.0
    estimated = _shield(stiff, "estimated", noise_bound=0.003)
    assert chosen.state_error[-1][1] < 0.6 * estimated.state_error[-1][1]  # 0.30 against 0.58
    assert _shield(very, None, noise_bound=0.003)._method.drift_mode == "estimated"
    with pytest.raises(ModelShieldError, match=r"do not close.*drift='estimated'"):
        _shield(_damper(10.0), "known", noise_bound=0.003)
    assert _shield(_damper(10.0), None, noise_bound=0.003)._method.drift_mode == "estimated"
    with pytest.raises(ModelShieldError, match=r"drift must be None .* 'known'"):
        _shield(soft, "exact")


def test_a_model_without_drift_has_no_drift_mode_to_choose() -> None:
    """The point mass's chains have no drift: both settings give the same ESOs, and the
    certificate reports no drift mode."""
    from esor_gym.envs.point_mass import point_mass_model

    model = point_mass_model()
    a, b = _shield(model, "known"), _shield(model, None)
    np.testing.assert_array_equal(a.state_error, b.state_error)
    assert "drift_known" not in b.certificate.numbers


@pytest.mark.parametrize("drift", ["known", "estimated"])
def test_segway_error_bounds_hold_on_trajectories(drift: str) -> None:
    """The Segway env (random turning disturbances of up to 2, 0.1 mm / 0.1 mrad noise) under
    its nominal law, the model shield's ESOs following it as observers (``observe``): at every
    step of 4 episodes the true state and disturbance lie within the step's error bounds of the
    estimates the next ``filter`` would use."""
    env = gym.make(
        "esor_gym/Segway-v0", disturbance="random", noise_std=1.0e-4, max_episode_seconds=8.0
    )
    base = env.unwrapped
    seg, u_max = base.model, float(base.u_max)
    model = _segway_model()
    noise = with_rounding(base.noise_bound, model, env.observation_space)  # float32 obs
    sh = _shield(model, drift, start_at_rest=True, noise_bound=noise)
    assert sh._method.drift_mode == drift
    worst = np.zeros(2)
    for ep in range(4):
        obs, info = env.reset(seed=ep)
        sh.reset(obs)
        k = 0
        while True:
            x, d = info["state"], info["disturbance"][2:]
            assert np.all(np.abs(x) <= model.state_high)  # the box: the bounds' premise
            xhat, dhat = sh.estimate(obs)
            e_x = sh.observer_state_error[min(k, len(sh.observer_state_error) - 1)]
            e_d = sh.disturbance_error[min(k, len(sh.disturbance_error) - 1)]
            assert np.all(np.abs(xhat - x) <= e_x), (ep, k)
            assert np.all(np.abs(dhat - d) <= e_d), (ep, k)
            worst = np.maximum(
                worst, [np.max(np.abs(xhat - x) / e_x), np.max(np.abs(dhat - d) / e_d)]
            )
            a = np.float32(np.clip(seg.nominal_law(x) / u_max, -1.0, 1.0))
            sh.observe(obs, [float(a) * u_max])  # what the env applies for the action
            obs, _, terminated, truncated, info = env.step(np.array([a]))
            k += 1
            if terminated or truncated:
                break
    # the check saw real errors, not a stalled estimate (measured, at the automatic 28 rad/s
    # known and 57 rad/s estimated: the largest errors reach 28 % of the state bound and 35 %
    # of the disturbance bound known, 36 % and 11 % estimated)
    assert np.all(worst > 0.05)


def _linear_pitch_shield(alphas: tuple[float, float], **kw: Any) -> Any:
    """The Segway env (10 ms, random turning disturbance) behind ``SafetyShield.from_model``
    with the two linear pitch HOCBFs at ``alphas`` and the automatic ESO bandwidth."""
    from shields import SafetyShield

    env = gym.make("esor_gym/Segway-v0", disturbance="random")
    model = env.unwrapped.control_affine_model(  # type: ignore[attr-defined]
        barrier="pitch_linear", alphas=alphas, omega_max=3.6
    )
    return SafetyShield.from_model(env, model, start_at_rest=True, max_refinements=6, **kw)


def test_the_segway_with_linear_pitch_barriers_is_certified_in_its_speed_box() -> None:
    """Through the public API at the paper's 10 ms, with the drift a known part of the ESOs,
    the linear pitch HOCBFs at rates (3, 12) are proven at the automatic bandwidth, 80 rad/s
    (other rates, bandwidths and the estimated drift: the test below); at 10 rad/s 49 %
    of the box is unproven. The proof assumes the speed stays in |v| <= 2, which no barrier
    keeps (the certificate names the open faces), and the random turning disturbance breaks
    it under full throttle and under a zero reference alike: holding the pitch against it
    takes acceleration, the speed runs away (measured 21 and 19 m/s), the steps outside are
    flagged (926 of 1,535 and 1,361 of 1,477) and the Segway falls (at 15 and 14 s). A
    certified Segway still needs a barrier that keeps the speed."""
    from shields.certificate import UncertifiedError, UncertifiedWarning

    shielded = _linear_pitch_shield((3.0, 12.0))
    cert = shielded.certificate
    assert cert.certified and cert.numbers["drift_known"] == 1.0
    assert cert.numbers["omega_c[phi]"] == pytest.approx(80.0)
    assert cert.numbers["open_box_faces"] == 4.0
    assert "p >= -10.0, p <= 10.0, v >= -2.0, v <= 2.0 (no barrier" in cert.assumptions[0]
    with pytest.raises(UncertifiedError, match="not proven"):
        _linear_pitch_shield((3.0, 12.0), omega_c=10.0)
    with pytest.warns(UncertifiedWarning, match="left the declared box"):
        for action in (1.0, 0.0):
            shielded.reset(seed=0)
            outside, falls, steps = 0, 0, 0
            v_max = 0.0
            while steps < 2000:
                *_, terminated, truncated, info = shielded.step(np.array([action], np.float32))
                steps += 1
                outside += bool(info["shield"]["outside_box"])
                v_max = max(v_max, abs(float(info["state"][2])))
                if info["h"] < 0.0:
                    falls += 1
                if terminated or truncated:
                    break
            assert v_max > 5.0 and outside > 100  # the speed leaves the box, flagged
            assert falls > 0 and terminated and steps < 2000  # then it falls


@pytest.mark.parametrize(
    "kw", [{"drift": "estimated"}, {"alphas": (3.0, 15.0)}, {"omega_c": 20.0}], ids=str
)
def test_the_segways_linear_pitch_certificate_holds_for_other_settings(kw: dict[str, Any]) -> None:
    """The linear pitch HOCBFs are proven too with the drift estimated (at its 160 rad/s), at
    the rates (3, 15), and at 20 rad/s (3.3 % of the box unproven there before the pitch was
    read from its measurement)."""
    assert _linear_pitch_shield(**{"alphas": (3.0, 12.0), **kw}).certificate.certified


def test_no_bounded_speed_segway_holds_its_pitch_against_every_disturbance_of_the_box() -> None:
    """Why the linear-pitch Segway's speed runs away, from the model alone: at any constant
    speed (``v' = omega' = omega = 0``) the two rows ``f + g u + d = 0`` fix the lean the
    disturbance needs, ``g_omega (f_v + d1) = g_v (f_omega + d2)``, whatever the speed. At the
    declared box's corners ``(2, 2)`` and ``(-2, -2)`` that lean is 0.653 rad, beyond the pitch
    barriers' ``sqrt(pi/10) = 0.560``: against such a persistent disturbance no input holds both
    the pitch and a bounded speed, so no certificate over this box can keep the speed. The
    paper's turning disturbance is bounded in norm, ``|d| <= 2``, where the largest such lean is
    0.508 < 0.560: the model API would need that norm bound (it declares boxes)."""
    import sympy as sp
    from scipy.optimize import brentq

    model = SegwayModel().as_control_affine(
        disturbance=paper_segway_disturbances().bounds, barrier="pitch_linear"
    )
    G = sp.Matrix(model.g_matrix)
    parts = sp.lambdify(model.x, [model.f_exprs[2], model.f_exprs[3], G[2, 0], G[3, 0]], "math")

    def steady_lean(d1: float, d2: float, v: float) -> float:
        def residual(phi: float) -> float:
            f_v, f_w, g_v, g_w = parts(0.0, phi, v, 0.0)
            return float(g_w * (f_v + d1) - g_v * (f_w + d2))

        grid = np.linspace(-1.5, 1.5, 601)
        vals = [residual(p) for p in grid]
        roots = [
            brentq(residual, grid[i], grid[i + 1])
            for i in range(len(grid) - 1)
            if vals[i] * vals[i + 1] < 0.0
        ]
        assert len(roots) == 1  # one lean per disturbance
        return abs(roots[0])

    limit = math.sqrt(math.pi / 10.0)
    for v in (0.0, 2.0, 6.0):
        assert steady_lean(2.0, 2.0, v) == pytest.approx(0.653, abs=1e-3)
        assert steady_lean(-2.0, -2.0, v) == pytest.approx(0.653, abs=1e-3)
        assert steady_lean(2.0, -2.0, v) == pytest.approx(0.300, abs=1e-3)
    assert steady_lean(2.0, 2.0, 0.0) > limit
    on_circle = max(
        steady_lean(2.0 * math.cos(t), 2.0 * math.sin(t), 0.0) for t in np.linspace(0, math.pi, 181)
    )
    assert on_circle == pytest.approx(0.508, abs=2e-3) and on_circle < limit


def test_a_fixed_bandwidth_derives_each_drift_mode_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ladder climbs only where an automatic bandwidth stopped at its cap: with
    ``omega_c`` given, each drift mode is derived once, also when its bounds do not close."""
    from shields.model_methods import ESOMethod

    calls: list[bool] = []
    derive = ESOMethod._derive

    def counting(self: ESOMethod, *args: Any, **kwargs: Any) -> None:
        calls.append(self._drift_known)
        derive(self, *args, **kwargs)

    monkeypatch.setattr(ESOMethod, "_derive", counting)
    damper = _damper(10.0)
    kw: dict[str, Any] = {"omega_c": 20.0, "noise_bound": 0.003}
    with pytest.raises(ModelShieldError, match="do not close"):
        _shield(damper, "known", **kw)  # the known drift's bounds do not close
    assert calls == [True]
    calls.clear()
    assert _shield(damper, None, **kw)._method.drift_mode == "estimated"
    assert calls == [True, False]
    calls.clear()
    model = _segway_model()
    _shield(model, None, start_at_rest=True, noise_bound=1.5e-6)  # automatic: it climbs
    assert len(calls) > 2
