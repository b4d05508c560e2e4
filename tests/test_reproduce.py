"""Paper reproduction: robust rows stay safe, the Segway orderings, the summary, the script."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
from experiments import paper
from experiments.plots import FIGURE_FILES

HORIZON = 8.0  # s: long enough for the nominal Segway QP to leave the safe set (t ~ 4.8 s)
SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reproduce_paper.py"


@pytest.fixture(scope="module")
def paper_runs() -> dict[str, dict[str, paper.RunResult]]:
    return paper.run_all(HORIZON)


@pytest.fixture(scope="module")
def paper_summary(paper_runs) -> dict:
    return paper.summary(paper_runs)


def test_robust_methods_stay_safe(paper_runs) -> None:
    for scenario, rows in paper_runs.items():
        for name, res in rows.items():
            if res.spec.method != "nominal":
                assert res.metrics.min_h >= 0.0, (scenario, name, res.metrics.min_h)


def test_nominal_cbf_qp_leaves_the_safe_set_on_the_segway(paper_runs) -> None:
    assert paper_runs["segway"]["nominal"].metrics.min_h < 0.0


def test_dob_more_conservative_than_esor_on_the_segway(paper_runs) -> None:
    seg = paper_runs["segway"]
    assert seg["dob"].metrics.mean_h > seg["esor"].metrics.mean_h


def test_acc_esor_and_dob_close_and_ar_most_conservative(paper_runs) -> None:
    acc = paper_runs["acc"]
    assert abs(acc["esor"].metrics.mean_h - acc["dob"].metrics.mean_h) < 0.5
    assert acc["ar"].metrics.mean_h > max(acc[m].metrics.mean_h for m in ("oracle", "esor", "dob"))


def test_summary_has_every_row_and_metric_finite(paper_summary) -> None:
    expected = {
        "acc": {"oracle", "ar", "esor", "dob", "esor_sound", "esor_rigorous"},
        "segway": {"nominal", "esor", "dob", "esor_sound", "esor_rigorous"},
        "acc_unmeasured": {"oracle", "ar", "esor", "dob"},
    }
    for scenario, rows in expected.items():
        assert rows <= set(paper_summary[scenario]), scenario
    for scenario, rows in paper_summary.items():
        for name, row in rows.items():
            assert list(row) == list(paper.METRICS), (scenario, name)
            assert all(math.isfinite(v) for v in row.values()), (scenario, name, row)
    steps = round(HORIZON / 0.01)
    assert 0 < paper_summary["segway"]["esor"]["interventions"] <= steps


def test_esor_margin_modes_are_named(paper_runs) -> None:
    acc = paper_runs["acc"]
    assert acc["esor"].margin == "steady-state, Lemma 1 at T = 0.0001 s"
    assert acc["esor_rigorous"].margin.startswith("rigorous")
    # The rigorous margin is the larger one, so it keeps a larger gap.
    assert acc["esor_rigorous"].metrics.min_h > acc["esor"].metrics.min_h


def test_claims_cover_the_paper(paper_runs) -> None:
    claims = paper.evaluate_claims(paper_runs)
    by_text = {(c.text, c.row): c for c in claims}
    assert by_text[("ESOR-QP and DOB-CBF-QP keep the Segway in the safe set", "esor")].reproduced
    assert {c.figure for c in claims} == {"Fig. 1", "Fig. 2", "Fig. 4", "Fig. 5"}


def test_script_writes_figures_summary_and_report(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce_paper"] = module
    spec.loader.exec_module(module)
    assert module.main(["--out", str(tmp_path), "--horizon", "6"]) == 0
    for name in FIGURE_FILES.values():
        data = (tmp_path / name).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000, name
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert {"acc", "segway"} <= set(summary)
    report = (tmp_path / "report.md").read_text()
    for name in FIGURE_FILES.values():
        assert f"]({name})" in report
    assert "steady-state" in report and "reproduced" in report
    assert not list(tmp_path.glob("*.tmp")), "temporary files left behind"


def test_bad_horizon_and_scenario_raise() -> None:
    with pytest.raises(ValueError, match="horizon"):
        paper.run_all(-1.0)
    with pytest.raises(KeyError, match="unknown scenario"):
        paper.run_all(1.0, keys=["nope"])


def test_write_atomic_replaces(tmp_path: Path) -> None:
    target = tmp_path / "x.txt"
    paper.write_atomic(target, "old")
    paper.write_atomic(target, "new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["x.txt"]
