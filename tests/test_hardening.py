"""The shield composes with Gymnasium: wrappers, periods, checkers, policies, bad input."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import esor_gym  # noqa: F401  (registers the environments)
from shields import SafetyShield, ShieldError, make_shield
from shields.batch import ShieldedVectorEnv
from shields.evaluation import rollout

ACC = "esor_gym/ACC-v0"
SEGWAY = "esor_gym/Segway-v0"


# -- 1. wrappers below and above the shield ---------------------------------------------------
@pytest.mark.parametrize(
    "inner",
    [
        lambda e: gym.wrappers.RescaleAction(e, -2.0, 2.0),
        lambda e: gym.wrappers.RescaleAction(e, 0.0, 1.0),
        gym.wrappers.NormalizeObservation,
        lambda e: gym.wrappers.TransformObservation(e, lambda o: 2 * o, e.observation_space),
        gym.wrappers.Autoreset,
    ],
    ids=["rescale_-2_2", "rescale_0_1", "normalize_obs", "transform_obs", "autoreset"],
)
def test_wrappers_the_shield_cannot_see_through_are_refused(inner) -> None:
    wrapped = inner(gym.make(ACC))
    name = type(wrapped).__name__
    with pytest.raises(ShieldError, match=rf"cannot see through {name}.*Put it outside"):
        SafetyShield(wrapped)


def test_transparent_wrappers_below_and_any_wrapper_above_keep_the_guarantee() -> None:
    inner = gym.wrappers.RecordEpisodeStatistics(gym.wrappers.ClipAction(gym.make(ACC)))
    env = gym.wrappers.NormalizeObservation(
        gym.wrappers.RescaleAction(SafetyShield(inner), 0.0, 1.0)
    )
    env.reset(seed=0)
    worst = np.inf
    for _ in range(2000):
        *_, info = env.step(np.array([1.0], np.float32))  # full throttle in the outer units
        worst = min(worst, info["h"])
        assert info["shield"]["u_safe"] <= 1.0
    assert worst >= 0.0 and info["shield"]["interventions"] > 0

    class Logged(gym.Wrapper):
        shield_transparent = True  # the user's promise: it changes neither actions nor outputs

    SafetyShield(Logged(gym.make(ACC)))


# -- 2. the shield's period --------------------------------------------------------------------
def test_shield_period_must_be_the_env_period_or_a_whole_multiple() -> None:
    env = gym.make(ACC)
    for bad in (0.0, -0.01, 0.015, float("nan")):
        with pytest.raises(ShieldError, match="dt"):
            make_shield(env, dt=bad)
    assert make_shield(env, dt=0.02).dt == pytest.approx(0.02)  # a loop that holds 2 steps
    with pytest.raises(ShieldError, match="decides at every step"):
        SafetyShield(gym.make(ACC), dt=0.02)
    assert SafetyShield(gym.make(ACC), dt=0.01).shield.dt == 0.01


# -- 3. deterministic infos: gymnasium's checker ----------------------------------------------
def test_gymnasium_check_env_passes_on_the_shielded_envs() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "different from the unwrapped version"
        check_env(SafetyShield(gym.make(ACC)))
        check_env(SafetyShield(gym.make(SEGWAY), certify="off"))
    timed = SafetyShield(gym.make(ACC), timing=True)
    timed.reset(seed=0)
    *_, info = timed.step(np.zeros(1, np.float32))
    assert info["shield"]["solve_time"] > 0.0
    plain = SafetyShield(gym.make(ACC))
    plain.reset(seed=0)
    *_, info = plain.step(np.zeros(1, np.float32))
    assert "solve_time" not in info["shield"]


# -- 5. clear errors on bad input ----------------------------------------------------------------
def test_bad_actions_are_refused_with_a_clear_error() -> None:
    env = SafetyShield(gym.make(ACC))
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action is None"):
        env.step(None)
    with pytest.raises(TypeError, match="must be a number"):
        env.step("fast")
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2, np.float32))


def test_vector_shield_checks_shapes_and_supports_sync_vector_envs() -> None:
    native = gym.make_vec(ACC, num_envs=4, vectorization_mode="vector_entry_point")
    venv = ShieldedVectorEnv(native)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(4, 1\)"):
        venv.step(np.zeros((2, 2), np.float32))
    sync = gym.vector.SyncVectorEnv(
        [lambda: gym.make(ACC, lead_profile="stop_and_go")] * 2,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    shielded = ShieldedVectorEnv(sync)
    shielded.reset(seed=1)
    worst = np.inf
    for _ in range(1500):
        *_, info = shielded.step(np.ones((2, 1), np.float32))
        worst = min(worst, float(np.min(info["h"])))
    assert worst >= 0.0 and shielded.shield.certificate.certified
    # The same decisions as the single shield on the same seed.
    single = SafetyShield(gym.make(ACC, lead_profile="stop_and_go"))
    single.reset(seed=1)
    for _ in range(1500):
        *_, s_info = single.step(np.ones(1, np.float32))
    assert s_info["h"] == pytest.approx(float(info["h"][0]), rel=1e-9)
    next_step = gym.vector.SyncVectorEnv([lambda: gym.make(ACC)] * 2)
    with pytest.raises(ShieldError, match="SAME_STEP"):
        ShieldedVectorEnv(next_step)
    mixed = gym.vector.SyncVectorEnv(
        [lambda: gym.make(ACC), lambda: gym.make(ACC, disturbance="none")],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    with pytest.raises(ShieldError, match="configured differently"):
        ShieldedVectorEnv(mixed)


def test_rollout_horizon_follows_the_period() -> None:
    env = gym.make(ACC, dt=0.02)
    ro = rollout(env, lambda o, i: 0.0, make_shield(env), seed=0)
    assert ro.steps == 1000 and ro.t[-1] == pytest.approx(20.0 - 0.02)


# -- 4. ShieldedPolicy as a drop-in policy ------------------------------------------------------
def test_shielded_policy_works_with_sb3_evaluate_policy() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    from shields import ShieldedPolicy

    env = Monitor(gym.wrappers.TimeLimit(gym.make(ACC, lead_profile="stop_and_go"), 600))
    safe = ShieldedPolicy(lambda o: np.array([1.0], np.float32), make_shield(env))
    resets = []
    original = safe.shield.reset

    def spy(y0, **kw):
        resets.append(np.array(y0))
        return original(y0, **kw)

    safe.shield.reset = spy  # type: ignore[method-assign]
    returns, lengths = evaluate_policy(safe, env, n_eval_episodes=3, return_episode_rewards=True)
    assert len(returns) == 3 and all(n == 600 for n in lengths)
    assert len(resets) == 3  # restarted on the first observation of every episode
    assert safe.shield.n_interventions > 0 and safe.shield.n_infeasible == 0


def test_shielded_policy_in_a_plain_loop_resets_itself() -> None:
    from shields import ShieldedPolicy

    env = gym.make(ACC)
    safe = ShieldedPolicy(lambda o: np.array([1.0], np.float32), make_shield(env))
    obs, _ = env.reset(seed=0)
    worst = np.inf
    for _ in range(400):
        obs, _, _, _, info = env.step(safe.act(obs))  # no reset(): the first call restarts
        worst = min(worst, info["h"])
    assert worst >= 0.0
    obs, _ = env.reset(seed=1)
    action, state = safe.predict(obs[None, :], episode_start=np.array([True]))
    assert action.shape == (1, 1) and state is None
    with pytest.raises(ShieldError, match="one environment"):
        safe.predict(np.stack([obs, obs]))
    oracle = ShieldedPolicy(lambda o: 0.0, make_shield(env, "oracle"))
    with pytest.raises(ShieldError, match="privileged"):
        oracle.predict(obs)
