"""The README's Python blocks and the examples run as written, each on its own."""

from __future__ import annotations

import re
import runpy
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_python_blocks_and_names_the_slow_marker() -> None:
    text = README.read_text()
    assert len(_blocks()) >= 5
    assert "pytest -m slow" in text  # and the marker exists on real tests (pyproject, tests)
    tests = Path(__file__).resolve().parent
    assert any("@pytest.mark.slow" in p.read_text() for p in tests.glob("test_*.py"))
    for example in EXAMPLES:  # the README points at every example
        assert example.name in text, example.name


@pytest.mark.parametrize("k", range(len(_blocks())))
def test_readme_python_block_runs_on_its_own(k: int) -> None:
    block = _blocks()[k]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # e.g. the Segway quickstart's uncertified shield
        exec(compile(block, f"{README}:block{k}", "exec"), {"__name__": "__readme__"})


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        runpy.run_path(str(path), run_name="__main__")
    assert capsys.readouterr().out.strip()  # every example reports what it did
