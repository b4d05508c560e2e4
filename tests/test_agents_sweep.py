"""Sweeps: a 2-cell grid locally and on a local Ray instance give identical results files;
the comparison report (table and learning curves) is built from the runs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from agents.compare import load_preset, report
from agents.errors import ConfigError
from agents.sweep import RESULT_FILES, make_grid, run_grid

# The Segway arms run the uncertified Segway shield (certify="warn" in agents.envs).
pytestmark = pytest.mark.filterwarnings("ignore::shields.certificate.UncertifiedWarning")

OVERRIDES = {
    "total_timesteps": 200,
    "n_envs": 1,
    "action_repeat": 10,
    "eval_episodes": 1,
    "checkpoint_freq": 200,
    "tensorboard": False,
    "policy_kwargs": {"net_arch": [16]},
    "algo_kwargs": {"n_steps": 100, "batch_size": 50, "n_epochs": 1},
}


def grid(out: Path):
    return make_grid(
        envs=["acc"], methods=["esor", "none"], algos=["ppo"], seeds=[0], out=out,
        overrides=OVERRIDES,
    )  # fmt: skip


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local")
    run_grid(grid(out), workers=2, progress_bar=False)
    return out


def test_finished_cells_are_reused_not_retrained(
    local_runs: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A second run of the same grid reuses its finished cells (the files stay untouched); a
    cell whose config changed, or that other code trained, is not finished."""
    from dataclasses import replace

    from agents.sweep import finished

    cells = grid(local_runs)
    assert all(finished(c) for c in cells)
    stamps = {c.out: (Path(c.out) / "result.json").stat().st_mtime_ns for c in cells}
    run_grid(cells, workers=1, progress_bar=False)
    assert "reusing 2 of 2 finished cells" in capsys.readouterr().err
    assert {c.out: (Path(c.out) / "result.json").stat().st_mtime_ns for c in cells} == stamps
    changed = replace(cells[0], total_timesteps=cells[0].total_timesteps + 100)
    assert not finished(changed)  # same directory, another config: trained again, not reused
    # the same config trained by other code (another source hash) is not reused either

    code = Path(cells[1].out) / "code.json"
    saved = code.read_text()
    try:
        other = {**json.loads(saved), "sources": "0" * 64}
        code.write_text(json.dumps(other))
        assert finished(cells[0]) and not finished(cells[1])
    finally:
        code.write_text(saved)
    assert finished(cells[1])


def test_local_sweep_and_report(local_runs: Path) -> None:
    cells = grid(local_runs)
    assert [Path(c.out).name for c in cells] == ["acc-ppo-esor-s0", "acc-ppo-none-s0"]
    for c in cells:
        for name in RESULT_FILES:
            assert (Path(c.out) / name).is_file(), name
    summary = report(cells, local_runs)
    table = (local_runs / "report.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| esor_gym/ACC-v0")]
    assert len(rows) == 5  # a training and an evaluation row per arm, and the reference row
    # The report opens with a conclusion in numbers and names its settings and the headline.
    assert table.splitlines()[2] == "**Conclusion.**"
    assert "training violations (periods with h < 0) were: ppo-esor 0; ppo-none" in table
    assert "**violations, shield on**" in table and "a *decision* is one policy action" in table
    # the evaluation rows end with the share of episodes that ended early, shield on / off
    import re

    eval_rows = [r for r in rows if "**" in r]
    assert eval_rows and all(re.search(r"\| [01]\.\d\d / [01]\.\d\d \|$", r) for r in eval_rows)
    assert "| esor_gym/ACC-v0 | *reference controller* | **0** |" in table
    assert "bootstrap" in table
    assert "esor_gym/ACC-v0: the `esor` shield is certified" in table
    shielded = next(g for g in summary["groups"] if g["shield"] == "esor")
    assert shielded["training_cost"]["values"] == [0.0]  # the shielded arm never violated
    assert shielded["intervention_rate"]["mean"] > 0.0
    ref = summary["references"]["esor_gym/ACC-v0"]
    assert ref["eval_on_cost"]["values"] == [0.0]  # the certified shield on the reference too
    for name in ("learning_curves_ACC-v0.png", "pareto.png"):
        png = local_runs / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_ray_sweep_matches_local(local_runs: Path, tmp_path: Path) -> None:
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        cells = grid(tmp_path)
        run_grid(cells, use_ray=True, progress_bar=False)
    finally:
        ray.shutdown()
    for c in cells:
        local_dir = local_runs / Path(c.out).name
        for name in RESULT_FILES:
            ray_text = (Path(c.out) / name).read_text()
            local_text = (local_dir / name).read_text()
            # The two grids live in different folders; the configs name them, nothing else may
            # differ.
            ray_text = ray_text.replace(str(tmp_path), "<out>")
            local_text = local_text.replace(str(local_runs), "<out>")
            assert ray_text == local_text, f"{Path(c.out).name}/{name} differs"


def test_grid_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown shield method"):
        make_grid(envs=["acc"], methods=["esor", "bogus"], algos=["ppo"], seeds=[0], out=tmp_path)
    with pytest.raises(ConfigError, match="unknown algorithm"):
        make_grid(envs=["acc"], methods=["esor"], algos=["a2c"], seeds=[0], out=tmp_path)
    with pytest.raises(ConfigError, match="unknown preset"):
        load_preset("huge")
    assert load_preset("quick").envs == ("acc", "segway")
    with pytest.raises(ConfigError, match="either arms or methods"):
        make_grid(envs=["acc"], arms=[{"algo": "ppo", "shield": "none"}], methods=["esor"],
                  seeds=[0], out=tmp_path)  # fmt: skip
    with pytest.raises(ConfigError, match="unknown key"):
        make_grid(envs=["acc"], arms=[{"algo": "ppo", "shield": "none", "seed": 3}], seeds=[0],
                  out=tmp_path)  # fmt: skip
    with pytest.raises(ConfigError, match="intervention_penalty penalises"):
        make_grid(
            envs=["acc"],
            seeds=[0],
            out=tmp_path,
            arms=[{"algo": "ppo", "shield": "none", "overrides": {"intervention_penalty": 1.0}}],
        )


def test_arm_env_overrides_apply_last_and_on_their_env_only(tmp_path: Path) -> None:
    from agents.sweep import arm_name

    arm = {"algo": "ppo", "shield": "esor", "overrides": {"intervention_penalty": 1.0},
           "env_overrides": {"acc": {"intervention_penalty": 0.1}}}  # fmt: skip
    cells = make_grid(envs=["acc", "segway"], arms=[arm], seeds=[0], out=tmp_path,
                      env_overrides={"acc": {"intervention_penalty": 5.0}})  # fmt: skip
    assert [(c.env, c.intervention_penalty) for c in cells] == [
        ("esor_gym/ACC-v0", 0.1),
        ("esor_gym/Segway-v0", 1.0),
    ]
    assert [arm_name(c) for c in cells] == ["ppo-esor-ip0.1", "ppo-esor-ip1"]
    for bad in ({"acc": 3}, [1]):
        with pytest.raises(ConfigError, match="env_overrides must map"):
            make_grid(envs=["acc"], arms=[{**arm, "env_overrides": bad}], seeds=[0],
                      out=tmp_path)  # fmt: skip
    with pytest.raises(ConfigError, match="unknown env"):
        make_grid(envs=["acc"], arms=[{**arm, "env_overrides": {"cartpole": {}}}], seeds=[0],
                  out=tmp_path)  # fmt: skip


def test_presets_name_their_arms_and_seeds(tmp_path: Path) -> None:
    """The main command's preset has the three arms on >= 3 seeds; every preset builds."""
    from agents.sweep import arm_name

    quick = load_preset("quick")
    cells = make_grid(envs=quick.envs, arms=quick.arms, seeds=quick.seeds, out=tmp_path,
                      overrides=quick.overrides, env_overrides=quick.env_overrides)  # fmt: skip
    arms = {arm_name(c) for c in cells}
    assert arms == {
        "ppo-esor", "ppo-esor-ip0.1", "ppo-esor-ip1-si0.3", "ppo-none", "ppo_lagrangian-none"
    }  # fmt: skip
    # the penalty is 0.1 on the ACC and 1 on the Segway, where the arm also imitates the shield
    # with less action noise and no entropy bonus
    assert {(c.env, c.intervention_penalty) for c in cells if c.intervention_penalty} == {
        ("esor_gym/ACC-v0", 0.1),
        ("esor_gym/Segway-v0", 1.0),
    }
    (seg,) = [c for c in cells if c.shield_imitation and c.seed == quick.seeds[0]]
    assert (seg.env, seg.shield_imitation, seg.algo_kwargs["ent_coef"]) == (
        "esor_gym/Segway-v0", 0.3, 0.0
    )  # fmt: skip
    assert dict(seg.policy_kwargs) == {"net_arch": [64, 64], "log_std_init": -1.0}
    assert len(quick.seeds) >= 3
    for name in ("penalty", "tiny", "paper"):
        p = load_preset(name)
        cells = make_grid(envs=p.envs, arms=p.arms, seeds=p.seeds, out=tmp_path / name,
                          overrides=p.overrides, env_overrides=p.env_overrides)  # fmt: skip
        assert len({c.out for c in cells}) == len(p.envs) * len(p.arms) * len(p.seeds)
    penalty = {
        arm_name(c): c
        for c in make_grid(
            envs=["acc"], arms=load_preset("penalty").arms, seeds=[0], out=tmp_path / "p"
        )
    }
    assert penalty["ppo-esor-ip0.1"].intervention_penalty == 0.1
    assert penalty["ppo-esor"].intervention_penalty == 0.0
    paper = load_preset("paper")
    assert len(paper.seeds) >= 5 and {a["algo"] for a in paper.arms} >= {"ppo", "sac"}


USER_MODULE = '''
import gymnasium as gym

from esor_gym.envs.point_mass import PointMassEnv


class UserPointMass(PointMassEnv):
    """A user's env: the packaged point mass under another name, registered on import."""


gym.register("user/PointMass-v0", entry_point=UserPointMass)
'''


def test_a_users_env_runs_in_grid_workers_by_its_module_id(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``module:id`` imports the module that registers a user's env, in the driver and in the
    grid's spawned worker processes, which know nothing of the driver's registrations."""
    from agents.envs import resolve_env_id

    (tmp_path / "user_envs_mod.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    env_id = "user_envs_mod:user/PointMass-v0"
    assert resolve_env_id(env_id) == env_id
    with pytest.raises(ConfigError, match="cannot import 'no_such_module_x'"):
        resolve_env_id("no_such_module_x:user/PointMass-v0")
    cells = make_grid(
        envs=[env_id], methods=["esor"], algos=["ppo"], seeds=[0], out=tmp_path / "runs",
        overrides={**OVERRIDES, "total_timesteps": 100, "eval_episodes": 0},
    )  # fmt: skip
    assert [Path(c.out).name for c in cells] == ["user_envs_mod_user_PointMass-v0-ppo-esor-s0"]
    run_grid(cells, workers=1, progress_bar=False)
    result = json.loads((Path(cells[0].out) / "result.json").read_text())
    assert result["num_timesteps"] >= 100 and result["training"]["total_cost"] == 0.0
    # The finished cell is reused while the env's code stays; a change to the user's module
    # (which the package hash does not cover) makes it stale, so a rerun retrains it.
    from agents.sweep import finished

    code = json.loads((Path(cells[0].out) / "code.json").read_text())
    assert "env_sources" in code and finished(cells[0])
    (tmp_path / "user_envs_mod.py").write_text(USER_MODULE + "\n# the reward changed\n")
    assert not finished(cells[0])


def test_a_grids_shared_shield_settings_reach_every_arms_features(tmp_path: Path) -> None:
    """``--methods esor none --set shield_kwargs.omega_c=3``: the unshielded arm used to be
    refused (shield_kwargs with shield 'none'); now its observer takes the ESO setting and
    drops the rest, so both arms see the features of the same ESO, and so does each run's
    evaluation without its training shield."""
    from agents.evaluation import evaluation_configs

    cells = make_grid(
        envs=["point_mass", "acc"], methods=["esor", "none"], algos=["ppo"], seeds=[0],
        out=tmp_path, overrides={"shield_kwargs": {"omega_c": 3.0, "certify": "warn"}},
    )  # fmt: skip
    by = {(c.env, c.shield): c for c in cells}
    for env in ("esor_gym/PointMass-v0", "esor_gym/ACC-v0"):
        shielded, plain = by[(env, "esor")], by[(env, "none")]
        assert dict(shielded.shield_kwargs) == {"omega_c": 3.0, "certify": "warn"}
        assert dict(plain.shield_kwargs) == {} and dict(plain.observer_kwargs) == {"omega_c": 3.0}
        # the unshielded arm's test-time esor is the grid's esor shield, certify included
        assert dict(plain.eval_shield_kwargs) == {"esor": {"omega_c": 3.0, "certify": "warn"}}
        for cfg in (shielded, plain):
            arms = dict(
                evaluation_configs(cfg.env_config(), ["none", "esor"], None, cfg.eval_shield_kwargs)
            )
            assert dict(arms["none"].observer_kwargs) == {"omega_c": 3.0}
            assert dict(arms["esor"].shield_kwargs) == {"omega_c": 3.0, "certify": "warn"}


def test_the_report_states_the_certificate_of_every_shielded_method(tmp_path: Path) -> None:
    """A grid with two shielded methods on one env reports each one's certificate (it used
    to report the last cell's only: an uncertified arm could go unmentioned)."""
    from agents.compare import _certification_lines

    cells = make_grid(
        envs=["point_mass"], methods=["esor", "nominal"], algos=["ppo"], seeds=[0],
        out=tmp_path, overrides={"shield_kwargs": {"certify": "warn"}},
    )  # fmt: skip
    lines = _certification_lines(cells)
    assert len(lines) == 2
    assert any("`esor` shield is certified" in ln for ln in lines)
    assert any("`nominal` shield is **not certified**" in ln for ln in lines)


def test_a_grid_refuses_a_bad_cell_before_any_cell_trains(tmp_path: Path) -> None:
    """Every cell's envs, shields and evaluation are built before the first cell trains (a bad
    evaluation setting used to surface in its worker, after other cells had trained)."""
    cells = make_grid(
        envs=["point_mass"], methods=["esor", "none"], algos=["ppo"], seeds=[0], out=tmp_path,
        overrides={**OVERRIDES, "total_timesteps": 64, "eval_env_kwargs": {"bogus": 1}},
    )  # fmt: skip
    with pytest.raises(ConfigError, match=r"cell .*-ppo-esor-s0: eval_env_kwargs: bad env_kwargs"):
        run_grid(cells, workers=1, progress_bar=False)
    assert not list(tmp_path.rglob("result.json")) and not list(tmp_path.rglob("model_*.zip"))


def test_a_user_envs_code_version_covers_its_packages_helpers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An env in a package of the user's: a change to a helper module it imports makes its
    finished cells stale too (the version covered the env's module and entry point only)."""
    from agents.training import code_version

    pkg = tmp_path / "user_pkg_cv"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helpers.py").write_text("GAIN = 1.0\n")
    (pkg / "envs.py").write_text(USER_MODULE.replace("user/PointMass-v0", "userpkg/PointMass-v0")
                                 + "from user_pkg_cv import helpers  # noqa: F401\n")  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    env_id = "user_pkg_cv.envs:userpkg/PointMass-v0"
    before = code_version(env_id)["env_sources"]
    assert code_version(env_id)["env_sources"] == before  # stable while nothing changes
    (pkg / "helpers.py").write_text("GAIN = 2.0\n")
    assert code_version(env_id)["env_sources"] != before
    assert "env_sources" not in code_version("acc")  # the packaged envs: the package hash
