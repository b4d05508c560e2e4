"""The public model contract: a control-affine plant, its outputs, bounds and barriers.

A user describes a system once::

    x' = f(x) + g(x) u + E d,     y = c(x),     u_low <= u <= u_high,     h_j(x) >= 0,

and everything a shield needs is derived from that description by symbolic differentiation
(SymPy, at construction; the derived expressions are compiled to plain Python/NumPy code, so the
per-step cost stays in microseconds): the chain form of every output (its relative degree, the
known part ``L_g L_f^(r-1) y`` of its input gain, the disturbance row), the map from the chain
coordinates back to the state, and each barrier's high-order CBF chain (Xiao & Belta 2019)

    psi_0 = h,   psi_k = L_f psi_(k-1) + alpha_k psi_(k-1),   k = 1 .. r_h - 1,

with the last row ``Psi(x, u, d) = L_f psi + L_g psi u + L_E psi d + alpha_r psi`` that the
shield keeps non-negative. The functions ``f``, ``g``, ``c`` and ``h`` receive a sequence of SymPy
symbols and return expressions; write them with ordinary arithmetic and ``sympy`` functions
(``sympy.sin``, ``sympy.sqrt``, ...). Nothing here knows a plant by name, and nothing imports
:mod:`shields`: the environment (the truth) and the shield (the nominal model) read the same
object.

Structure the first version refuses, with a :class:`ModelError` that names the condition:
outputs whose chain coordinates are not linear in the state (the ESO estimate is mapped back to
``x`` by a constant matrix), a sum of relative degrees other than the number of states, a
disturbance row that depends on the state, a disturbance that enters below an output's last
chain level, and a barrier level that sees the input or the disturbance before its last one.
State-dependent drifts ``L_f^r y`` and input gains ``L_g L_f^(r-1) y`` are accepted, and so is a
chain declared shorter than its output's relative degree (``relative_degrees``), whose top is then
driven by drift alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import sympy as sp
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Barrier",
    "BarrierChain",
    "ControlAffineModel",
    "Disturbance",
    "ModelError",
    "OutputChain",
]


class ModelError(ValueError):
    """The model description is inconsistent or has a structure the library cannot handle."""


@dataclass(frozen=True)
class Disturbance:
    """One disturbance channel ``d_k``, added to the derivative of state ``state``.

    Attributes:
        name: label.
        state: index of the state whose derivative it enters (a column of ``E`` is a unit
            vector).
        magnitude: ``|d_k| <= magnitude``.
        rate: ``|d_k'| <= rate`` (Assumption 2's Lipschitz constant in time).
        low, high: declared range (default ``[-magnitude, magnitude]``); the ESO starts at its
            middle.
    """

    name: str
    state: int
    magnitude: float
    rate: float
    low: float | None = None
    high: float | None = None

    @classmethod
    def from_bound(cls, name: str, state: int, bound: Any) -> Disturbance:
        """The channel of a declared :class:`esor_gym.Bound` (magnitude, rate, range)."""
        return cls(name, state, bound.magnitude, bound.rate, bound.low, bound.high)

    @property
    def range(self) -> tuple[float, float]:
        lo = -self.magnitude if self.low is None else float(self.low)
        hi = self.magnitude if self.high is None else float(self.high)
        return lo, hi


@dataclass(frozen=True)
class Barrier:
    """A barrier ``h(x) >= 0`` and the rates of its high-order CBF chain.

    Attributes:
        name: label.
        h: ``h(x) -> sympy expression``.
        alphas: linear class-K rates ``alpha_1 .. alpha_r`` [1/s], one per relative-degree
            level (``alpha_r`` multiplies the last level in the QP row). Empty: 1 /s each.
    """

    name: str
    h: Callable[[Sequence[sp.Symbol]], Any]
    alphas: tuple[float, ...] = ()


@dataclass(frozen=True)
class OutputChain:
    """One measured output in chain form ``z_1 = y, ..., z_r = L_f^(r-1) y``.

    ``z_r' = b(x) + a(x) u + R d``: ``coords`` are the expressions of ``z_1 .. z_r``; ``b`` the
    drift ``L_f^r y``; ``a`` the input gain row ``L_g L_f^(r-1) y`` (expressions, length m); ``R``
    the disturbance row (constants, length p). The chain ends where the input or a disturbance
    first enters: ``a`` is identically zero for an unactuated channel, one a disturbance drives
    before the input reaches it (the ACC's gap, driven by the lead speed, whose ESO then
    estimates that disturbance).
    """

    name: str
    index: int
    r: int
    coords: tuple[sp.Expr, ...]
    b: sp.Expr
    a: tuple[sp.Expr, ...]
    R: tuple[float, ...]


@dataclass(frozen=True)
class BarrierChain:
    """A barrier's HOCBF chain and its QP row ``Psi = a(x) + b(x) u + e(x) d``.

    Attributes:
        name, r: the barrier and its relative degree.
        alphas: the rates used (length r).
        psi: ``psi_0 = h, ..., psi_(r-1)`` (expressions).
        a: ``L_f psi_(r-1) + alpha_r psi_(r-1)``.
        b: ``L_g psi_(r-1)`` (length m).
        e: ``L_E psi_(r-1)`` (length p).
        written: the same chain derived from ``h`` as written, without expanding (None where
            that is the expanded form). Its expressions equal the others; their interval
            enclosures are often tighter (a term ``(v - w)^2`` stays one square of one
            difference), and the shield's bounds and certificate intersect both.
    """

    name: str
    r: int
    alphas: tuple[float, ...]
    psi: tuple[sp.Expr, ...]
    a: sp.Expr
    b: tuple[sp.Expr, ...]
    e: tuple[sp.Expr, ...]
    written: BarrierChain | None = None

    def forms(self) -> tuple[BarrierChain, ...]:
        """The chain's equivalent forms: itself, then the written one where it differs."""
        return (self,) if self.written is None else (self, self.written)


def _finite_vector(name: str, value: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} must be {n} finite numbers, got {value!r}")
    return arr


def _symbolic(what: str, fn: Callable[[Sequence[sp.Symbol]], Any], x: Sequence[sp.Symbol]) -> Any:
    """``fn(x)`` on the state's SymPy symbols, with a failure turned into a :class:`ModelError`
    that says how to write it (numpy's and math's functions do not take symbols)."""
    try:
        return fn(x)
    except (TypeError, ValueError, AttributeError) as exc:
        raise ModelError(
            f"{what} failed on the state's SymPy symbols ({type(exc).__name__}: {exc}); write "
            "it with ordinary arithmetic and sympy functions (sympy.sin, sympy.sqrt, ...; "
            "not numpy.sin or math.sin), with no branches on the state's value (if, max, "
            "np.maximum): the shield differentiates it"
        ) from None


def _expressions(what: str, values: Any) -> list[sp.Expr]:
    """``values`` as a list of SymPy expressions, or a :class:`ModelError` naming ``what``."""
    try:
        return [sp.sympify(v) for v in values]
    except (TypeError, sp.SympifyError) as exc:
        raise ModelError(
            f"{what} must be a sequence of expressions, got {values!r}: {exc}"
        ) from None


def _is_zero(expr: sp.Expr) -> bool:
    return sp.simplify(expr) == 0


def _constant(name: str, expr: sp.Expr, x: Sequence[sp.Symbol]) -> float:
    expr = sp.simplify(expr)
    if expr.free_symbols & set(x):
        raise ModelError(f"{name} = {expr} depends on the state; it must be a constant")
    if expr.free_symbols:
        raise ModelError(
            f"{name} = {expr} has unknown symbols {sorted(map(str, expr.free_symbols))}"
        )
    return float(expr)


class ControlAffineModel:
    """A control-affine plant ``x' = f(x) + g(x) u + E d`` with outputs, bounds and barriers.

    Args:
        name: label (used in messages and certificates).
        states, inputs: names of the states (n) and inputs (m >= 1).
        f: ``f(x) -> n expressions``.
        g: ``g(x) -> n x m expressions`` (a list of n rows).
        outputs: ``c(x) -> expressions`` of the measured outputs.
        output_names: labels of the outputs (default ``y0, y1, ...``).
        relative_degrees: the relative degree of each output (checked); ``None`` derives
            them. A declared degree below the derived one truncates that output's chain: its
            ESO then estimates the drift ``L_f^r y`` at the declared level as its total
            disturbance (no input gain, no disturbance row). That is how a measured output
            whose full chain would be redundant joins the others, e.g. a measured position and
            velocity, both of degree 1, of a double integrator.
        disturbances: the :class:`Disturbance` channels (p >= 0).
        input_low, input_high: input bounds (m each, ``low < 0 < high`` not required but
            ``low < high``).
        barriers: the :class:`Barrier` functions to keep non-negative.
        state_low, state_high: the declared operating box; the margins, the sampled-data bound
            and the certificate are computed over it, and an environment built on the model
            ends an episode that leaves it.

    Attributes (derived): ``x``, ``u``, ``d`` (the symbols), ``rhs_exprs`` (n expressions),
    ``chains`` (:class:`OutputChain` per output), ``barrier_chains`` (:class:`BarrierChain` per
    barrier), ``chain_to_state`` (n x n matrix ``T`` and offset ``t0`` with ``x = T (z - t0)``),
    and the compiled callables :meth:`rhs`, :meth:`rhs_columns`, :meth:`output`.
    """

    def __init__(
        self,
        *,
        name: str,
        states: Sequence[str],
        inputs: Sequence[str],
        f: Callable[[Sequence[sp.Symbol]], Sequence[Any]],
        g: Callable[[Sequence[sp.Symbol]], Sequence[Sequence[Any]]],
        outputs: Callable[[Sequence[sp.Symbol]], Sequence[Any]],
        input_low: ArrayLike,
        input_high: ArrayLike,
        state_low: ArrayLike,
        state_high: ArrayLike,
        disturbances: Sequence[Disturbance] = (),
        barriers: Sequence[Barrier] = (),
        output_names: Sequence[str] | None = None,
        relative_degrees: Sequence[int] | None = None,
    ) -> None:
        self.name = str(name)
        self.state_names = tuple(str(s) for s in states)
        self.input_names = tuple(str(s) for s in inputs)
        n, m = len(self.state_names), len(self.input_names)
        if n < 1 or m < 1:
            raise ModelError(f"need at least one state and one input, got n = {n}, m = {m}")
        self.n, self.m = n, m
        self.disturbances = tuple(disturbances)
        p = len(self.disturbances)
        self.p = p
        self.x = sp.symbols(f"x0:{n}", real=True)
        self.u = sp.symbols(f"u0:{m}", real=True)
        self.d = sp.symbols(f"d0:{p}", real=True) if p else ()
        self.input_low = _finite_vector("input_low", input_low, m)
        self.input_high = _finite_vector("input_high", input_high, m)
        if np.any(self.input_low >= self.input_high):
            raise ModelError(f"need input_low < input_high, got {input_low!r}, {input_high!r}")
        self.state_low = _finite_vector("state_low", state_low, n)
        self.state_high = _finite_vector("state_high", state_high, n)
        if np.any(self.state_low >= self.state_high):
            raise ModelError(f"need state_low < state_high, got {state_low!r}, {state_high!r}")

        fx = _expressions("f(x)", _symbolic("f(x)", f, self.x))
        if len(fx) != n:
            raise ModelError(f"f must return {n} expressions (one per state), got {len(fx)}")
        gx_rows = _symbolic("g(x)", g, self.x)
        try:
            rows = [_expressions("a row of g(x)", row) for row in gx_rows]
        except (TypeError, ModelError):
            raise ModelError(
                f"g must return {n} rows (one per state) of {m} entries (one per input), e.g. "
                f"[[0], [1]] for n = 2, m = 1; got {gx_rows!r}"
            ) from None
        if len({len(row) for row in rows}) > 1:
            raise ModelError(
                f"g must return {n} rows of {m} entries (states x inputs); its rows have "
                f"{[len(row) for row in rows]} entries"
            )
        gx = sp.Matrix(rows) if rows and rows[0] else sp.zeros(len(rows), 0)
        if gx.shape != (n, m):
            raise ModelError(f"g must return an {n} x {m} matrix (states x inputs), got {gx.shape}")
        E = sp.zeros(n, p)
        for k, dist in enumerate(self.disturbances):
            if not isinstance(dist, Disturbance):
                raise ModelError(f"disturbances[{k}] must be a Disturbance, got {dist!r}")
            if not 0 <= dist.state < n:
                raise ModelError(
                    f"disturbance {dist.name!r} enters state {dist.state}; valid: 0..{n - 1}"
                )
            if not (math.isfinite(dist.magnitude) and dist.magnitude >= 0.0):
                raise ModelError(f"disturbance {dist.name!r}: magnitude must be finite >= 0")
            if not (math.isfinite(dist.rate) and dist.rate >= 0.0):
                raise ModelError(f"disturbance {dist.name!r}: rate must be finite >= 0")
            lo, hi = dist.range
            if not (-dist.magnitude - 1e-12 <= lo <= hi <= dist.magnitude + 1e-12):
                raise ModelError(
                    f"disturbance {dist.name!r}: need -magnitude <= low <= high <= magnitude"
                )
            E[dist.state, k] = 1
        self.f_exprs = tuple(fx)
        self.g_matrix = gx
        self.E = E
        rhs = (
            sp.Matrix(fx)
            + gx * sp.Matrix(self.u)
            + (E * sp.Matrix(self.d) if p else sp.zeros(n, 1))
        )
        self.rhs_exprs = tuple(rhs)
        unknown = (
            set().union(*(e.free_symbols for e in self.rhs_exprs))
            - set(self.x)
            - set(self.u)
            - set(self.d)
        )
        if unknown:
            raise ModelError(f"f or g use symbols that are not states: {sorted(map(str, unknown))}")

        ys = _expressions("outputs(x)", _symbolic("outputs(x)", outputs, self.x))
        if not ys:
            raise ModelError("the model needs at least one measured output")
        names = (
            tuple(output_names)
            if output_names is not None
            else tuple(f"y{i}" for i in range(len(ys)))
        )
        if len(names) != len(ys):
            raise ModelError(f"{len(ys)} outputs but {len(names)} output names")
        self.output_names = names
        self.output_exprs = tuple(ys)
        if relative_degrees is not None and len(relative_degrees) != len(ys):
            raise ModelError(f"{len(ys)} outputs but {len(relative_degrees)} relative degrees")
        self.chains = tuple(
            self._chain(i, y, None if relative_degrees is None else int(relative_degrees[i]))
            for i, y in enumerate(ys)
        )
        self.chain_to_state, self.chain_offset = self._chain_inverse()

        # The Barrier objects hold the user's functions (often lambdas, which do not pickle);
        # the model keeps only the derived expressions.
        self.barrier_chains = tuple(self._barrier(b) for b in barriers)
        self._compile()

    _COMPILED = ("_rhs", "_rhs_np", "_out", "_h", "_rows")

    def _compile(self) -> None:
        """Compile the numeric functions from the expressions (also after unpickling)."""
        args = (*self.x, *self.u, *self.d)
        self._rhs = sp.lambdify(args, self.rhs_exprs, modules="math", cse=True)
        self._rhs_np = sp.lambdify(args, self.rhs_exprs, modules="numpy", cse=True)
        self._out = sp.lambdify(self.x, self.output_exprs, modules="math", cse=True)
        self._h = sp.lambdify(self.x, [b.psi[0] for b in self.barrier_chains], modules="math")
        self._rows: Callable[..., Any] | None = None  # compiled on first use (row_values)

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._COMPILED}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._compile()

    # -- derivation ------------------------------------------------------------------------------
    def lie(self, expr: sp.Expr, field: Sequence[sp.Expr], *, expand: bool = True) -> sp.Expr:
        """``L_field expr = grad(expr) . field`` (expanded, or as the chain rule writes it)."""
        out = sum(sp.diff(expr, xi) * fi for xi, fi in zip(self.x, field, strict=True))
        return sp.expand(out) if expand else sp.sympify(out)

    def _lg(self, expr: sp.Expr, expand: bool = True) -> tuple[sp.Expr, ...]:
        return tuple(
            self.lie(expr, list(self.g_matrix[:, j]), expand=expand) for j in range(self.m)
        )

    def _le(self, expr: sp.Expr, expand: bool = True) -> tuple[sp.Expr, ...]:
        return tuple(self.lie(expr, list(self.E[:, k]), expand=expand) for k in range(self.p))

    def _chain(self, i: int, y: sp.Expr, expected: int | None) -> OutputChain:
        name = self.output_names[i]
        if expected is not None and expected < 1:
            raise ModelError(f"output {name!r}: a declared relative degree must be >= 1")
        coords = [sp.expand(y)]
        for level in range(self.n + 1):
            z = coords[-1]
            lg = self._lg(z)
            # The chain ends where the input or a disturbance first enters: an ESO's total
            # disturbance sits at its top. A disturbance before the input makes an unactuated
            # channel (input gain 0; the ACC's gap, driven by the lead speed).
            if any(not _is_zero(v) for v in lg) or any(not _is_zero(v) for v in self._le(z)):
                r = level + 1
                break
            if expected is not None and level + 1 == expected:
                # A chain truncated where it was declared to end: neither the input nor a
                # disturbance has reached it, so its top's derivative is drift alone (a = 0,
                # R = 0), which the ESO estimates as its total disturbance.
                r = expected
                break
            coords.append(self.lie(z, self.f_exprs))
        else:
            raise ModelError(
                f"output {name!r} has no finite relative degree (neither the input nor a "
                "disturbance reaches it)"
            )
        if expected is not None and expected != r:
            raise ModelError(
                f"output {name!r} has relative degree {r}, not the declared {expected}"
                + (
                    " (a chain can be declared shorter than the relative degree, not longer)"
                    if expected > r
                    else ""
                )
            )
        top = coords[-1]
        a = tuple(sp.simplify(v) for v in lg)
        if any(v.free_symbols - set(self.x) for v in a):
            raise ModelError(f"the input gain of output {name!r} uses symbols that are not states")
        R = tuple(
            _constant(f"the disturbance row of output {name!r}", v, self.x) for v in self._le(top)
        )
        return OutputChain(
            name=name,
            index=i,
            r=r,
            coords=tuple(coords),
            b=self.lie(top, self.f_exprs),
            a=a,
            R=R,
        )

    def _chain_inverse(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        coords = [c for ch in self.chains for c in ch.coords]
        if len(coords) != self.n:
            unactuated = [ch for ch in self.chains if all(_is_zero(v) for v in ch.a)]
            early = [ch.name for ch in unactuated if any(v != 0.0 for v in ch.R)]
            short = [ch.name for ch in unactuated if all(v == 0.0 for v in ch.R)]
            raise ModelError(
                f"the outputs' relative degrees sum to {len(coords)}, not to the {self.n} states: "
                "the ESOs cannot reconstruct the whole state (measure other outputs)"
                + (
                    f"; in {', '.join(map(repr, early))} a disturbance enters below the input and "
                    "ends the chain there"
                    if early
                    else ""
                )
                + (
                    f"; {', '.join(map(repr, short))} declared shorter than its relative degree"
                    if short
                    else ""
                )
            )
        J = sp.Matrix(coords).jacobian(self.x)
        if J.free_symbols & set(self.x):
            raise ModelError(
                "the chain coordinates (outputs and their derivatives) are not linear in the "
                "state; the first version maps the ESO estimates back to the state by a matrix"
            )
        Jn = np.array(J.tolist(), dtype=np.float64)
        if abs(np.linalg.det(Jn)) < 1e-12:
            raise ModelError("the chain coordinates do not determine the state (singular map)")
        zero = {xi: 0 for xi in self.x}
        offset = np.array([float(c.subs(zero)) for c in coords], dtype=np.float64)
        return np.asarray(np.linalg.inv(Jn), dtype=np.float64), offset

    def _barrier(self, barrier: Barrier) -> BarrierChain:
        if not isinstance(barrier, Barrier):
            raise ModelError(f"barriers must be Barrier objects, got {barrier!r}")
        value = _symbolic(f"barrier {barrier.name!r}: h(x)", barrier.h, self.x)
        try:
            h = sp.expand(sp.sympify(value))
        except (TypeError, sp.SympifyError):
            raise ModelError(
                f"barrier {barrier.name!r}: h(x) must return one expression, got {value!r}"
            ) from None
        if h.free_symbols - set(self.x):
            raise ModelError(f"barrier {barrier.name!r} uses symbols that are not states")
        # The relative degree does not depend on the rates: L_g (L_f psi + alpha psi) = L_g L_f
        # psi wherever L_g psi = 0.
        level = h
        for r in range(1, self.n + 2):
            if any(not _is_zero(v) for v in self._lg(level)):
                break
            if any(not _is_zero(v) for v in self._le(level)):
                raise ModelError(
                    f"barrier {barrier.name!r}: a disturbance reaches level {r} of its HOCBF "
                    "chain before the input does; the shield cannot counter it there"
                )
            level = self.lie(level, self.f_exprs)
        else:
            raise ModelError(f"barrier {barrier.name!r}: the input never reaches it")
        alphas = tuple(float(a) for a in barrier.alphas) if barrier.alphas else (1.0,) * r
        if len(alphas) != r:
            raise ModelError(
                f"barrier {barrier.name!r} has relative degree {r}: give {r} rates "
                f"(alphas), got {len(alphas)}"
            )
        if any(not (math.isfinite(a) and a > 0.0) for a in alphas):
            raise ModelError(f"barrier {barrier.name!r}: rates must be finite and > 0")
        chain = self._hocbf(barrier.name, h, alphas, expand=True)
        written = sp.sympify(value)
        if written == h:
            return chain
        return replace(chain, written=self._hocbf(barrier.name, written, alphas, expand=False))

    def _hocbf(
        self, name: str, h: sp.Expr, alphas: tuple[float, ...], expand: bool
    ) -> BarrierChain:
        """The HOCBF chain of ``h`` with the rates ``alphas`` (expanded, or as written)."""

        def tidy(e: sp.Expr) -> sp.Expr:
            return sp.expand(e) if expand else e

        psi = [h]
        for k in range(1, len(alphas)):
            psi.append(
                tidy(self.lie(psi[-1], self.f_exprs, expand=expand) + alphas[k - 1] * psi[-1])
            )
        top = psi[-1]
        return BarrierChain(
            name=name,
            r=len(alphas),
            alphas=alphas,
            psi=tuple(psi),
            a=tidy(self.lie(top, self.f_exprs, expand=expand) + alphas[-1] * top),
            b=self._lg(top, expand),
            e=self._le(top, expand),
        )

    # -- numbers ---------------------------------------------------------------------------------
    def rhs(self, x: Sequence[float], u: Sequence[float], d: Sequence[float]) -> tuple[float, ...]:
        """``f(x) + g(x) u + E d`` on floats."""
        return tuple(self._rhs(*x, *u, *d))

    def rhs_columns(
        self, X: NDArray[np.float64], U: NDArray[np.float64], D: NDArray[np.float64]
    ) -> list[Any]:
        """The same over columns: ``X`` (N, n), ``U`` (N, m), ``D`` (N, p); n arrays (N,)."""
        return list(self._rhs_np(*X.T, *U.T, *D.T))

    @property
    def rhs_unread(self) -> tuple[int, ...]:
        """Indices of the states no right-hand side reads (the integrator skips their stage
        values, :func:`esor_gym.integrate.rk4`)."""
        used = set().union(*(e.free_symbols for e in self.rhs_exprs))
        return tuple(i for i, xi in enumerate(self.x) if xi not in used)

    def rhs_function(self, batched: bool = False) -> Callable[..., tuple[Any, ...]]:
        """``rhs(x_1, ..., x_n, u, d) -> x'`` in the convention of :func:`esor_gym.integrate.rk4`:
        ``u`` and ``d`` are tuples of floats (``batched=False``, math functions), or ``u`` an
        ``(N, m)`` array and ``d`` a tuple of ``(N,)`` columns (``batched=True``, numpy)."""
        return _RightHandSide(self, batched).rhs

    def output(self, x: Sequence[float]) -> tuple[float, ...]:
        """The measured outputs ``c(x)`` (no noise)."""
        return tuple(float(v) for v in self._out(*x))

    def barrier_values(self, x: Sequence[float]) -> NDArray[np.float64]:
        """``h_j(x)`` of every barrier."""
        return np.array(self._h(*x), dtype=np.float64)

    @property
    def driven_states(self) -> tuple[bool, ...]:
        """Per state, whether the input enters its derivative (a nonzero row of ``g``)."""
        return tuple(any(not _is_zero(v) for v in self.g_matrix[i, :]) for i in range(self.n))

    def row_values(
        self, x: Sequence[float], u: Sequence[float], d: Sequence[float]
    ) -> tuple[float, ...]:
        """Every barrier's HOCBF row ``Psi = a(x) + b(x) u + e(x) d`` at a true state, input
        and disturbance (floats; no margin): what the shield keeps non-negative."""
        if self._rows is None:
            rows = [
                bc.a
                + sum(b * ui for b, ui in zip(bc.b, self.u, strict=True))
                + sum(e * dk for e, dk in zip(bc.e, self.d, strict=True))
                for bc in self.barrier_chains
            ]
            self._rows = sp.lambdify((*self.x, *self.u, *self.d), rows, modules="math")
        return tuple(self._rows(*x, *u, *d))

    def state_from_chain(self, z: Sequence[float]) -> NDArray[np.float64]:
        """``x`` from the stacked chain coordinates (outputs' order)."""
        return self.chain_to_state @ (np.asarray(z, dtype=np.float64) - self.chain_offset)

    def __repr__(self) -> str:
        return (
            f"ControlAffineModel({self.name!r}, n={self.n}, m={self.m}, p={self.p}, "
            f"outputs={[(c.name, c.r) for c in self.chains]}, "
            f"barriers={[(b.name, b.r) for b in self.barrier_chains]})"
        )


class _RightHandSide:
    """A model's right-hand side for :func:`esor_gym.integrate.rk4` (picklable: it holds the
    model, whose compiled functions are rebuilt on unpickling)."""

    __slots__ = ("batched", "model")

    def __init__(self, model: ControlAffineModel, batched: bool) -> None:
        self.model, self.batched = model, batched

    def rhs(self, *args: Any) -> tuple[Any, ...]:
        *x, u, d = args
        if self.batched:
            return tuple(self.model._rhs_np(*x, *u.T, *d))
        return tuple(self.model._rhs(*x, *u, *d))
