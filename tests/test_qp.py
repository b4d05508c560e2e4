"""Tests of the QP layer: closed forms, cross-solver agreement, KKT, warm start, failures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shields.qp import (
    DenseQP,
    QPError,
    QPResult,
    QPStatus,
    SmallQP,
    make_qp,
    solve_small_qp_batch,
    solve_with_qpsolvers,
)

# Options for qpsolvers' proxqp backend. Without the duality-gap test it can stop ~1e-5 off the
# optimum. Its eps_primal_inf cannot be set through proxsuite's functional solve, so the default
# 1e-4 calls a few percent of these feasible problems infeasible: those are skipped.
TIGHT = {"eps_abs": 1e-10, "eps_rel": 0.0, "check_duality_gap": True, "eps_duality_gap_abs": 1e-10}


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def projection_instances(rng: np.random.Generator, N: int) -> dict[str, np.ndarray]:
    """min (u - r)^2 s.t. a u >= b, |u| <= umax with b chosen so the set is non-empty."""
    r = rng.uniform(-3.0, 3.0, N)
    a = rng.choice([-1.0, 1.0], N) * rng.uniform(0.2, 3.0, N)
    umax = rng.uniform(0.5, 2.0, N)
    # The boundary point b / a lies inside [-umax, umax], so a u >= b meets the box.
    b = a * rng.uniform(-1.0, 1.0, N) * umax
    lo = np.where(a > 0, np.maximum(-umax, b / a), -umax)
    hi = np.where(a < 0, np.minimum(umax, b / a), umax)
    return {"r": r, "a": a, "b": b, "umax": umax, "u_star": np.clip(r, lo, hi)}


def random_feasible(
    rng: np.random.Generator, N: int, n: int, m: int, *, diagonal: bool = False
) -> dict[str, np.ndarray]:
    """Random feasible QPs built around a known feasible point, with some infinite bounds."""
    if diagonal:
        P = np.zeros((N, n, n))
        P[:, np.arange(n), np.arange(n)] = rng.uniform(0.1, 10.0, (N, n))
    else:
        A = rng.normal(size=(N, n, n))
        P = A @ np.swapaxes(A, 1, 2) + 0.2 * np.eye(n)
    q = rng.normal(scale=3.0, size=(N, n))
    C = rng.normal(size=(N, m, n))
    xf = rng.normal(size=(N, n))
    cx = np.einsum("nij,nj->ni", C, xf)
    l = cx - rng.uniform(0.0, 1.0, (N, m))
    u = cx + rng.uniform(0.0, 1.0, (N, m))
    l[rng.random((N, m)) < 0.4] = -np.inf
    u[rng.random((N, m)) < 0.4] = np.inf
    lb = xf - rng.uniform(0.0, 2.0, (N, n))
    ub = xf + rng.uniform(0.0, 2.0, (N, n))
    lb[rng.random((N, n)) < 0.3] = -np.inf
    ub[rng.random((N, n)) < 0.3] = np.inf
    return {"P": P, "q": q, "C": C, "l": l, "u": u, "lb": lb, "ub": ub}


def item(data: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
    return {key: value[k] for key, value in data.items()}


def objective(P: np.ndarray, q: np.ndarray, x: np.ndarray) -> np.ndarray:
    return 0.5 * np.einsum("...i,...ij,...j->...", x, P, x) + np.einsum("...i,...i->...", q, x)


# --- closed forms -------------------------------------------------------------------------


def test_projection_closed_form_all_solvers(rng: np.random.Generator) -> None:
    d = projection_instances(rng, 300)
    N = d["r"].size
    P = np.full((N, 1, 1), 2.0)
    q = -2.0 * d["r"][:, None]
    C = d["a"][:, None, None]
    l = d["b"][:, None]
    u = np.full((N, 1), np.inf)
    lb, ub = -d["umax"][:, None], d["umax"][:, None]

    x, found = solve_small_qp_batch(P, q, C, l, u, lb, ub)
    assert found.all()
    assert_allclose(x[:, 0], d["u_star"], atol=1e-8, rtol=0)

    dense = DenseQP(1, 1)
    x_dense = np.array(
        [
            dense.solve(P=P[k], q=q[k], C=C[k], l=l[k], u=u[k], lb=lb[k], ub=ub[k]).x[0]
            for k in range(N)
        ]
    )
    assert_allclose(x_dense, d["u_star"], atol=1e-8, rtol=0)

    res_qps = [
        solve_with_qpsolvers(P[k], q[k], C[k], l[k], u[k], lb[k], ub[k], **TIGHT)
        for k in range(100)
    ]
    ok = np.array([r.found for r in res_qps])
    assert ok.mean() >= 0.9
    x_qps = np.array([r.x[0] for r in res_qps])
    assert_allclose(x_qps[ok], d["u_star"][:100][ok], atol=1e-8, rtol=0)


def test_unconstrained_and_box_only_closed_form(rng: np.random.Generator) -> None:
    """Diagonal P with only a box: the solution is the clipped unconstrained minimiser."""
    N = 200
    p = rng.uniform(0.1, 5.0, (N, 2))
    q = rng.normal(scale=4.0, size=(N, 2))
    P = np.zeros((N, 2, 2))
    P[:, [0, 1], [0, 1]] = p
    lb, ub = np.full((N, 2), -1.0), np.full((N, 2), 1.0)
    x, found = solve_small_qp_batch(P, q, lb=lb, ub=ub)
    assert found.all()
    assert_allclose(x, np.clip(-q / p, -1.0, 1.0), atol=1e-12)
    x_free, _ = solve_small_qp_batch(P, q)
    assert_allclose(x_free, -q / p, rtol=1e-12)


# --- cross-solver agreement and KKT --------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_exact_vs_proxsuite_vs_qpsolvers(rng: np.random.Generator, n: int, m: int) -> None:
    N = 400
    data = random_feasible(rng, N, n, m, diagonal=(m == 2))
    x_ex, found = solve_small_qp_batch(**data)
    assert found.all()

    # Independent instances: warm starting from an unrelated problem only hurts here.
    tight = DenseQP(n, m, eps_abs=1e-11, warm_start=False)
    results = [tight.solve(**item(data, k)) for k in range(N)]
    assert all(r.found for r in results)
    solved = np.array([r.status == QPStatus.SOLVED for r in results])
    assert solved.mean() >= 0.99  # the rest went through the exact fallback
    x_px = np.array([r.x for r in results])
    assert_allclose(x_ex[solved], x_px[solved], atol=1e-8, rtol=0)
    obj_ex = objective(data["P"], data["q"], x_ex)
    assert_allclose(obj_ex, [r.obj for r in results], atol=1e-8, rtol=1e-10)

    # Default tolerance against a fresh qpsolvers solve per instance (the slow path).
    default = DenseQP(n, m, warm_start=False)
    k_sub = range(80)
    x_def = np.array([default.solve(**item(data, k)).x for k in k_sub])
    res_qp = [solve_with_qpsolvers(**item(data, k), **TIGHT) for k in k_sub]
    ok = np.array([r.found for r in res_qp])
    assert ok.mean() >= 0.9
    x_qp = np.array([r.x for r in res_qp])
    assert_allclose(x_qp[ok], x_def[ok], atol=1e-6, rtol=0)
    assert_allclose(x_qp[ok], x_ex[:80][ok], atol=1e-6, rtol=0)


@pytest.mark.parametrize("n", [1, 2])
def test_exact_solution_satisfies_kkt(rng: np.random.Generator, n: int) -> None:
    data = random_feasible(rng, 300, n, 3)
    solver = SmallQP(n, 3)
    for k in range(300):
        d = item(data, k)
        r = solver.solve(**d)
        assert r.found
        x, z, zb = r.x, r.z, r.z_box
        assert z is not None and zb is not None
        # Stationarity with the package's sign convention.
        assert_allclose(d["P"] @ x + d["q"] + d["C"].T @ z + zb, 0.0, atol=1e-9)
        cx = d["C"] @ x
        assert np.all(cx >= d["l"] - 1e-9) and np.all(cx <= d["u"] + 1e-9)
        assert np.all(x >= d["lb"] - 1e-9) and np.all(x <= d["ub"] + 1e-9)
        # Complementarity and sign: z > 0 only on an active upper side, z < 0 on a lower one.
        assert np.all(np.where(z > 1e-9, np.abs(cx - d["u"]), 0.0) < 1e-9)
        assert np.all(np.where(z < -1e-9, np.abs(cx - d["l"]), 0.0) < 1e-9)
        assert np.all(np.where(zb > 1e-9, np.abs(x - d["ub"]), 0.0) < 1e-9)
        assert np.all(np.where(zb < -1e-9, np.abs(x - d["lb"]), 0.0) < 1e-9)


def test_dense_duals_match_exact(rng: np.random.Generator) -> None:
    data = random_feasible(rng, 100, 2, 2, diagonal=True)
    dense, exact = DenseQP(2, 2), SmallQP(2, 2)
    for k in range(100):
        rd, re = dense.solve(**item(data, k)), exact.solve(**item(data, k))
        assert rd.z is not None and re.z is not None
        assert_allclose(rd.z, re.z, atol=1e-6)
        assert_allclose(rd.z_box, re.z_box, atol=1e-6)


# --- warm start ----------------------------------------------------------------------------


def clf_cbf_sequence(steps: int) -> list[dict[str, np.ndarray]]:
    """A slowly varying CLF-CBF-QP in (u, s): min (u - u_ref)^2 + p s^2."""
    t = np.linspace(0.0, 4.0, steps)
    seq = []
    for tk in t:
        u_ref = 1.5 * np.sin(tk)
        a, b = 1.0 + 0.3 * np.cos(tk), 0.4 * np.sin(1.3 * tk) - 0.2
        c, e = 0.8, 0.5 * np.cos(tk)
        seq.append(
            {
                "q": np.array([-2.0 * u_ref, 0.0]),
                "C": np.array([[a, 0.0], [c, -1.0]]),
                "l": np.array([b, -np.inf]),
                "u": np.array([np.inf, e]),
            }
        )
    return seq


def test_warm_start_matches_fresh_solves_without_rebuilding() -> None:
    P = np.diag([2.0, 20.0])
    lb, ub = np.array([-1.0, -np.inf]), np.array([1.0, np.inf])
    seq = clf_cbf_sequence(200)
    warm = DenseQP(2, 2)
    solver_id = id(warm.solver)
    warm_iters, cold_iters = [], []
    for k, step in enumerate(seq):
        extra = {"P": P, "lb": lb, "ub": ub} if k == 0 else {}
        r = warm.solve(**step, **extra)
        fresh = DenseQP(2, 2, warm_start=False).solve(P=P, lb=lb, ub=ub, **step)
        x_ex, _ = solve_small_qp_batch(
            P[None],
            step["q"][None],
            step["C"][None],
            step["l"][None],
            step["u"][None],
            lb[None],
            ub[None],
        )
        assert r.found and fresh.found
        assert_allclose(r.x, fresh.x, atol=1e-8)
        assert_allclose(r.x, x_ex[0], atol=1e-8)
        assert id(warm.solver) == solver_id
        warm_iters.append(r.iterations)
        cold_iters.append(fresh.iterations)
    assert warm.n_solves == len(seq)
    # The point of warm starting: fewer iterations on a slowly varying sequence.
    assert np.mean(warm_iters[1:]) < np.mean(cold_iters[1:])


def test_exact_and_dense_keep_data_between_calls() -> None:
    """Arguments left out keep their previous values in both backends."""
    for backend in ("proxsuite", "exact"):
        qp = make_qp(1, 1, backend=backend)
        qp.solve(
            P=np.array([[2.0]]),
            q=np.array([-2.0]),
            C=np.array([[1.0]]),
            l=np.array([0.5]),
            u=np.array([np.inf]),
            lb=np.array([-1.0]),
            ub=np.array([1.0]),
        )
        r = qp.solve(q=np.array([-6.0]))  # r = 3, clipped by |u| <= 1
        assert_allclose(r.x, [1.0], atol=1e-9)
        r = qp.solve(q=np.array([2.0]))  # r = -1, held up by u >= 0.5
        assert_allclose(r.x, [0.5], atol=1e-9)


# --- infeasibility ---------------------------------------------------------------------------


def test_infeasible_1d_returns_least_violation_point() -> None:
    """a u >= b cannot be met with |u| <= 1: the nearest input bound is returned."""
    data = {
        "P": np.array([[2.0]]),
        "q": np.array([-1.0]),
        "C": np.array([[2.0]]),
        "l": np.array([3.0]),
        "u": np.array([np.inf]),
        "lb": np.array([-1.0]),
        "ub": np.array([1.0]),
    }
    for solver in (DenseQP(1, 1), SmallQP(1, 1)):
        r = solver.solve(**data)
        assert not r.found
        assert r.status == QPStatus.PRIMAL_INFEASIBLE
        assert np.all(np.isfinite(r.x))
        assert_allclose(r.x, [1.0], atol=1e-9)
    x, found = solve_small_qp_batch(*(v[None] for v in data.values()))
    assert not found[0]
    assert_allclose(x[0], [1.0], atol=1e-9)
    r = solve_with_qpsolvers(**data)
    assert not r.found and np.all(np.isfinite(r.x))


def test_infeasible_2d_keeps_satisfiable_rows() -> None:
    """CBF row u >= 4 is out of reach of |u| <= 1; the CLF row u - s <= 0 still holds."""
    data = {
        "P": np.diag([2.0, 20.0]),
        "q": np.array([-6.0, 0.0]),
        "C": np.array([[1.0, 0.0], [1.0, -1.0]]),
        "l": np.array([4.0, -np.inf]),
        "u": np.array([np.inf, 0.0]),
        "lb": np.array([-1.0, -np.inf]),
        "ub": np.array([1.0, np.inf]),
    }
    for solver in (DenseQP(2, 2), SmallQP(2, 2)):
        r = solver.solve(**data)
        assert not r.found and r.status == QPStatus.PRIMAL_INFEASIBLE
        assert_allclose(r.x, [1.0, 1.0], atol=1e-9)


def test_conflicting_rows_split_the_violation() -> None:
    """u >= 3 and u <= 1 with no box: both are violated by 1 at u = 2."""
    x, found = solve_small_qp_batch(
        np.array([[[1.0]]]),
        np.array([[0.0]]),
        np.array([[[1.0], [1.0]]]),
        np.array([[3.0, -np.inf]]),
        np.array([[np.inf, 1.0]]),
    )
    assert not found[0]
    assert_allclose(x[0], [2.0], atol=1e-9)


def test_batch_mixes_feasible_and_infeasible(rng: np.random.Generator) -> None:
    data = random_feasible(rng, 64, 2, 2)
    bad = np.zeros(64, dtype=bool)
    bad[::5] = True
    data["lb"][bad], data["ub"][bad] = -1.0, 1.0
    data["C"][bad] = np.array([[1.0, 0.0], [0.0, 1.0]])
    data["l"][bad] = np.array([5.0, -np.inf])
    data["u"][bad] = np.array([np.inf, 0.5])
    x, found = solve_small_qp_batch(**data)
    assert np.array_equal(found, ~bad)
    assert np.all(np.isfinite(x))
    assert_allclose(x[bad, 0], 1.0, atol=1e-9)
    assert np.all(x[bad, 1] <= 0.5 + 1e-9)
    x_good, _ = solve_small_qp_batch(**{k: v[~bad] for k, v in data.items()})
    assert_allclose(x[~bad], x_good, atol=1e-12)


def test_dense_recovers_after_infeasible_step() -> None:
    qp = DenseQP(1, 1)
    base = {
        "P": np.array([[2.0]]),
        "q": np.array([0.0]),
        "C": np.array([[1.0]]),
        "u": np.array([np.inf]),
        "lb": np.array([-1.0]),
        "ub": np.array([1.0]),
    }
    assert not qp.solve(**base, l=np.array([2.0])).found
    r = qp.solve(l=np.array([0.25]))
    assert r.found and r.status == QPStatus.SOLVED
    assert_allclose(r.x, [0.25], atol=1e-9)


# --- input errors ------------------------------------------------------------------------------


def test_bad_shapes_and_nan_raise_qperror() -> None:
    qp = DenseQP(2, 1)
    good = {
        "P": np.eye(2),
        "q": np.zeros(2),
        "C": np.ones((1, 2)),
        "l": np.zeros(1),
        "u": np.ones(1),
        "lb": -np.ones(2),
        "ub": np.ones(2),
    }
    with pytest.raises(QPError, match=r"C must have shape \(1, 2\)"):
        qp.solve(**{**good, "C": np.ones((2, 2))})
    with pytest.raises(QPError, match="q contains NaN"):
        qp.solve(**{**good, "q": np.array([0.0, np.nan])})
    with pytest.raises(QPError, match="l contains NaN"):
        SmallQP(2, 1).solve(**{**good, "l": np.array([np.nan])})
    with pytest.raises(QPError, match="positive definite"):
        SmallQP(2, 1).solve(**{**good, "P": np.diag([1.0, 0.0])})
    with pytest.raises(QPError, match="symmetric"):
        qp.solve(**{**good, "P": np.array([[1.0, 0.5], [0.0, 1.0]])})
    with pytest.raises(QPError, match="first solve needs"):
        DenseQP(1, 1).solve(q=np.zeros(1))
    with pytest.raises(QPError, match=r"q must have shape \(N, n\)"):
        solve_small_qp_batch(np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(QPError, match="unknown QP backend"):
        make_qp(1, 1, backend="cvxpy")  # type: ignore[arg-type]
    with pytest.raises(QPError, match="box=False"):
        DenseQP(1, 0, box=False).solve(P=np.eye(1), q=np.zeros(1), lb=np.zeros(1))


def test_unknown_keyword_is_a_type_error() -> None:
    with pytest.raises(TypeError):
        DenseQP(1, 1).solve(P=np.eye(1), q=np.zeros(1), C=np.ones((1, 1)), G=np.ones(1))  # type: ignore[call-arg]


def test_result_is_frozen() -> None:
    r = SmallQP(1, 0).solve(P=np.eye(1), q=np.array([-1.0]))
    assert isinstance(r, QPResult)
    assert_allclose(r.x, [1.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.found = False  # type: ignore[misc]


def test_public_api_is_documented() -> None:
    import shields.qp as qp_module

    for name in qp_module.__all__:
        obj = getattr(qp_module, name)
        if name != "QPBackend":  # a typing alias carries no docstring of its own
            assert obj.__doc__ and len(obj.__doc__.strip()) > 20, name
    for func in (solve_small_qp_batch, solve_with_qpsolvers):
        for arg in ("P", "q", "C", "lb"):
            assert f"    {arg}" in (func.__doc__ or ""), (func.__name__, arg)


# --- DenseQP against the exact solver: random, warm sequences, infeasible, recorded shields ----


def _exact(data: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The exact solver on a stacked batch (keys P, q, C, l, u, lb, ub)."""
    return solve_small_qp_batch(**data)


def _stack(seq: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {key: np.stack([step[key] for step in seq]) for key in seq[0]}


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("m", [1, 2, 3, 4])
@pytest.mark.parametrize("warm", [True, False])
def test_dense_matches_exact_on_random_problems(
    rng: np.random.Generator, n: int, m: int, warm: bool
) -> None:
    """One solver object, unrelated problems back to back: the active set changes every call."""
    N = 200
    data = random_feasible(rng, N, n, m)
    x_ex, found = _exact(data)
    assert found.all()
    qp = DenseQP(n, m, warm_start=warm, check=False)
    solver = qp.solver
    results = [qp.solve(**item(data, k)) for k in range(N)]
    assert qp.solver is solver and qp.n_solves == N
    assert all(r.found for r in results)
    status = np.array([r.status for r in results])
    assert set(status) <= {QPStatus.SOLVED, QPStatus.SOLVED_EXACT_FALLBACK}
    # proxsuite itself solves nearly all of them; the exact fallback is the exception.
    assert np.mean(status == QPStatus.SOLVED) >= 0.95
    x = np.array([r.x for r in results])
    assert_allclose(x, x_ex, atol=1e-7, rtol=0)
    assert_allclose([r.obj for r in results], objective(data["P"], data["q"], x_ex), atol=1e-7)
    for r in results:
        assert r.z is not None and r.z.shape == (m,)
        assert r.z_box is not None and r.z_box.shape == (n,)


def moving_sequence(n: int, m: int, steps: int, seed: int = 3) -> list[dict[str, np.ndarray]]:
    """A smoothly moving feasible QP whose active set changes several times.

    Rows l_i < c_i(t) x < u_i with l_i < 0 < u_i (x = 0 stays feasible) and rotating (n = 2)
    or sign-changing (n = 1) coefficients; the unconstrained minimiser circles at radius 2.
    """
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.5 * np.eye(n)
    C0 = rng.normal(size=(m, n))
    phase = rng.uniform(0.0, 2.0 * np.pi, m)
    lower_inf = rng.random(m) < 0.5
    seq = []
    for t in np.linspace(0.0, 4.0 * np.pi, steps):
        if n == 1:
            C = C0 * np.cos(t + phase)[:, None] + 0.05
            x_ref = np.array([2.0 * np.sin(t)])
        else:
            rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
            C = C0 @ rot
            x_ref = 2.0 * np.array([np.cos(0.7 * t), np.sin(1.3 * t)])
        l = -0.3 - 0.2 * (1.0 + np.sin(t + phase))
        l[lower_inf] = -np.inf
        u = 0.3 + 0.2 * (1.0 + np.cos(0.5 * t + phase))
        seq.append(
            {
                "P": P,
                "q": -P @ x_ref,
                "C": C,
                "l": l,
                "u": u,
                "lb": np.full(n, -1.0),
                "ub": np.r_[np.inf, np.full(n - 1, 0.8)] if n == 2 else np.full(n, 1.0),
            }
        )
    return seq


def _active_sets(data: dict[str, np.ndarray], x: np.ndarray, tol: float = 1e-7) -> set[bytes]:
    cx = np.einsum("nij,nj->ni", data["C"], x)
    act = np.concatenate(
        [
            np.abs(cx - data["u"]) < tol,
            np.abs(cx - data["l"]) < tol,
            np.abs(x - data["ub"]) < tol,
            np.abs(x - data["lb"]) < tol,
        ],
        axis=1,
    )
    return {row.tobytes() for row in act}


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_dense_warm_sequence_follows_active_set_changes(n: int, m: int) -> None:
    seq = moving_sequence(n, m, 300)
    data = _stack(seq)
    x_ex, found = _exact(data)
    assert found.all()
    assert len(_active_sets(data, x_ex)) >= 3  # the sequence does cross active-set changes

    warm, cold = DenseQP(n, m, check=False), DenseQP(n, m, check=False, warm_start=False)
    # The multi-input shield's calling pattern: the same arrays refilled in place every step.
    bufs = {key: np.empty_like(value) for key, value in seq[0].items()}
    refill = DenseQP(n, m, check=False)
    res_w, res_c, res_r = [], [], []
    for step in seq:
        res_w.append(warm.solve(**step))
        res_c.append(cold.solve(**step))
        for key, value in step.items():
            bufs[key][...] = value
        res_r.append(refill.solve(**bufs))
    for results in (res_w, res_c, res_r):
        assert all(r.found for r in results)
        assert_allclose(np.array([r.x for r in results]), x_ex, atol=1e-7, rtol=0)
    # In-place refills are seen exactly as fresh arrays are (bitwise the same solves).
    for a, b in zip(res_w, res_r, strict=True):
        assert np.array_equal(a.x, b.x) and a.iterations == b.iterations
    # Warm starting pays on a slowly moving problem.
    assert np.mean([r.iterations for r in res_w]) < np.mean([r.iterations for r in res_c])


def test_dense_fast_path_equals_checked_path(rng: np.random.Generator) -> None:
    """check=False skips validation only: every result is bitwise the checked one."""
    for n, m in ((1, 2), (2, 3)):
        data = random_feasible(rng, 100, n, m)
        seq = [item(data, k) for k in range(100)] + moving_sequence(n, m, 100)
        fast, checked = DenseQP(n, m, check=False), DenseQP(n, m, check=True)
        for step in seq:
            a, b = fast.solve(**step), checked.solve(**step)
            assert a.status == b.status and a.iterations == b.iterations
            assert np.array_equal(a.x, b.x) and a.obj == b.obj
            assert np.array_equal(a.z, b.z) and np.array_equal(a.z_box, b.z_box)


def infeasible_instances(rng: np.random.Generator, N: int, n: int, m: int) -> dict[str, np.ndarray]:
    """Random problems whose first row cannot be met anywhere in the box [-1, 1]^n."""
    data = random_feasible(rng, N, n, m)
    data["lb"][:] = -1.0
    data["ub"][:] = 1.0
    reach = np.abs(data["C"][:, 0, :]).sum(axis=1)  # max of |c_0 x| over the box
    gap = rng.uniform(0.05, 1.0, N)
    upper = rng.random(N) < 0.5
    data["l"][:, 0] = np.where(upper, -np.inf, reach + gap)
    data["u"][:, 0] = np.where(upper, -reach - gap, np.inf)
    return data


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_dense_infeasible_gives_least_violation_and_recovers(
    rng: np.random.Generator, n: int, m: int
) -> None:
    """Infeasible steps interleaved with feasible ones, on one warm-started solver."""
    N = 40
    bad = infeasible_instances(rng, N, n, m)
    good = random_feasible(rng, N, n, m)
    x_bad, f_bad = _exact(bad)
    x_good, f_good = _exact(good)
    assert not f_bad.any() and f_good.all()
    qp = DenseQP(n, m, check=False)
    for k in range(N):
        r = qp.solve(**item(bad, k))
        assert not r.found and r.status == QPStatus.PRIMAL_INFEASIBLE
        assert np.all(np.isfinite(r.x)) and np.isfinite(r.obj)
        assert_allclose(r.x, x_bad[k], atol=1e-9, rtol=0)  # the documented least-violation x
        assert np.all(r.x >= -1.0) and np.all(r.x <= 1.0)  # the box stays hard
        r = qp.solve(**item(good, k))
        assert r.found and r.status in (QPStatus.SOLVED, QPStatus.SOLVED_EXACT_FALLBACK)
        assert_allclose(r.x, x_good[k], atol=1e-7, rtol=0)


@pytest.mark.parametrize(
    ("env_id", "settings"),
    [
        ("esor_gym/ACC-v0", {}),
        ("esor_gym/ACC-v0", {"clf": True}),  # two variables (u, CLF slack), two rows
        ("esor_gym/Segway-v0", {"certify": "off"}),
    ],
)
def test_dense_matches_exact_on_recorded_shield_qps(env_id: str, settings: dict) -> None:
    import gymnasium as gym

    import esor_gym  # noqa: F401  (registers the environments)
    from shields import make_shield
    from shields.evaluation import rollout

    env = gym.make(env_id)
    rec = make_shield(env, "esor", record=True, **settings)
    policy_rng = np.random.default_rng(0)
    rollout(env, lambda o, i: policy_rng.uniform(-1, 1), rec, seed=0, max_steps=300)
    mats = [rec.record_matrices(r) for r in rec.records]
    x_ex, found = _exact(_stack(mats))
    n, m = mats[0]["q"].size, mats[0]["l"].size
    # The shields' call: every array passed, fresh, each step.
    qp = DenseQP(n, m, check=False)
    results = [qp.solve(**step) for step in mats]
    assert np.array_equal([r.found for r in results], found)
    assert np.mean([r.status == QPStatus.SOLVED for r in results]) >= 0.95 * found.mean()
    assert_allclose(np.array([r.x for r in results]), x_ex, atol=1e-7, rtol=0)
    # And end to end: the shield's proxsuite path gives the exact backend's input.
    prox = make_shield(env, "esor", qp_backend="proxsuite", **settings)
    u_max = float(env.unwrapped.u_max)  # type: ignore[attr-defined]
    u_exact = np.array([rec.solve_record(r)[0] for r in rec.records])
    u_prox = np.array([prox.solve_record(r)[0] for r in rec.records])
    assert_allclose(u_prox, u_exact, atol=1e-7 * u_max, rtol=0)


def test_dense_results_are_private_copies() -> None:
    qp = DenseQP(2, 1, check=False)
    base = {
        "P": np.diag([2.0, 4.0]),
        "C": np.array([[1.0, 1.0]]),
        "l": np.array([-np.inf]),
        "u": np.array([0.5]),
        "lb": np.array([-1.0, -1.0]),
        "ub": np.array([1.0, 1.0]),
    }
    r1 = qp.solve(q=np.array([-2.0, -4.0]), **base)  # unconstrained optimum (1, 1): row active
    x1 = r1.x.copy()
    r2 = qp.solve(q=np.array([2.0, 0.0]))
    assert np.array_equal(r1.x, x1)
    res = qp.solver.results
    for arr in (r2.x, r2.z, r2.z_box):
        assert arr is not None
        assert not np.shares_memory(arr, res.x) and not np.shares_memory(arr, res.z)
        assert not np.shares_memory(arr, r1.x)
    assert_allclose(r1.x, [0.0, 0.5], atol=1e-8)
    assert_allclose(r2.x, [-1.0, 0.0], atol=1e-8)
    # Built like any QPResult: equal to one made through the constructor, and frozen.
    same = QPResult(
        found=r2.found,
        x=r2.x,
        obj=r2.obj,
        iterations=r2.iterations,
        solve_time=r2.solve_time,
        status=r2.status,
        z=r2.z,
        z_box=r2.z_box,
    )
    assert same == r2
    assert all(getattr(same, f.name) is getattr(r2, f.name) for f in dataclasses.fields(r2))
    assert type(r2.iterations) is int and type(r2.obj) is float
    with pytest.raises(dataclasses.FrozenInstanceError):
        r2.x = x1  # type: ignore[misc]


def test_dense_fast_path_converts_loose_input_and_rejects_bad_shapes() -> None:
    data = {
        "P": np.array([[2.0, 0.0], [0.0, 2.0]]),
        "q": np.array([-1.0, -3.0]),
        "C": np.array([[1.0, 1.0]]),
        "l": np.array([-np.inf]),
        "u": np.array([1.0]),
        "lb": np.array([-1.0, -1.0]),
        "ub": np.array([1.0, 1.0]),
    }
    ref = DenseQP(2, 1).solve(**data)
    qp = DenseQP(2, 1, check=False)
    qp.solve(**data)
    loose = {
        "P": [[2, 0], [0, 2]],  # nested list of ints
        "q": np.array([-1.0, -3.0], dtype=np.float32),
        "C": np.array([1.0, 1.0]),  # flat for a (1, 2) matrix
        "l": -np.inf,  # scalar for a 1-vector
        "u": np.array([1]),  # integers
        "lb": np.array([-1.0, -1.0]).astype(">f8"),  # non-native byte order
        "ub": np.ones((2, 2))[:, 0],  # a strided view
    }
    r = qp.solve(**loose)
    assert r.found
    assert_allclose(r.x, ref.x, atol=1e-9, rtol=0)
    again = qp.solve(**data)  # nothing changed: the warm start is the solution
    assert again.iterations == 0 and np.array_equal(again.x, r.x)
    with pytest.raises(QPError, match=r"C must have shape \(1, 2\)"):
        qp.solve(q=np.array([3.0, 1.0]), C=np.ones((2, 2)))
    # The failed call changed nothing: the new q is still new to the solver.
    r = qp.solve(q=np.array([3.0, 1.0]))
    assert_allclose(r.x, DenseQP(2, 1).solve(**{**data, "q": np.array([3.0, 1.0])}).x, atol=1e-9)
    with pytest.raises(QPError, match="box=False"):
        DenseQP(2, 1, box=False, check=False).solve(P=np.eye(2), q=np.zeros(2), ub=np.ones(2))


def test_dense_without_box_and_with_more_variables(rng: np.random.Generator) -> None:
    """box=False (no z_box), and n = 3, where only proxsuite and qpsolvers apply."""
    data = random_feasible(rng, 60, 2, 3)
    data["lb"][:] = -np.inf
    data["ub"][:] = np.inf
    x_ex, found = _exact(data)
    assert found.all()  # random_feasible problems stay feasible without their box
    qp = DenseQP(2, 3, box=False, check=False)
    for k in range(60):
        d = {key: v for key, v in item(data, k).items() if key not in ("lb", "ub")}
        r = qp.solve(**d)
        assert r.found and r.z_box is None and r.z is not None
        assert_allclose(r.x, x_ex[k], atol=1e-7, rtol=0)

    # n = 3 has no exact fallback: proxsuite's rare max-iteration stops come back found=False.
    data3 = random_feasible(rng, 40, 3, 2)
    qp3 = DenseQP(3, 2, check=False)
    n_found = 0
    for k in range(40):
        d = item(data3, k)
        r = qp3.solve(**d)
        assert np.all(np.isfinite(r.x))
        assert_allclose(r.obj, objective(d["P"], d["q"], r.x), rtol=1e-12, atol=1e-12)
        ref = solve_with_qpsolvers(**d, **TIGHT)
        if r.found and ref.found:
            n_found += 1
            assert_allclose(r.x, ref.x, atol=1e-6, rtol=0)
    assert n_found >= 30


# --- the free-minimiser check of DenseQP ----------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3])
def test_dense_free_check_is_exact_and_proxsuite_takes_the_rest(n: int) -> None:
    """Diagonal P: where the box-clipped free minimiser meets the rows it is returned without
    proxsuite (0 iterations) and equals the exact optimum; elsewhere proxsuite solves. Both
    agree with the same solver run without the check."""
    rng = np.random.default_rng(7 + n)
    m, N = 2, 300
    d = rng.uniform(0.5, 3.0, n)
    P = np.diag(d)
    with_check, without = DenseQP(n, m, check=False), DenseQP(n, m, check=False, free_check=False)
    lb, ub = -np.ones(n), np.ones(n)
    free_steps = 0
    for k in range(N):
        q = rng.uniform(-4.0, 4.0, n)
        C = rng.normal(size=(m, n))
        l = np.array([rng.uniform(-2.0, 0.0), -np.inf])  # x = 0 stays feasible
        u = np.array([np.inf, rng.uniform(0.0, 2.0)])
        args = {"q": q, "C": C, "l": l, "u": u}
        if k == 0:
            args.update(P=P, lb=lb, ub=ub)
        a, b = with_check.solve(**args), without.solve(**args)
        x_free = np.clip(-q / d, lb, ub)
        r = C @ x_free
        free = bool(np.all(r >= l) and np.all(r <= u))
        free_steps += free and k > 0
        assert a.found and b.found
        if free and k > 0:
            assert a.iterations == 0 and np.array_equal(a.x, x_free)
            # the multipliers: rows inactive, the box's from stationarity P x + q + z_box = 0
            assert np.array_equal(a.z, np.zeros(m))
            assert_allclose(P @ a.x + q + a.z_box, 0.0, atol=1e-14)
            assert a.obj == pytest.approx(0.5 * a.x @ P @ a.x + q @ a.x, abs=1e-12)
        else:
            assert a.iterations > 0 or k == 0
        assert_allclose(a.x, b.x, atol=1e-7, rtol=0)
    assert with_check.n_free == free_steps and 0.2 * N < free_steps < 0.8 * N


def test_dense_free_check_hands_held_back_data_to_proxsuite() -> None:
    """Data given on free steps (a new C, new bounds) reaches proxsuite on the next step that
    needs it, also when that step passes None for it."""
    P = np.eye(2)
    qp, exact = DenseQP(2, 1, check=False), SmallQP(2, 1)
    C1, C2 = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    inf = np.array([np.inf])
    # 1: row x0 >= 0.5 active (proxsuite); 2: a new row x1 >= -5 and a free reference
    qp.solve(P=P, q=np.array([0.0, 0.0]), C=C1, l=np.array([0.5]), u=inf)
    step2 = qp.solve(q=np.array([-0.2, 0.1]), C=C2, l=np.array([-5.0]))
    assert step2.iterations == 0 and qp.n_free == 1
    # 3: C and l passed as None keep C2, -5 -> the row x1 >= -5 binds at x1 = -5
    step3 = qp.solve(q=np.array([0.0, 8.0]))
    box = np.full(2, np.inf)
    ref = exact.solve(P=P, q=np.array([0.0, 8.0]), C=C2, l=np.array([-5.0]), u=inf, lb=-box, ub=box)
    assert step3.iterations > 0
    assert_allclose(step3.x, ref.x, atol=1e-8)
    assert_allclose(step3.x, [0.0, -5.0], atol=1e-8)


def test_dense_free_check_needs_a_diagonal_positive_p() -> None:
    qp = DenseQP(2, 1, check=False)
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    C, l, u = np.array([[1.0, 1.0]]), np.array([-10.0]), np.array([10.0])
    for k in range(5):
        q = np.array([0.1 * k, -0.2])  # the free minimiser is feasible every step
        res = qp.solve(P=P, q=q, C=C, l=l, u=u) if k == 0 else qp.solve(q=q)
        assert_allclose(res.x, np.linalg.solve(P, -q), atol=1e-8)
    assert qp.n_free == 0


def test_dense_free_check_follows_p_given_back_and_declines_bad_data() -> None:
    """A P given back after a free step (equal to what proxsuite holds) is the P the next free
    check uses; NaN rows and an empty box are never answered as free; the validated path
    refuses bounds that cannot be met."""
    P1 = np.array([[2.0, 0.5], [0.5, 1.0]])
    C, l, u = np.array([[1.0, 1.0]]), np.array([-100.0]), np.array([100.0])
    q = np.array([1.0, -2.0])
    qp = DenseQP(2, 1, check=False)
    qp.solve(P=P1, q=q, C=C, l=l, u=u)
    assert qp.solve(P=np.eye(2), q=q).iterations == 0  # free, with P = I
    assert_allclose(qp.solve(P=P1, q=q).x, np.linalg.solve(P1, -q), atol=1e-8)
    assert qp.solve(P=np.diag([4.0, 1.0]), q=q).x == pytest.approx([-0.25, 2.0])
    assert qp.solve(P=P1, q=q).x == pytest.approx(np.linalg.solve(P1, -q), abs=1e-8)
    one = {"P": 2.0 * np.eye(1), "C": np.ones((1, 1)), "l": np.array([-5.0]), "u": np.array([5.0])}
    box = {"lb": -np.ones(1), "ub": np.ones(1)}
    qp = DenseQP(1, 1, check=False)
    qp.solve(q=np.zeros(1), **one, **box)
    bad = qp.solve(q=np.array([-1.0]), C=np.array([[np.nan]]))
    assert qp.n_free == 0 and not bad.found  # proxsuite, and the shield's backup, decide
    checked = DenseQP(1, 1)
    with pytest.raises(QPError, match="lb > ub"):
        checked.solve(q=np.zeros(1), **one, lb=np.ones(1), ub=np.zeros(1))
    with pytest.raises(QPError, match="l > u"):
        checked.solve(q=np.zeros(1), **{**one, "l": np.array([6.0])}, **box)
