"""The ACC-v0 and Segway-v0 environments: API conformance, physics, accuracy, safety signals."""

from __future__ import annotations

import math
import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import esor_gym
from esor_gym.disturbances import Bound
from esor_gym.envs import ACCEnv, SegwayEnv
from esor_gym.plants import ACCParams, SegwayParams

IDS = ["esor_gym/ACC-v0", "esor_gym/Segway-v0"]
G = 9.81


def _rollout(env: gym.Env, actions: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations and true states along a fixed action sequence."""
    obs, info = env.reset(seed=seed)
    observations, states = [obs], [info["state"]]
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        observations.append(obs)
        states.append(info["state"])
        if terminated or truncated:
            break
    return np.array(observations), np.array(states)


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 1)).astype(np.float32)


# -- API conformance -------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_checkers_pass_without_warnings(env_id: str, render_mode: str | None) -> None:
    kwargs: dict[str, Any] = {"render_mode": render_mode, "disturbance": "random"}
    if env_id.endswith("ACC-v0"):
        kwargs["lead_profile"] = "random"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(gym.make(env_id, **kwargs).unwrapped)
        sb3_check_env(gym.make(env_id, **kwargs).unwrapped)
        # noisy observations still pass: the noise comes from np_random after the seed
        gym_check_env(gym.make(env_id, noise_std=0.01).unwrapped)


@pytest.mark.parametrize("env_id", IDS)
def test_episode_limit_is_a_time(env_id: str) -> None:
    """20 s whatever the period: 400 steps at dt = 0.05 (a step-count limit gave 100 s)."""
    for dt, steps in ((0.05, 400), (0.02, 1000)):
        env = gym.make(env_id, dt=dt)
        assert env.unwrapped.max_episode_steps == steps
        env.reset(seed=0)
        n, truncated = 0, False
        while not truncated:
            *_, terminated, truncated, info = env.step(np.zeros(1, np.float32))
            n += 1
            if terminated:  # the unshielded Segway falls; the limit still holds per episode
                break
        assert terminated or (n == steps and info["t"] == pytest.approx(20.0))
    assert gym.make(env_id, max_episode_seconds=None).unwrapped.max_episode_steps is None
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", dt=0.05)
    assert vec.unwrapped.max_episode_steps == 400
    with pytest.raises(ValueError, match="max_episode_seconds"):
        gym.make(env_id, max_episode_seconds=0.0)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize(
    ("name", "value", "match"),
    [("effort_weight", float("nan"), "finite"), ("termination_penalty", -1.0, ">= 0")],
)
def test_reward_settings_are_checked(env_id: str, name: str, value: float, match: str) -> None:
    with pytest.raises(ValueError, match=f"{name} must be.*{match}|{match}"):
        gym.make(env_id, **{name: value})


@pytest.mark.parametrize("env_id", IDS)
def test_registration_and_time_limit(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec is not None and env.spec.max_episode_steps is None  # the env's own limit
    assert env.unwrapped.max_episode_steps == esor_gym.EPISODE_STEPS == 2000
    assert gym.make("esor_gym:" + env_id).unwrapped.dt == 0.01
    base = env.unwrapped
    _, info = env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        if env_id.endswith("ACC-v0"):
            a = np.array([-0.3], np.float32)  # braking: no collision within 20 s
        else:
            u = base.model.nominal_law(info["state"]) / base.u_max  # type: ignore[attr-defined]
            a = np.array([np.clip(u, -1, 1)], np.float32)
        _, _, terminated, truncated, info = env.step(a)
        steps += 1
        assert not terminated, f"{env_id} terminated at t={info['t']}"
    assert steps == 2000 and info["t"] == pytest.approx(20.0)


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_trajectory(env_id: str) -> None:
    kwargs: dict[str, Any] = {"disturbance": "random", "noise_std": 0.05}
    if env_id.endswith("ACC-v0"):
        kwargs["lead_profile"] = "random"
    actions = _actions(300)
    obs_a, x_a = _rollout(gym.make(env_id, **kwargs), actions, seed=3)
    obs_b, x_b = _rollout(gym.make(env_id, **kwargs), actions, seed=3)
    _, x_c = _rollout(gym.make(env_id, **kwargs), actions, seed=4)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(x_a, x_b)
    assert not np.allclose(x_a[-1], x_c[-1])  # another seed draws other disturbances


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_identically(env_id: str) -> None:
    env = gym.make(env_id, disturbance="random", noise_std=0.02).unwrapped
    env.reset(seed=9)
    for a in _actions(50):
        env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    for a in _actions(100, seed=1):
        o1, r1, _, _, i1 = env.step(a)
        o2, r2, _, _, i2 = clone.step(a)
        assert np.array_equal(o1, o2) and r1 == r2
        assert np.array_equal(i1["state"], i2["state"]) and i1["t"] == i2["t"]


@pytest.mark.parametrize("env_cls", [ACCEnv, SegwayEnv])
def test_info_keys_and_observation_is_outputs_only(env_cls: type) -> None:
    env = env_cls()
    obs, info = env.reset(seed=0)
    keys = {"state", "disturbance", "h", "cost", "t", "u"}
    assert set(info) == keys and info["cost"] == 0.0 and info["u"] == 0.0 and info["t"] == 0.0
    for a in _actions(20):
        obs, _, _, _, info = env.step(a)
    assert set(info) == keys
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape == (2,)
    assert_allclose(obs, env.model.output(info["state"]), rtol=1e-6)  # y only, no noise
    assert info["h"] == pytest.approx(env.true_model.h(info["state"]), rel=1e-12)
    assert info["u"] == pytest.approx(float(a[0]) * env.u_max)
    assert info["state"] is not env.step(a)[4]["state"]


def test_acc_lead_speed_measured() -> None:
    env = ACCEnv(lead_speed_measured=True, lead_profile="stop_and_go")
    assert env.observation_space.shape == (3,) and env.obs_names == ("v_f", "D", "v_l")
    env.reset(seed=0)
    for _ in range(600):
        obs, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert obs[2] == pytest.approx(info["disturbance"][1], rel=1e-6)
    assert obs[2] == pytest.approx(env.lead_family.value(6.0), rel=1e-6)  # type: ignore[attr-defined]


def test_measurement_noise_statistics() -> None:
    env = SegwayEnv(noise_std=(0.02, 0.005), disturbance="none")
    env.reset(seed=1)
    errors = []
    for _ in range(2000):
        obs, _, _, _, info = env.step(np.zeros(1, np.float32))
        errors.append(obs - info["state"][:2])
    std = np.std(errors, axis=0)
    assert_allclose(std, [0.02, 0.005], rtol=0.08)
    assert np.all(np.abs(np.mean(errors, axis=0)) < 3 * std / math.sqrt(2000))


# -- disturbances and bounds -----------------------------------------------------------------------
def test_acc_disturbance_bounds_and_info() -> None:
    env = ACCEnv()
    w = 2 * math.pi / 10
    assert env.disturbance_bounds == {
        "d0": Bound(0.2 * G, 0.2 * G * w, rate2=0.2 * G * w * w),
        "v_l": Bound(13.89, 0.0, low=13.89, high=13.89, rate2=0.0),
    }
    env.reset(seed=0)
    for _ in range(250):
        _, _, _, _, info = env.step(np.zeros(1, np.float32))
    assert_allclose(info["disturbance"], [0.2 * G * math.sin(2 * math.pi * 2.5 / 10), 13.89])
    random_env = ACCEnv(disturbance="random", lead_profile="random")
    # Speeds in [0, 20] m/s, accelerations up to 4 m/s^2, ramp curvature 2 * 4^2 / (10 * 0.5).
    assert random_env.disturbance_bounds["v_l"] == Bound(20.0, 4.0, low=0.0, high=20.0, rate2=6.4)
    assert ACCEnv(disturbance="none").disturbance_bounds["d0"] == Bound(0.0, 0.0, 0.0, 0.0, 0.0)


def test_segway_disturbance_bounds_hold_along_random_episodes() -> None:
    env = SegwayEnv(disturbance="random")
    bounds = env.disturbance_bounds
    expected = Bound(2.0, 0.4 * math.pi, rate2=2.0 * (0.2 * math.pi) ** 2)
    assert bounds == {"d1": expected, "d2": expected}
    for seed in range(5):
        env.reset(seed=seed)
        ds = [env.step(np.zeros(1, np.float32))[4]["disturbance"] for _ in range(500)]
        ds = np.array(ds)
        assert np.all(ds[:, :2] == 0.0)
        assert np.abs(ds[:, 2]).max() <= bounds["d1"].magnitude
        assert np.abs(np.diff(ds[:, 3])).max() / env.dt <= bounds["d2"].rate


# -- physics ---------------------------------------------------------------------------------------
def test_acc_drag_compensation_gives_constant_speed() -> None:
    """u = F_r(v0) with no d0: v stays v0 and D(t) = D0 + (v_l - v0) t (closed form)."""
    p = ACCParams()
    a = 2.0**-5  # exactly representable in float32, so the applied force is exactly F_r(v0)
    target = a * p.u_max
    v0 = (-p.f1 + math.sqrt(p.f1**2 - 4 * p.f2 * (p.f0 - target))) / (2 * p.f2)
    assert 16.0 < v0 < 17.0
    env = ACCEnv(disturbance="none", initial_state=(v0, 80.0))
    assert env.model.drag(v0) == pytest.approx(target, rel=1e-14)
    env.reset(seed=0)
    states, times = [], []
    for _ in range(2000):
        _, _, terminated, _, info = env.step(np.array([a], np.float32))
        assert not terminated
        states.append(info["state"])
        times.append(info["t"])
    x, t = np.array(states), np.array(times)
    assert_allclose(x[:, 0], v0, rtol=1e-12)
    assert_allclose(x[:, 1], 80.0 + (13.89 - v0) * t, rtol=1e-10)


def _acc_reference(env: ACCEnv, x0: np.ndarray, inputs: list[float]) -> np.ndarray:
    model, d0, vl = env.true_model, env._d0, env._vl
    x, out = x0, [x0]
    for k, u in enumerate(inputs):
        t0 = k * env.dt
        sol = solve_ivp(
            lambda t, x, u=u: model.dynamics(x, u, [d0.value(t), vl.value(t)]),
            (t0, t0 + env.dt), x, method="DOP853", rtol=1e-10, atol=1e-12,
        )  # fmt: skip
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def test_acc_rk4_matches_solve_ivp_over_an_episode() -> None:
    """Default episode with a bounded input sequence (partly saturated), stop-and-go lead."""
    env = ACCEnv(lead_profile="stop_and_go")
    _, info = env.reset(seed=0)
    states, inputs = [info["state"]], []
    for k in range(2000):
        a = np.array([1.1 * math.sin(2 * math.pi * k / 700) - 0.2], np.float32)
        _, _, _, _, info = env.step(a)
        states.append(info["state"])
        inputs.append(info["u"])  # the applied (clipped) force
    ref = _acc_reference(env, states[0], inputs)
    err = np.abs(np.array(states) - ref).max(axis=0) / np.abs(ref).max(axis=0)
    assert np.all(err < 1e-6), err


def test_segway_rk4_matches_solve_ivp_over_an_episode() -> None:
    """Nominal law held per step (a stable closed loop; the open loop is unstable, so replaying
    a recorded input sequence would amplify any difference by e^(4.2 * 20))."""
    env = SegwayEnv()
    model = env.true_model
    d1, d2 = env.disturbance_pair.sample(np.random.default_rng(0))  # the paper signals are fixed

    def policy(x: np.ndarray) -> np.ndarray:
        return np.array([np.clip(model.nominal_law(x) / env.u_max, -1, 1)], np.float32)

    _, info = env.reset(seed=0)
    states = [info["state"]]
    for _ in range(2000):
        _, _, _, _, info = env.step(policy(info["state"]))
        states.append(info["state"])
    x, ref = states[0], [states[0]]
    for k in range(2000):
        u, t0 = float(policy(x)[0]) * env.u_max, k * env.dt
        sol = solve_ivp(
            lambda t, x, u=u: model.dynamics(x, u, [0, 0, d1.value(t), d2.value(t)]),  # type: ignore[attr-defined]
            (t0, t0 + env.dt), x, method="DOP853", rtol=1e-10, atol=1e-12,
        )  # fmt: skip
        x = sol.y[:, -1]
        ref.append(x)
    ref_arr = np.array(ref)
    err = np.abs(np.array(states) - ref_arr).max(axis=0) / np.abs(ref_arr).max(axis=0)
    assert np.all(err < 1e-6), err


def test_substeps_adapt_to_dt() -> None:
    assert (ACCEnv().n_substeps, ACCEnv().substep) == (1, 0.01)
    assert SegwayEnv().n_substeps == 2
    env = SegwayEnv(dt=0.05)
    assert env.n_substeps == 10 and env.substep == pytest.approx(0.005)
    fine = SegwayEnv(dt=1e-4)
    assert fine.n_substeps == 1 and fine.metadata["render_fps"] == 10000
    fine.reset(seed=0)
    for _ in range(100):
        _, _, _, _, info = fine.step(np.zeros(1, np.float32))
    assert info["t"] == pytest.approx(0.01)
    # the same 10 ms with dt = 1e-4 and with dt = 1e-2 agree (input held constant)
    coarse = SegwayEnv()
    coarse.reset(seed=0)
    assert_allclose(
        coarse.step(np.zeros(1, np.float32))[4]["state"], info["state"], rtol=1e-8, atol=1e-10
    )


def test_model_mismatch() -> None:
    heavy = ACCParams(m=1.1 * 1650)
    env = ACCEnv(params=heavy, disturbance="none")
    assert env.true_model.params.m == pytest.approx(1815.0) and env.model.params.m == 1650.0
    assert env.u_max == ACCParams().u_max  # the actuator bound is the designer's (nominal)
    env.reset(seed=0)
    nominal = ACCEnv(disturbance="none")
    nominal.reset(seed=0)
    a = np.array([0.5], np.float32)
    for _ in range(100):
        x_true = env.step(a)[4]["state"]
        x_nom = nominal.step(a)[4]["state"]
    # one second of 0.5 u_max: the heavier car accelerates 1/1.1 as much (drag changes little)
    dv_true, dv_nom = x_true[0] - 20.0, x_nom[0] - 20.0
    assert dv_true / dv_nom == pytest.approx(1 / 1.1, rel=0.02)
    seg = SegwayEnv(params=SegwayParams(m=44.798 * 1.2))
    assert seg.true_model.params.m != seg.model.params.m


# -- safety signals --------------------------------------------------------------------------------
def test_unshielded_segway_nominal_law_violates_h() -> None:
    env = gym.make("esor_gym/Segway-v0")
    model = env.unwrapped.model  # type: ignore[attr-defined]
    u_max = env.unwrapped.u_max  # type: ignore[attr-defined]
    _, info = env.reset(seed=0)
    costs, hs = [], []
    for _ in range(2000):
        a = np.array([np.clip(model.nominal_law(info["state"]) / u_max, -1, 1)], np.float32)
        _, _, terminated, truncated, info = env.step(a)
        costs.append(info["cost"])
        hs.append(info["h"])
        assert not terminated  # it leaves the safe set but does not fall
    costs_arr, hs_arr = np.array(costs), np.array(hs)
    assert costs_arr.sum() > 0 and truncated
    assert np.array_equal(costs_arr == 1.0, hs_arr < 0.0)
    assert hs_arr.min() < -0.2  # |phi| reaches about 0.8 rad, far beyond sqrt(pi/10) = 0.56


def test_acc_full_throttle_violates_then_collides() -> None:
    env = gym.make("esor_gym/ACC-v0")
    _, info = env.reset(seed=0)
    first_cost_t = None
    for _ in range(2000):
        _, reward, terminated, _, info = env.step(np.ones(1, np.float32))
        if info["cost"] == 1.0 and first_cost_t is None:
            first_cost_t = info["t"]
            assert info["h"] < 0.0
        if terminated:
            break
    assert terminated and info["state"][1] <= 0.0
    assert first_cost_t is not None and first_cost_t < info["t"]
    assert reward < -2000.0  # collision penalty
    # closed-form check of the time of violation: h(0) = 64 m and dh/dt < -6 m/s, so < 11 s
    assert 2.0 < first_cost_t < 11.0


# -- configuration errors and bad actions ----------------------------------------------------------
@pytest.mark.parametrize("env_cls", [ACCEnv, SegwayEnv])
@pytest.mark.parametrize(
    "bad", [np.array([np.nan], np.float32), np.array([np.inf]), np.zeros(2), np.zeros((1, 1)), "x"]
)
def test_bad_action_raises_and_leaves_state(env_cls: type, bad: Any) -> None:
    env = env_cls()
    env.reset(seed=0)
    env.step(np.array([0.3], np.float32))
    before = (env._x, env.t, env._u)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)
    assert (env._x, env.t, env._u) == before


def test_out_of_range_action_is_clipped() -> None:
    env = ACCEnv()
    env.reset(seed=0)
    assert env.step(np.array([3.0], np.float32))[4]["u"] == env.u_max


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"mass": 2.0}, TypeError, "mass"),
        ({"dt": 0.0}, ValueError, "dt"),
        ({"dt": -0.01}, ValueError, "dt"),
        ({"dt": 1e-5}, ValueError, "1e-04|0.0001"),
        ({"max_substep": 0.0}, ValueError, "max_substep"),
        ({"lead_profile": "zigzag"}, ValueError, "constant.*random.*stop_and_go"),
        ({"disturbance": "storm"}, ValueError, "none.*paper.*random"),
        ({"disturbance": 3}, TypeError, "disturbance"),
        ({"params": SegwayParams()}, TypeError, "ACCParams"),
        ({"noise_std": -1.0}, ValueError, "noise_std"),
        ({"noise_std": [0.1, 0.1, 0.1]}, ValueError, "noise_std"),
        ({"initial_state": (1.0,)}, ValueError, "initial_state"),
        ({"render_mode": "human"}, ValueError, "rgb_array"),
        ({"lead_speed_measured": 1}, TypeError, "lead_speed_measured"),
    ],
)
def test_acc_configuration_errors(kwargs: dict[str, Any], exc: type, match: str) -> None:
    with pytest.raises(exc, match=match):
        ACCEnv(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"lead_profile": "constant"}, TypeError, "lead_profile"),
        ({"disturbance": "storm"}, ValueError, "none.*paper.*random"),
        ({"params": ACCParams()}, TypeError, "SegwayParams"),
        ({"initial_state": (0.0, float("nan"), 0.0, 0.0)}, ValueError, "initial_state"),
    ],
)
def test_segway_configuration_errors(kwargs: dict[str, Any], exc: type, match: str) -> None:
    with pytest.raises(exc, match=match):
        SegwayEnv(**kwargs)


def test_negative_mass_raises_through_make() -> None:
    with pytest.raises(ValueError, match="m must be > 0"):
        gym.make("esor_gym/ACC-v0", params=ACCParams(m=-1650.0))


def test_reset_options() -> None:
    env = SegwayEnv()
    obs, info = env.reset(seed=0, options={"initial_state": (0.5, 0.1, 0.0, 0.0)})
    assert_allclose(obs, [0.5, 0.1]) and info["h"] == pytest.approx(math.pi / 10 - 0.01)
    obs, _ = env.reset(seed=0)
    assert_allclose(obs, [0.0, 0.0])  # the override lasts one episode
    with pytest.raises(ValueError, match="reset options"):
        env.reset(options={"initial_states": (0, 0, 0, 0)})


# -- rendering -------------------------------------------------------------------------------------
@pytest.mark.parametrize(("env_id", "shape"), [(IDS[0], (160, 600, 3)), (IDS[1], (300, 600, 3))])
def test_render_frames(env_id: str, shape: tuple[int, int, int]) -> None:
    env = gym.wrappers.RenderCollection(gym.make(env_id, render_mode="rgb_array"))
    env.reset(seed=0)
    for _ in range(150):
        env.step(np.ones(1, np.float32))
    frames = env.render()
    assert len(frames) == 151
    for frame in (frames[0], frames[-1]):
        assert frame.dtype == np.uint8 and frame.shape == shape
    assert not np.array_equal(frames[0], frames[-1])  # the scene moved
    assert len(np.unique(frames[-1].reshape(-1, 3), axis=0)) >= 4  # more than a blank frame
    assert gym.make(env_id).unwrapped.render() is None


def test_record_video_accepts_frames(tmp_path: Any) -> None:
    pytest.importorskip("moviepy")
    env = gym.wrappers.RecordVideo(
        gym.make(IDS[1], render_mode="rgb_array"), str(tmp_path), episode_trigger=lambda e: True
    )
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.zeros(1, np.float32))
    env.close()
    assert list(tmp_path.glob("*.mp4"))
