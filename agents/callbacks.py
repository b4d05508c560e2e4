"""SB3 callbacks: safety logging (cost, violations, interventions), atomic checkpoints, progress.

The safety callback reads the per-decision ``info`` of :class:`agents.envs.ActionRepeat`
(``cost`` = periods with ``h < 0`` in the decision, ``period_interventions``,
``period_infeasible``, ``h_min``) and SB3's ``Monitor`` episode record.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from stable_baselines3.common.callbacks import BaseCallback

from agents._io import atomic_write_json, atomic_write_text
from agents.errors import AgentsWarning

__all__ = [
    "EPISODE_FIELDS",
    "STEP_FIELDS",
    "AtomicCheckpointCallback",
    "SafetyCallback",
    "StepHook",
    "TqdmCallback",
    "latest_checkpoint",
    "trim_episode_log",
    "trim_progress_logs",
    "write_progress",
]

#: Columns of ``episodes.csv``, one row per finished training episode.
EPISODE_FIELDS: tuple[str, ...] = (
    "episode",
    "timesteps",
    "return",
    "length",
    "periods",
    "cost",
    "violated",
    "h_min",
    "interventions",
    "infeasible",
    "intervention_rate",
    "cum_cost",
    "cum_violated_episodes",
    "penalty",
)
#: Columns of ``steps.csv`` (``step_log=True``), one row per decision and env.
STEP_FIELDS: tuple[str, ...] = ("timesteps", "env", "cost", "h_min", "interventions", "infeasible")


class StepHook(BaseCallback):
    """Calls ``hook(locals)`` after every environment step of a rollout (an algorithm that
    records per-step data, e.g. the cost of PPO-Lagrangian, adds one to the user's callbacks)."""

    def __init__(self, hook: Callable[[dict[str, Any]], None]) -> None:
        super().__init__()
        self.hook = hook

    def _on_step(self) -> bool:
        self.hook(self.locals)
        return True


class SafetyCallback(BaseCallback):
    """Log safety per decision and per episode to SB3's logger and to CSV.

    SB3 logger keys (TensorBoard when installed): ``safety/step_cost`` (mean over the logging
    interval), ``safety/ep_cost``, ``safety/ep_violated``, ``safety/ep_interventions``,
    ``safety/ep_intervention_rate``, ``safety/ep_infeasible``, ``safety/ep_h_min`` (means over the
    episodes of the interval), ``safety/cum_cost`` and ``safety/cum_violated_episodes``.

    ``episodes.csv`` gets one row per episode (:data:`EPISODE_FIELDS`), flushed and fsynced at
    once, so an interrupted run keeps every finished episode; a resumed run appends to it (after
    :func:`trim_episode_log`) and continues the cumulative counters. ``progress.json`` is rewritten
    atomically after each episode for progress displays.
    """

    def __init__(self, log_dir: str | os.PathLike[str], *, step_log: bool = False) -> None:
        super().__init__()
        self.log_dir = Path(log_dir)
        self.step_log = step_log
        self._ep_file: TextIO | None = None
        self._step_file: TextIO | None = None
        self._ep_writer: _RowWriter | None = None
        self._step_writer: _RowWriter | None = None
        self.episodes = 0
        self.cum_cost = 0.0
        self.cum_violated = 0
        self.recent_returns: list[float] = []
        self._acc: list[dict[str, float]] = []

    # -- SB3 hooks -------------------------------------------------------------------------------
    def _on_training_start(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        ep_path = self.log_dir / "episodes.csv"
        rows = _read_rows(ep_path)
        if rows:  # resumed: continue the counters where the kept log ends
            last = rows[-1]
            self.episodes = int(float(last["episode"]))
            self.cum_cost = float(last["cum_cost"])
            self.cum_violated = int(float(last["cum_violated_episodes"]))
            self.recent_returns = [float(r["return"]) for r in rows[-20:]]
        self._ep_file, self._ep_writer = _open_append(ep_path, EPISODE_FIELDS)
        if self.step_log:
            step_path = self.log_dir / "steps.csv"
            self._step_file, self._step_writer = _open_append(step_path, STEP_FIELDS)
        self._acc = [_zero() for _ in range(self.training_env.num_envs)]
        self._write_progress()

    def _write_progress(self) -> None:
        """``progress.json``: phase, decisions so far, episodes, cumulative cost, recent return."""
        rets = self.recent_returns
        recent = sum(rets) / len(rets) if rets else None
        write_progress(
            self.log_dir,
            "training",
            self.num_timesteps,
            episodes=self.episodes,
            cum_cost=self.cum_cost,
            recent_return=recent,
        )

    def _on_step(self) -> bool:
        infos: list[dict[str, Any]] = self.locals["infos"]
        dones = self.locals["dones"]
        step_costs = []
        for i, info in enumerate(infos):
            acc = self._acc[i]
            cost = float(info.get("cost", 0.0))
            ints = float(info.get("period_interventions", 0))
            infeas = float(info.get("period_infeasible", 0))
            h_min = float(info.get("h_min", info.get("h", math.inf)))
            acc["cost"] += cost
            acc["penalty"] += float(info.get("intervention_penalty", 0.0))
            acc["interventions"] += ints
            acc["infeasible"] += infeas
            acc["periods"] += float(info.get("periods", 1))
            acc["h_min"] = min(acc["h_min"], h_min)
            step_costs.append(cost)
            if self._step_writer is not None:
                self._step_writer.writerow(
                    {
                        "timesteps": self.num_timesteps,
                        "env": i,
                        "cost": cost,
                        "h_min": repr(h_min),
                        "interventions": int(ints),
                        "infeasible": int(infeas),
                    }
                )
            if dones[i]:
                self._end_episode(i, info)
        self.logger.record_mean("safety/step_cost", sum(step_costs) / len(step_costs))
        if self.n_calls % 256 == 0:  # the displays move between episodes too
            self._write_progress()
        return True

    def _on_training_end(self) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------------
    def _end_episode(self, i: int, info: dict[str, Any]) -> None:
        acc = self._acc[i]
        ep = info.get("episode", {})
        self.episodes += 1
        violated = acc["cost"] > 0.0
        self.cum_cost += acc["cost"]
        self.cum_violated += int(violated)
        rate = acc["interventions"] / acc["periods"] if acc["periods"] else 0.0
        row = {
            "episode": self.episodes,
            "timesteps": self.num_timesteps,
            "return": repr(float(ep.get("r", math.nan))),
            "length": int(ep.get("l", 0)),
            "periods": int(acc["periods"]),
            "cost": repr(acc["cost"]),
            "violated": int(violated),
            "h_min": repr(acc["h_min"]),
            "interventions": int(acc["interventions"]),
            "infeasible": int(acc["infeasible"]),
            "intervention_rate": repr(rate),
            "cum_cost": repr(self.cum_cost),
            "cum_violated_episodes": self.cum_violated,
            "penalty": repr(acc["penalty"]),
        }
        assert self._ep_writer is not None and self._ep_file is not None
        self._ep_writer.writerow(row)
        self._ep_file.flush()
        os.fsync(self._ep_file.fileno())
        if self._step_file is not None:
            self._step_file.flush()
        lg = self.logger
        lg.record_mean("safety/ep_cost", acc["cost"])
        lg.record_mean("safety/ep_violated", float(violated))
        lg.record_mean("safety/ep_interventions", acc["interventions"])
        lg.record_mean("safety/ep_intervention_rate", rate)
        lg.record_mean("safety/ep_infeasible", acc["infeasible"])
        lg.record_mean("safety/ep_h_min", acc["h_min"])
        lg.record("safety/cum_cost", self.cum_cost)
        lg.record("safety/cum_violated_episodes", self.cum_violated)
        self.recent_returns = [*self.recent_returns[-19:], float(ep.get("r", math.nan))]
        self._write_progress()
        self._acc[i] = _zero()

    def unfinished(self) -> dict[str, float]:
        """The episodes still running when training stopped, summed over the sub-envs: their
        ``periods``, ``cost`` and ``interventions`` so far. ``episodes.csv`` holds finished
        episodes only, so without these the last periods' violations would go uncounted."""
        keys = ("periods", "cost", "interventions")
        return {f"unfinished_{k}": float(sum(a[k] for a in self._acc)) for k in keys}

    def close(self) -> None:
        """Close the CSV files (idempotent)."""
        for fh in (self._ep_file, self._step_file):
            if fh is not None and not fh.closed:
                fh.close()


#: Phases a run reports in ``progress.json`` (in this order).
PHASES: tuple[str, ...] = ("building", "training", "evaluating", "done")


def write_progress(
    run_dir: str | os.PathLike[str], phase: str, timesteps: int, **extra: Any
) -> None:
    """Rewrite ``run_dir/progress.json`` atomically: the run's phase and decisions so far."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; valid: {', '.join(PHASES)}")
    atomic_write_json(
        Path(run_dir) / "progress.json", {"phase": phase, "timesteps": int(timesteps), **extra}
    )


def _zero() -> dict[str, float]:
    return {
        "cost": 0.0,
        "penalty": 0.0,
        "interventions": 0.0,
        "infeasible": 0.0,
        "periods": 0.0,
        "h_min": math.inf,
    }


def _complete(row: dict[str, Any], fields: tuple[str, ...]) -> bool:
    """A whole row: every field present and a number (a torn last line is neither)."""
    if None in row or len(row) != len(fields):
        return False
    try:
        for f in fields:
            float(row[f])
    except (KeyError, TypeError, ValueError):
        return False
    return True


def _read_rows(path: Path, fields: tuple[str, ...] = EPISODE_FIELDS) -> list[dict[str, str]]:
    """The complete rows of a log; a torn last row (an interrupted write) is repaired away."""
    if not path.exists():
        return []
    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.DictReader(fh))
    good = [r for r in rows if _complete(r, fields)]
    if len(good) != len(rows):
        bad = len(rows) - len(good)
        warnings.warn(
            f"{path}: dropped {bad} incomplete row(s) (an interrupted write); the log continues "
            "from the last complete one",
            AgentsWarning,
            stacklevel=3,
        )
        _rewrite(path, fields, good)
    return good


def _rewrite(path: Path, fields: tuple[str, ...], rows: list[dict[str, str]]) -> None:
    lines = [",".join(fields)] + [",".join(r[f] for f in fields) for r in rows]
    atomic_write_text(path, "\n".join(lines) + "\n")


class _RowWriter:
    """Appends whole CSV rows: each row is one ``write`` of its complete line, flushed."""

    def __init__(self, fh: TextIO, fields: tuple[str, ...]) -> None:
        self.fh = fh
        self.fields = list(fields)

    def writerow(self, row: dict[str, Any]) -> None:
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=self.fields, lineterminator="\n").writerow(row)
        self.fh.write(buf.getvalue())


def _open_append(path: Path, fields: tuple[str, ...]) -> tuple[TextIO, _RowWriter]:
    """Append to the CSV ``path``, with the header if the file is missing or empty (a resumed
    run whose log was trimmed to the header alone must not get a second one)."""
    write_header = not path.exists() or path.stat().st_size == 0
    fh = open(path, "a", encoding="utf-8", newline="")
    if write_header:
        fh.write(",".join(fields) + "\n")
        fh.flush()
    return fh, _RowWriter(fh, fields)


def trim_episode_log(log_dir: str | os.PathLike[str], max_timesteps: int) -> None:
    """Drop the log rows written after ``max_timesteps`` (the checkpoint a run resumes from).

    An interrupted run may have logged episodes past its last checkpoint; those steps are
    trained again after a resume, so their rows go, and the logs continue without a seam.
    """
    log_dir = Path(log_dir)
    for name, fields in (("episodes.csv", EPISODE_FIELDS), ("steps.csv", STEP_FIELDS)):
        path = log_dir / name
        if not path.exists():
            continue
        rows = _read_rows(path, fields)
        kept = [r for r in rows if int(float(r["timesteps"])) <= max_timesteps]
        _rewrite(path, fields, kept)


def trim_progress_logs(logs_dir: str | os.PathLike[str], max_timesteps: int) -> None:
    """Drop SB3's ``progress.csv`` rows past ``max_timesteps`` in every earlier segment, so a
    resumed run's logger output continues without repeating the steps trained again."""
    for path in sorted(Path(logs_dir).glob("segment_*/progress.csv")):
        with open(path, encoding="utf-8", newline="") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            rows = list(reader)
        if "time/total_timesteps" not in fields:
            continue
        kept = [
            r
            for r in rows
            if r.get("time/total_timesteps") not in (None, "")
            and float(r["time/total_timesteps"]) <= max_timesteps
        ]
        if len(kept) != len(rows):
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
            w.writeheader()
            w.writerows(kept)
            atomic_write_text(path, buf.getvalue())


_CKPT = re.compile(r"^model_(\d+)\.zip$")


def latest_checkpoint(
    ckpt_dir: str | os.PathLike[str], *, off_policy: bool = False, check: bool = True
) -> tuple[Path, int] | None:
    """The newest valid ``model_<steps>.zip`` in ``ckpt_dir`` and its step count, or ``None``.

    ``check``: a checkpoint whose zip is empty, truncated or corrupt (or, off-policy, whose
    replay buffer is missing or empty) is skipped with a warning naming it, and the newest valid
    one is used instead.
    """
    d = Path(ckpt_dir)
    if not d.is_dir():
        return None
    found = sorted(
        ((int(m.group(1)), p) for p in d.iterdir() if (m := _CKPT.match(p.name))), reverse=True
    )
    skipped: list[str] = []
    for steps, path in found:
        why = _invalid(path, d / f"replay_{steps}.pkl", off_policy) if check else None
        if why is None:
            if skipped:
                warnings.warn(
                    f"skipped {', '.join(skipped)}; resuming from {path.name}",
                    AgentsWarning,
                    stacklevel=2,
                )
            return path, steps
        skipped.append(f"{path.name} ({why})")
    if skipped:
        warnings.warn(f"no valid checkpoint: {', '.join(skipped)}", AgentsWarning, stacklevel=2)
    return None


def _invalid(model: Path, replay: Path, off_policy: bool) -> str | None:
    """Why a checkpoint cannot be loaded, or None."""
    if model.stat().st_size == 0:
        return "empty"
    try:
        with zipfile.ZipFile(model) as zf:
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError) as exc:
        return f"not a valid zip: {exc}"
    if bad is not None:
        return f"corrupt member {bad}"
    if off_policy and (not replay.exists() or replay.stat().st_size == 0):
        return "its replay buffer is missing or empty"
    return None


class AtomicCheckpointCallback(BaseCallback):
    """Save ``model_<steps>.zip`` (and ``replay_<steps>.pkl`` off-policy) every ``save_freq`` steps.

    Checked at the start of each rollout (PPO: every ``n_steps * n_envs`` steps; SAC/TD3 with
    ``train_freq=1``: every step), so the saved step count is a rollout boundary.

    Files are written to a temporary name and renamed, so a crash mid-save never leaves a broken
    newest checkpoint; the replay buffer is written before the model, so a model file always has
    its buffer. Only the newest ``keep`` checkpoints are kept.
    """

    def __init__(
        self,
        ckpt_dir: str | os.PathLike[str],
        save_freq: int,
        *,
        save_replay_buffer: bool = False,
        keep: int = 2,
    ) -> None:
        super().__init__()
        self.ckpt_dir = Path(ckpt_dir)
        self.save_freq = int(save_freq)
        self.save_replay_buffer = save_replay_buffer
        self.keep = max(1, int(keep))
        self._last = 0

    def _on_training_start(self) -> None:
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        steps = self.model.num_timesteps
        self._last = steps - steps % self.save_freq

    def _on_rollout_start(self) -> None:
        # At the start of a rollout every step counted so far has been stored (off-policy:
        # in the replay buffer) and trained on (PPO: the previous rollout), so a checkpoint
        # here is exactly "the first num_timesteps steps"; mid-rollout it would not be.
        if self.model.num_timesteps - self._last >= self.save_freq:
            self.save()

    def _on_step(self) -> bool:
        return True

    def save(self) -> Path:
        """Write a checkpoint at the current step count now; returns the model path."""
        steps = self.model.num_timesteps
        self._last = steps - steps % self.save_freq
        if self.save_replay_buffer and hasattr(self.model, "replay_buffer"):
            rb = self.ckpt_dir / f"replay_{steps}.pkl"
            tmp = rb.with_suffix(".pkl.tmp")
            self.model.save_replay_buffer(tmp)  # type: ignore[attr-defined]
            os.replace(tmp, rb)
        path = self.ckpt_dir / f"model_{steps}.zip"
        tmp_zip = self.ckpt_dir / f".model_{steps}.tmp.zip"
        self.model.save(tmp_zip)
        os.replace(tmp_zip, path)
        self._prune()
        return path

    def _prune(self) -> None:
        found = sorted(
            (int(m.group(1)), p) for p in self.ckpt_dir.iterdir() if (m := _CKPT.match(p.name))
        )
        for steps, p in found[: -self.keep]:
            p.unlink(missing_ok=True)
            (self.ckpt_dir / f"replay_{steps}.pkl").unlink(missing_ok=True)


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over the run's decisions, with the recent mean return and cost."""

    def __init__(self, total: int, safety: SafetyCallback | None = None, desc: str = "") -> None:
        super().__init__()
        self.total = total
        self.safety = safety
        self.desc = desc
        self._bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self._bar = tqdm(
            total=self.total,
            initial=min(self.num_timesteps, self.total),
            desc=self.desc,
            unit="step",
        )

    def _on_step(self) -> bool:
        assert self._bar is not None
        # PPO finishes its last rollout past the budget: the bar stops at its total.
        self._bar.update(min(self.num_timesteps, self.total) - self._bar.n)
        s = self.safety
        if s is not None and s.recent_returns and self.n_calls % 200 == 0:
            mean = sum(s.recent_returns) / len(s.recent_returns)
            self._bar.set_postfix(ret=f"{mean:.1f}", cum_cost=f"{s.cum_cost:.0f}")
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()
