"""Natively vectorised environments: same trajectories as the single envs, seeding, autoreset,
errors, and SB3 training through the adapter."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import esor_gym
from esor_gym.disturbances import Disturbance, Sinusoid
from esor_gym.vector import ACCVectorEnv, SegwayVectorEnv, SignalBank

ACC = "esor_gym/ACC-v0"
SEGWAY = "esor_gym/Segway-v0"
RTOL = 1e-9

#: (env id, kwargs): random families, stop-and-go lead, measured lead; the ACC starts close so
#: that full throttle collides (termination) as well as hitting the time limit (truncation).
SCENARIOS = [
    (ACC, {"disturbance": "random", "lead_profile": "random", "initial_state": (20.0, 40.0)}),
    (ACC, {"lead_profile": "stop_and_go", "lead_speed_measured": True}),
    (SEGWAY, {"disturbance": "random"}),
    (SEGWAY, {}),
]


def make_vec(env_id: str, n: int, **kwargs: Any) -> gym.vector.VectorEnv:
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)


def actions_for(n_steps: int, n: int, seed: int = 1) -> np.ndarray:
    """Random actions; sub-env 0 at full throttle so that the ACC collides."""
    acts = np.random.default_rng(seed).uniform(-1, 1, (n_steps, n, 1)).astype(np.float32)
    acts[:, 0] = 1.0
    return acts


def close(a: Any, b: Any) -> bool:
    return bool(np.allclose(a, b, rtol=RTOL, atol=1e-12))


@pytest.mark.parametrize(("env_id", "kwargs"), SCENARIOS)
def test_vector_env_reproduces_single_envs_across_autoresets(
    env_id: str, kwargs: dict[str, Any]
) -> None:
    n, n_steps, limit, seed = 3, 650, 250, 11
    acts = actions_for(n_steps, n)
    venv = make_vec(env_id, n, max_episode_steps=limit, **kwargs)
    obs_v, info_v = venv.reset(seed=seed)
    steps = []
    for k in range(n_steps):
        steps.append(venv.step(acts[k]))
    n_done = 0
    for i in range(n):
        env = gym.make(env_id, max_episode_steps=limit, **kwargs)
        obs, info = env.reset(seed=seed + i)  # sub-env i with seed s is gym.make + reset(s + i)
        assert np.allclose(obs, obs_v[i], rtol=1e-6, atol=1e-6)
        assert close(info["state"], info_v["state"][i])
        for k in range(n_steps):
            obs, reward, terminated, truncated, info = env.step(acts[k, i])
            o_v, r_v, te_v, tr_v, inf_v = steps[k]
            assert (terminated, truncated) == (bool(te_v[i]), bool(tr_v[i])), (k, i)
            assert close(reward, r_v[i]), (k, i, reward, r_v[i])
            if terminated or truncated:
                n_done += 1
                assert inf_v["_final_obs"][i]
                assert np.allclose(obs, inf_v["final_obs"][i], rtol=1e-6, atol=1e-6)
                fin = inf_v["final_info"]
                assert fin["_state"][i]
                for key in ("state", "disturbance", "h", "cost", "t", "u"):
                    assert close(info[key], fin[key][i]), (key, k, i)
                obs, info = env.reset()  # SAME_STEP: the vector row is already the new episode
            for key in ("state", "disturbance", "h", "cost", "t", "u"):
                assert close(info[key], inf_v[key][i]), (key, k, i, info[key], inf_v[key][i])
            assert np.allclose(obs, o_v[i], rtol=1e-6, atol=1e-6), (k, i)
    assert n_done >= n * (n_steps // limit)  # every sub-env went through autoresets


def test_make_vec_builds_the_native_classes_with_same_step_autoreset() -> None:
    acc, seg = make_vec(ACC, 4), make_vec(SEGWAY, 2)
    assert isinstance(acc.unwrapped, ACCVectorEnv)
    assert isinstance(seg.unwrapped, SegwayVectorEnv)
    assert acc.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP
    assert acc.observation_space.shape == (4, 2) and acc.action_space.shape == (4, 1)
    assert acc.unwrapped.max_episode_steps == esor_gym.EPISODE_STEPS  # from the registration
    obs, info = seg.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (2, 2)
    assert info["state"].shape == (2, 4) and info["disturbance"].shape == (2, 4)
    for key in ("h", "cost", "t", "u"):
        assert info[key].shape == (2,) and info["_" + key].all()


def test_seeding_is_reproducible_and_distinct_per_sub_env() -> None:
    venv = make_vec(ACC, 3, disturbance="random")
    _, a = venv.reset(seed=4)
    _, b = venv.reset(seed=[4, 5, 6])  # the int seed s means [s, s + 1, s + 2]
    assert close(a["disturbance"], b["disturbance"])
    _, single = gym.make(ACC, disturbance="random").reset(seed=6)
    assert close(single["disturbance"], a["disturbance"][2])
    assert not np.allclose(a["disturbance"][0], a["disturbance"][1])  # one stream per sub-env
    _, c = venv.reset(seed=None)  # fresh entropy
    assert not np.allclose(c["disturbance"], a["disturbance"])


def test_partial_reset_and_initial_state_option() -> None:
    venv = make_vec(ACC, 3)
    venv.reset(seed=0)
    for _ in range(5):
        venv.step(np.ones((3, 1), dtype=np.float32))
    mask = np.array([False, True, False])
    obs, info = venv.reset(options={"reset_mask": mask, "initial_state": (15.0, 80.0)})
    np.testing.assert_array_equal(info["t"], [0.05, 0.0, 0.05])
    np.testing.assert_allclose(obs[1], [15.0, 80.0])
    assert obs[0, 0] > 20.0  # untouched sub-env keeps its state


def test_bad_actions_raise_and_leave_the_state_unchanged() -> None:
    venv = make_vec(SEGWAY, 2)
    with pytest.raises(gym.error.ResetNeeded):
        venv.step(np.zeros((2, 1)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite"):
        venv.step(np.array([[0.0], [np.nan]]))
    *_, info2 = venv.step(np.zeros((2, 1)))
    np.testing.assert_array_equal(info2["t"], [0.01, 0.01])
    with pytest.raises(TypeError):
        make_vec(ACC, 2, no_such_argument=1)
    with pytest.raises(ValueError, match="reset options"):
        venv.reset(options={"bogus": 1})


def test_signal_bank_matches_value_for_every_kind() -> None:
    class Ramp(Disturbance):  # a user-defined signal: evaluated through its own value()
        magnitude_bound = 1.0
        rate_bound = 1.0

        def value(self, t: float) -> float:
            return 0.1 * t

        def derivative(self, t: float) -> float:
            return 0.1

    rng = np.random.default_rng(3)
    signals = [
        Sinusoid(1.5, 7.0, 0.3, 0.2),
        esor_gym.disturbances.random_lead_speed().sample(rng),
        esor_gym.disturbances.StopAndGo(v_low=5.0, v_high=5.0),  # flat: zero-length ramps
        esor_gym.disturbances.constant_lead_speed(),
        Ramp(),
    ]
    bank = SignalBank(len(signals))
    for i, s in enumerate(signals):
        bank.set(i, s)
    out = np.empty(len(signals))

    def check() -> None:
        for t in np.linspace(0.0, 60.0, 301):
            vals = bank.value(np.full(len(signals), t), out)
            expected = [s.value(float(t)) for s in signals]
            np.testing.assert_allclose(vals, expected, rtol=1e-12, atol=1e-12)

    check()
    # Autoresets: a new draw of the same family updates its parameters in place, another
    # family or a user-defined signal moves the slot to another group.
    for i, new in (
        (1, esor_gym.disturbances.random_lead_speed().sample(rng)),
        (0, esor_gym.disturbances.StopAndGo(v_low=2.0, v_high=9.0, t_offset=1.0)),
        (3, Ramp()),
        (4, Sinusoid(0.5, 3.0)),
    ):
        signals[i] = new
        bank.set(i, new)
        check()


def test_sb3_ppo_trains_on_the_vector_env() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    from esor_gym.sb3 import SB3VecEnv

    venv = SB3VecEnv(make_vec(ACC, 4, max_episode_steps=40))
    obs = venv.reset()
    assert obs.shape == (4, 2)
    for _ in range(40):
        venv.step_async(np.zeros((4, 1), dtype=np.float32))
        obs, rewards, dones, infos = venv.step_wait()
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"].shape == (2,) for i in infos)
    assert rewards.dtype == np.float32 and "cost" in infos[0]
    model = PPO(
        "MlpPolicy",
        VecMonitor(venv),
        n_steps=32,
        batch_size=64,
        n_epochs=1,
        policy_kwargs={"net_arch": [8]},
        seed=0,
        device="cpu",
    )
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))  # no folder in the temp directory
    model.learn(256)
    assert model.num_timesteps >= 256
    assert len(model.ep_info_buffer) >= 4  # episodes finished and were counted by VecMonitor


def _to_goal(obs: np.ndarray) -> np.ndarray:
    """Straight at the goal (6, 0) through the obstacle at the origin: plain point masses
    collide and their episodes end on the colliding step."""
    d = np.array([6.0, 0.0]) - obs
    return np.clip(3.0 * d / np.linalg.norm(d, axis=-1, keepdims=True), -1, 1).astype(np.float32)


def test_sb3_adapter_reports_the_step_that_ended_each_episode() -> None:
    """A collision ends a point mass's episode; with same-step autoreset its row of ``info``
    is already the next episode's reset (cost 0, h of the new start). SB3's DummyVecEnv of
    single envs reports the colliding step; the adapter must too, or a safety callback never
    sees a violation. 8 sub-envs, 1500 steps: the same dones and costs as the DummyVecEnv."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from esor_gym.sb3 import SB3VecEnv
    from esor_gym.vector import step_values

    N, steps, pm = 8, 1500, "esor_gym/PointMass-v0"
    kw: dict[str, Any] = {"wind": "none", "noise_std": 0.0}  # noise: the vector env's own draws
    raw = gym.make_vec(pm, N, vectorization_mode="vector_entry_point", **kw)
    obs, _ = raw.reset(seed=0)
    h_info, h_step, ends = np.inf, np.inf, 0
    for _ in range(steps):
        obs, _, term, trunc, info = raw.step(_to_goal(obs))
        ends += int((term | trunc).sum())
        h_info = min(h_info, float(info["h"].min()))
        h_step = min(h_step, float(step_values(info, "h").min()))
    assert ends > 10 and h_step < 0.0 <= h_info  # the collisions live in final_info only

    def collect(venv: Any) -> tuple[int, float, float]:
        venv.seed(0)
        obs = venv.reset()
        dones, cost, h = 0, 0.0, np.inf
        for _ in range(steps):
            obs, _, done, infos = venv.step(_to_goal(obs))
            dones += int(done.sum())
            cost += sum(i["cost"] for i in infos)
            h = min(h, min(i["h"] for i in infos))
        return dones, cost, h

    adapter = SB3VecEnv(
        gym.make_vec(pm, N, vectorization_mode="vector_entry_point", **kw),
        info_keys=("cost", "h"),
    )
    dummy = DummyVecEnv([lambda: gym.make(pm, **kw)] * N)
    got, want = collect(adapter), collect(dummy)
    assert got[0] == want[0] == ends and got[1] == want[1] > 10.0
    assert got[2] == pytest.approx(want[2], abs=1e-9) and got[2] == pytest.approx(h_step)


def test_sb3_adapter_splits_the_shield_record_per_sub_env() -> None:
    """``info["shield"]`` of the shielded vector envs is a dict of arrays: the adapter hands
    each sub-env its own dict of values (it raised AttributeError before)."""
    from esor_gym.sb3 import SB3VecEnv
    from shields.wrappers import ModelShieldedVectorEnv

    pm = "esor_gym/PointMass-v0"
    venv = gym.make_vec(pm, 3, vectorization_mode="vector_entry_point")
    shielded = ModelShieldedVectorEnv(venv, venv.unwrapped.model, start_at_rest=True)
    adapter = SB3VecEnv(shielded, info_keys=("cost", "shield"))
    adapter.seed(0)
    obs = adapter.reset()
    for _ in range(5):
        obs, _, _, infos = adapter.step(_to_goal(obs))
    assert len(infos) == 3
    for d in infos:
        rec = d["shield"]
        assert isinstance(rec["intervened"], bool) and len(rec["u_safe"]) == 2
        assert rec["certified"] is True and rec["steps"] == 5
        assert not any(k.startswith("_") for k in rec)
    assert [d["shield"]["u_safe"] for d in infos] != [infos[0]["shield"]["u_safe"]] * 3


def test_sb3_adapter_leaves_out_the_keys_a_sub_env_did_not_report() -> None:
    """A nested info dict carries gymnasium's ``_key`` masks: a sub-env whose row of a key is
    masked out must not get the default-filled value (a still-running env was handed the
    finished one's reset record, ``certified`` False)."""
    from gymnasium.vector import SyncVectorEnv

    from esor_gym.sb3 import SB3VecEnv

    class Short(gym.Env):  # type: ignore[type-arg]
        observation_space = gym.spaces.Box(-1, 1, (1,))
        action_space = gym.spaces.Box(-1, 1, (1,))

        def __init__(self, length: int) -> None:
            self.length, self.k = length, 0

        def reset(self, *, seed: int | None = None, options: Any = None) -> Any:
            self.k = 0
            return np.zeros(1, np.float32), {"shield": {"certified": True}}

        def step(self, action: Any) -> Any:
            self.k += 1
            info = {"cost": float(self.k), "shield": {"intervened": True, "margin": 0.5}}
            return np.zeros(1, np.float32), 0.0, self.k >= self.length, False, info

    venv = SyncVectorEnv(
        [lambda: Short(1), lambda: Short(3)], autoreset_mode=AutoresetMode.SAME_STEP
    )
    adapter = SB3VecEnv(venv, info_keys=("cost", "shield"))
    adapter.reset()
    _, _, dones, infos = adapter.step(np.zeros((2, 1)))
    assert dones.tolist() == [True, False]
    assert infos[0]["shield"] == {"intervened": True, "margin": 0.5} and infos[0]["cost"] == 1.0
    assert infos[1]["shield"] == {"intervened": True, "margin": 0.5}  # no reset keys


def test_step_values_refuses_final_info_without_a_mask() -> None:
    from esor_gym.vector import step_values

    info = {"h": np.array([1.0, 2.0]), "final_info": {"h": np.array([-1.0, 0.0])}}
    with pytest.raises(KeyError, match="no mask says which sub-envs finished"):
        step_values(info, "h")
    info["_final_obs"] = np.array([True, False])
    assert step_values(info, "h").tolist() == [-1.0, 2.0]
