"""Exceptions of the ``agents`` package: bad configuration is reported before any training."""

from __future__ import annotations

__all__ = [
    "AgentsError",
    "AgentsWarning",
    "CheckpointNotFoundError",
    "ConfigError",
    "NoReferenceController",
    "TrainingInterrupted",
]


class AgentsError(ValueError):
    """Base class of the errors raised by :mod:`agents`."""


class ConfigError(AgentsError):
    """An unknown key, algorithm, environment id, shield method or a value of the wrong type."""


class NoReferenceController(ConfigError):
    """The env declares no nominal controller for :mod:`agents.reference` (a user's env without
    ``nominal_control``); a comparison then reports no reference row."""


class CheckpointNotFoundError(AgentsError, FileNotFoundError):
    """``resume`` was asked for but the run directory holds no checkpoint."""


class TrainingInterrupted(AgentsError):
    """SIGINT or SIGTERM stopped training; a checkpoint was saved first.

    Attributes:
        run_dir: the run directory; steps: the decisions in the saved checkpoint;
        signal_name: ``"SIGINT"`` or ``"SIGTERM"``.
    """

    def __init__(self, run_dir: str, steps: int, signal_name: str) -> None:
        self.run_dir, self.steps, self.signal_name = run_dir, steps, signal_name
        super().__init__(
            f"{signal_name}: training stopped at {steps} decisions, checkpoint saved; resume "
            f"with: python scripts/train.py --resume {run_dir}"
        )


class AgentsWarning(UserWarning):
    """Something was repaired or skipped (a torn log row, a corrupt checkpoint) and said so."""
