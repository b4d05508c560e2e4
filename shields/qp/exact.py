"""Exact active-set solver for the shield's tiny QPs (n <= 2), vectorised over a batch.

With P positive definite the optimum is unique and is the solution of the equality-constrained
problem on *some* set of at most n linearly independent active constraints (drop dependent
ones: the multipliers of the rest still certify optimality). Enumerating every such set, keeping
the primal-feasible candidates and taking the one with the lowest objective therefore gives the
optimum exactly, up to rounding. With 2m + 2n one-sided constraints (m <= 3, n <= 2) there are
at most 1 + 10 + 45 = 56 candidates, each a 1x1 or 2x2 linear solve written out in closed form,
so the whole batch is a few dozen numpy operations with no Python loop over the batch.

Infeasible entries get the *least-violation point*. The box is kept hard (in a shield it is
the actuator limit: a backup input that breaks it is useless; an empty box, lb > ub, is first
collapsed to its midpoint) and row violations are measured as distances in x-space,
v_i(x) = max(c_i x - u_i, l_i - c_i x) / ||c_i||. Then:

1. each row is relaxed by the violation it cannot avoid even alone,
   r_i = max(0, min over the box of v_i(x)) (closed form);
2. if the relaxed rows still conflict with one another, all rows are relaxed further by the
   common t* = min over the box of max_i v_i(x) of the step-1 problem (a small LP in (x, t),
   solved by enumerating its vertices);
3. x is the QP minimiser over the box subject to the relaxed rows.

In the shield's typical failure, a CBF row that the input bounds cannot meet, this is the input
bound closest to the CBF half-space, with the other rows (a CLF with its slack) still satisfied.
"""

from __future__ import annotations

import time
from itertools import combinations

import numpy as np

from ._common import (
    FloatArray,
    QPInputError,
    QPResult,
    QPStatus,
    as_float_array,
    check_problem,
)

__all__ = ["SmallQP", "solve_small_qp_batch"]

#: Primal feasibility tolerance of a candidate, relative to max(1, |bound|).
FEAS_TOL = 1e-9
#: Multiplier sign tolerance, relative to max(1, max |multiplier|).
DUAL_TOL = 1e-9
#: Relative determinant below which a candidate's active rows count as linearly dependent.
SINGULAR_TOL = 1e-12
#: Stand-in for infinite box bounds in the least-violation LP, so its polyhedron has vertices.
_BIG = 1e8

_COMBOS: dict[tuple[int, int], list[np.ndarray]] = {}


def _combos(n_cons: int, max_k: int) -> list[np.ndarray]:
    """Index arrays (S_k, k) of all k-subsets of n_cons constraints, k = 0..max_k (cached)."""
    key = (n_cons, max_k)
    if key not in _COMBOS:
        sets = [list(combinations(range(n_cons), k)) for k in range(max_k + 1)]
        _COMBOS[key] = [np.array(s, dtype=np.intp).reshape(len(s), k) for k, s in enumerate(sets)]
    return _COMBOS[key]


def _inv_small(M: FloatArray) -> tuple[FloatArray, np.ndarray]:
    """Closed-form inverse of a batch of 1x1 or 2x2 matrices and a 'nonsingular' mask.

    Singular entries get an identity inverse (and mask False) so no warning is raised.
    """
    k = M.shape[-1]
    if k == 1:
        d = M[..., 0, 0]
        # Only an all-zero row gives a singular 1x1 block; the threshold just avoids overflow.
        ok = np.abs(d) > 1e-200
        safe = np.where(ok, d, 1.0)
        return (1.0 / safe)[..., None, None], ok
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    scale = np.abs(a * d) + np.abs(b * c)
    ok = np.abs(det) > SINGULAR_TOL * np.where(scale > 0.0, scale, 1.0)
    inv_det = 1.0 / np.where(ok, det, 1.0)
    inv = np.empty_like(M)
    inv[..., 0, 0] = np.where(ok, d * inv_det, 1.0)
    inv[..., 0, 1] = np.where(ok, -b * inv_det, 0.0)
    inv[..., 1, 0] = np.where(ok, -c * inv_det, 0.0)
    inv[..., 1, 1] = np.where(ok, a * inv_det, 1.0)
    return inv, ok


def _one_sided(
    C: FloatArray, l: FloatArray, u: FloatArray, lb: FloatArray, ub: FloatArray
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Stack all constraints as G x <= h: rows [C; -C; I; -I], h = [u; -l; ub; -lb].

    Returns G (N, K, n), h (N, K) with infinite entries replaced by 0, and the finite mask.
    """
    N, _, n = C.shape
    eye = np.broadcast_to(np.eye(n), (N, n, n))
    G = np.concatenate([C, -C, eye, -eye], axis=1)
    h = np.concatenate([u, -l, ub, -lb], axis=1)
    finite = np.isfinite(h)
    return G, np.where(finite, h, 0.0), finite


def _enumerate_qp(
    P: FloatArray,
    q: FloatArray,
    G: FloatArray,
    h: FloatArray,
    finite: np.ndarray,
) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Core enumeration for min 1/2 x'Px + q'x s.t. G x <= h (finite rows only).

    Returns x (N, n), multipliers lam (N, K) >= 0 of the one-sided rows, and found (N,).
    """
    N, K, n = G.shape
    Pinv, _ = _inv_small(P)  # P is positive definite: always invertible
    x0 = -np.einsum("nij,nj->ni", Pinv, q)
    # W = G P^-1 G^T and G x0 serve every candidate's Schur complement system.
    GPinv = np.einsum("nkj,nji->nki", G, Pinv)
    W = np.einsum("nki,nli->nkl", GPinv, G)
    Gx0 = np.einsum("nki,ni->nk", G, x0)

    xs = [x0[:, None, :]]
    lams = [np.zeros((N, 1, K))]
    valid = [np.ones((N, 1), dtype=bool)]
    for k, idx in enumerate(_combos(K, n)):
        if k == 0 or idx.shape[0] == 0:
            continue
        S = idx.shape[0]
        # Active block of W and right-hand side: W_SS lam_S = G_S x0 - h_S.
        W_SS = W[:, idx[:, :, None], idx[:, None, :]]  # (N, S, k, k)
        rhs = Gx0[:, idx] - h[:, idx]  # (N, S, k)
        W_inv, ok = _inv_small(W_SS)
        lam_S = np.einsum("nsij,nsj->nsi", W_inv, rhs)
        ok &= np.all(finite[:, idx], axis=-1)
        lam_S = np.where(ok[..., None], lam_S, 0.0)
        # x = x0 - P^-1 G_S^T lam_S
        x = x0[:, None, :] - np.einsum("nski,nsk->nsi", GPinv[:, idx, :], lam_S)
        lam = np.zeros((N, S, K))
        lam[:, np.arange(S)[:, None], idx] = lam_S
        xs.append(x)
        lams.append(lam)
        valid.append(ok)
    X = np.concatenate(xs, axis=1)  # (N, S_all, n)
    LAM = np.concatenate(lams, axis=1)  # (N, S_all, K)
    VALID = np.concatenate(valid, axis=1)  # (N, S_all)

    resid = np.einsum("nki,nsi->nsk", G, X) - h[:, None, :]
    tol = FEAS_TOL * np.maximum(1.0, np.abs(h))[:, None, :]
    primal = VALID & np.all((resid <= tol) | ~finite[:, None, :], axis=-1)
    lam_scale = np.maximum(1.0, np.max(np.abs(LAM), axis=-1))
    dual = np.all(LAM >= -DUAL_TOL * lam_scale[..., None], axis=-1)
    obj = 0.5 * np.einsum("nsi,nij,nsj->ns", X, P, X) + np.einsum("nsi,ni->ns", X, q)
    # Prefer a point that satisfies all KKT conditions (its multipliers are the right ones);
    # fall back to the best primal-feasible candidate if rounding spoils the sign test.
    kkt = primal & dual
    best_kkt = np.argmin(np.where(kkt, obj, np.inf), axis=1)
    best_primal = np.argmin(np.where(primal, obj, np.inf), axis=1)
    best = np.where(np.any(kkt, axis=1), best_kkt, best_primal)
    found = np.any(primal, axis=1)
    rows = np.arange(N)
    return X[rows, best], LAM[rows, best], found


def _min_max_violation(
    C: FloatArray, l: FloatArray, u: FloatArray, lb: FloatArray, ub: FloatArray, w: FloatArray
) -> FloatArray:
    """t* = min over the box of the largest normalised row violation (LP vertex enumeration)."""
    N, m, n = C.shape
    Cn = C / w[..., None]
    lb_b = np.where(np.isfinite(lb), lb, -_BIG)
    ub_b = np.where(np.isfinite(ub), ub, _BIG)
    # Constraints on y = (x, t) as A y <= b.
    ones = np.ones((N, m, 1))
    eye = np.broadcast_to(np.eye(n), (N, n, n))
    zeros = np.zeros((N, n, 1))
    A = np.concatenate(
        [
            np.concatenate([Cn, -ones], axis=2),
            np.concatenate([-Cn, -ones], axis=2),
            np.concatenate([eye, zeros], axis=2),
            np.concatenate([-eye, zeros], axis=2),
        ],
        axis=1,
    )
    b = np.concatenate([u / w, -l / w, ub_b, -lb_b], axis=1)
    finite = np.isfinite(b)
    b0 = np.where(finite, b, 0.0)
    K = A.shape[1]
    idx = np.array(list(combinations(range(K), n + 1)), dtype=np.intp)
    A_S = A[:, idx, :]  # (N, S, n+1, n+1)
    b_S = b0[:, idx]
    det = np.linalg.det(A_S)
    scale = np.prod(np.linalg.norm(A_S, axis=-1), axis=-1)
    ok = (np.abs(det) > SINGULAR_TOL * scale) & np.all(finite[:, idx], axis=-1)
    A_safe = np.where(ok[..., None, None], A_S, np.eye(n + 1))
    y = np.linalg.solve(A_safe, np.where(ok[..., None], b_S, 0.0)[..., None])[..., 0]
    resid = np.einsum("nki,nsi->nsk", A, y) - b0[:, None, :]
    tol = FEAS_TOL * np.maximum(1.0, np.abs(b0))[:, None, :]
    feas = ok & np.all((resid <= tol) | ~finite[:, None, :], axis=-1)
    t = np.where(feas, y[..., n], np.inf)
    t_star = np.min(t, axis=1)
    # Unreachable for a pointed polyhedron; keep the result finite regardless.
    return np.where(np.isfinite(t_star), t_star, 0.0)


def _box_extremes(C: FloatArray, lb: FloatArray, ub: FloatArray) -> tuple[FloatArray, FloatArray]:
    """min and max of each c_i x over the box, shape (N, m); +-inf when unbounded."""
    pos = C > 0.0
    neg = C < 0.0
    lbx = lb[:, None, :]
    ubx = ub[:, None, :]
    # Zero coefficients contribute nothing (and must not meet an infinite bound: 0 * inf).
    lo = np.where(pos, C * np.where(pos, lbx, 0.0), 0.0) + np.where(
        neg, C * np.where(neg, ubx, 0.0), 0.0
    )
    hi = np.where(pos, C * np.where(pos, ubx, 0.0), 0.0) + np.where(
        neg, C * np.where(neg, lbx, 0.0), 0.0
    )
    return lo.sum(axis=-1), hi.sum(axis=-1)


def _least_violation(
    P: FloatArray,
    q: FloatArray,
    C: FloatArray,
    l: FloatArray,
    u: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
) -> FloatArray:
    """Least-violation points of infeasible problems (definition in the module docstring)."""
    empty_box = lb > ub
    if np.any(empty_box):
        mid = 0.5 * (np.where(empty_box, lb, 0.0) + np.where(empty_box, ub, 0.0))
        lb = np.where(empty_box, mid, lb)
        ub = np.where(empty_box, mid, ub)
    norms = np.linalg.norm(C, axis=-1)
    w = np.where(norms > 0.0, norms, 1.0)
    # Step 1: the violation each row has at its best point in the box.
    cmin, cmax = _box_extremes(C, lb, ub)
    # (comparisons with +-inf are fine; the differences below are only taken where finite)
    over = np.where(np.isfinite(u) & (cmin > u), cmin - np.where(np.isfinite(u), u, 0.0), 0.0)
    under = np.where(np.isfinite(l) & (cmax < l), np.where(np.isfinite(l), l, 0.0) - cmax, 0.0)
    relax = (over + under) * (1.0 + 1e-12)
    l1 = l - relax
    u1 = u + relax
    G, h, finite = _one_sided(C, l1, u1, lb, ub)
    x, _, found = _enumerate_qp(P, q, G, h, finite)
    still = ~found
    if np.any(still) and C.shape[1] > 0:
        # Step 2: the rows conflict among themselves; relax all by the min-max violation.
        t_star = _min_max_violation(C[still], l1[still], u1[still], lb[still], ub[still], w[still])
        extra = (np.maximum(t_star, 0.0) * (1.0 + 1e-12))[:, None] * w[still]
        G2, h2, finite2 = _one_sided(
            C[still], l1[still] - extra, u1[still] + extra, lb[still], ub[still]
        )
        x2, _, found2 = _enumerate_qp(P[still], q[still], G2, h2, finite2)
        x[still] = x2
        found[still] = found2
    # Last resort, never expected: the box-clipped unconstrained minimiser.
    Pinv, _ = _inv_small(P)
    x_clip = np.clip(-np.einsum("nij,nj->ni", Pinv, q), lb, ub)
    # The box is hard: remove the enumeration's tolerance-sized excursions beyond it.
    return np.clip(np.where(found[:, None], x, x_clip), lb, ub)


def _solve_batch(
    P: FloatArray,
    q: FloatArray,
    C: FloatArray,
    l: FloatArray,
    u: FloatArray,
    lb: FloatArray,
    ub: FloatArray,
) -> tuple[FloatArray, np.ndarray, FloatArray]:
    """Unchecked batch solve: x (N, n), found (N,), one-sided multipliers (N, 2m + 2n).

    A problem with data no point can be shown to meet (a nan anywhere in the rows or the box,
    a non-finite coefficient, a lower bound of +inf or an upper bound of -inf: only -inf below
    and +inf above mean "no bound") is infeasible, with ``x`` the box-clipped unconstrained
    minimiser; the enumeration would drop such rows as absent.
    """
    G, h, finite = _one_sided(C, l, u, lb, ub)
    x, lam, found = _enumerate_qp(P, q, G, h, finite)
    binds = (l > -np.inf) | (u < np.inf) | np.isnan(l) | np.isnan(u)  # rows with a bound
    broken = (
        (~np.isfinite(C).all(axis=2) & binds).any(axis=1)
        | (np.isnan(l) | (l == np.inf) | np.isnan(u) | (u == -np.inf)).any(axis=1)
        | (np.isnan(lb) | (lb == np.inf) | np.isnan(ub) | (ub == -np.inf)).any(axis=1)
    )
    if broken.any():
        found &= ~broken
    if not np.all(found):
        bad = ~found & ~broken
        if bad.any():
            x[bad] = _least_violation(P[bad], q[bad], C[bad], l[bad], u[bad], lb[bad], ub[bad])
        if broken.any():
            Pinv, _ = _inv_small(P[broken])
            free = -np.einsum("nij,nj->ni", Pinv, q[broken])
            with np.errstate(invalid="ignore"):
                x[broken] = np.clip(free, lb[broken], ub[broken])
        lam[~found] = 0.0
    return x, found, lam


def _batch_inputs(
    P: object,
    q: object,
    C: object | None,
    l: object | None,
    u: object | None,
    lb: object | None,
    ub: object | None,
) -> tuple[FloatArray, ...]:
    """Shape-check and default the batch data; returns P, q, C, l, u, lb, ub as arrays."""
    q_arr = np.asarray(q, dtype=np.float64)
    if q_arr.ndim != 2 or q_arr.shape[1] not in (1, 2):
        raise QPInputError(f"q must have shape (N, n) with n = 1 or 2, got {q_arr.shape}")
    N, n = q_arr.shape
    P_arr = as_float_array("P", P, (N, n, n))
    if C is None:
        C_arr = np.zeros((N, 0, n))
    else:
        C_arr = np.asarray(C, dtype=np.float64)
        if C_arr.ndim != 3 or C_arr.shape[0] != N or C_arr.shape[2] != n:
            raise QPInputError(f"C must have shape (N, m, n) = ({N}, m, {n}), got {C_arr.shape}")
    m = C_arr.shape[1]
    l_arr = np.full((N, m), -np.inf) if l is None else as_float_array("l", l, (N, m))
    u_arr = np.full((N, m), np.inf) if u is None else as_float_array("u", u, (N, m))
    lb_arr = np.full((N, n), -np.inf) if lb is None else as_float_array("lb", lb, (N, n))
    ub_arr = np.full((N, n), np.inf) if ub is None else as_float_array("ub", ub, (N, n))
    return P_arr, q_arr, C_arr, l_arr, u_arr, lb_arr, ub_arr


def solve_small_qp_batch(
    P: FloatArray,
    q: FloatArray,
    C: FloatArray | None = None,
    l: FloatArray | None = None,
    u: FloatArray | None = None,
    lb: FloatArray | None = None,
    ub: FloatArray | None = None,
    *,
    check: bool = True,
) -> tuple[FloatArray, np.ndarray]:
    """Solve N independent QPs with n <= 2 variables exactly by active-set enumeration.

    Problem k: min 1/2 x'P_k x + q_k'x s.t. l_k <= C_k x <= u_k, lb_k <= x <= ub_k.

    Args:
        P: Cost matrices, shape (N, n, n), symmetric positive definite.
        q: Linear costs, shape (N, n); fixes N and n (n must be 1 or 2).
        C: Row matrices, shape (N, m, n); None for no general rows.
        l, u: Row bounds, shape (N, m); +-inf for a missing side, None for all missing.
        lb, ub: Box bounds, shape (N, n); +-inf or None for a missing side.
        check: Validate finiteness, bound signs and positive definiteness (cheap, but
            skippable when the caller builds the data itself).

    Returns:
        x: Solutions, shape (N, n), always finite. For an infeasible entry, the least-violation
            point defined in the module docstring.
        found: Boolean mask, shape (N,), False for infeasible entries.

    Raises:
        QPInputError: Wrong shapes, NaN data, or (with ``check``) P not positive definite.
    """
    data = _batch_inputs(P, q, C, l, u, lb, ub)
    if check:
        check_problem(*data, require_pd=True)
    x, found, _ = _solve_batch(*data)
    return x, found


class SmallQP:
    """Single-problem front end of the exact solver with the :class:`DenseQP` interface.

    Data passed to :meth:`solve` is kept between calls, so a shield passes only what changes
    each step (typically q, C and l), exactly as with :class:`~shields.qp.DenseQP`.

    Args:
        n: Number of variables (1 or 2).
        m: Number of general rows.
        box: Whether box bounds are used (without it lb/ub must not be passed).
        check: Validate the data on every call; when False only the first call is checked.
    """

    def __init__(self, n: int, m: int, *, box: bool = True, check: bool = True) -> None:
        if n not in (1, 2):
            raise QPInputError(f"the exact solver handles n = 1 or 2 variables, got n = {n}")
        if m < 0:
            raise QPInputError(f"m must be >= 0, got {m}")
        self.n, self.m, self.box, self.check = n, m, box, check
        # Batch-of-one buffers, updated in place so the solve path allocates no problem data.
        self._P = np.full((1, n, n), np.nan)
        self._q = np.full((1, n), np.nan)
        self._C = np.full((1, m, n), np.nan)
        self._l = np.full((1, m), -np.inf)
        self._u = np.full((1, m), np.inf)
        self._lb = np.full((1, n), -np.inf)
        self._ub = np.full((1, n), np.inf)
        self._initialised = False

    def solve(
        self,
        *,
        P: FloatArray | None = None,
        q: FloatArray | None = None,
        C: FloatArray | None = None,
        l: FloatArray | None = None,
        u: FloatArray | None = None,
        lb: FloatArray | None = None,
        ub: FloatArray | None = None,
    ) -> QPResult:
        """Solve with the given data; None keeps the value from the previous call.

        The first call needs P, q and (if m > 0) C; bounds default to +-inf.
        """
        t0 = time.perf_counter()
        first = not self._initialised
        n, m = self.n, self.m
        if first and (P is None or q is None or (m > 0 and C is None)):
            raise QPInputError("the first solve needs P, q and C (when m > 0)")
        if not self.box and (lb is not None or ub is not None):
            raise QPInputError("lb/ub given to a SmallQP built with box=False")
        validate = self.check or first
        for name, value, buf, shape in (
            ("P", P, self._P, (n, n)),
            ("q", q, self._q, (n,)),
            ("C", C, self._C, (m, n)),
            ("l", l, self._l, (m,)),
            ("u", u, self._u, (m,)),
            ("lb", lb, self._lb, (n,)),
            ("ub", ub, self._ub, (n,)),
        ):
            if value is not None:
                buf[0] = as_float_array(name, value, shape) if validate else value
        if validate:
            check_problem(
                self._P, self._q, self._C, self._l, self._u, self._lb, self._ub, require_pd=True
            )
        self._initialised = True
        x, found, lam = _solve_batch(
            self._P, self._q, self._C, self._l, self._u, self._lb, self._ub
        )
        x0 = x[0]
        lam0 = lam[0]
        obj = float(0.5 * x0 @ self._P[0] @ x0 + self._q[0] @ x0)
        ok = bool(found[0])
        return QPResult(
            found=ok,
            x=x0,
            obj=obj,
            iterations=0,
            solve_time=time.perf_counter() - t0,
            status=QPStatus.SOLVED if ok else QPStatus.PRIMAL_INFEASIBLE,
            z=(lam0[:m] - lam0[m : 2 * m]) if ok else None,
            z_box=(lam0[2 * m : 2 * m + n] - lam0[2 * m + n :]) if ok else None,
        )
