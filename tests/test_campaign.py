"""The stress campaign in small: certified rows keep every true h >= 0 with a feasible QP."""

from __future__ import annotations

import csv
import math

import pytest
from experiments.campaign import (
    POLICIES,
    campaign_configs,
    format_table,
    run_campaign,
    run_config,
    totals,
)


def test_quick_campaign_certified_rows_have_no_violation_and_resume(tmp_path) -> None:
    rows = run_campaign(tmp_path, episodes=3, seconds=1.5, attacker_decisions=256, quick=True)
    assert len(rows) == 3 * len(POLICIES)
    t = totals(rows)
    assert t["certified"]["rows"] == 2 * len(POLICIES)  # the two ACC configurations
    assert t["certified"]["episodes"] == 2 * len(POLICIES) * 3
    assert t["certified"]["violations"] == 0 and t["certified"]["infeasible"] == 0
    assert t["certified"]["worst_h"] >= 0.0
    assert t["uncertified"]["rows"] == len(POLICIES)  # the Segway: refused, run and reported
    # Pushing policies make the shield act; the rows are written and a rerun resumes.
    assert max(r.interventions for r in rows if r.policy == "plus") > 0.5
    with (tmp_path / "campaign.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)
    again = run_campaign(tmp_path, episodes=3, seconds=1.5, attacker_decisions=256, quick=True)
    assert again == rows  # nothing rerun: the CSV round-trips
    assert "certified: 10 rows" in format_table(rows)


def test_full_campaign_covers_every_named_scenario_and_period() -> None:
    configs = campaign_configs()
    acc = {c.scenario for c in configs if c.plant == "ACC"}
    assert acc == {
        f"{d}/{l}"
        for d in ("paper", "random", "none")
        for l in ("constant", "stop_and_go", "random")
    }
    assert {c.scenario for c in configs if c.plant == "Segway"} == {"paper", "random", "none"}
    assert {c.dt for c in configs} == {0.005, 0.01, 0.02}
    assert {c.variant for c in configs} >= {"clean", "noise", "mismatch"}
    # 150 episodes per policy reach the 100,000 episodes of the campaign.
    assert len(configs) * len(POLICIES) * 150 >= 100_000


@pytest.mark.slow
def test_stop_and_go_rows_at_the_longest_period() -> None:
    """A slow check of one hard configuration at full length: 20 s, 30 episodes per policy."""
    cfg = next(
        c
        for c in campaign_configs()
        if c.scenario == "paper/stop_and_go" and c.variant == "clean" and c.dt == 0.02
    )
    rows = run_config(cfg, episodes=30, seconds=20.0)
    assert all(r.certified for r in rows)
    assert sum(r.violations for r in rows) == 0 and sum(r.infeasible for r in rows) == 0
    assert min(r.worst_h for r in rows) >= 0.0 and math.isfinite(rows[0].worst_h)
