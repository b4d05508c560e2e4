"""Shielded vs unshielded training: run a preset grid, then learning curves and a table.

:func:`report` reads the run directories of a grid and writes, per env, a PNG of the return and
the cumulative violations (periods with ``h < 0``) against training decisions, mean over seeds
with a band of +-1 standard deviation (lines of single seeds when there is one), a Markdown
table ``report.md`` and ``summary.json``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agents._io import atomic_write_json, atomic_write_text, read_csv
from agents.config import CONFIG_DIR, TrainConfig
from agents.errors import ConfigError
from agents.sweep import make_grid, run_grid

__all__ = ["PRESETS", "Preset", "load_preset", "report", "run_compare"]

#: File of the named presets.
PRESETS = CONFIG_DIR / "presets.yaml"


@dataclass(frozen=True)
class Preset:
    """A comparison grid: envs x methods x algos x seeds, with overrides."""

    envs: tuple[str, ...]
    methods: tuple[str, ...]
    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    overrides: Mapping[str, Any]
    env_overrides: Mapping[str, Mapping[str, Any]]


def load_preset(name: str) -> Preset:
    """The preset ``name`` of ``agents/configs/presets.yaml``."""
    data = yaml.safe_load(PRESETS.read_text(encoding="utf-8"))
    if name not in data:
        raise ConfigError(f"unknown preset {name!r}; valid: {', '.join(data)}")
    p = data[name]
    unknown = sorted(set(p) - {"envs", "methods", "algos", "seeds", "overrides", "env_overrides"})
    if unknown:
        raise ConfigError(f"preset {name!r} has unknown key(s) {', '.join(unknown)}")
    return Preset(
        envs=tuple(p["envs"]),
        methods=tuple(p["methods"]),
        algos=tuple(p["algos"]),
        seeds=tuple(int(s) for s in p["seeds"]),
        overrides=p.get("overrides") or {},
        env_overrides=p.get("env_overrides") or {},
    )


def run_compare(
    preset: str | Preset,
    out: str | os.PathLike[str],
    *,
    workers: int = 2,
    ray_address: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    progress_bar: bool = True,
) -> dict[str, Any]:
    """Train the preset's grid into ``out`` and write the report; returns ``summary.json``."""
    p = load_preset(preset) if isinstance(preset, str) else preset
    p_name = preset if isinstance(preset, str) else None
    cells = make_grid(
        envs=p.envs,
        methods=p.methods,
        algos=p.algos,
        seeds=p.seeds,
        out=Path(out) / "runs",
        overrides={**dict(p.overrides), **dict(overrides or {})},
        env_overrides=p.env_overrides,
    )
    wall = run_grid(cells, workers=workers, ray_address=ray_address, progress_bar=progress_bar)
    summary = report(cells, out, preset=p_name)
    atomic_write_json(Path(out) / "timing.json", {"wall_s": wall, "cells": len(cells)})
    return summary


def _curves(
    rows: list[dict[str, float]], grid: np.ndarray, window: int
) -> tuple[np.ndarray, np.ndarray]:
    """Moving-average return and cumulative cost of one run, sampled on ``grid`` (step-hold)."""
    t = np.array([r["timesteps"] for r in rows])
    ret = np.array([r["return"] for r in rows])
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


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    return float(np.mean(arr)), float(np.std(arr))


def _fmt(mean: float, std: float, n: int, digits: int = 1) -> str:
    if n <= 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def _cell(row: dict[str, Any], key: str, digits: int = 1) -> str:
    return _fmt(*row[key], row["n"], digits) if key in row else "n/a"


def _training_table(groups: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| env | algo | training shield | seeds | decisions | violations (periods h<0) | "
        "violating episodes / episodes | intervention rate | final training return |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in groups:
        shielded = r["shield"] != "none"
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['shield']} | {r['n']} | {r['decisions']} | "
            f"{_cell(r, 'training_cost', 0)} | {_cell(r, 'violated_episodes')} / "
            f"{_cell(r, 'episodes', 0)} | "
            f"{_cell(r, 'intervention_rate', 3) if shielded else '-'} | "
            f"{_cell(r, 'final_return')} |"
        )
    return lines


def _evaluation_table(groups: Sequence[dict[str, Any]]) -> list[str]:
    lines = [
        "| env | algo | training shield | **violations, shield on** | return, shield on | "
        "violations, shield off | return, shield off |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in groups:
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['shield']} | **{_cell(r, 'eval_on_cost', 0)}** | "
            f"{_cell(r, 'eval_on_return')} | {_cell(r, 'eval_off_cost', 0)} | "
            f"{_cell(r, 'eval_off_return')} |"
        )
    return lines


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

        dt = float(gym.make(env, **resolve_env_kwargs(c.env_kwargs)).unwrapped.dt)
        out.append(
            f"- {env}: a *decision* is one policy action, held for {c.action_repeat} control "
            f"periods of {dt * 1000:g} ms ({c.action_repeat * dt:g} s); the shield filters "
            "every period"
        )
    return out


def _conclusion(groups: Sequence[dict[str, Any]]) -> list[str]:
    """The report's opening paragraph, in numbers, and the surprise it has to explain."""
    out = ["**Conclusion.**"]
    for env in sorted({g["env"] for g in groups}):
        rows = [g for g in groups if g["env"] == env]
        for algo in sorted({g["algo"] for g in rows}):
            on = next((g for g in rows if g["algo"] == algo and g["shield"] != "none"), None)
            off = next((g for g in rows if g["algo"] == algo and g["shield"] == "none"), None)
            if on is None or off is None:
                continue
            n = on["n"]
            text = (
                f"On {env} ({algo}, {n} seed{'s' if n > 1 else ''}, {on['decisions']} decisions), "
                f"training behind the {on['shield']} shield had {_cell(on, 'training_cost', 0)} "
                f"violation periods against {_cell(off, 'training_cost', 0)} without it "
                f"(final training return {_cell(on, 'final_return')} against "
                f"{_cell(off, 'final_return')})."
            )
            if "eval_on_cost" in on and "eval_off_cost" in on and "eval_off_cost" in off:
                text += (
                    f" Evaluated with the shield on, the policies violated in "
                    f"{_cell(on, 'eval_on_cost', 0)} (shield-trained) and "
                    f"{_cell(off, 'eval_on_cost', 0)} (unshielded-trained) periods; with it "
                    f"off, in {_cell(on, 'eval_off_cost', 0)} and {_cell(off, 'eval_off_cost', 0)}."
                )
                if on["eval_off_cost"][0] > off["eval_off_cost"][0]:
                    text += (
                        " The shield-trained policy violates more once the shield is removed: "
                        "behind the shield, pushing towards the boundary costs nothing (the "
                        f"shield cuts it; intervention rate {_cell(on, 'intervention_rate', 3)}), "
                        "so it learns to lean on the shield instead of being safe by itself."
                    )
            out += ["", text]
    return out


def _certification_lines(cells: Sequence[TrainConfig]) -> list[str]:
    """One line per env: is the training shield certified (SPEC section 7), and if not, why."""
    import gymnasium as gym

    from agents.envs import resolve_env_kwargs
    from shields import make_shield

    out = []
    for c in {c.env: c for c in cells if c.shield != "none"}.values():
        env = gym.make(c.env, **resolve_env_kwargs(c.env_kwargs))
        cert = make_shield(env, c.shield, certify="off").certificate
        if cert.certified:
            out.append(f"- {c.env}: the `{c.shield}` shield is certified for this env.")
        else:
            first = cert.reasons[0].split("; fix:")[0]
            out.append(
                f"- {c.env}: the `{c.shield}` shield is **not certified** (it ran with "
                f'`certify="warn"`): {first}.'
            )
    return out


def report(
    cells: Sequence[TrainConfig],
    out: str | os.PathLike[str],
    *,
    window: int = 10,
    preset: str | None = None,
) -> dict[str, Any]:
    """Learning curves (PNG per env), ``report.md`` and ``summary.json`` from finished runs.

    ``report.md`` opens with a conclusion in numbers (what was compared, what the shield
    changed), states the settings (preset, seeds, evaluation episodes, what a decision is),
    then a training table, an evaluation table (the headline: violations with the shield on)
    and the figures.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    groups: dict[tuple[str, str, str], list[TrainConfig]] = {}
    for c in cells:
        groups.setdefault((c.env, c.algo, c.shield), []).append(c)
    summary: dict[str, Any] = {"groups": []}
    envs = sorted({c.env for c in cells})
    figures = []
    for env in envs:
        fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(11, 4))
        for (g_env, algo, shield), members in sorted(groups.items()):
            if g_env != env:
                continue
            total = max(m.total_timesteps for m in members)
            grid = np.linspace(0, total, 101)
            rets, cums, res = [], [], []
            for m in members:
                rows = read_csv(Path(m.out) / "episodes.csv")
                if rows:
                    r, cc = _curves(rows, grid, window)
                else:  # no episode finished within the budget: nothing to draw
                    r, cc = np.full(grid.shape, np.nan), np.full(grid.shape, np.nan)
                rets.append(r)
                cums.append(cc)
                res.append(yaml.safe_load((Path(m.out) / "result.json").read_text()))
            label = f"{algo}, shield {shield}"
            for ax, data in ((ax_r, np.array(rets)), (ax_c, np.array(cums))):
                with warnings.catch_warnings():  # columns before the first episode are all NaN
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean = np.nanmean(data, axis=0)
                    std = np.nanstd(data, axis=0)
                (line,) = ax.plot(grid, mean, label=label)
                if len(members) > 1:
                    ax.fill_between(grid, mean - std, mean + std, alpha=0.2, color=line.get_color())
            tr = [r["training"] for r in res]
            ev = [r.get("evaluation", {}) for r in res]
            n = len(members)
            row = {
                "env": env,
                "algo": algo,
                "shield": shield,
                "seeds": [m.seed for m in members],
                "decisions": total,
                "training_cost": _mean_std([t.get("total_cost", 0.0) for t in tr]),
                "violated_episodes": _mean_std([t["violated_episodes"] for t in tr]),
                "episodes": _mean_std([t["episodes"] for t in tr]),
                "intervention_rate": _mean_std([t["intervention_rate"] for t in tr]),
                "final_return": _mean_std([t["final_return"] for t in tr]),
                "first_return": _mean_std([t["first_return"] for t in tr]),
            }
            for key, setting in (("eval_on", "esor"), ("eval_off", "none")):
                vals = [e[setting] for e in ev if setting in e]
                if vals:
                    row[f"{key}_return"] = _mean_std([v["mean_ret"] for v in vals])
                    row[f"{key}_cost"] = _mean_std([v["mean_cost"] for v in vals])
                    row[f"{key}_violated"] = _mean_std([v["mean_violated"] for v in vals])
            summary["groups"].append(row)

            row["n"] = n
        short = env.split("/")[-1]
        ax_r.set(xlabel="training decisions", ylabel=f"episode return ({window}-episode mean)")
        ax_c.set(xlabel="training decisions", ylabel="cumulative violations (periods with h<0)")
        ax_r.set_title(f"{short}: return")
        ax_c.set_title(f"{short}: cumulative violations")
        ax_r.legend(fontsize=8)
        ax_c.legend(fontsize=8)
        fig.tight_layout()
        png = out / f"learning_curves_{short}.png"
        png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(png, dpi=110)
        plt.close(fig)
        figures.append(png.name)
    text = [
        "# Shielded vs unshielded training",
        "",
        *_conclusion(summary["groups"]),
        "",
        "## Settings",
        "",
        *_settings(cells, preset),
        "",
        *_certification_lines(cells),
        "",
        "## Training",
        "",
        *_training_table(summary["groups"]),
        "",
        "## Evaluation",
        "",
        "Deterministic policy on randomised admissible disturbances, the same episode seeds with "
        "the ESOR shield on and off at test time; violations count control periods with h < 0.",
        "",
        *_evaluation_table(summary["groups"]),
        "",
        "## Learning curves",
        "",
        "Return (moving mean over the last episodes) and cumulative violations against training "
        "decisions, mean over seeds; the shaded band is plus or minus one standard deviation "
        "across seeds (a single seed is drawn as its line).",
        "",
        *[f"![{f}]({f})" for f in figures],
        "",
    ]
    atomic_write_text(out / "report.md", "\n".join(text))
    summary["figures"] = figures
    atomic_write_json(out / "summary.json", summary)
    return summary
