"""The stress campaign in small: certified rows keep every true h >= 0 with a feasible QP."""

from __future__ import annotations

import csv
import math

import gymnasium as gym
import pytest
from experiments.campaign import (
    POLICIES,
    _read_rows,
    campaign_configs,
    format_table,
    model_shielded,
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


def test_the_model_shield_arm_runs_the_acc_rows_through_the_public_api(tmp_path) -> None:
    """``shield="model"``: the ACC's configurations (the Segway has no model-API counterpart)
    behind ``ModelShieldedVectorEnv`` with the env's certified stopping model and full braking
    as its backup. Both quick configurations are certified by the generic certificate; no true
    h < 0 and no infeasible step; the backup acts within the start-up transient only (at most
    its settle steps per episode); the rows go to their own CSV, which an older file without
    the new columns still reads. Behind the paper's constant lead the model takes the smoothed
    relative stopping form, as the built-in shield takes the relative one, and every start
    of the env lies in it (the RSS form's held none of them)."""
    rows = run_campaign(
        tmp_path, episodes=2, seconds=1.0, attacker_decisions=256, quick=True, shield="model"
    )
    assert [c.plant for c in campaign_configs(quick=True, shield="model")] == ["ACC", "ACC"]
    assert len(rows) == 2 * len(POLICIES) and all(r.certified for r in rows)
    t = totals(rows)["certified"]
    assert t["violations"] == 0 and t["infeasible"] == 0 and t["worst_h"] >= 0.0
    venv = gym.make_vec(
        "esor_gym/ACC-v0",
        2,
        vectorization_mode="vector_entry_point",
        disturbance="random",
        lead_profile="random",
        dt=0.02,
    )
    settle = model_shielded(venv).shield.single.settle_steps
    for r in rows:
        if r.scenario == "random/random":
            assert 0 < r.backup <= settle * r.episodes
    paper = [r for r in rows if r.scenario == "paper/constant"]
    assert paper and all(r.uncertified_starts == 0 for r in paper)
    assert (tmp_path / "campaign_model.csv").exists() and not (tmp_path / "campaign.csv").exists()
    assert "backup steps" in format_table(rows)
    # a CSV written before the backup and outside-box columns existed
    old = tmp_path / "old.csv"
    text = (tmp_path / "campaign_model.csv").read_text().splitlines()
    head = text[0].split(",")
    keep = [i for i, name in enumerate(head) if name not in ("backup", "outside_box")]
    old.write_text("\n".join(",".join(line.split(",")[i] for i in keep) for line in text) + "\n")
    assert [r.backup for r in _read_rows(old)] == [0] * len(rows)
    with pytest.raises(ValueError, match="unknown shield 'oracle'; valid: builtin, model"):
        campaign_configs(shield="oracle")


def test_the_stress_script_runs_the_model_arm(tmp_path, monkeypatch, capsys) -> None:
    """``scripts/stress.py --campaign --quick --shield model``: the table with the model
    shield's columns and its CSV; an unknown shield is refused by argparse."""
    import stress

    argv = ["stress.py", "--campaign", "--quick", "--shield", "model", "--out", str(tmp_path)]
    argv += ["--episodes", "1", "--seconds", "0.5", "--attacker-decisions", "0"]
    monkeypatch.setattr("sys.argv", argv)
    stress.main()
    out = capsys.readouterr().out
    assert "certified: 10 rows, 10 episodes" in out and "backup steps" in out
    assert f"written: {tmp_path}/campaign_model.csv" in out
    monkeypatch.setattr("sys.argv", ["stress.py", "--campaign", "--shield", "oracle"])
    with pytest.raises(SystemExit):
        stress.main()
