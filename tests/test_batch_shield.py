"""Batched shield: the same decisions as N single shields, safety on the batch, errors."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import esor_gym  # noqa: F401  (registers the environments)
from shields import SafetyShield, ShieldError, make_shield
from shields.batch import BatchShield, ShieldedVectorEnv, make_batch_shield

ACC = "esor_gym/ACC-v0"
SEGWAY = "esor_gym/Segway-v0"
RTOL = 1e-9

#: (env id, env kwargs, shield settings): both plants, certified and paper modes, the CLF.
CASES = [
    (ACC, {"disturbance": "random", "lead_profile": "random"}, {}),
    (ACC, {"lead_profile": "random", "lead_speed_measured": True}, {"clf": True}),
    (
        ACC,
        {"initial_state": (20.0, 60.0)},
        {"barrier": "headway", "alpha": 0.25, "certify": "off"},
    ),
    (SEGWAY, {"disturbance": "random"}, {"certify": "off"}),  # not certified (the HOCBF set)
    (SEGWAY, {}, {"margin": "rigorous", "certify": "off"}),
]


def make_vec(env_id: str, n: int, **kwargs: Any) -> gym.vector.VectorEnv:
    return gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)


@pytest.mark.parametrize("method", ["esor", "oracle"])
@pytest.mark.parametrize(("env_id", "kwargs", "settings"), CASES)
def test_batch_shield_reproduces_single_shields_across_autoresets(
    env_id: str, kwargs: dict[str, Any], settings: dict[str, Any], method: str
) -> None:
    n, n_steps, limit, seed = 3, 450, 200, 7
    acts = np.random.default_rng(2).uniform(-1, 1, (n_steps, n, 1)).astype(np.float32)
    acts[:, 0] = 1.0  # pushes on the barrier: the shield must intervene
    venv = ShieldedVectorEnv(
        make_vec(env_id, n, max_episode_steps=limit, **kwargs), method, **settings
    )
    venv.reset(seed=seed)
    steps = [venv.step(acts[k]) for k in range(n_steps)]
    n_intervened = 0
    for i in range(n):
        env = SafetyShield(gym.make(env_id, max_episode_steps=limit, **kwargs), method, **settings)
        env.reset(seed=seed + i)
        for k in range(n_steps):
            _, reward, terminated, truncated, info = env.step(acts[k, i])
            _, r_v, te_v, tr_v, inf_v = steps[k]
            s, s_v = info["shield"], inf_v["shield"]
            for key in ("u_safe", "u_ref", "margin", "h_hat", "slack"):
                assert np.isclose(s[key], s_v[key][i], rtol=RTOL, atol=1e-12), (key, k, i)
            for key in ("intervened", "feasible", "override", "interventions", "steps"):
                assert s[key] == s_v[key][i], (key, k, i)
            x_hat, d_hat = s["estimates"]
            np.testing.assert_allclose(x_hat, s_v["estimates"][0][i], rtol=RTOL, atol=1e-12)
            np.testing.assert_allclose(d_hat, s_v["estimates"][1][i], rtol=RTOL, atol=1e-12)
            assert np.isclose(reward, r_v[i], rtol=RTOL, atol=1e-12)
            assert (terminated, truncated) == (bool(te_v[i]), bool(tr_v[i]))
            n_intervened += s["intervened"]
            if terminated or truncated:
                _, info = env.reset()
            np.testing.assert_allclose(info["state"], inf_v["state"][i], rtol=RTOL, atol=1e-12)
    assert n_intervened > 0


@pytest.mark.parametrize("env_id", [ACC, SEGWAY])
def test_shielded_batch_keeps_the_true_barrier_nonnegative(env_id: str) -> None:
    n = 16
    settings = {"certify": "off"} if env_id == SEGWAY else {}
    venv = ShieldedVectorEnv(make_vec(env_id, n, disturbance="random"), "esor", **settings)
    _, info = venv.reset(seed=100)
    rng = np.random.default_rng(0)
    h_min = np.inf
    for _ in range(600):
        acts = rng.choice([-1.0, 1.0], size=(n, 1)).astype(np.float32)  # bang-bang policy
        *_, info = venv.step(acts)
        h_min = min(h_min, float(info["h"].min()))
        if env_id == ACC:  # the Segway's HOCBF row can lose authority (then: the backup)
            assert info["shield"]["feasible"].all()
    assert h_min >= 0.0


def test_infeasible_rows_get_the_documented_backup() -> None:
    env = gym.make(ACC)
    batch = make_batch_shield(env, 2, "esor")
    single = make_shield(env, "esor")
    y = np.array([[20.0, 10.0], [20.0, 100.0]])  # sub-env 0 is far inside the unsafe set
    batch.reset(y)
    np.testing.assert_array_equal(batch.start_certified, [False, True])
    with pytest.warns(UserWarning, match="outside the shield's certified set"):
        single.reset(y[0])
    u, info = batch.filter(y, np.array([1000.0, 1000.0]))
    u0, info0 = single.filter(y[0], 1000.0)
    assert not info["feasible"][0] and info["feasible"][1]
    assert u[0] == u0 == -env.unwrapped.u_max  # full braking
    assert np.isclose(info["slack"][0], info0["slack"], rtol=RTOL)
    np.testing.assert_array_equal(batch.n_infeasible, [1, 0])


@pytest.mark.parametrize("env_id", [ACC, "esor_gym/Segway-v0"])
def test_rows_and_bounds_that_are_not_numbers_are_infeasible_in_both_shells(env_id: str) -> None:
    """A row ``a u >= b`` or an input interval with a NaN proves no input safe: the single and
    the batched closed forms both flag it infeasible (Python's ``max(-u_max, nan)`` alone
    would drop the bound) and return a finite input: the documented backup where it is a
    number (the ACC's full braking), else the reference clipped to the box (the Segway's
    backup reads the row); finite rows are decided as before."""
    from shields.pipeline import solve_interval, solve_row

    env = gym.make(env_id)
    single = make_shield(env, "esor", certify="off")
    batch = make_batch_shield(env, 4, "esor", certify="off")
    umax, nan = single.u_max, float("nan")
    a = np.array([nan, -1e-3, nan, -1e-3])
    b = np.array([-1.0, nan, nan, -1.0])
    r = np.array([2.0, -2.0, 0.5, 0.5]) * umax
    u, feasible, _ = solve_row(batch, a, b, r, None)
    for i in range(4):
        ui, fi, _ = solve_row(single, float(a[i]), float(b[i]), float(r[i]), None)
        assert (fi, bool(feasible[i])) == (i == 3, i == 3)
        assert ui == u[i] and np.isfinite(ui)
        if i < 3 and env_id == ACC:
            assert ui == -umax  # full braking: a backup that reads no row
        elif i < 3:
            assert ui == min(max(float(r[i]), -umax), umax)
    lo, hi = np.array([nan, -np.inf, nan, -0.5 * umax]), np.array([0.2 * umax, nan, nan, np.inf])
    u, feasible, _ = solve_interval(batch, lo, hi, r, None)
    for i in range(4):
        ui, fi, _ = solve_interval(single, float(lo[i]), float(hi[i]), float(r[i]), None)
        assert (fi, bool(feasible[i])) == (i == 3, i == 3)
        assert ui == u[i] and np.isfinite(ui)
    assert u[0] == 0.2 * umax  # the stopping rows' bound: a number, so the backup
    assert u[1] == -umax and u[2] == 0.5 * umax  # no bound: the clipped references


def test_nominal_method_and_nonfinite_references() -> None:
    env = gym.make(ACC, lead_speed_measured=True)
    batch = make_batch_shield(env, 2, "nominal", certify="off")  # d0 is not zero: uncertified
    single = make_shield(env, "nominal", certify="off")
    y = np.array([[20.0, 60.0, 13.89], [24.0, 45.0, 13.89]])
    state = y[:, :2].copy()
    batch.reset(y, state=state)
    np.testing.assert_array_equal(batch.start_certified, [True, False])  # 60 m suffice, 45 not
    with pytest.warns(UserWarning, match="outside the shield's certified set"):
        single.reset(y[1], state=state[1])
    u, info = batch.filter(y, np.array([np.nan, 3000.0]), state=state)
    u1, _ = single.filter(y[1], 3000.0, state=state[1])
    assert info["nonfinite_ref"].tolist() == [True, False]
    assert np.isclose(u[1], u1, rtol=RTOL)
    with pytest.raises(ShieldError, match="privileged"):
        batch.filter(y, np.zeros(2))


def test_batch_shield_rejects_what_it_does_not_batch() -> None:
    env = gym.make(ACC)
    paper = {"certify": "off", "barrier": "headway"}
    with pytest.raises(ShieldError, match="not batched"):
        BatchShield(make_shield(env, "dob", **paper), 4)
    with pytest.raises(ShieldError, match="certified and headway"):
        BatchShield(make_shield(env, "esor", **{**paper, "barrier": "braking"}), 4)
    batch = make_batch_shield(env, 2)
    with pytest.raises(ShieldError, match="before reset"):
        batch.filter(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ShieldError, match="shape"):
        batch.reset(np.zeros((3, 2)))
    with pytest.raises(ShieldError, match="SAME_STEP"):
        ShieldedVectorEnv(gym.make_vec(ACC, num_envs=2, vectorization_mode="sync"))


def test_viability_override_matches_the_single_shield_under_bang_bang() -> None:
    n, n_steps = 3, 400
    acts = np.random.default_rng(3).choice([-1.0, 1.0], (n_steps, n, 1)).astype(np.float32)
    venv = ShieldedVectorEnv(make_vec(SEGWAY, n, disturbance="random"), "esor", certify="off")
    venv.reset(seed=1)
    records = [venv.step(acts[k])[-1]["shield"] for k in range(n_steps)]
    n_override = 0
    for i in range(n):
        env = SafetyShield(gym.make(SEGWAY, disturbance="random"), "esor", certify="off")
        env.reset(seed=1 + i)
        for k in range(n_steps):
            *_, terminated, truncated, info = env.step(acts[k, i])
            s = info["shield"]
            assert s["override"] == records[k]["override"][i], (k, i)
            assert np.isclose(s["u_safe"], records[k]["u_safe"][i], rtol=RTOL, atol=1e-12)
            n_override += s["override"]
            if terminated or truncated:
                env.reset()
    assert n_override > 0  # the backup law did take over


@pytest.mark.parametrize("barrier", ["certified", "headway"])
def test_batch_timing_reports_each_sub_envs_share_on_both_paths(barrier: str) -> None:
    """``timing=True``: the row and the interval constraint both report the solve's wall time,
    shared among the sub-envs (one closed form serves the batch), as non-negative floats."""
    settings = {"barrier": barrier, "timing": True}
    if barrier == "headway":
        settings.update(alpha=0.25, certify="off")
    env = gym.make(ACC, initial_state=(20.0, 60.0))
    batch = make_batch_shield(env, 4, **settings)
    y = np.tile(np.array([20.0, 60.0]), (4, 1))
    batch.reset(y)
    _, info = batch.filter(y, np.full(4, 1e4))
    t = info["solve_time"]
    assert t.shape == (4,) and np.all(t >= 0.0) and np.all(t == t[0]) and t[0] < 0.1
    quiet = make_batch_shield(env, 4, **{**settings, "timing": False})
    quiet.reset(y)
    assert "solve_time" not in quiet.filter(y, np.zeros(4))[1]


def test_batch_reads_its_single_shields_configuration_through() -> None:
    """A change to the single shield's ``timing`` reaches its batch (and the batch's setter
    writes through): one configuration, not a copy taken at construction."""
    env = gym.make(ACC, initial_state=(20.0, 60.0))
    batch = make_batch_shield(env, 2)
    y = np.tile(np.array([20.0, 60.0]), (2, 1))
    batch.reset(y)
    assert "solve_time" not in batch.filter(y, np.zeros(2))[1]
    batch.single.timing = True
    assert batch.timing and "solve_time" in batch.filter(y, np.zeros(2))[1]
    batch.timing = False
    assert not batch.single.timing and "solve_time" not in batch.filter(y, np.zeros(2))[1]
    assert batch.clf == batch.single.clf and batch.sampled_data == batch.single.sampled_data
