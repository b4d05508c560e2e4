"""Evaluation of a trained policy on randomised admissible disturbances, with and without shield.

Episode ``i`` of every test setting uses ``reset(seed=seed + i)``, so the shielded and the
unshielded evaluation of one policy face the same disturbance draws.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents._io import atomic_write_csv, atomic_write_json
from agents.envs import EnvConfig, make_env
from agents.errors import ConfigError

__all__ = [
    "ACC_FOLLOWABLE_LEAD",
    "EVAL_ENV_KWARGS",
    "EpisodeResult",
    "evaluate",
    "evaluate_run",
    "evaluate_settings",
    "evaluation_configs",
    "summarise",
]

#: A lead-speed family for training and evaluation: it slows to 60-90 % of a 16-20 m/s cruise
#: speed at up to 1 m/s^2 (a speed drop of at least 1.6 m/s, so the ramps' curvature is
#: declared: ``Bound.rate2`` = 2 * 1^2 / 1.6). With ``d0`` up to 0.2 g pushing forward only
#: 0.3 g - 0.2 g = 0.98 m/s^2 of braking are certain, and the certified shield keeps the gap
#: for a lead that might brake at 1 m/s^2 down to 9.6 m/s (the env's default start leaves it).
ACC_FOLLOWABLE_LEAD: dict[str, Any] = {
    "class": "RandomStopAndGo",
    "v_high": [16.0, 20.0],
    "v_low_fraction": [0.6, 0.9],
    "accel": [0.2, 1.0],
}
#: Randomised admissible disturbances for testing: the random families keep the paper's bounds.
EVAL_ENV_KWARGS: dict[str, dict[str, Any]] = {
    "esor_gym/ACC-v0": {"disturbance": "random", "lead_profile": ACC_FOLLOWABLE_LEAD},
    "esor_gym/Segway-v0": {"disturbance": "random"},
    "esor_gym/PointMass-v0": {"wind": "random"},
}


@dataclass(frozen=True)
class EpisodeResult:
    """One evaluation episode.

    Attributes:
        shield: the test-time shield (``none`` or a method).
        episode: index; the env was reset with ``seed + episode``.
        seed: the reset seed.
        ret: undiscounted return.
        decisions: policy steps; ``periods``: control periods ``dt``.
        cost: periods with ``h < 0``; ``violated``: cost > 0.
        h_min: smallest true barrier value.
        terminated: collision (ACC, point mass), fall (Segway) or leaving the arena.
        interventions, infeasible: shield counts over the episode (0 without a shield).
        intervention_rate: interventions per period.
    """

    shield: str
    episode: int
    seed: int
    ret: float
    decisions: int
    periods: int
    cost: float
    violated: bool
    h_min: float
    terminated: bool
    interventions: int
    infeasible: int
    intervention_rate: float


def evaluate(
    model: Any,
    env_config: EnvConfig,
    *,
    episodes: int = 10,
    seed: int = 10_000,
    deterministic: bool = True,
) -> list[EpisodeResult]:
    """Run ``episodes`` episodes of ``model`` (SB3 ``predict``) on the env of ``env_config``."""
    env = make_env(env_config, monitor=False)
    results = []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            ret = cost = 0.0
            h_min = math.inf
            decisions = periods = interventions = infeasible = 0
            terminated = truncated = False
            while not (terminated or truncated):
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, reward, terminated, truncated, info = env.step(np.asarray(action))
                ret += float(reward)
                cost += float(info["cost"])
                h_min = min(h_min, float(info["h_min"]))
                periods += int(info["periods"])
                interventions += int(info.get("period_interventions", 0))
                infeasible += int(info.get("period_infeasible", 0))
                decisions += 1
            results.append(
                EpisodeResult(
                    shield=env_config.shield,
                    episode=i,
                    seed=seed + i,
                    ret=ret,
                    decisions=decisions,
                    periods=periods,
                    cost=cost,
                    violated=cost > 0.0,
                    h_min=h_min,
                    terminated=bool(terminated),
                    interventions=interventions,
                    infeasible=infeasible,
                    intervention_rate=interventions / periods if periods else 0.0,
                )
            )
    finally:
        env.close()
    return results


def summarise(results: Sequence[EpisodeResult]) -> dict[str, float]:
    """Means over episodes (return, cost, violation rate, intervention rate, ...)."""
    n = len(results)
    if n == 0:
        return {"episodes": 0}
    arr = {k: np.array([getattr(r, k) for r in results], dtype=float) for k in _NUMERIC}
    out: dict[str, float] = {"episodes": n}
    for k, v in arr.items():
        out[f"mean_{k}"] = float(v.mean())
    out["std_ret"] = float(arr["ret"].std())
    out["total_cost"] = float(arr["cost"].sum())
    out["min_h_min"] = float(arr["h_min"].min())
    return out


_NUMERIC = (
    "ret",
    "cost",
    "violated",
    "h_min",
    "terminated",
    "interventions",
    "infeasible",
    "intervention_rate",
)


def evaluate_settings(
    model: Any,
    env_config: EnvConfig,
    *,
    shields: Iterable[str] = ("none", "esor"),
    episodes: int = 10,
    seed: int = 10_000,
    env_kwargs: Mapping[str, Any] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    shield_kwargs: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Evaluate under each test-time shield setting; optionally write ``eval.json``/``eval.csv``.

    ``env_kwargs`` defaults to :data:`EVAL_ENV_KWARGS` for the env (randomised admissible
    disturbances), on top of the training env kwargs; ``shield_kwargs`` maps a test-time
    method to settings of its own (:func:`evaluation_configs`). Returns ``{shield: summary}``
    plus the per-episode rows under ``"episodes"``.
    """
    rows: list[EpisodeResult] = []
    summary: dict[str, Any] = {}
    for s, cfg in evaluation_configs(env_config, shields, env_kwargs, shield_kwargs):
        res = evaluate(model, cfg, episodes=episodes, seed=seed)
        rows.extend(res)
        summary[s] = summarise(res)
    report = {"summary": summary, "episodes": [asdict(r) for r in rows], "seed": seed}
    if out_dir is not None:
        out = Path(out_dir)
        atomic_write_json(out / "eval.json", report)
        fields = list(EpisodeResult.__dataclass_fields__)
        atomic_write_csv(out / "eval.csv", (asdict(r) for r in rows), fields)
    return report


def evaluation_configs(
    env_config: EnvConfig,
    shields: Iterable[str],
    env_kwargs: Mapping[str, Any] | None = None,
    shield_kwargs: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[tuple[str, EnvConfig]]:
    """The env config of each test-time shield setting: the training env with the evaluation's
    env kwargs (default :data:`EVAL_ENV_KWARGS`), the training shield's kwargs for the same
    method and none for the others, and the ESO settings the training features came from (the
    training ``esor`` shield's, or its observer's) for the ESO of every other setting.
    ``shield_kwargs`` (a run's ``eval_shield_kwargs``) adds settings per test-time method,
    e.g. ``{"nominal": {"certify": "warn"}}`` to test an uncertified baseline."""
    shields = tuple(shields)
    per_method = dict(shield_kwargs or {})
    unknown = sorted(set(per_method) - set(shields))
    if unknown:
        raise ConfigError(
            f"eval_shield_kwargs names {unknown}, which are not test-time settings "
            f"(eval_shields: {', '.join(shields)})"
        )
    if "none" in per_method:
        raise ConfigError("eval_shield_kwargs.none: the unshielded setting takes no settings")
    from agents.envs import observer_keys

    extra = EVAL_ENV_KWARGS.get(env_config.env, {}) if env_kwargs is None else dict(env_kwargs)
    kwargs = {**dict(env_config.env_kwargs), **extra}
    # The features the policy was trained on: the ESO settings of the training shield (esor) or
    # of the training observer reach the ESO of every test-time setting.
    keys = observer_keys(env_config.env)
    if env_config.shield == "esor":
        eso = {k: v for k, v in env_config.shield_kwargs.items() if k in keys}
    else:
        eso = dict(env_config.observer_kwargs)

    def arm(s: str) -> EnvConfig:
        if s == env_config.shield:
            shield_kwargs, observer = env_config.shield_kwargs, env_config.observer_kwargs
        elif s == "esor":  # its own ESO makes the features
            shield_kwargs, observer = eso, {}
        else:
            shield_kwargs, observer = {}, eso
        return EnvConfig(
            env=env_config.env,
            shield=s,
            shield_kwargs={**dict(shield_kwargs), **dict(per_method.get(s, {}))},
            action_repeat=env_config.action_repeat,
            features=env_config.features,
            env_kwargs=kwargs,
            observer_kwargs=observer,
        )

    return [(s, arm(s)) for s in shields]


def evaluate_run(
    run_dir: str | os.PathLike[str],
    *,
    model_path: str | os.PathLike[str] | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    shields: Iterable[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Load a run's model (``final_model.zip`` by default) and :func:`evaluate_settings` it.

    ``episodes``, ``seed`` and ``shields`` default to the run's own evaluation settings
    (``eval_episodes`` (10 if the run had none), ``eval_seed``, ``eval_shields``), so that the
    defaults reproduce the run's evaluation. The files go to ``out_dir``, by default
    ``RUN_DIR/evaluate``: the run's own ``eval.json``, which its ``result.json`` summarises,
    is never overwritten.
    """
    from agents.config import algo_class
    from agents.errors import CheckpointNotFoundError
    from agents.training import load_run_config

    cfg = load_run_config(Path(run_dir))
    path = Path(model_path) if model_path is not None else Path(run_dir) / "final_model.zip"
    if not path.is_file():
        raise CheckpointNotFoundError(f"model file {str(path)!r} not found")
    shields = tuple(cfg.eval_shields if shields is None else shields)
    for s in shields:
        EnvConfig(env=cfg.env, shield=s)  # bad test-time methods fail before loading the model
    model = algo_class(cfg.algo).load(path, device="cpu")
    return evaluate_settings(
        model,
        cfg.env_config(),
        shields=shields,
        episodes=(cfg.eval_episodes or 10) if episodes is None else episodes,
        seed=cfg.eval_seed if seed is None else seed,
        env_kwargs=cfg.eval_env_kwargs,
        out_dir=Path(run_dir) / "evaluate" if out_dir is None else out_dir,
        shield_kwargs={k: v for k, v in cfg.eval_shield_kwargs.items() if k in shields},
    )
