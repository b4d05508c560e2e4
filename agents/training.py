"""Train SB3 agents (PPO, SAC, TD3) with or without the shield; checkpoints and resume.

A run directory holds::

    config.yaml          resolved config (a resume reads it back)
    episodes.csv         one row per training episode (agents.callbacks.EPISODE_FIELDS)
    checkpoints/         model_<steps>.zip (+ replay_<steps>.pkl off-policy), newest kept
    logs/segment_<k>/    SB3 logger output of each (resumed) segment: progress.csv, TensorBoard
    final_model.zip      the trained model
    eval.json, eval.csv  final evaluation with and without the shield (eval_episodes > 0)
    result.json          summary of training and evaluation (deterministic: no wall times)
    timing.json          wall time (kept apart so result files compare equal across runs)
    code.json            what trained it: a hash of the packages' sources and the versions of
                         the libraries the numbers depend on (a grid reuses a finished cell
                         only for the same config and the same code)
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from agents._io import atomic_write_json, atomic_write_text, read_csv
from agents.callbacks import (
    AtomicCheckpointCallback,
    SafetyCallback,
    TqdmCallback,
    latest_checkpoint,
    trim_episode_log,
    trim_progress_logs,
    write_progress,
)
from agents.config import RESUMABLE_KEYS, TrainConfig, algo_class, as_overrides, deep_merge
from agents.envs import EnvConfig, make_env
from agents.errors import CheckpointNotFoundError, ConfigError, TrainingInterrupted
from agents.evaluation import evaluate_settings

__all__ = [
    "TrainResult",
    "load_run_config",
    "resume_config",
    "train",
    "training_summary",
    "validate",
]


@dataclass(frozen=True)
class TrainResult:
    """What :func:`train` produced.

    Attributes:
        run_dir: the run directory.
        model: the trained SB3 model.
        num_timesteps: decisions trained in total (including resumed segments).
        summary: the content of ``result.json``.
    """

    run_dir: Path
    model: Any
    num_timesteps: int
    summary: dict[str, Any]


def load_run_config(run_dir: str | Path) -> TrainConfig:
    """The resolved config saved in ``run_dir/config.yaml``."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise CheckpointNotFoundError(f"{str(path)!r} not found: not a run directory")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        reason = str(exc).splitlines()[0]
        raise ConfigError(f"{str(path)!r} is corrupt ({reason}); the run cannot resume") from None
    return TrainConfig.from_dict(data)


def resume_config(
    run_dir: str | Path, overrides: Mapping[str, Any] | Iterable[str] | None = None
) -> TrainConfig:
    """The saved config of ``run_dir`` with ``overrides`` (e.g. a larger ``total_timesteps``).

    Only :data:`~agents.config.RESUMABLE_KEYS` may change: a resumed run trains what it
    trained (env, shield, algorithm, hyperparameters, seed), or its records would lie.
    """
    saved = load_run_config(run_dir)
    base = saved.to_dict()
    extra = as_overrides(overrides)
    if "out" in extra and str(extra["out"]) != str(run_dir):
        raise ConfigError("a resumed run stays in its directory; drop the 'out' override")
    merged = deep_merge(base, extra)
    changed = sorted(k for k in merged if k not in RESUMABLE_KEYS and merged[k] != base.get(k))
    if changed:
        what = ", ".join(f"{k} ({base.get(k)!r} -> {merged[k]!r})" for k in changed)
        raise ConfigError(
            f"a resumed run cannot change what it trains: {what}; start a new run for that. "
            f"Allowed on resume: {', '.join(sorted(RESUMABLE_KEYS - {'out'}))}"
        )
    return TrainConfig.from_dict({**merged, "out": str(run_dir)})


def validate(config: TrainConfig) -> None:
    """Build the training env and every evaluation env once, before training (``train`` then
    builds the model before it writes anything). Any bad setting raises
    :class:`~agents.errors.ConfigError` with one line, so no training time is wasted on a run
    whose evaluation would fail."""
    env_cfg = config.env_config()
    make_env(env_cfg, monitor=False).close()
    if config.eval_episodes > 0:
        from agents.evaluation import evaluation_configs

        try:
            configs = evaluation_configs(
                env_cfg, config.eval_shields, config.eval_env_kwargs, config.eval_shield_kwargs
            )
        except ConfigError as exc:
            raise ConfigError(f"evaluation: {exc}") from None
        for s, cfg in configs:
            try:
                make_env(cfg, monitor=False).close()
            except ConfigError as exc:
                msg = str(exc)
                if s != config.shield:  # its settings come from eval_shield_kwargs
                    msg = msg.replace(
                        "shield_kwargs.certify=warn to train with it anyway",
                        f"eval_shield_kwargs.{s}.certify=warn to test it anyway",
                    )
                where = (
                    "eval_env_kwargs"  # the evaluation's env settings are the bad ones
                    if msg.startswith("bad env_kwargs")
                    else f"evaluation with the test-time shield {s!r}"
                )
                raise ConfigError(f"{where}: {msg}") from None


def train(
    config: TrainConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress_bar: bool = False,
    extra_callback: Callable[[], Any] | None = None,
) -> TrainResult:
    """Train ``config`` into ``config.out``; all checks run before the first training step.

    Args:
        config: the run (see :class:`agents.config.TrainConfig`).
        resume: continue from the newest checkpoint in ``config.out/checkpoints`` with the step
            count it holds (``reset_num_timesteps=False``), appending to the logs.
            :class:`~agents.errors.CheckpointNotFoundError` if there is none.
        overwrite: delete an existing run directory first (otherwise a directory that already
            holds checkpoints is refused, so a run is never silently mixed with another).
        progress_bar: show a tqdm bar.
        extra_callback: factory of one more SB3 callback (tests).
    """
    if not isinstance(config, TrainConfig):
        raise ConfigError(f"train() needs a TrainConfig, got {type(config).__name__}")
    run_dir = Path(config.out)
    ckpt_dir = run_dir / "checkpoints"
    start: tuple[Path, int] | None = None
    if resume:
        start = latest_checkpoint(ckpt_dir, off_policy=config.off_policy)
        if start is None:
            raise CheckpointNotFoundError(
                f"cannot resume: no valid checkpoint (model_<steps>.zip) in {str(ckpt_dir)!r}"
            )
        if start[1] > 0 and not (run_dir / "episodes.csv").exists():
            raise ConfigError(
                f"cannot resume: {str(run_dir / 'episodes.csv')!r} is missing, so the run's "
                f"episode counters cannot continue from the checkpoint's {start[1]} decisions; "
                "restore the file, or start again with --overwrite"
            )
        if start[1] >= config.total_timesteps and (run_dir / "result.json").exists():
            raise ConfigError(
                f"checkpoint {start[0].name} already has {start[1]} steps >= total_timesteps "
                f"{config.total_timesteps}; raise total_timesteps to train further"
            )
        # A checkpoint at the budget without result.json: the run stopped after training (in
        # its final evaluation, say); resuming skips the learning and finishes the run.
    elif latest_checkpoint(ckpt_dir, check=False) is not None or (run_dir / "result.json").exists():
        if not overwrite:
            raise ConfigError(
                f"{str(run_dir)!r} already holds a run; pass resume=True (--resume) to continue "
                "it or overwrite=True (--overwrite) to start again"
            )
        shutil.rmtree(run_dir)

    run_dir.mkdir(parents=True, exist_ok=True)
    write_progress(run_dir, "building", 0 if start is None else start[1])
    import torch
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv

    # One thread per worker: the networks are tiny and parallel runs share two cores.
    torch.set_num_threads(config.torch_threads)
    env_cfg = config.env_config()
    validate(config)  # bad env, shield, evaluation or model settings fail here, not mid-run
    cls = algo_class(config.algo)
    if config.shield_imitation > 0:
        from agents.imitation import ShieldImitationPPO

        cls = ShieldImitationPPO

    venv = DummyVecEnv([lambda: _training_env(env_cfg, config.reward_scale)] * config.n_envs)
    if start is not None:
        trim_episode_log(run_dir, start[1])
        trim_progress_logs(run_dir / "logs", start[1])
        model = cls.load(start[0], env=venv, device="cpu")
        replay = ckpt_dir / f"replay_{start[1]}.pkl"
        if config.off_policy:
            if not replay.exists():
                raise CheckpointNotFoundError(f"replay buffer {str(replay)!r} is missing")
            model.load_replay_buffer(replay)
        # SB3 does not store the env seeds; seed the fresh envs from the step count so a resumed
        # run does not replay the first episodes' disturbances.
        venv.seed(config.seed + start[1])
    else:
        kwargs: dict[str, Any] = dict(config.algo_kwargs)
        if config.action_noise_std is not None:
            dim = int(np.prod(venv.action_space.shape or (1,)))
            kwargs["action_noise"] = NormalActionNoise(
                np.zeros(dim), np.full(dim, float(config.action_noise_std))
            )
        if config.shield_imitation > 0:
            kwargs["imitation_coef"] = float(config.shield_imitation)
        try:
            model = cls(
                config.policy,
                venv,
                seed=config.seed,
                device="cpu",
                policy_kwargs=dict(config.policy_kwargs) or None,
                verbose=0,
                **kwargs,
            )
        except (TypeError, ValueError, KeyError, AssertionError, AttributeError) as exc:
            venv.close()
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(
                f"cannot build {config.algo} with policy {config.policy!r}, policy_kwargs "
                f"{dict(config.policy_kwargs)!r} and algo_kwargs {dict(config.algo_kwargs)!r}: "
                f"{reason}"
            ) from None
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", config_text(config))
    model.set_logger(_logger(run_dir, config, 0 if start is None else start[1]))

    safety = SafetyCallback(run_dir, step_log=config.step_log)
    ckpt = AtomicCheckpointCallback(
        ckpt_dir,
        config.checkpoint_freq,
        save_replay_buffer=config.off_policy,
        keep=config.keep_checkpoints,
    )
    callbacks: list[Any] = [safety, ckpt]
    if progress_bar:
        callbacks.append(TqdmCallback(config.total_timesteps, safety, desc=run_dir.name))
    if extra_callback is not None:
        callbacks.append(extra_callback())
    stop = _StopOnSignal()
    callbacks.append(stop)
    done = 0 if start is None else start[1]
    t0 = time.perf_counter()
    try:
        if done < config.total_timesteps:
            with stop.handling():
                model.learn(
                    total_timesteps=config.total_timesteps - done,
                    callback=CallbackList(callbacks),
                    reset_num_timesteps=start is None,
                )
    finally:
        safety.close()
    train_time = time.perf_counter() - t0
    if stop.signal_name is not None:  # a checkpoint of what was trained, then a clear stop
        if stop.cut and not config.off_policy:
            # PPO trains whole rollouts: the steps of the one cut short trained nothing, so the
            # checkpoint counts up to its start (a resumed run then ends where an
            # uninterrupted one does, and its episode log is trimmed to that count)
            model.num_timesteps = stop.rollout_start
        saved = ckpt.save()
        venv.close()
        raise TrainingInterrupted(str(run_dir), _steps_of(saved), stop.signal_name)
    if done < config.total_timesteps:  # else the resumed checkpoint is the last one
        ckpt.save()
    model.save(run_dir / "final_model.zip")
    venv.close()

    summary: dict[str, Any] = {
        "config": config.to_dict(),
        "num_timesteps": int(model.num_timesteps),
        # the finished episodes' totals (episodes.csv) and the ones still running at the end
        "training": {**training_summary(run_dir), **safety.unfinished()},
    }
    if config.eval_episodes > 0:
        write_progress(run_dir, "evaluating", int(model.num_timesteps))
        t1 = time.perf_counter()
        report = evaluate_settings(
            model,
            env_cfg,
            shields=config.eval_shields,
            episodes=config.eval_episodes,
            seed=config.eval_seed,
            env_kwargs=config.eval_env_kwargs,
            out_dir=run_dir,
            shield_kwargs=config.eval_shield_kwargs,
        )
        summary["evaluation"] = report["summary"]
        eval_time = time.perf_counter() - t1
    else:
        eval_time = 0.0
    atomic_write_json(run_dir / "code.json", code_version(config.env))
    atomic_write_json(run_dir / "result.json", summary)
    atomic_write_json(run_dir / "timing.json", {"train_s": train_time, "eval_s": eval_time})
    write_progress(run_dir, "done", int(model.num_timesteps))
    return TrainResult(run_dir, model, int(model.num_timesteps), summary)


def config_text(config: TrainConfig) -> str:
    """The text of a run's ``config.yaml`` (what a resume reads back and a grid compares)."""
    return yaml.safe_dump(config.to_dict(), sort_keys=True)


#: Libraries whose version can change a run's numbers.
_VERSIONED = ("numpy", "scipy", "sympy", "torch", "stable_baselines3", "gymnasium", "proxsuite")


def code_version(env: str | None = None) -> dict[str, Any]:
    """``{"sources": sha256 of every .py file of agents, shields and esor_gym (paths and bytes,
    sorted), "packages": {name: version}}``: what a run's numbers depend on besides its
    config. With ``env`` a user's env (not one of esor_gym's), ``"env_sources"`` adds the
    sha256 of the files that define it (the module of a ``module:id``, the entry point's
    source file), read afresh on every call, so a finished grid cell is retrained after its
    env's code changed."""
    import hashlib

    out: dict[str, Any] = dict(_package_version())
    files = _env_source_files(env, _ROOT) if env is not None else []
    if files:
        env_digest = hashlib.sha256()
        for path in files:
            env_digest.update(path.name.encode())
            env_digest.update(path.read_bytes())
        out["env_sources"] = env_digest.hexdigest()
    return out


#: The repository root (the folder of the agents, shields and esor_gym packages).
_ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def _package_version() -> dict[str, Any]:
    """The package part of :func:`code_version` (computed once per process)."""
    import hashlib
    from importlib import metadata

    digest = hashlib.sha256()
    for package in ("agents", "shields", "esor_gym"):
        for path in sorted((_ROOT / package).rglob("*.py")):
            digest.update(path.relative_to(_ROOT).as_posix().encode())
            digest.update(path.read_bytes())
    versions: dict[str, str | None] = {}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name.replace("_", "-"))
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"sources": digest.hexdigest(), "packages": versions}


def _env_source_files(env: str, root: Path) -> list[Path]:
    """The source files of a user's env outside this repository's packages: the module named
    by a ``module:id`` and the file of the registered entry point, and, where either lives in a
    package, every ``.py`` file of that top-level package (the helpers it imports); sorted,
    existing only. Installed packages (site-packages) are covered by their versions."""
    import importlib
    import inspect

    import gymnasium as gym

    from agents.envs import resolve_env_id

    full = resolve_env_id(env)
    module, _, env_id = full.rpartition(":")
    found: set[Path] = set()
    objects: list[Any] = []
    if module:
        objects.append(importlib.import_module(module))
    try:
        entry = gym.spec(env_id).entry_point
    except gym.error.Error:
        entry = None
    if isinstance(entry, str):
        mod_name, _, attr = entry.partition(":")
        try:
            objects.append(getattr(importlib.import_module(mod_name), attr))
        except (ImportError, AttributeError):
            pass
    elif entry is not None:
        objects.append(entry)
    for obj in objects:
        try:
            source = inspect.getsourcefile(obj)
        except TypeError:  # a builtin or a C extension: nothing to hash
            source = None
        if source is None:
            continue
        path = Path(source).resolve()
        if not path.is_file() or "site-packages" in path.parts:
            continue
        if any(path.is_relative_to(root / p) for p in ("agents", "shields", "esor_gym")):
            continue
        found.add(path)
        module_name = obj.__name__ if inspect.ismodule(obj) else getattr(obj, "__module__", "")
        top = str(module_name).split(".")[0]
        package = importlib.import_module(top) if top else None
        package_file = getattr(package, "__file__", None)
        if package_file is not None and Path(package_file).name == "__init__.py":
            found.update(p.resolve() for p in Path(package_file).parent.rglob("*.py"))
    return sorted(found)


class _StopOnSignal(BaseCallback):
    """Turns SIGINT/SIGTERM during ``learn`` into a clean stop at the next step.

    The handlers are installed only around ``learn`` and only in the main thread (signals are
    delivered there); the previous handlers are restored afterwards.
    """

    def __init__(self) -> None:
        super().__init__()
        self.signal_name: str | None = None
        #: the step count at the start of the current rollout (on-policy algorithms train on
        #: whole rollouts: a stop inside one has trained on nothing after it)
        self.rollout_start = 0
        #: whether the stop cut a rollout short (a signal during the last update does not)
        self.cut = False

    @contextlib.contextmanager
    def handling(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {}

        def handler(signum: int, frame: Any) -> None:
            self.signal_name = signal.Signals(signum).name

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
        try:
            yield
        finally:
            for sig, h in previous.items():
                signal.signal(sig, h)

    def _on_rollout_start(self) -> None:
        self.rollout_start = self.num_timesteps

    def _on_step(self) -> bool:
        if self.signal_name is None:
            return True
        self.cut = True
        return False


def _steps_of(path: Path) -> int:
    return int(path.stem.split("_")[-1])


def _logger(run_dir: Path, config: TrainConfig, resumed_at: int) -> Any:
    """SB3's logger for this segment: ``logs/segment_<k>/progress.csv`` and one TensorBoard
    folder for the whole run, continued with ``purge_step`` at the resumed step count so the
    steps trained again replace the ones logged past the checkpoint instead of repeating."""
    from stable_baselines3.common.logger import CSVOutputFormat, Logger, TensorBoardOutputFormat

    logs = run_dir / "logs"
    segment = len(list(logs.glob("segment_*"))) if logs.exists() else 0
    folder = logs / f"segment_{segment}"
    folder.mkdir(parents=True, exist_ok=True)
    formats: list[Any] = [CSVOutputFormat(str(folder / "progress.csv"))]
    if config.tensorboard and importlib.util.find_spec("tensorboard") is not None:
        from torch.utils.tensorboard import SummaryWriter

        tb = TensorBoardOutputFormat.__new__(TensorBoardOutputFormat)
        tb.writer = SummaryWriter(
            log_dir=str(logs / "tensorboard"), purge_step=resumed_at if resumed_at else None
        )
        tb._is_closed = False
        formats.append(tb)
    return Logger(folder=str(folder), output_formats=formats)


def _training_env(env_cfg: EnvConfig, reward_scale: float) -> gym.Env:
    """:func:`make_env` with the reward the algorithm sees scaled by ``reward_scale`` (outside
    the ``Monitor``: episode returns are logged unscaled)."""
    env = make_env(env_cfg)
    if reward_scale != 1.0:
        env = gym.wrappers.TransformReward(env, lambda r: reward_scale * float(r))
    return env


def _task_return(row: dict[str, float]) -> float:
    return row["return"] + row.get("penalty", 0.0)


def training_summary(run_dir: str | Path, tail: float = 0.1) -> dict[str, float]:
    """Totals of ``episodes.csv``: cost, violating episodes, interventions, final return.

    ``final_return`` is the mean over the last ``tail`` fraction of the episodes (at least 1),
    of the task's return: an intervention penalty (``penalty`` column) is added back, so that
    runs with and without it compare in the same reward.
    """
    path = Path(run_dir) / "episodes.csv"
    rows = read_csv(path) if path.exists() else []
    if not rows:
        nan = float("nan")
        return {"episodes": 0, "total_cost": 0.0, "violated_episodes": 0.0, "interventions": 0.0,
                "infeasible": 0.0, "intervention_rate": nan, "final_return": nan, "penalty": 0.0,
                "first_return": nan}  # fmt: skip
    n_tail = max(1, round(tail * len(rows)))
    periods = sum(r["periods"] for r in rows)
    return {
        "episodes": len(rows),
        "total_cost": sum(r["cost"] for r in rows),
        "violated_episodes": sum(r["violated"] for r in rows),
        "interventions": sum(r["interventions"] for r in rows),
        "infeasible": sum(r["infeasible"] for r in rows),
        "intervention_rate": sum(r["interventions"] for r in rows) / periods if periods else 0.0,
        "final_return": float(np.mean([_task_return(r) for r in rows[-n_tail:]])),
        "first_return": float(np.mean([_task_return(r) for r in rows[:n_tail]])),
        "penalty": sum(r.get("penalty", 0.0) for r in rows),
    }
