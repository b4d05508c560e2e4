"""Training runs lose nothing: signals, resume logs, corrupt files, config checks, file modes."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.callbacks import BaseCallback

from agents.config import load_config
from agents.errors import AgentsWarning, CheckpointNotFoundError, ConfigError, TrainingInterrupted
from agents.training import resume_config, train

REPO = Path(__file__).resolve().parents[1]
TINY = {
    "env": "acc",
    "algo": "ppo",
    "shield": "esor",
    "n_envs": 1,
    "action_repeat": 10,
    "eval_episodes": 0,
    "checkpoint_freq": 100,
    "keep_checkpoints": 3,
    "tensorboard": False,
    "policy_kwargs": {"net_arch": [16]},
    "algo_kwargs": {"n_steps": 100, "batch_size": 50, "n_epochs": 1},
}


def tiny(tmp_path: Path, **extra: object):
    return load_config(overrides={**TINY, "out": str(tmp_path / "run"), **extra})


class _Signal(BaseCallback):
    """Delivers a signal to this process at a given step (as a user's Ctrl-C would)."""

    def __init__(self, at: int, sig: int = signal.SIGINT) -> None:
        super().__init__()
        self.at, self.sig = at, sig

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            signal.raise_signal(self.sig)
        return True


def _episodes(run: Path) -> list[dict[str, str]]:
    with open(run / "episodes.csv", newline="") as fh:
        return list(csv.DictReader(fh))


# -- 6. SIGINT / SIGTERM -----------------------------------------------------------------------
def test_sigint_saves_a_checkpoint_and_the_run_resumes(tmp_path: Path) -> None:
    cfg = tiny(tmp_path, total_timesteps=600)
    before = signal.getsignal(signal.SIGINT)  # Python's default, or SIG_IGN in a background job
    with pytest.raises(TrainingInterrupted, match=r"resume with: python scripts/train.py"):
        train(cfg, extra_callback=lambda: _Signal(250))
    run = tmp_path / "run"
    steps = sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("model_*.zip"))
    # PPO trains whole rollouts of 100: the one the signal cut short (200-250) trained
    # nothing, so the checkpoint counts the 200 decisions trained on, and the resumed run ends
    # at 600, where an uninterrupted one does (it used to count 250 and end at 650).
    assert steps[-1] == 200
    assert [int(float(r["timesteps"])) for r in _episodes(run)] == [200]
    result = train(resume_config(run), resume=True)
    assert result.num_timesteps == 600
    rows = _episodes(run)
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert signal.getsignal(signal.SIGINT) is before  # restored


def test_sigterm_ends_the_script_with_a_one_line_message(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        str(REPO / "scripts" / "train.py"),
        "--env", "acc", "--algo", "ppo", "--shield", "none", "--out", str(run),
        "--no-progress", "--set", "total_timesteps=200000", "eval_episodes=0",
        "tensorboard=false", "checkpoint_freq=100000", "action_repeat=10",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=REPO)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        path = run / "episodes.csv"
        if path.exists() and path.read_text().count("\n") >= 2:  # header and one episode
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert lines[-1].startswith("SIGTERM: training stopped at ")
    assert f"--resume {run}" in lines[-1] and "Traceback" not in err
    assert list((run / "checkpoints").glob("model_*.zip"))


# -- 7. resumed logs continue without repeating steps -----------------------------------------
def test_resume_trims_progress_csv_and_purges_tensorboard(tmp_path: Path) -> None:
    cfg = tiny(tmp_path, total_timesteps=500, tensorboard=True)
    train(cfg)
    run = tmp_path / "run"
    (run / "checkpoints" / "model_500.zip").unlink()  # as if the run died after logging 500
    train(resume_config(run, ["total_timesteps=700"]), resume=True)
    steps = []
    for seg in sorted((run / "logs").glob("segment_*/progress.csv")):
        with open(seg, newline="") as fh:
            steps += [int(float(r["time/total_timesteps"])) for r in csv.DictReader(fh)]
    assert steps == sorted(steps) and len(steps) == len(set(steps)) and steps[-1] == 700
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "logs" / "tensorboard"))
    acc.Reload()
    tag = "time/fps" if "time/fps" in acc.Tags()["scalars"] else acc.Tags()["scalars"][0]
    tb_steps = [e.step for e in acc.Scalars(tag)]
    assert tb_steps == sorted(tb_steps) and len(tb_steps) == len(set(tb_steps))


# -- 8. corrupt files ----------------------------------------------------------------------------
def test_corrupt_newest_checkpoint_falls_back_and_says_so(tmp_path: Path) -> None:
    train(tiny(tmp_path, total_timesteps=300))
    run = tmp_path / "run"
    (run / "checkpoints" / "model_300.zip").write_bytes(b"")  # empty, as a full disk leaves it
    with pytest.warns(AgentsWarning, match=r"skipped model_300.zip \(empty\); resuming from "):
        result = train(resume_config(run, ["total_timesteps=400"]), resume=True)
    assert result.num_timesteps == 400
    (run / "checkpoints" / "model_400.zip").write_bytes(b"PK\x03\x04 truncated")
    with pytest.warns(AgentsWarning, match="not a valid zip"):
        train(resume_config(run, ["total_timesteps=500"]), resume=True)


def test_torn_last_csv_row_is_repaired_and_a_missing_log_refused(tmp_path: Path) -> None:
    cfg = tiny(tmp_path, total_timesteps=400)
    with pytest.raises(TrainingInterrupted):
        train(cfg, extra_callback=lambda: _Signal(350))
    run = tmp_path / "run"
    with open(run / "episodes.csv", "a") as fh:
        fh.write("3,380,-12.5,20")  # an interrupted write: a torn row, no newline
    with pytest.warns(AgentsWarning, match="dropped 1 incomplete row"):
        train(resume_config(run, ["total_timesteps=500"]), resume=True)
    rows = _episodes(run)
    assert all(None not in r.values() for r in rows) and rows[-1]["episode"] == str(len(rows))
    (run / "episodes.csv").unlink()
    with pytest.raises(ConfigError, match=r"episodes\.csv.*missing"):
        train(resume_config(run, ["total_timesteps=600"]), resume=True)


# -- 9. resume changes nothing that is trained ---------------------------------------------------
def test_resume_refuses_overrides_that_change_what_is_trained(tmp_path: Path) -> None:
    cfg = tiny(tmp_path, total_timesteps=200)
    train(cfg)
    run = tmp_path / "run"
    for bad in (["shield=none"], ["algo=sac"], ["seed=3"], ["env=segway"], ["action_repeat=5"]):
        with pytest.raises(ConfigError, match="cannot change what it trains"):
            resume_config(run, bad)
    ok = resume_config(run, ["total_timesteps=400", "eval_episodes=2", "tensorboard=true"])
    assert ok.total_timesteps == 400 and ok.shield == "esor"


# -- 10. the whole config is checked before training ---------------------------------------------
@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ({"eval_episodes": 1, "eval_env_kwargs": {"bogus": 1}}, "eval_env_kwargs"),
        ({"eval_shields": "esor"}, "eval_shields must be a list"),
        ({"policy_kwargs": {"net_arch": "big"}}, "cannot build ppo"),
        ({"policy_kwargs": {"net_arhc": [16]}}, "cannot build ppo"),
        ({"env_kwargs": {"noise_std": "abc"}}, "bad env_kwargs"),
        ({"env_kwargs": {"dt": 0}}, "bad env_kwargs"),
    ],
)
def test_bad_configs_fail_before_training(tmp_path: Path, extra: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        train(tiny(tmp_path, **extra))
    assert not (tmp_path / "run" / "episodes.csv").exists()


def test_train_script_reports_bad_input_in_one_line(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("env: [unclosed\n")
    (run / "checkpoints").mkdir()
    cases = (
        ["--resume", str(run)],
        ["--env", "acc", "--out", str(tmp_path / "x"), "--set", "eval_env_kwargs.bogus=1"],
        ["--env", "acc", "--out", str(tmp_path / "y"), "--set", "policy_kwargs.net_arch=big"],
    )
    # the three scripts at once: each spends its seconds importing torch
    procs = [
        subprocess.Popen(
            [sys.executable, str(REPO / "scripts" / "train.py"), "--no-progress", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        for args in cases
    ]
    try:
        for args, proc in zip(cases, procs, strict=True):
            _, stderr = proc.communicate(timeout=120)
            lines = stderr.strip().splitlines()
            assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (
                args,
                stderr,
            )
    finally:  # none left running after a failure
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


# -- 11. results files get the user's mode ------------------------------------------------------
def test_results_files_have_the_users_mode(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        train(tiny(tmp_path, total_timesteps=200))
    finally:
        os.umask(old)
    run = tmp_path / "run"
    for name in ("result.json", "config.yaml", "timing.json"):
        assert (run / name).stat().st_mode & 0o777 == 0o644, name
    with pytest.raises(CheckpointNotFoundError):
        resume_config(tmp_path / "nowhere")


# -- 12. the rl-zoo3 files build what they name --------------------------------------------------
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_zoo_hyperparameter_files_build_their_wrappers_and_safety_callback(
    algo: str, tmp_path: Path
) -> None:
    """What rl-zoo3 does with the files: import each wrapper and callback by name and build it
    with its keyword arguments (the Segway's shield states certify=warn)."""
    import importlib
    import warnings

    import gymnasium as gym
    import yaml

    from agents.callbacks import SafetyCallback

    def load(name: str):
        module, _, cls = name.rpartition(".")
        return getattr(importlib.import_module(module), cls)

    conf = yaml.safe_load((REPO / "agents" / "configs" / "zoo" / f"{algo}.yml").read_text())
    assert set(conf) == {"esor_gym/ACC-v0", "esor_gym/Segway-v0"}
    for env_id, hp in conf.items():
        env = gym.make(env_id)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for entry in hp["env_wrapper"]:
                ((name, kwargs),) = entry.items()
                env = load(name)(env, **(kwargs or {}))
        env.reset(seed=0)
        *_, info = env.step(env.action_space.sample())
        assert {"cost", "period_interventions", "periods"} <= set(info)
        ((cb_name, cb_kwargs),) = hp["callback"][0].items()
        cb = load(cb_name)(**cb_kwargs)
        assert isinstance(cb, SafetyCallback)
        assert "ppo" in cb_kwargs["log_dir"] or "sac" in cb_kwargs["log_dir"]


# -- 15. progress: an accurate total and the phase ----------------------------------------------
def test_progress_reports_phases_and_never_passes_the_budget(tmp_path: Path) -> None:
    import json

    from agents.callbacks import write_progress
    from agents.sweep import read_progress

    cells = [tiny(tmp_path / f"c{k}", total_timesteps=200) for k in range(4)]
    for c in cells:
        Path(c.out).mkdir(parents=True)
    write_progress(cells[0].out, "training", 250)  # PPO's last rollout went past its budget
    write_progress(cells[1].out, "evaluating", 200)
    write_progress(cells[2].out, "training", 120)
    done, phases = read_progress(cells)  # cells[3] has not written anything yet
    assert done == 200 + 200 + 120 and phases == {
        "building": 1, "training": 2, "evaluating": 1, "done": 0,
    }  # fmt: skip

    seen = []

    class Probe(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls in (1, 300):
                path = tmp_path / "run" / "progress.json"
                seen.append(json.loads(path.read_text())["phase"])
            return True

    train(tiny(tmp_path, total_timesteps=400, eval_episodes=1), extra_callback=Probe)
    final = json.loads((tmp_path / "run" / "progress.json").read_text())
    assert seen == ["training", "training"] and final == {"phase": "done", "timesteps": 400}


def test_a_dotted_env_kwargs_override_changes_only_its_key() -> None:
    """``env_kwargs.noise_std=0`` reaches into the packaged env kwargs (the docstring's dotted
    keys); it used to replace them all, so training ran the default scenario while the
    evaluation kept the random families. A whole ``env_kwargs`` mapping still replaces."""
    from agents.config import load_config
    from agents.training import config_text

    packaged = dict(load_config(overrides=["env=acc"]).env_kwargs)
    assert packaged and "noise_std" not in packaged
    dotted = load_config(overrides=["env=acc", "env_kwargs.noise_std=0.0"])
    assert dict(dotted.env_kwargs) == {**packaged, "noise_std": 0.0}
    whole = load_config(overrides={"env": "acc", "env_kwargs": {"noise_std": 0.0}})
    assert dict(whole.env_kwargs) == {"noise_std": 0.0}
    assert "noise_std: 0.0" in config_text(dotted)  # plain mappings: YAML writes them


@pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")
def test_a_test_time_baseline_gets_settings_of_its_own() -> None:
    """Testing an esor run also with the uncertified ``nominal`` baseline: the refusal names
    the key that lets it run (it advised shield_kwargs.certify=warn, which never reached the
    test-time shield), and ``eval_shield_kwargs.nominal.certify=warn`` runs it."""
    from agents.config import load_config
    from agents.evaluation import evaluation_configs
    from agents.training import validate

    over = ["env=point_mass", "shield=esor", "eval_shields=[none, nominal]", "eval_episodes=1"]
    with pytest.raises(
        ConfigError, match=r"test-time shield 'nominal'.*eval_shield_kwargs\.nominal\.certify=warn"
    ):
        validate(load_config(overrides=over))
    cfg = load_config(overrides=[*over, "eval_shield_kwargs.nominal.certify=warn"])
    validate(cfg)
    arms = dict(
        evaluation_configs(cfg.env_config(), cfg.eval_shields, None, cfg.eval_shield_kwargs)
    )
    assert arms["nominal"].shield_kwargs["certify"] == "warn" and not arms["none"].shield_kwargs
    with pytest.raises(ConfigError, match="not test-time settings"):
        validate(load_config(overrides=[*over, "eval_shield_kwargs.dob.certify=warn"]))


def test_a_signal_in_the_first_rollout_resumes_to_a_finished_run(tmp_path: Path) -> None:
    """A signal inside the first PPO rollout checkpoints 0 trained steps; the resume trims the
    episode log to its header and must not write a second one (training_summary then failed
    on a header row, after the whole budget had trained)."""
    cfg = tiny(tmp_path, total_timesteps=300)
    with pytest.raises(TrainingInterrupted):
        train(cfg, extra_callback=lambda: _Signal(10))
    run = tmp_path / "run"
    assert sorted(p.name for p in (run / "checkpoints").glob("model_*.zip")) == ["model_0.zip"]
    result = train(resume_config(run), resume=True)
    assert result.num_timesteps == 300
    lines = (run / "episodes.csv").read_text().splitlines()
    assert sum(ln.startswith("episode,") for ln in lines) == 1 and len(lines) > 1


class _SignalAfterCollecting(BaseCallback):
    """Delivers a signal once the last rollout is collected, i.e. during its update."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total = total

    def _on_rollout_end(self) -> None:
        if self.num_timesteps >= self.total:
            signal.raise_signal(signal.SIGINT)

    def _on_step(self) -> bool:
        return True


def test_a_signal_during_the_last_update_keeps_the_trained_steps(tmp_path: Path) -> None:
    """No rollout was cut: the last one was collected and trained, so the checkpoint counts
    its steps (rolling back to its start would retrain it on a resume)."""
    cfg = tiny(tmp_path, total_timesteps=300)
    with pytest.raises(TrainingInterrupted):
        train(cfg, extra_callback=lambda: _SignalAfterCollecting(300))
    run = tmp_path / "run"
    steps = sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("model_*.zip"))
    assert steps[-1] == 300


def test_a_dotted_override_with_a_mapping_value_replaces_that_mapping() -> None:
    """``env_kwargs.lead_profile={...}`` names the profile whole: the packaged profile's other
    keys must not leak into it (they made a StopAndGo with RandomStopAndGo's keys)."""
    from agents.config import load_config

    cfg = load_config(
        overrides=["env=acc", "env_kwargs.lead_profile={class: StopAndGo, v_high: 18.0}"]
    )
    assert dict(cfg.env_kwargs["lead_profile"]) == {"class": "StopAndGo", "v_high": 18.0}
    assert cfg.env_kwargs["disturbance"] == "random"  # the packaged rest stays
