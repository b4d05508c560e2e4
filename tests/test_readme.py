"""Every Python block of the README runs, in order, as a new user would paste it."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_python_blocks_and_names_the_slow_marker() -> None:
    text = README.read_text()
    assert len(_blocks()) >= 5
    assert "pytest -m slow" in text  # and the marker exists on real tests (pyproject, tests)
    tests = Path(__file__).resolve().parent
    assert any("@pytest.mark.slow" in p.read_text() for p in tests.glob("test_*.py"))


@pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")
def test_readme_python_blocks_run() -> None:
    # What the README leaves to the reader: a policy and a measurement log.
    namespace: dict = {
        "my_policy": lambda obs: np.zeros(1, dtype=np.float32),
        "measurements_and_inputs": [(20.0 + 0.01 * k, 100.0) for k in range(20)],
    }
    for block in _blocks():
        exec(compile(block, str(README), "exec"), namespace)
