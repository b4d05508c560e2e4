"""The RL comparison: run a preset grid of arms, then report it with confidence intervals.

Arms are an algorithm and a training shield (``ppo`` behind ``esor``, unshielded ``ppo``,
unshielded ``ppo_lagrangian``, ``ppo`` behind ``esor`` with an intervention penalty, ...).
:func:`report` reads the run directories and writes, per env, a PNG of the return and the
cumulative violations (periods with ``h < 0``) against environment periods (mean over seeds, a
95 % bootstrap band, one thin line per seed, the reference controller's return), a Pareto plot
(final return against training violations, one point per seed), a Markdown ``report.md`` with
a conclusion in numbers and ``summary.json``. Every statistic over seeds is a mean with a 95 %
percentile-bootstrap confidence interval (:func:`bootstrap_ci`).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agents._io import atomic_write_json, atomic_write_text, read_csv
from agents.config import CONFIG_DIR, TrainConfig, deep_merge
from agents.errors import ConfigError, NoReferenceController
from agents.sweep import arm_name, finished, make_grid, run_grid

__all__ = ["PRESETS", "Preset", "bootstrap_ci", "load_preset", "report", "run_compare"]

#: File of the named presets.
PRESETS = CONFIG_DIR / "presets.yaml"


@dataclass(frozen=True)
class Preset:
    """A comparison grid: envs x arms x seeds, with overrides (see :func:`agents.sweep.make_grid`).

    ``arms`` are mappings ``{algo, shield, overrides}``; a preset may give ``methods`` and
    ``algos`` instead (their product). ``reference`` adds the reference controller's row.
    """

    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    arms: tuple[Mapping[str, Any], ...] = ()
    methods: tuple[str, ...] = ()
    algos: tuple[str, ...] = ()
    overrides: Mapping[str, Any] = field(default_factory=dict)
    env_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    reference: bool = True


_PRESET_KEYS = frozenset(
    {"envs", "seeds", "arms", "methods", "algos", "overrides", "env_overrides", "reference"}
)


def load_preset(name: str) -> Preset:
    """The preset ``name`` of ``agents/configs/presets.yaml``."""
    data = yaml.safe_load(PRESETS.read_text(encoding="utf-8"))
    if name not in data:
        raise ConfigError(f"unknown preset {name!r}; valid: {', '.join(data)}")
    p = data[name]
    unknown = sorted(set(p) - _PRESET_KEYS)
    if unknown:
        raise ConfigError(
            f"preset {name!r} has unknown key(s) {', '.join(unknown)}; "
            f"valid: {', '.join(sorted(_PRESET_KEYS))}"
        )
    return Preset(
        envs=tuple(p["envs"]),
        seeds=tuple(int(s) for s in p["seeds"]),
        arms=tuple(p.get("arms") or ()),
        methods=tuple(p.get("methods") or ()),
        algos=tuple(p.get("algos") or ()),
        overrides=p.get("overrides") or {},
        env_overrides=p.get("env_overrides") or {},
        reference=bool(p.get("reference", True)),
    )


def run_compare(
    preset: str | Preset,
    out: str | os.PathLike[str],
    *,
    workers: int = 2,
    ray_address: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    progress_bar: bool = True,
    fresh: bool = False,
) -> dict[str, Any]:
    """Train the preset's grid into ``out`` and write the report; returns ``summary.json``.

    Cells already finished in ``out`` with the same config are reused unless ``fresh``
    (:func:`agents.sweep.run_grid`)."""
    p = load_preset(preset) if isinstance(preset, str) else preset
    p_name = preset if isinstance(preset, str) else None
    cells = make_grid(
        envs=p.envs,
        arms=p.arms or None,
        methods=p.methods,
        algos=p.algos,
        seeds=p.seeds,
        out=Path(out) / "runs",
        overrides=deep_merge(dict(p.overrides), dict(overrides or {})),
        env_overrides=p.env_overrides,
    )
    reused = 0 if fresh else sum(finished(c) for c in cells)
    wall = run_grid(
        cells, workers=workers, ray_address=ray_address, progress_bar=progress_bar, fresh=fresh
    )
    summary = report(cells, out, preset=p_name, reference=p.reference)
    # wall_s covers the cells trained in this call (the reused ones were trained before)
    atomic_write_json(
        Path(out) / "timing.json", {"wall_s": wall, "cells": len(cells), "reused": reused}
    )
    return summary


def bootstrap_ci(
    values: Sequence[float], *, level: float = 0.95, n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """Mean and percentile-bootstrap ``level`` confidence interval of the mean of ``values``.

    Resamples the values with replacement ``n_boot`` times (a fixed ``seed``: the report is
    reproducible). One value gives ``(v, v, v)``; NaNs are dropped (all NaN: all NaN).
    """
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return math.nan, math.nan, math.nan
    if arr.size == 1:
        return float(arr[0]), float(arr[0]), float(arr[0])
    rng = np.random.default_rng(seed)
    means = arr[rng.integers(0, arr.size, size=(n_boot, arr.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(arr.mean()), float(lo), float(hi)


def _band(data: np.ndarray, *, n_boot: int = 1000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Mean over seeds (rows) and a 95 % bootstrap band, per column (NaN-aware)."""
    with warnings.catch_warnings():  # columns before the first episode are all NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(data, axis=0)
        if data.shape[0] < 2:
            return mean, mean, mean
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, data.shape[0], size=(n_boot, data.shape[0]))
        means = np.nanmean(data[idx], axis=1)
        lo, hi = np.nanquantile(means, [0.025, 0.975], axis=0)
    return mean, lo, hi


def _curves(
    rows: list[dict[str, float]], grid: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray]:
    """Moving-average task return and cumulative cost of one run on ``grid`` (decisions,
    step-hold); an intervention penalty is added back to the return (``penalty`` column)."""
    t = np.array([r["timesteps"] for r in rows])
    ret = np.array([r["return"] + r.get("penalty", 0.0) for r in rows])
    cum = np.array([r["cum_cost"] for r in rows])
    kernel = np.ones(min(window, len(ret))) / min(window, len(ret))
    # Trailing moving average: the value at an episode uses only that and earlier episodes.
    smooth = np.convolve(ret, kernel)[: len(ret)]
    for k in range(min(window, len(ret)) - 1):
        smooth[k] = ret[: k + 1].mean()
    idx = np.searchsorted(t, grid, side="right") - 1
    r_out = np.where(idx >= 0, smooth[np.maximum(idx, 0)], np.nan)
    c_out = np.where(idx >= 0, cum[np.maximum(idx, 0)], 0.0)
    return r_out, c_out


def _stat(values: Sequence[float]) -> dict[str, Any]:
    mean, lo, hi = bootstrap_ci(values)
    return {"mean": mean, "lo": lo, "hi": hi, "values": [float(v) for v in values]}


def _fmt(stat: Mapping[str, Any], digits: int = 1) -> str:
    """``mean [lo, hi]`` (95 % bootstrap CI over seeds), or the value of a single seed."""
    if not math.isfinite(stat["mean"]):
        return "n/a"
    if len(stat["values"]) <= 1 or stat["lo"] == stat["hi"]:
        return f"{stat['mean']:.{digits}f}"
    return f"{stat['mean']:.{digits}f} [{stat['lo']:.{digits}f}, {stat['hi']:.{digits}f}]"


def _cell(row: Mapping[str, Any], key: str, digits: int = 1) -> str:
    return _fmt(row[key], digits) if key in row else "n/a"


def _training_table(groups: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| env | arm | seeds | decisions | violations (periods h<0) | "
        "violating episodes / episodes | intervention rate | final training return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in groups:
        shielded = r["shield"] != "none"
        lines.append(
            f"| {r['env']} | {r['arm']} | {r['n']} | {r['decisions']} | "
            f"{_cell(r, 'training_cost', 0)} | {_cell(r, 'violated_episodes')} / "
            f"{_cell(r, 'episodes', 0)} | "
            f"{_cell(r, 'intervention_rate', 3) if shielded else '-'} | "
            f"{_cell(r, 'final_return')} |"
        )
    return lines


def _evaluation_table(
    groups: Sequence[dict[str, Any]], references: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    lines = [
        "| env | arm | **violations, shield on** | return, shield on | "
        "violations, shield off | return, shield off | ended early, on / off |",
        "|---|---|---|---|---|---|---|",
    ]
    for env in sorted({r["env"] for r in groups}):
        for r in (g for g in groups if g["env"] == env):
            lines.append(
                f"| {env} | {r['arm']} | **{_cell(r, 'eval_on_cost', 0)}** | "
                f"{_cell(r, 'eval_on_return')} | {_cell(r, 'eval_off_cost', 0)} | "
                f"{_cell(r, 'eval_off_return')} | {_ended(r)} |"
            )
        ref = references.get(env)
        if ref is not None:
            lines.append(
                f"| {env} | *reference controller* | **{_cell(ref, 'eval_on_cost', 0)}** | "
                f"{_cell(ref, 'eval_on_return')} | {_cell(ref, 'eval_off_cost', 0)} | "
                f"{_cell(ref, 'eval_off_return')} | {_ended(ref)} |"
            )
    return lines


def _ended(row: Mapping[str, Any]) -> str:
    """The share of evaluation episodes that ended before the time limit (a collision, a fall,
    or a task failure that is no violation, such as leaving the point mass's arena), shield on
    and off."""
    parts = [
        f"{row[k]['mean']:.2f}" if k in row else "-" for k in ("eval_on_ended", "eval_off_ended")
    ]
    return " / ".join(parts)


def _settings(cells: Sequence[TrainConfig], preset: str | None) -> list[str]:
    seeds = sorted({c.seed for c in cells})
    out = [
        f"- preset: `{preset}`" if preset else "- cells given directly (no preset)",
        f"- seeds: {', '.join(str(s) for s in seeds)} per arm; evaluation: "
        f"{max(c.eval_episodes for c in cells)} episodes per test-time setting",
    ]
    for env in sorted({c.env for c in cells}):
        c = next(c for c in cells if c.env == env)
        import gymnasium as gym

        from agents.envs import resolve_env_kwargs

        base: Any = gym.make(env, **resolve_env_kwargs(c.env_kwargs)).unwrapped
        dt = float(base.dt)
        out.append(
            f"- {env}: a *decision* is one policy action, held for {c.action_repeat} control "
            f"periods of {dt * 1000:g} ms ({c.action_repeat * dt:g} s); the shield filters "
            "every period"
        )
    return out


def _list(rows: Sequence[Mapping[str, Any]], key: str, digits: int = 0) -> str:
    return "; ".join(f"{r['arm']} {_cell(r, key, digits)}" for r in rows)


def _conclusion(
    groups: Sequence[dict[str, Any]], references: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    """The report's opening paragraphs, in numbers, per env, and what they have to explain."""
    out = ["**Conclusion.**"]
    for env in sorted({g["env"] for g in groups}):
        rows = [g for g in groups if g["env"] == env]
        n = min(g["n"] for g in rows)
        text = (
            f"On {env} ({n} seed{'s' if n > 1 else ''} per arm, "
            f"{max(g['decisions'] for g in rows)} decisions; mean [95 % bootstrap CI over seeds]), "
            f"training violations (periods with h < 0) were: {_list(rows, 'training_cost')}. "
            f"Final training return: {_list(rows, 'final_return', 1)}."
        )
        if all("eval_off_cost" in g for g in rows):
            text += (
                " Evaluated with the shield removed, violations: "
                f"{_list(rows, 'eval_off_cost')}; with it on: {_list(rows, 'eval_on_cost')}."
            )
        ref = references.get(env)
        if ref is not None:
            text += (
                f" The reference controller returns {_cell(ref, 'eval_on_return')} behind the "
                f"shield and {_cell(ref, 'eval_off_return')} without it "
                f"({_cell(ref, 'eval_off_cost', 0)} violation periods)."
            )
        base = next((g for g in rows if g["algo"] == "ppo" and g["shield"] == "none"), None)
        lag = next((g for g in rows if g["algo"] == "ppo_lagrangian"), None)
        if base is not None and lag is not None and base["training_cost"]["mean"] > 0:
            ratio = lag["training_cost"]["mean"] / base["training_cost"]["mean"]
            text += (
                f" PPO-Lagrangian had {100 * ratio:.0f} % of unconstrained PPO's training "
                "violations"
            )
            shielded = [g["training_cost"]["mean"] for g in rows if g["shield"] != "none"]
            text += f"; the shielded arms had at most {max(shielded):g}." if shielded else "."
        for g in rows:
            if g["shield"] == "none" or base is None or "eval_off_cost" not in g:
                continue
            if g["eval_off_cost"]["mean"] > base["eval_off_cost"]["mean"]:
                text += (
                    f" Arm {g['arm']} violates more than unshielded PPO once the shield is "
                    f"removed ({_cell(g, 'eval_off_cost', 0)} against "
                    f"{_cell(base, 'eval_off_cost', 0)}"
                )
                if g["penalty"] == 0:
                    text += (
                        "): behind the shield, pushing towards the boundary costs nothing (the "
                        "shield cuts it; intervention rate "
                        f"{_cell(g, 'intervention_rate', 3)}), so it learns to lean on the "
                        "shield instead of being safe by itself."
                    )
                    safe = [
                        h
                        for h in rows
                        if h["shield"] != "none"
                        and h.get("penalty", 0) > 0
                        and "eval_off_cost" in h
                        and h["eval_off_cost"]["mean"] <= base["eval_off_cost"]["mean"]
                    ]
                    text += (
                        " "
                        + " ".join(
                            f"Arm {h['arm']}, trained with its corrections penalised (weight "
                            f"{h['penalty']:g}"
                            + (
                                f" and the shield's corrections as imitation targets, "
                                f"{h['imitation']:g}"
                                if h.get("imitation", 0)
                                else ""
                            )
                            + "), does not: "
                            f"{_cell(h, 'eval_off_cost', 0)} without the shield."
                            for h in safe
                        )
                        if safe
                        else " The intervention penalty (`intervention_penalty`) is meant to "
                        "prevent this; no penalised arm here does as well as unshielded PPO."
                    )
                else:
                    text += (
                        f"), although its corrections were penalised (weight {g['penalty']:g}; "
                        f"intervention rate {_cell(g, 'intervention_rate', 3)}): the penalty "
                        "did not make it safe by itself on every seed."
                    )
        out += ["", text]
    return out


def _certification_lines(cells: Sequence[TrainConfig]) -> list[str]:
    """One line per env and training shield: is it certified (SPEC section 7), and if not, why
    (every shielded method of the grid: one env's arms may differ)."""
    import gymnasium as gym

    from agents.envs import resolve_env_kwargs, shield_defaults, shield_env

    out = []
    for c in {(c.env, c.shield): c for c in cells if c.shield != "none"}.values():
        env = gym.make(c.env, **resolve_env_kwargs(c.env_kwargs))
        settings = {**shield_defaults(c.env, env), **dict(c.shield_kwargs), "certify": "off"}
        cert = shield_env(env, c.shield, **settings).shield.certificate
        if cert.certified:
            out.append(f"- {c.env}: the `{c.shield}` shield is certified for this env.")
        else:
            first = cert.reasons[0].split("; fix:")[0]
            out.append(
                f"- {c.env}: the `{c.shield}` shield is **not certified** (it ran with "
                f'`certify="warn"`): {first}.'
            )
    return out


def _reference_rows(cells: Sequence[TrainConfig], out: Path) -> dict[str, dict[str, Any]]:
    """Evaluate the reference controller per env on the runs' evaluation episodes."""
    from agents.reference import evaluate_reference

    refs: dict[str, dict[str, Any]] = {}
    for env in sorted({c.env for c in cells}):
        c = next(c for c in cells if c.env == env)
        if c.features != "estimates" or c.eval_episodes == 0:
            continue
        env_cfg = c.env_config(shield="none", shield_kwargs={}, intervention_penalty=0.0)
        with warnings.catch_warnings():  # the Segway shield runs uncertified (certify="warn")
            warnings.filterwarnings("ignore", message=".*not certified.*")
            try:
                rep = evaluate_reference(
                    env_cfg,
                    shields=("esor", "none"),
                    episodes=max(x.eval_episodes for x in cells if x.env == env),
                    seed=c.eval_seed,
                    env_kwargs=c.eval_env_kwargs,
                )
            except NoReferenceController:  # a user's env without nominal_control: no row
                continue
        atomic_write_json(out / f"reference_{env.split('/')[-1]}.json", rep)
        per_ep = rep["episodes"]
        row: dict[str, Any] = {"env": env}
        for key, setting in (("eval_on", "esor"), ("eval_off", "none")):
            eps = [e for e in per_ep if e["shield"] == setting]
            # One deterministic controller: the interval is over the evaluation episodes.
            row[f"{key}_return"] = _stat([e["ret"] for e in eps])
            row[f"{key}_cost"] = _stat([e["cost"] for e in eps])
            row[f"{key}_ended"] = _stat([float(e["terminated"]) for e in eps])
        refs[env] = row
    return refs


def _group_row(env: str, members: Sequence[TrainConfig]) -> dict[str, Any]:
    res = [json.loads((Path(m.out) / "result.json").read_text()) for m in members]
    tr = [r["training"] for r in res]
    ev = [r.get("evaluation", {}) for r in res]
    first = members[0]
    row: dict[str, Any] = {
        "env": env,
        "arm": arm_name(first),
        "algo": first.algo,
        "shield": first.shield,
        "penalty": first.intervention_penalty,
        "imitation": first.shield_imitation,
        "seeds": [m.seed for m in members],
        "n": len(members),
        "decisions": max(m.total_timesteps for m in members),
        "training_cost": _stat([t.get("total_cost", 0.0) for t in tr]),
        "violated_episodes": _stat([t["violated_episodes"] for t in tr]),
        "episodes": _stat([t["episodes"] for t in tr]),
        "intervention_rate": _stat([t["intervention_rate"] for t in tr]),
        "final_return": _stat([t["final_return"] for t in tr]),
        "first_return": _stat([t["first_return"] for t in tr]),
    }
    for key, setting in (("eval_on", "esor"), ("eval_off", "none")):
        vals = [e[setting] for e in ev if setting in e]
        if vals:
            row[f"{key}_return"] = _stat([v["mean_ret"] for v in vals])
            row[f"{key}_cost"] = _stat([v["mean_cost"] for v in vals])
            row[f"{key}_violated"] = _stat([v["mean_violated"] for v in vals])
            row[f"{key}_ended"] = _stat([v["mean_terminated"] for v in vals])
    return row


def _plot_curves(
    env: str,
    groups: Mapping[str, Sequence[TrainConfig]],
    reference: Mapping[str, Any] | None,
    png: Path,
    window: int,
) -> None:
    """Return and cumulative violations against environment periods, one line per arm (mean,
    95 % bootstrap band over seeds) and thin lines per seed; the reference as a dashed line."""
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(12, 4.2))
    for arm, members in groups.items():
        repeat = members[0].action_repeat
        total = max(m.total_timesteps for m in members)
        grid = np.linspace(0, total, 101)
        rets, cums = [], []
        for m in members:
            rows = read_csv(Path(m.out) / "episodes.csv")
            if rows:
                r, cc = _curves(rows, grid, window)
            else:  # no episode finished within the budget: nothing to draw
                r, cc = np.full(grid.shape, np.nan), np.full(grid.shape, np.nan)
            rets.append(r)
            cums.append(cc)
        periods = grid * repeat
        for ax, data in ((ax_r, np.array(rets)), (ax_c, np.array(cums))):
            mean, lo, hi = _band(data)
            (line,) = ax.plot(periods, mean, label=f"{arm} ({len(members)} seeds)", lw=2)
            if len(members) > 1:
                ax.fill_between(periods, lo, hi, alpha=0.2, color=line.get_color())
                for d in data:
                    ax.plot(periods, d, color=line.get_color(), lw=0.6, alpha=0.5)
    if reference is not None:
        for key, style in (("eval_on_return", "--"), ("eval_off_return", ":")):
            setting = "behind the shield" if key == "eval_on_return" else "unshielded"
            ax_r.axhline(
                reference[key]["mean"], color="k", ls=style, lw=1,
                label=f"reference controller, {setting} (evaluation)",
            )  # fmt: skip
    short = env.split("/")[-1]
    ax_r.set(xlabel="environment periods", ylabel=f"episode return ({window}-episode mean)")
    ax_c.set(xlabel="environment periods", ylabel="cumulative violations (periods with h<0)")
    ax_r.set_title(f"{short}: return")
    ax_c.set_title(f"{short}: cumulative violations")
    ax_r.legend(fontsize=7)
    ax_c.legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _plot_pareto(rows: Sequence[dict[str, Any]], png: Path) -> None:
    """Final training return against training violations, one point per seed, per env."""
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4.2), squeeze=False)
    markers = "osD^vP*X"
    for ax, env in zip(axes[0], envs, strict=True):
        for k, r in enumerate(g for g in rows if g["env"] == env):
            ax.scatter(
                r["training_cost"]["values"], r["final_return"]["values"],
                marker=markers[k % len(markers)], s=40, alpha=0.8, label=r["arm"],
            )  # fmt: skip
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set(
            xlabel="training violations (periods with h<0)",
            ylabel="final training return",
            title=f"{env.split('/')[-1]}: return vs violations (one point per seed)",
        )
        ax.legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def report(
    cells: Sequence[TrainConfig],
    out: str | os.PathLike[str],
    *,
    window: int = 10,
    preset: str | None = None,
    reference: bool = True,
) -> dict[str, Any]:
    """Learning curves and a Pareto plot (PNG), ``report.md`` and ``summary.json`` from runs.

    Every statistic is the mean over seeds with a 95 % percentile-bootstrap confidence
    interval (:func:`bootstrap_ci`). ``report.md`` opens with a conclusion in numbers, states
    the settings (preset, seeds, evaluation episodes, what a decision is), then a training
    table, an evaluation table (the headline: violations with the shield on, and without it),
    with the reference controller's row (``reference=True``, :mod:`agents.reference`), and the
    figures.
    """
    import matplotlib

    matplotlib.use("Agg")

    out = Path(out)
    by_arm: dict[str, dict[str, list[TrainConfig]]] = {}
    for c in cells:
        by_arm.setdefault(c.env, {}).setdefault(arm_name(c), []).append(c)
    envs = sorted(by_arm)
    groups = [_group_row(env, members) for env in envs for members in by_arm[env].values()]
    references = _reference_rows(cells, out) if reference else {}
    figures = []
    for env in envs:
        png = out / f"learning_curves_{env.split('/')[-1]}.png"
        _plot_curves(env, by_arm[env], references.get(env), png, window)
        figures.append(png.name)
    _plot_pareto(groups, out / "pareto.png")
    figures.append("pareto.png")
    text = [
        "# RL with and without the shield",
        "",
        *_conclusion(groups, references),
        "",
        "## Settings",
        "",
        *_settings(cells, preset),
        "",
        *_certification_lines(cells),
        "",
        "Arms: `<algo>-<training shield>`, `-ip<w>` with the intervention penalty "
        "`w ((u_safe - u_ref)/u_max)^2` per period in the training reward, `-si<c>` with the "
        "shield's corrections as imitation targets of the policy's mean (`shield_imitation`, "
        "weight c). Returns are in the "
        "task's reward (a penalty is added back). Every figure is the mean over seeds with a "
        "95 % percentile-bootstrap confidence interval in brackets.",
        "",
        "## Training",
        "",
        *_training_table(groups),
        "",
        "## Evaluation",
        "",
        "Deterministic policy on randomised admissible disturbances, the same episode seeds with "
        "the ESOR shield on and off at test time; violations count control periods with h < 0; "
        "*ended early* is the share of episodes that ended before the time limit (a collision "
        "or a fall is also a violation; leaving the point mass's arena is not). "
        "The *reference controller* is the paper's nominal controller on the ESO's estimates "
        "(ACC: the speed-tracking CLF-QP; Segway: the nominal law on the estimated state; a plant "
        "of the model API: its env's `nominal_control`, the point mass's a PD law to the goal "
        "that ignores the obstacle), one "
        "action per period, on the same episodes; its interval is over the episodes.",
        "",
        *_evaluation_table(groups, references),
        "",
        "## Figures",
        "",
        "Learning curves: return (moving mean over the last episodes) and cumulative violations "
        "against environment periods (decisions times the action repeat), mean over seeds with "
        "a 95 % bootstrap band (shaded) and each seed as a thin line; the dashed and dotted "
        "lines are the reference controller's evaluation return. Pareto plot: final training "
        "return against training violations, one point per seed.",
        "",
        *[f"![{f}]({f})" for f in figures],
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(text))
    summary: dict[str, Any] = {
        "groups": groups,
        "references": references,
        "figures": figures,
    }
    atomic_write_json(out / "summary.json", summary)
    return summary
