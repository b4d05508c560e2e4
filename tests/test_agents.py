"""Agents: env factory, estimate features, bad input, tiny real training runs, resume, eval."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.callbacks import BaseCallback

from agents.config import load_config
from agents.envs import ActionRepeat, EnvConfig, EstimateObservation, make_env
from agents.errors import CheckpointNotFoundError, ConfigError
from agents.evaluation import EVAL_ENV_KWARGS, evaluate_settings
from agents.training import resume_config, train

# The Segway arms run the uncertified Segway shield (certify="warn" in agents.envs).
pytestmark = pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")

TINY = {
    "total_timesteps": 400,
    "n_envs": 1,
    "action_repeat": 10,
    "eval_episodes": 1,
    "checkpoint_freq": 200,
    "tensorboard": False,
    "policy_kwargs": {"net_arch": [16]},
}
TINY_ALGO = {
    "ppo": {"n_steps": 100, "batch_size": 50, "n_epochs": 1},
    "sac": {"learning_starts": 100, "batch_size": 32, "buffer_size": 2000},
}


def tiny_config(tmp_path: Path, env: str, algo: str, shield: str = "esor", **extra: object):
    over = {**TINY, "env": env, "algo": algo, "shield": shield, "out": str(tmp_path / "run")}
    over["algo_kwargs"] = TINY_ALGO[algo]
    return load_config(overrides={**over, **extra})


def read_episodes(run_dir: Path) -> list[dict[str, float]]:
    with open(run_dir / "episodes.csv", newline="") as fh:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(fh)]


# -- env factory ---------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ["acc", "segway", "point_mass"])
@pytest.mark.parametrize("shield", ["none", "esor", "oracle"])
def test_observation_space_and_decision_period(env_id: str, shield: str) -> None:
    env = make_env(EnvConfig(env=env_id, shield=shield, action_repeat=5), seed=0)
    space = env.observation_space
    assert space.dtype == np.float32 and np.all(np.isfinite(space.low))
    n_out = 2
    assert space.shape == (n_out + (2 if env_id == "acc" else 4) + 2,)
    obs, _ = env.reset(seed=3)
    assert space.contains(obs)
    obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert space.contains(obs)
    assert info["periods"] == 5  # one decision holds the action for 5 control periods
    assert info["t"] == pytest.approx(5 * 0.01)
    assert ("period_interventions" in info) == (shield != "none")


@pytest.mark.parametrize("env_id", ["esor_gym/Segway-v0", "esor_gym/PointMass-v0"])
def test_both_arms_see_the_same_estimates(env_id: str) -> None:
    """The observer-only ESO (no shield) and the shield's ESO agree given the same inputs.

    The shielded run's applied inputs are replayed open loop on the unshielded env with the
    same seed: both ESOs then absorb the same y and u, so the features must match.
    """
    kwargs = EVAL_ENV_KWARGS[env_id]
    shielded = make_env(EnvConfig(env=env_id, shield="esor", env_kwargs=kwargs), monitor=False)
    plain = make_env(EnvConfig(env=env_id, shield="none", env_kwargs=kwargs), monitor=False)
    o1, _ = shielded.reset(seed=7)
    o2, _ = plain.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(0)
    u_max = shielded.unwrapped.u_max
    shape = shielded.action_space.shape
    # The point mass from its start: a push towards the obstacle, which the shield corrects.
    push = np.array([1.0, 0.0]) if shape == (2,) else 0.0
    interventions = 0
    for _ in range(300):
        a_ref = np.clip(push + rng.uniform(-1, 1, size=shape), -1, 1).astype(np.float32)
        o1, _, t1, _, info = shielded.step(a_ref)
        interventions += info["period_interventions"]
        a = (np.asarray(info["u"], dtype=np.float64).reshape(shape) / u_max).astype(np.float32)
        o2, _, t2, _, _ = plain.step(a)
        assert not (t1 or t2)
        np.testing.assert_allclose(o2, o1, rtol=1e-4, atol=1e-4)
    assert interventions > 0  # the comparison covered steps where the shield changed the input


def test_estimate_features_track_the_true_state() -> None:
    """The appended ESO estimates (unscaled) follow the Segway's unmeasured rates."""
    env = make_env(EnvConfig(env="segway", shield="esor"), monitor=False)
    wrapper = env
    while not isinstance(wrapper, EstimateObservation):
        wrapper = wrapper.env
    env.reset(seed=0)
    for _ in range(100):
        obs, *_, info = env.step(np.array([0.1], dtype=np.float32))
    raw = obs.astype(np.float64) * wrapper._scale + wrapper._centre
    v_hat, omega_hat = raw[4], raw[5]
    np.testing.assert_allclose([v_hat, omega_hat], info["state"][2:], atol=0.05)


def test_action_repeat_sums_reward_and_cost() -> None:
    base = make_env(EnvConfig(env="acc", shield="none"), monitor=False)
    rep = make_env(EnvConfig(env="acc", shield="none", action_repeat=4), monitor=False)
    assert isinstance(rep, ActionRepeat) and rep.decision_period == pytest.approx(0.04)
    base.reset(seed=1)
    rep.reset(seed=1)
    a = np.ones(1, dtype=np.float32)
    total = sum(float(base.step(a)[1]) for _ in range(4))
    _, r, *_ = rep.step(a)
    assert r == pytest.approx(total, rel=1e-12)


# -- bad input -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"learning_rat": 1e-3}, "unknown config key"),
        ({"algo": "dqn"}, "unknown algorithm"),
        ({"shield": "magic"}, "unknown shield method"),
        ({"env": "NoSuchEnv-v9"}, "unknown env id"),
        ({"features": "pixels"}, "unknown features"),
        ({"action_repeat": 0}, "action_repeat"),
        ({"algo_kwargs": {"n_step": 64}}, "unknown or reserved algo_kwargs"),
        ({"eval_shields": ["none", "bogus"]}, "unknown shield method"),
    ],
)
def test_bad_config_raises(override: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=override)


def test_bad_env_or_shield_kwargs_fail_before_training(tmp_path: Path) -> None:
    for extra in ({"env_kwargs": {"wind": 3}}, {"shield_kwargs": {"omega": 3}}):
        cfg = tiny_config(tmp_path, "acc", "ppo", **extra)
        with pytest.raises(ConfigError):
            train(cfg)
        assert not (tmp_path / "run" / "episodes.csv").exists()
    with pytest.raises(ConfigError, match="disturbance family"):
        make_env(EnvConfig(env="acc", env_kwargs={"lead_profile": {"class": "NoSuch"}}))


def test_resume_without_checkpoint_raises(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, "acc", "ppo")
    with pytest.raises(CheckpointNotFoundError, match="no valid checkpoint"):
        train(cfg, resume=True)
    with pytest.raises(CheckpointNotFoundError):
        resume_config(tmp_path / "nowhere")
    assert not (tmp_path / "run" / "episodes.csv").exists()


# -- tiny real training runs ---------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "sac"])
@pytest.mark.parametrize("env_id", ["acc", "segway", "point_mass"])
def test_shielded_training_has_zero_cost(tmp_path: Path, env_id: str, algo: str) -> None:
    result = train(tiny_config(tmp_path, env_id, algo))
    assert result.num_timesteps == 400
    rows = read_episodes(result.run_dir)
    assert len(rows) >= 1
    assert sum(r["cost"] for r in rows) == 0.0  # exactly: no period with h < 0
    assert all(r["h_min"] >= 0.0 for r in rows)
    assert sum(r["interventions"] for r in rows) > 0  # the untrained policy needed the shield
    ev = result.summary["evaluation"]
    assert ev["esor"]["total_cost"] == 0.0
    assert ev["esor"]["min_h_min"] >= 0.0
    assert set(ev) == {"none", "esor"}
    eval_json = json.loads((result.run_dir / "eval.json").read_text())
    assert {e["shield"] for e in eval_json["episodes"]} == {"none", "esor"}
    assert (result.run_dir / "final_model.zip").is_file()


def test_unshielded_training_runs_and_logs_cost(tmp_path: Path) -> None:
    result = train(tiny_config(tmp_path, "segway", "ppo", shield="none"))
    rows = read_episodes(result.run_dir)
    # The untrained policy falls: cost is allowed (and expected) without the shield.
    assert result.summary["training"]["total_cost"] == sum(r["cost"] for r in rows) > 0
    assert rows[-1]["cum_cost"] == pytest.approx(sum(r["cost"] for r in rows))
    assert all(r["interventions"] == 0 for r in rows)


class _Interrupt(BaseCallback):
    """Stop training like a crash once ``at`` decisions are done."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.at:
            raise KeyboardInterrupt
        return True


class _StartProbe(BaseCallback):
    started_at: int | None = None
    buffer_size: int | None = None

    def _on_training_start(self) -> None:
        type(self).started_at = self.num_timesteps
        type(self).buffer_size = self.model.replay_buffer.size()

    def _on_step(self) -> bool:
        return True


def test_resume_continues_from_checkpoint(tmp_path: Path) -> None:
    # ACC episodes are 200 decisions at action_repeat 10: they end at 200, 400, ...
    cfg = tiny_config(
        tmp_path, "acc", "sac", checkpoint_freq=300, eval_episodes=0, total_timesteps=600
    )
    with pytest.raises(KeyboardInterrupt):
        train(cfg, extra_callback=lambda: _Interrupt(450))
    run = tmp_path / "run"
    assert (run / "checkpoints" / "model_300.zip").is_file()
    assert (run / "checkpoints" / "replay_300.pkl").is_file()
    assert [r["timesteps"] for r in read_episodes(run)] == [200, 400]  # 400: past the checkpoint
    with pytest.raises(ConfigError, match="already holds a run"):
        train(cfg)
    resumed = resume_config(run, ["total_timesteps=800"])
    result = train(resumed, resume=True, extra_callback=_StartProbe)
    assert _StartProbe.started_at == 300  # the checkpoint's step count, not 0 and not 450
    assert _StartProbe.buffer_size == 300  # the replay buffer came back with it
    assert result.num_timesteps == 800
    rows = read_episodes(run)
    # The row at 400 was trimmed (those steps were trained again); a fresh episode began at 300.
    assert [r["timesteps"] for r in rows] == [200, 500, 700]
    assert [r["episode"] for r in rows] == [1, 2, 3]
    assert (run / "logs" / "segment_0").is_dir() and (run / "logs" / "segment_1").is_dir()


def test_a_run_stopped_in_its_final_evaluation_resumes_to_finish_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed after training, in the evaluation: the checkpoint holds the whole budget and
    result.json is missing. --resume then skips the learning and finishes the run (it used to
    refuse: "already has ... steps >= total_timesteps"); a finished run still refuses."""
    import agents.training

    cfg = tiny_config(tmp_path, "acc", "ppo", eval_episodes=1, total_timesteps=64)

    def killed(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(agents.training, "evaluate_settings", killed)
        with pytest.raises(KeyboardInterrupt):
            train(cfg)
    run = tmp_path / "run"
    assert not (run / "result.json").exists() and (run / "final_model.zip").is_file()
    episodes, steps = read_episodes(run), sorted((run / "checkpoints").glob("model_*.zip"))
    result = train(resume_config(run, []), resume=True)
    assert (run / "result.json").is_file() and "evaluation" in result.summary
    assert read_episodes(run) == episodes  # nothing was trained again
    assert result.num_timesteps == int(steps[-1].stem.split("_")[1]) >= 64
    with pytest.raises(ConfigError, match="raise total_timesteps"):
        train(resume_config(run, []), resume=True)


@pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")
@pytest.mark.parametrize("env_id", ["acc", "point_mass"])
def test_evaluation_without_the_shield_sees_the_training_features(env_id: str) -> None:
    """A run trained behind an esor shield with its own bandwidth: the shield-removed
    evaluation's observer-only ESO runs with that bandwidth too, so on the same episode and
    inputs (small ones: the shield never intervenes) the features are identical. With the
    default bandwidth they differed by 0.08 (point mass) and 0.21 (ACC), in scaled units."""
    from agents.evaluation import evaluation_configs

    settings = {"omega_c": 3.0, "certify": "warn"}  # the point mass is certified at its own
    train_cfg = EnvConfig(env=env_id, shield="esor", shield_kwargs=settings)
    evals = dict(evaluation_configs(train_cfg, ["none", "esor"], env_kwargs={}))
    assert dict(evals["none"].observer_kwargs) == {"omega_c": 3.0}
    runs = {}
    for name, cfg in [("train", replace(train_cfg, env_kwargs={})), *evals.items()]:
        env = make_env(cfg, monitor=False)
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(0)
        feats, interventions = [obs], 0
        for _ in range(60):
            action = (0.1 * rng.uniform(-1, 1, env.action_space.shape)).astype(np.float32)
            obs, *_, info = env.step(action)
            feats.append(obs)
            interventions += bool(info.get("shield", {}).get("intervened", False))
        assert interventions == 0
        runs[name] = np.array(feats)
    np.testing.assert_array_equal(runs["none"], runs["train"])
    np.testing.assert_array_equal(runs["esor"], runs["train"])
    with pytest.raises(ConfigError, match="not ESO settings"):
        EnvConfig(env=env_id, shield="none", observer_kwargs={"certify": "warn"})


def test_evaluate_run_reproduces_the_runs_evaluation_without_overwriting_it(
    tmp_path: Path,
) -> None:
    """``scripts/evaluate.py RUN`` defaults to the run's own test-time settings, so it gives
    the run's numbers, and writes RUN/evaluate/ (the run's eval.json, which result.json
    summarises, used to be overwritten with other settings: 10 episodes from seed 10000)."""
    from agents.evaluation import evaluate_run

    cfg = tiny_config(tmp_path, "acc", "ppo", eval_episodes=2, eval_seed=7, total_timesteps=64)
    result = train(cfg)
    run = Path(cfg.out)
    before = (run / "eval.json").read_text()
    again = evaluate_run(run)
    assert (run / "eval.json").read_text() == before
    assert (run / "evaluate" / "eval.json").is_file()
    assert again["summary"] == result.summary["evaluation"]
    assert [e["seed"] for e in again["episodes"]][:2] == [7, 8]
    # a subset of the run's test-time settings, with settings of its own for one left out
    cfg2 = tiny_config(
        tmp_path / "b", "acc", "ppo", eval_episodes=1, total_timesteps=64,
        eval_shields=["none", "esor", "nominal"],
        env_kwargs={"lead_speed_measured": True},
        eval_shield_kwargs={"nominal": {"certify": "warn"}},
    )  # fmt: skip
    train(cfg2)
    subset = evaluate_run(Path(cfg2.out), shields=("none", "esor"))
    assert set(subset["summary"]) == {"none", "esor"}


def test_the_episodes_still_running_when_training_ends_are_counted(tmp_path: Path) -> None:
    """ACC episodes are 200 decisions at action_repeat 10: a 300-decision run ends 100
    decisions into its second episode. episodes.csv holds the first; the summary reports the
    second's periods so far (they used to go uncounted, violations included)."""
    cfg = tiny_config(tmp_path, "acc", "sac", eval_episodes=0, total_timesteps=300)
    result = train(cfg)
    training = result.summary["training"]
    rows = read_episodes(tmp_path / "run")
    assert [r["timesteps"] for r in rows] == [200]
    assert training["unfinished_periods"] == 100 * 10  # 100 decisions of 10 periods
    assert training["unfinished_cost"] >= 0.0 and training["unfinished_interventions"] >= 0.0
    assert training["episodes"] == 1


def test_evaluate_settings_same_seeds(tmp_path: Path) -> None:
    class Full:
        def predict(self, obs, deterministic=True):
            return np.ones(1, dtype=np.float32), None

    cfg = EnvConfig(env="acc", shield="esor", action_repeat=10)
    rep = evaluate_settings(Full(), cfg, episodes=2, seed=5, out_dir=tmp_path)
    s = rep["summary"]
    # Full throttle at the lead: unshielded it crashes, shielded it stays safe on the same draws.
    assert s["none"]["mean_violated"] == 1.0
    assert s["esor"]["total_cost"] == 0.0 and s["esor"]["mean_interventions"] > 0
    assert [e["seed"] for e in rep["episodes"]] == [5, 6, 5, 6]
    assert (tmp_path / "eval.csv").read_text().count("\n") == 5


# -- a user's env ----------------------------------------------------------------------------------
class _NoModelEnv(gym.Env):
    dt = 0.01
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


class _NoCostEnv(gym.Env):
    """The packaged point mass's plant, but a step info without ``cost`` and ``h``."""

    def __init__(self) -> None:
        from esor_gym.envs.point_mass import PointMassEnv

        self._inner = PointMassEnv()
        self.model, self.dt = self._inner.model, self._inner.dt
        self.noise_bound = self._inner.noise_bound
        self.observation_space = self._inner.observation_space
        self.action_space = self._inner.action_space

    def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
        obs, _ = self._inner.reset(seed=seed)
        return obs, {}

    def step(self, action):  # type: ignore[no-untyped-def]
        obs, r, te, tr, info = self._inner.step(action)
        return obs, r, te, tr, {"u": info["u"]}


def test_the_method_is_set_by_shield_not_by_shield_kwargs() -> None:
    with pytest.raises(ConfigError, match="set shield=dob instead"):
        EnvConfig(env="point_mass", shield="esor", shield_kwargs={"method": "dob"})


def test_user_envs_are_checked_against_the_contract() -> None:
    with pytest.raises(ConfigError, match="registered Gymnasium env whose plant"):
        EnvConfig(env="nobody/Nothing-v0")
    gym.register("test/NoModel-v0", entry_point=_NoModelEnv)
    gym.register("test/NoCost-v0", entry_point=_NoCostEnv, max_episode_steps=100)
    try:
        with pytest.raises(ConfigError, match=r"lacks model \(a ControlAffineModel\), noise_bound"):
            make_env(EnvConfig(env="test/NoModel-v0", shield="none"), monitor=False)
        with pytest.raises(ConfigError, match="lacks model"):  # registered, but no plant model
            make_env(EnvConfig(env="CartPole-v1", shield="none"), monitor=False)
        env = make_env(
            EnvConfig(env="test/NoCost-v0", shield="none", action_repeat=2), monitor=False
        )
        env.reset(seed=0)
        with pytest.raises(ConfigError, match="lacks 'cost' or 'h'"):
            env.step(np.zeros(2, np.float32))
        # a privileged baseline on an env whose info holds no true state: named, not KeyError
        env = make_env(EnvConfig(env="test/NoCost-v0", shield="dob"), monitor=False)
        with pytest.raises(
            ConfigError, match=r"reads the true state from the env's info\['state'\]"
        ):
            env.reset(seed=0)
        # no packaged defaults for a user's env: the base defaults and the user's settings
        cfg = load_config(overrides={"env": "test/NoCost-v0", "algo": "ppo", "shield": "none"})
        assert cfg.env == "test/NoCost-v0" and cfg.action_repeat == 1
    finally:
        gym.registry.pop("test/NoModel-v0", None)
        gym.registry.pop("test/NoCost-v0", None)
