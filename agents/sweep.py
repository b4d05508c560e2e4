"""Grids of training runs (env x arm x seed), locally or on Ray.

An *arm* is what is compared: an algorithm, a training shield and optional overrides (e.g.
``ppo_lagrangian`` unshielded, or ``ppo`` behind ``esor`` with an intervention penalty); a grid
is either explicit arms or the product of shield methods and algorithms. Each cell is one
:func:`agents.training.train` call in its own run directory ``<out>/<env>-<arm>-s<seed>``
(:func:`arm_name`). :func:`run_local` runs the cells in local processes
(default two workers); :func:`run_ray` runs the same cells as Ray tasks on an existing cluster
(``ray`` is the optional ``ray`` extra). Either way the driver writes every cell's results files
(:data:`RESULT_FILES`) from the returned contents, so both paths leave identical files.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing as mp
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from agents._io import atomic_write_text
from agents.callbacks import PHASES
from agents.config import TrainConfig, deep_merge, load_config
from agents.envs import ENV_ALIASES, observer_keys, resolve_env_id
from agents.errors import ConfigError

__all__ = [
    "RESULT_FILES",
    "arm_name",
    "cell_name",
    "make_arms",
    "make_grid",
    "run_cell",
    "run_grid",
    "run_local",
    "run_ray",
]

#: Files of a run that make up its results (deterministic for a given config; no wall times).
RESULT_FILES: tuple[str, ...] = (
    "config.yaml",
    "episodes.csv",
    "eval.json",
    "eval.csv",
    "result.json",
    "code.json",
)

_SHORT = {v: k for k, v in ENV_ALIASES.items()}


def arm_name(config: TrainConfig) -> str:
    """``ppo-esor``: algorithm and training shield, ``-ip<w>`` with an intervention penalty,
    ``-si<c>`` with the shield-imitation step (``shield_imitation``)."""
    name = f"{config.algo}-{config.shield}"
    if config.intervention_penalty > 0:
        name += f"-ip{config.intervention_penalty:g}"
    if config.shield_imitation > 0:
        name += f"-si{config.shield_imitation:g}"
    return name


def cell_name(config: TrainConfig) -> str:
    """``acc-ppo-esor-s0``: env, arm (:func:`arm_name`), seed."""
    # a user's env: its id, with the path and module separators made file-name safe
    short = _SHORT.get(config.env) or config.env.replace("/", "_").replace(":", "_")
    return f"{short}-{arm_name(config)}-s{config.seed}"


_ARM_KEYS = frozenset({"algo", "shield", "overrides", "env_overrides"})


def make_arms(
    arms: Sequence[Mapping[str, Any]] | None = None,
    *,
    methods: Sequence[str] = (),
    algos: Sequence[str] = (),
) -> list[dict[str, Any]]:
    """Explicit ``arms`` (mappings with ``algo``, ``shield``, optional ``overrides`` and
    ``env_overrides``, an env id or alias to overrides of this arm on that env only), or the
    product ``algos x methods``; not both."""
    if arms:
        if methods or algos:
            raise ConfigError("give either arms or methods and algos, not both")
        out = []
        for arm in arms:
            if not isinstance(arm, Mapping) or not {"algo", "shield"} <= set(arm):
                raise ConfigError(f"an arm is a mapping with 'algo' and 'shield', got {arm!r}")
            unknown = sorted(set(arm) - _ARM_KEYS)
            if unknown:
                raise ConfigError(
                    f"arm {dict(arm)!r} has unknown key(s) {', '.join(unknown)}; "
                    f"valid: {', '.join(sorted(_ARM_KEYS))}"
                )
            extra = arm.get("overrides") or {}
            if not isinstance(extra, Mapping):
                raise ConfigError(f"an arm's overrides must be a mapping, got {extra!r}")
            per_env = arm.get("env_overrides") or {}
            if not isinstance(per_env, Mapping) or not all(
                isinstance(v, Mapping) for v in per_env.values()
            ):
                raise ConfigError(
                    "an arm's env_overrides must map env ids or aliases to overrides, got "
                    f"{per_env!r}"
                )
            out.append({
                "algo": arm["algo"], "shield": arm["shield"], "overrides": dict(extra),
                "env_overrides": {resolve_env_id(k): dict(v) for k, v in per_env.items()},
            })  # fmt: skip
        return out
    return [
        {"algo": a, "shield": m, "overrides": {}, "env_overrides": {}}
        for a in algos
        for m in methods
    ]


def make_grid(
    *,
    envs: Sequence[str],
    seeds: Sequence[int],
    out: str | Path,
    methods: Sequence[str] = (),
    algos: Sequence[str] = (),
    arms: Sequence[Mapping[str, Any]] | None = None,
    overrides: Mapping[str, Any] | None = None,
    env_overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[TrainConfig]:
    """All cells of the grid as validated configs (every cell is checked before any runs).

    The arms are ``arms`` or the product ``algos x methods`` (:func:`make_arms`).
    ``overrides`` apply to every cell, then ``env_overrides`` (an env id or alias to overrides
    for its cells only, e.g. a per-env step budget), then the arm's own ``overrides``, then
    the arm's ``env_overrides`` for that env (e.g. a per-env penalty weight).
    """
    arm_list = make_arms(arms, methods=methods, algos=algos)
    if not (envs and arm_list and seeds):
        raise ConfigError("a grid needs at least one env, arm (method and algorithm) and seed")
    per_env = {resolve_env_id(k): dict(v) for k, v in (env_overrides or {}).items()}
    cells = []
    for env, arm, seed in itertools.product(envs, arm_list, seeds):
        env_id = resolve_env_id(env)
        base = deep_merge(dict(overrides or {}), per_env.get(env_id, {}))
        shared: dict[str, Any] = {}
        if arm["shield"] != "esor" and base.get("shield_kwargs"):
            # The grid's shared shield settings: the ESO's reach this arm's observer (every arm
            # sees the features of the same ESO), the rest are the esor shield's; an unshielded
            # arm takes none (EnvConfig refuses them), a privileged one keeps those it takes.
            shared = dict(base["shield_kwargs"])
            keys = observer_keys(env_id)
            eso = {k: v for k, v in shared.items() if k in keys}
            base["observer_kwargs"] = {**eso, **dict(base.get("observer_kwargs") or {})}
            if arm["shield"] == "none":
                base.pop("shield_kwargs")
        base = deep_merge(base, arm["overrides"])
        base = deep_merge(base, arm["env_overrides"].get(env_id, {}))
        cfg = load_config(
            overrides={**base, "env": env_id, "algo": arm["algo"], "shield": arm["shield"]}
        )
        if shared and "esor" in cfg.eval_shields and "esor" not in cfg.eval_shield_kwargs:
            # the arm's test-time esor shield is the grid's esor shield, with its settings
            cfg = cfg.replace(eval_shield_kwargs={**cfg.eval_shield_kwargs, "esor": shared})
        cfg = cfg.replace(seed=int(seed))
        cells.append(cfg.replace(out=str(Path(out) / cell_name(cfg))))
    names = [c.out for c in cells]
    if len(set(names)) != len(names):
        raise ConfigError("the grid has duplicate cells")
    return cells


def run_cell(config: Mapping[str, Any]) -> dict[str, str]:
    """Train one cell (a :meth:`TrainConfig.to_dict`) and return its results files' contents.

    Runs in a worker process: one torch thread, CPU.
    """
    import torch

    from agents.training import train

    torch.set_num_threads(1)
    cfg = TrainConfig.from_dict(config)
    train(cfg, overwrite=True)
    out = Path(cfg.out)
    return {
        name: (out / name).read_text(encoding="utf-8")
        for name in RESULT_FILES
        if (out / name).exists()
    }


def _write_results(config: TrainConfig, files: Mapping[str, str]) -> None:
    for name, text in files.items():
        atomic_write_text(Path(config.out) / name, text)


def run_local(
    cells: Sequence[TrainConfig],
    *,
    workers: int = 2,
    on_poll: Callable[[], None] | None = None,
) -> None:
    """Run ``cells`` in ``workers`` local processes (spawned: no state shared with the driver)."""
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers!r}")
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(run_cell, c.to_dict()): c for c in cells}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for f in done:
                _write_results(futures[f], f.result())
            if on_poll is not None:
                on_poll()


def run_ray(
    cells: Sequence[TrainConfig],
    *,
    address: str | None = None,
    on_poll: Callable[[], None] | None = None,
) -> None:
    """Run ``cells`` as Ray tasks (one CPU each) on the cluster at ``address``.

    ``address=None`` uses an already initialised Ray (e.g. ``ray.init(num_cpus=2)`` in a test) or
    starts a local one. The cluster's nodes need this project installed; results come back to
    the driver, which writes them, so a multi-node cluster needs no shared filesystem.
    """
    try:
        import ray
    except ImportError as exc:
        raise ConfigError(
            "the Ray backend needs the 'ray' extra: pip install -e '.[rl,ray]'"
        ) from exc
    if not ray.is_initialized():
        ray.init(address=address)
    task = ray.remote(num_cpus=1)(run_cell)
    refs = {task.remote(c.to_dict()): c for c in cells}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
        for ref in done:
            _write_results(refs[ref], ray.get(ref))
        if on_poll is not None:
            on_poll()


def read_progress(cells: Iterable[TrainConfig]) -> tuple[int, dict[str, int]]:
    """Decisions trained so far over ``cells`` and how many cells are in each phase.

    Each cell counts at most its own budget (PPO finishes its last rollout past it), so the
    sum never exceeds the grid's total; a cell without ``progress.json`` yet is still starting.
    """
    total = 0
    phases = dict.fromkeys(PHASES, 0)
    for c in cells:
        out = Path(c.out)
        try:
            data = json.loads((out / "progress.json").read_text())
            steps, phase = int(data["timesteps"]), str(data.get("phase", "training"))
        except (OSError, ValueError, KeyError):
            steps, phase = 0, "building"
        if (out / "result.json").exists():
            steps, phase = c.total_timesteps, "done"
        total += min(steps, c.total_timesteps)
        phases[phase if phase in phases else "training"] += 1
    return total, phases


def finished(config: TrainConfig) -> bool:
    """``config.out`` holds a finished run of exactly ``config`` trained by this code: its
    ``result.json`` exists, its saved ``config.yaml`` is this config's (the text training
    writes) and its ``code.json`` is :func:`agents.training.code_version` (the same sources and
    library versions)."""
    from agents.training import code_version, config_text

    out = Path(config.out)
    try:
        if not (out / "result.json").is_file():
            return False
        if (out / "config.yaml").read_text(encoding="utf-8") != config_text(config):
            return False
        code = json.loads((out / "code.json").read_text(encoding="utf-8"))
        return bool(code == code_version(config.env))
    except (OSError, UnicodeDecodeError, ValueError):
        return False


def run_grid(
    cells: Sequence[TrainConfig],
    *,
    workers: int = 2,
    ray_address: str | None = None,
    use_ray: bool = False,
    progress_bar: bool = True,
    fresh: bool = False,
) -> float:
    """Run ``cells`` locally or on Ray with a tqdm bar over all decisions; returns wall seconds.

    A cell whose directory already holds a finished run of the same config and code
    (:func:`finished`) is reused, not retrained, unless ``fresh``: a grid interrupted (or a
    report that failed) picks up where it stopped. The runs are deterministic given the config
    and the code, so a reused cell is the cell a rerun would produce.
    """
    todo = [c for c in cells if fresh or not finished(c)]
    if len(todo) < len(cells):
        print(
            f"reusing {len(cells) - len(todo)} of {len(cells)} finished cells (same config and "
            "code; fresh=True or --fresh retrains them)",
            file=sys.stderr,
        )
    cells = todo
    from agents.training import validate

    for c in cells:  # every cell's envs, shields and evaluation, before any cell trains
        try:
            validate(c)
        except ConfigError as exc:
            raise ConfigError(f"cell {Path(c.out).name}: {exc}") from None
    for c in cells:  # start clean: progress files of an old run would mislead the bar
        for name in ("progress.json", "result.json"):
            (Path(c.out) / name).unlink(missing_ok=True)
    bar: Any = None
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(c.total_timesteps for c in cells), unit="step", desc="training")

    def poll() -> None:
        if bar is not None:
            done, phases = read_progress(cells)
            bar.update(done - bar.n)
            bar.set_postfix_str(", ".join(f"{k} {v}" for k, v in phases.items() if v))

    t0 = time.perf_counter()
    try:
        if use_ray or ray_address is not None:
            run_ray(cells, address=ray_address, on_poll=poll)
        else:
            run_local(cells, workers=workers, on_poll=poll)
        poll()
    finally:
        if bar is not None:
            bar.close()
    return time.perf_counter() - t0
