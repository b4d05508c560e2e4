"""The RL study's pieces: the intervention penalty, the reference controller, the bootstrap
confidence intervals and the report of a grid with every arm."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from agents.compare import bootstrap_ci, load_preset, report
from agents.envs import EnvConfig, make_env
from agents.errors import ConfigError
from agents.reference import ReferenceController, evaluate_reference
from agents.sweep import make_grid, run_grid
from shields.barriers import ACCSpeedCLF
from shields.core import clf_argmin

pytestmark = pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")


def test_intervention_penalty_is_the_squared_correction() -> None:
    """Same episode with and without the penalty: the reward differs by exactly
    ``w * (u_safe - u_ref)^2`` per period (normalised units), summed over the held periods."""
    w = 3.0
    plain = make_env(EnvConfig(env="acc", shield="esor", action_repeat=5), monitor=False)
    pen = make_env(
        EnvConfig(env="acc", shield="esor", action_repeat=5, intervention_penalty=w),
        monitor=False,
    )
    plain.reset(seed=4)
    pen.reset(seed=4)
    total = 0.0
    for _ in range(40):  # full throttle: the shield corrects it on most periods
        _, r0, *_ = plain.step(np.array([1.0], np.float32))
        _, r1, _, _, info = pen.step(np.array([1.0], np.float32))
        sh = info["shield"]
        assert 0.0 <= info["intervention_penalty"]
        assert r0 - r1 == pytest.approx(info["intervention_penalty"], rel=1e-9, abs=1e-12)
        total += info["intervention_penalty"]
    # the last period's term is readable from the shield's info
    assert info["intervention_penalty"] >= w * (sh["u_safe"] - sh["u_ref"]) ** 2 - 1e-12
    assert total > 0.0


def test_intervention_penalty_needs_a_shield_and_a_sane_weight() -> None:
    with pytest.raises(ConfigError, match="shield is 'none'"):
        EnvConfig(env="acc", shield="none", intervention_penalty=1.0)
    for bad in (-1.0, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ConfigError, match="intervention_penalty"):
            EnvConfig(env="acc", shield="esor", intervention_penalty=bad)


def test_acc_reference_is_the_clf_qp_on_the_estimates() -> None:
    cfg = EnvConfig(env="acc", shield="none")
    ref = ReferenceController(cfg)
    env = make_env(cfg, monitor=False)
    obs, _ = env.reset(seed=1)
    model, u_max = env.unwrapped.model, float(env.unwrapped.u_max)
    clf = ACCSpeedCLF(model)
    for _ in range(30):
        a, _ = ref.predict(obs)
        x = obs.astype(np.float64) * ref._scale + ref._centre
        v, d0 = x[2], x[4]  # x_hat.v_f and d_hat.d0 follow the outputs (v_f, D)
        cu, c0, cd0 = clf.row(v)
        u = clf_argmin(model.drag(v), cu, -(c0 + cd0 * d0), 1 / u_max**2, 1e-3)
        assert a[0] == pytest.approx(np.clip(u / u_max, -1, 1), rel=1e-6)
        obs, *_ = env.step(a)
    with pytest.raises(ValueError, match="one observation"):
        ref.predict(np.zeros(3, np.float32))
    with pytest.raises(ConfigError, match="features='estimates'"):
        ReferenceController(EnvConfig(env="acc", shield="none", features="outputs"))


def test_reference_rows_on_both_envs() -> None:
    """Behind the certified ACC shield the reference never violates on randomised episodes;
    without it, it chases v_d = 24 m/s into the headway of a slower lead. The Segway's nominal
    law on the ESO estimates keeps it up without a shield."""
    acc = evaluate_reference(EnvConfig(env="acc", shield="none"), episodes=4)["summary"]
    assert acc["esor"]["total_cost"] == 0.0 and acc["esor"]["mean_intervention_rate"] > 0.5
    assert acc["none"]["total_cost"] > 0.0
    seg = evaluate_reference(EnvConfig(env="segway", shield="none"), episodes=3)["summary"]
    assert seg["none"]["mean_terminated"] == 0.0 and seg["esor"]["mean_terminated"] == 0.0


def test_bootstrap_ci_closed_forms_and_coverage() -> None:
    assert bootstrap_ci([3.0]) == (3.0, 3.0, 3.0)
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)
    mean, lo, hi = bootstrap_ci([0.0, 1.0, 5.0, np.nan])
    assert mean == 2.0 and 0.0 <= lo < mean < hi <= 5.0
    # Coverage of the true mean over many samples of 10 normals: near the nominal 95 %
    # (the percentile bootstrap under-covers a little for small n).
    rng = np.random.default_rng(0)
    hits = 0
    trials = 300
    for _ in range(trials):
        _, lo, hi = bootstrap_ci(rng.normal(1.0, 2.0, 10), n_boot=2000, seed=int(rng.integers(1e9)))
        hits += lo <= 1.0 <= hi
    assert 0.85 <= hits / trials <= 0.99


def test_report_of_every_arm(tmp_path: Path) -> None:
    """The tiny preset (all four arms, both envs, one seed): every arm trains, the report has
    its rows, the reference rows, the three figures and a conclusion in numbers."""
    p = load_preset("tiny")
    cells = make_grid(envs=p.envs, arms=p.arms, seeds=p.seeds, out=tmp_path / "runs",
                      overrides=p.overrides, env_overrides=p.env_overrides)  # fmt: skip
    run_grid(cells, workers=2, progress_bar=False)
    summary = report(cells, tmp_path, preset="tiny")
    text = (tmp_path / "report.md").read_text()
    arms = {(g["env"], g["arm"]) for g in summary["groups"]}
    assert len(arms) == 8 and ("esor_gym/Segway-v0", "ppo_lagrangian-none") in arms
    for g in summary["groups"]:
        if g["shield"] != "none":  # behind the shield: no training violation, on either env
            assert g["training_cost"]["values"] == [0.0]
    assert text.count("| *reference controller* |") == 2
    assert "PPO-Lagrangian had" in text or "ppo-none 0;" in text
    for f in ("learning_curves_ACC-v0.png", "learning_curves_Segway-v0.png", "pareto.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    assert set(summary["references"]) == {"esor_gym/ACC-v0", "esor_gym/Segway-v0"}


def test_reward_scale_scales_what_is_learned_not_what_is_logged(tmp_path: Path) -> None:
    from agents._io import read_csv
    from agents.config import load_config
    from agents.training import _training_env, train

    cfg = EnvConfig(env="acc", shield="none", action_repeat=5)
    plain, scaled = make_env(cfg), _training_env(cfg, 0.01)
    plain.reset(seed=3)
    scaled.reset(seed=3)
    for _ in range(20):
        a = np.array([0.3], np.float32)
        _, r0, *_ = plain.step(a)
        _, r1, *_ = scaled.step(a)
        assert r1 == pytest.approx(0.01 * r0, rel=1e-12) and r0 < 0
    # The first episode ends before the first update (200 decisions < n_steps = 256), so both
    # runs log the same unscaled return for it.
    first = []
    for scale in (1.0, 0.01):
        run = load_config(overrides={
            "env": "acc", "algo": "ppo", "shield": "none", "total_timesteps": 256, "n_envs": 1,
            "eval_episodes": 0, "tensorboard": False, "reward_scale": scale,
            "out": str(tmp_path / f"s{scale}"), "policy_kwargs": {"net_arch": [8]},
        })  # fmt: skip
        train(run)
        first.append(read_csv(tmp_path / f"s{scale}" / "episodes.csv")[0]["return"])
    assert first[0] == first[1] < -1.0
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ConfigError, match="reward_scale"):
            load_config(overrides={"env": "acc", "reward_scale": bad})


def test_conclusion_explains_a_penalised_arm_differently() -> None:
    """Both shielded arms violate more than unshielded PPO without the shield (the groups of
    the main run's Segway): only the unpenalised one is said to lean on the shield."""
    import json

    from agents.compare import _conclusion

    summary = json.loads((Path(__file__).parent / "data" / "segway_groups.json").read_text())
    text = " ".join(_conclusion(summary, {}))
    assert "Arm ppo-esor violates more than unshielded PPO" in text
    assert "learns to lean on the shield" in text and text.count("lean on the shield") == 1
    assert "Arm ppo-esor-ip1 violates more than unshielded PPO" in text
    assert "although its corrections were penalised (weight 1;" in text
    assert "no penalised arm here does as well as unshielded PPO" in text
    # A penalised arm that is safe without the shield is named as the one that does not lean.
    safe = dict(summary[1], arm="ppo-esor-ip1-si0.3", imitation=0.3)
    safe["eval_off_cost"] = {"mean": 0.0, "lo": 0.0, "hi": 0.0, "values": [0.0, 0.0, 0.0]}
    text = " ".join(_conclusion([*summary, safe], {}))
    assert (
        "Arm ppo-esor-ip1-si0.3, trained with its corrections penalised (weight 1 and the "
        "shield's corrections as imitation targets, 0.3), does not: 0 without the shield." in text
    )


def test_action_repeat_reports_the_shields_corrected_action() -> None:
    """``u_safe_corrected`` is the mean applied action over a decision's corrected periods (the
    same periods stepped one by one), absent after a decision the shield left alone."""
    held = make_env(EnvConfig(env="segway", shield="esor", action_repeat=5), monitor=False)
    single = make_env(EnvConfig(env="segway", shield="esor", action_repeat=1), monitor=False)
    held.reset(seed=3)
    single.reset(seed=3)
    a = np.array([-1.0], np.float32)  # full voltage: the HOCBF row binds once the body pitches
    seen = 0
    for _ in range(8):
        _, _, _, _, info = held.step(a)
        fixed = []
        for _ in range(5):
            _, _, _, _, one = single.step(a)
            if one["shield"]["intervened"]:
                fixed.append(one["shield"]["u_safe"])
        assert info["period_interventions"] == len(fixed)
        if fixed:
            seen += 1
            assert info["u_safe_corrected"] == pytest.approx(np.mean(fixed), abs=1e-12)
            assert info["u_safe_corrected"] > -1.0  # the shield pushed back against the pitch
        else:
            assert "u_safe_corrected" not in info
    assert 0 < seen < 8  # the first decision is left alone (no authority at phi = 0)


def test_shield_imitation_pulls_the_mean_action_to_the_corrections(tmp_path: Path) -> None:
    """One rollout behind the Segway shield: the supervised step cuts the loss on the corrected
    decisions; a run with it trains at zero cost and its model loads as a plain PPO."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.config import TrainConfig
    from agents.imitation import ShieldImitationPPO
    from agents.training import train

    cfg = EnvConfig(env="segway", shield="esor", action_repeat=5)
    venv = DummyVecEnv([lambda: make_env(cfg, seed=0)])
    model = ShieldImitationPPO(
        "MlpPolicy", venv, seed=0, device="cpu", n_steps=128, batch_size=64, n_epochs=2,
        policy_kwargs={"net_arch": [16]}, imitation_coef=1.0, imitation_epochs=20,
    )  # fmt: skip
    model.learn(128)
    before, after = model.last_imitation_loss
    assert before > 0.03  # the untrained policy's proposals were cut back
    assert after < 0.6 * before
    for bad in ({"shield": "none"}, {"algo": "sac"}, {"shield_imitation": -1.0}):
        with pytest.raises(ConfigError, match="shield_imitation"):
            TrainConfig(env="segway", **{"shield_imitation": 1.0, **bad})
    run = TrainConfig(
        env="segway", shield="esor", action_repeat=10, total_timesteps=256, eval_episodes=1,
        shield_imitation=1.0, intervention_penalty=1.0, tensorboard=False,
        checkpoint_freq=256, policy_kwargs={"net_arch": [16]},
        algo_kwargs={"n_steps": 128, "batch_size": 64, "n_epochs": 1}, out=str(tmp_path / "r"),
    )  # fmt: skip
    result = train(run)
    assert result.summary["training"]["total_cost"] == 0.0
    assert isinstance(PPO.load(result.run_dir / "final_model.zip", device="cpu"), PPO)


# -- a plant of the model API (the point mass: two inputs) ---------------------------------------
def test_point_mass_penalty_and_corrected_action_are_vectors() -> None:
    """With two inputs the penalty is ``w |u_safe - u_ref|^2`` per period and
    ``u_safe_corrected`` the mean applied action vector over the corrected periods (the same
    periods stepped one by one, with the penalty read off the shield's info)."""
    w, repeat = 2.0, 5
    held = make_env(
        EnvConfig(env="point_mass", shield="esor", action_repeat=repeat, intervention_penalty=w),
        monitor=False,
    )
    single = make_env(
        EnvConfig(env="point_mass", shield="esor", action_repeat=1, intervention_penalty=w),
        monitor=False,
    )
    held.reset(seed=2)
    single.reset(seed=2)
    a = np.array([1.0, 1.0], np.float32)  # both axes flat out: the speed barriers bind
    seen = 0
    for _ in range(30):
        _, _, _, _, info = held.step(a)
        fixed, penalty = [], 0.0
        for _ in range(repeat):
            _, _, _, _, one = single.step(a)
            sh = one["shield"]
            diff = np.asarray(sh["u_safe"], np.float64) - np.asarray(sh["u_ref"], np.float64)
            assert one["intervention_penalty"] == pytest.approx(w * float(diff @ diff), abs=1e-12)
            penalty += one["intervention_penalty"]
            if sh["intervened"]:
                fixed.append(np.asarray(sh["u_safe"], np.float64))
        assert info["intervention_penalty"] == pytest.approx(penalty, rel=1e-12, abs=1e-12)
        if fixed:
            seen += 1
            np.testing.assert_allclose(info["u_safe_corrected"], np.mean(fixed, axis=0), atol=1e-12)
            assert np.all(info["u_safe_corrected"] < 1.0)  # held back below full force
    assert seen > 0


def test_point_mass_reference_hits_the_obstacle_unless_shielded() -> None:
    """The point mass's reference (a PD law to the goal through the obstacle, on the ESO
    estimates) collides without the shield and never does behind it, on the same episodes."""
    cfg = EnvConfig(env="point_mass", shield="esor", action_repeat=1)
    rep = evaluate_reference(cfg, shields=("esor", "none"), episodes=2, seed=0)
    summary = rep["summary"]
    assert summary["esor"]["episodes"] == summary["none"]["episodes"] == 2
    assert summary["esor"]["total_cost"] == 0.0
    assert summary["esor"]["min_h_min"] >= 0.0
    assert summary["esor"]["mean_terminated"] == 0.0
    assert summary["none"]["total_cost"] > 0.0 and summary["none"]["mean_terminated"] == 1.0


def test_point_mass_takes_the_model_shields_methods() -> None:
    """The privileged baselines dob and ar run on the point mass through agents (the truth from
    the env's info); nominal is refused by its certificate (it assumes d = 0)."""
    for method in ("dob", "ar"):
        env = make_env(EnvConfig(env="point_mass", shield=method), monitor=False, seed=0)
        env.reset(seed=0)
        for _ in range(50):
            *_, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        assert info["cost"] == 0.0 and info["shield"]["steps"] == 50
    with pytest.raises(ConfigError, match="not certified"):  # nominal assumes d = 0
        make_env(EnvConfig(env="point_mass", shield="nominal"), monitor=False)


def test_shield_imitation_with_two_inputs_pulls_along_the_cut_only() -> None:
    """Two inputs: a decision's target direction is the unit vector from the corrected action
    to the proposal; the loss is the squared part of the mean past the target along it (0.09
    for a mean 0.3 past every target, whatever the offset along the constraint), and the
    supervised step cuts it."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents.imitation import ShieldImitationPPO

    cfg = EnvConfig(env="point_mass", shield="esor", action_repeat=5)
    venv = DummyVecEnv([lambda: make_env(cfg, seed=0)])
    model = ShieldImitationPPO(
        "MlpPolicy", venv, seed=0, device="cpu", n_steps=64, batch_size=32, n_epochs=1,
        learning_rate=3e-3, policy_kwargs={"net_arch": [16]}, imitation_coef=1.0,
        imitation_epochs=50,
    )  # fmt: skip
    # _record_step: direction and weight of a corrected decision, nothing for the others
    model._last_obs = np.zeros((2, 8), np.float32)
    infos = [
        {"period_interventions": 2, "periods": 5, "u_safe_corrected": np.array([0.2, -0.1])},
        {"period_interventions": 0, "periods": 5},
    ]
    model._record_step(infos, np.array([[0.8, 0.7], [0.1, 0.1]]))
    np.testing.assert_allclose(model._dirs[0][0], [0.6, 0.8], atol=1e-12)  # (0.6, 0.8) / 1
    np.testing.assert_array_equal(model._dirs[0][1], [0.0, 0.0])
    np.testing.assert_allclose(model._weights[0], [0.4, 0.0])
    # a batch whose means are 0.3 past every target along random cuts, shifted along them
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.5, 0.5, (64, 8)).astype(np.float32)
    import torch as th

    with th.no_grad():
        mu = model.policy.get_distribution(th.as_tensor(obs)).distribution.mean.numpy()
    mu = np.clip(mu.astype(np.float64), -1.0, 1.0)
    ang = rng.uniform(0.0, 0.5, 64)  # cuts within 30 degrees, as by one active constraint
    cut = np.column_stack([np.cos(ang), np.sin(ang)])
    along = np.column_stack([-np.sin(ang), np.cos(ang)]) * rng.uniform(-0.5, 0.5, (64, 1))
    target = mu - 0.3 * cut + along
    # one decision per step of one env, as _record_step stores them
    model._obs = [obs[i : i + 1] for i in range(64)]
    model._targets = [target[i : i + 1] for i in range(64)]
    model._weights = [np.ones(1) for _ in range(64)]
    model._dirs = [cut[i : i + 1] for i in range(64)]
    from stable_baselines3.common.logger import configure

    model.set_logger(configure(None, []))
    model._imitation_step()
    before, after = model.last_imitation_loss
    assert before == pytest.approx(0.09, rel=1e-5)  # float32 network, exact geometry
    assert after < 0.6 * before


class _Cart(gym.Env):  # type: ignore[type-arg]
    """A user's plant with input bounds (-1, 2) N and no ``u_max``: its reference law and the
    action it means must come from the model, not from an attribute the contract never asks."""

    dt, noise_bound = 0.01, np.array([0.001])

    def __init__(self) -> None:
        from test_point_mass import _model

        from esor_gym.model import Barrier

        self.model = _model(
            disturbances=(),
            input_low=(-1.0,),
            input_high=(2.0,),
            state_low=(-5.0, -2.0),
            state_high=(5.0, 2.0),
            barriers=(Barrier("wall", lambda x: 4.0 - x[0], (0.3, 1.0)),),
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.x = np.zeros(2)

    def nominal_control(self, x: Any) -> np.ndarray:
        return np.array([2.0 if x[0] < 0.5 else -1.0])  # the input box's two ends

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.x = np.zeros(2)
        return self.x[:1].astype(np.float32), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        u = -1.0 + (float(np.asarray(action).reshape(-1)[0]) + 1.0) * 1.5
        self.x = self.x + self.dt * np.array([self.x[1], u])
        h = 4.0 - float(self.x[0])
        info = {"h": h, "cost": float(h < 0), "u": np.array([u])}
        return self.x[:1].astype(np.float32), 0.0, h < 0, False, info


def test_reference_of_a_users_plant_maps_its_input_bounds_onto_the_actions() -> None:
    """The law's input goes through the shield's affine map of the model's bounds (-1, 2) onto
    the actions [-1, 1]: F = 2 is action 1, F = -1 is action -1 (``u / u_max`` would give
    0.5 and need an attribute the user's env does not have)."""
    gym.register("test/AsymmetricCart-v0", entry_point=_Cart, max_episode_steps=100)
    try:
        ref = ReferenceController(EnvConfig(env="test/AsymmetricCart-v0", shield="none"))
        env = make_env(EnvConfig(env="test/AsymmetricCart-v0", shield="none"), monitor=False)
        obs, _ = env.reset(seed=0)
        a, _ = ref.predict(obs)
        assert a.dtype == np.float32 and a.tolist() == [1.0]  # F = 2 at p = 0
        ref._law = lambda x: np.array([-1.0])
        assert ref.predict(obs)[0].tolist() == [-1.0]
        ref._law = lambda x: np.array([0.5])  # the middle of the bounds
        assert ref.predict(obs)[0].tolist() == [0.0]
    finally:
        gym.registry.pop("test/AsymmetricCart-v0", None)
