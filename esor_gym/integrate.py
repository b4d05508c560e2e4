"""Fixed-step classical RK4 with the input held: the one integrator of the single and vector envs.

The truth of every environment is integrated over a control period ``dt`` with ``substeps``
classical Runge-Kutta steps of length ``h = dt / substeps``, the input ``u`` held constant
(zero-order hold, as the shield applies it) and the disturbance signals sampled where RK4 needs
them. One state is a tuple of ``n`` components:

* single env: each component a float (one plant);
* vector env: each component an array of shape ``(N,)``, a column of the ``(N, n)`` state array
  (N plants, one numpy call per operation).

The plant supplies ``rhs(x_1, ..., x_n, u, d) -> (x_1', ..., x_n')``, written once over plain
arithmetic (``+ - * /`` and functions chosen once, ``math`` for floats or ``numpy`` for columns,
see the models' ``rhs_function``), and ``signal(t) -> d``, the disturbance sample at time(s)
``t`` (a float, or an ``(N,)`` array of per-plant times). Per sub-step ``[t, t + h]``::

    k1 = rhs(x, u, d(t)),               k2 = rhs(x + h/2 k1, u, d(t + h/2)),
    k3 = rhs(x + h/2 k2, u, d(t + h/2)), k4 = rhs(x + h k3, u, d(t + h)),
    x <- x + h/6 (k1 + 2 (k2 + k3) + k4),

with local error O(h^5) and global error O(h^4) for a smooth ``d``. The sub-step times are
``t = t0 + i h`` (computed, not accumulated, so they do not drift), ``t + h/2`` and ``t + h``;
the end sample of one sub-step is the start sample of the next, so ``signal`` runs twice per
sub-step, plus once at ``t0`` unless the caller passes that sample (``d_start``).

Why the stage sums are unrolled per state dimension: written with ``zip`` over the components the
step costs about 40 % more on floats (ACC env step 5.4 -> 8.0 us, Segway 11.3 -> 16.5 us,
measured), and a 1-D numpy state is slower still (numpy's per-call overhead on 2-4 elements). So
:func:`rk4` runs a function generated once per ``n`` from the single template in
:func:`_unrolled_source` (``x_j + h2 * k_j`` written out for each ``j``), the technique of
``dataclasses`` and ``collections.namedtuple``; it is exactly the arithmetic of a hand-written
RK4 and serves floats and columns alike.
"""

from __future__ import annotations

import linecache
from collections.abc import Callable
from typing import Any

__all__ = ["rk4"]

#: The generated integrators, by state dimension n and the components the rhs does not read.
_UNROLLED: dict[tuple[int, tuple[int, ...]], Callable[..., tuple[Any, ...]]] = {}


def rk4(
    rhs: Callable[..., tuple[Any, ...]],
    x: tuple[Any, ...],
    u: Any,
    signal: Callable[[Any], Any],
    t0: Any,
    dt: float,
    substeps: int,
    d_start: Any = None,
    *,
    unread: tuple[int, ...] = (),
) -> tuple[Any, ...]:
    """Integrate ``x' = rhs(*x, u, signal(t))`` from ``t0`` over ``dt`` [s] with ``substeps``
    classical RK4 steps and ``u`` held (module docstring).

    Args:
        rhs: the plant's right-hand side ``rhs(x_1, ..., x_n, u, d)`` returning the ``n``
            derivatives; plain arithmetic, so that floats and columns go through the same code.
        x: the state, a tuple of ``n`` floats or of ``n`` arrays of shape ``(N,)`` (not
            modified; the result is new objects).
        u: the input held over the period (float, ``(N,)`` array, or whatever ``rhs`` takes).
        signal: ``signal(t)`` -> the disturbance sample ``d`` passed to ``rhs``; must return new
            objects on every call (the samples at ``t + h/2`` and ``t + h`` are both alive).
        t0: start time(s) [s], a float or an ``(N,)`` array.
        dt: length of the period [s]; the sub-step is ``h = dt / substeps``.
        substeps: number of RK4 steps (>= 1).
        d_start: ``signal(t0)`` if the caller has it already (the vector env's info row), else
            None (it is then evaluated).
        unread: indices (sorted) of the components ``rhs`` does not read, e.g. a position whose
            derivative is another state (the ACC's gap, the Segway's wheel position). They are
            still integrated, but their stage values ``x_j + h/2 k_j`` are not formed (``rhs``
            gets the sub-step's start value there, which it ignores): the same result, three
            multiply-adds fewer per sub-step and component (on columns, six numpy calls).

    Returns:
        The state at ``t0 + dt``, a tuple like ``x``.
    """
    step = _UNROLLED.get((len(x), unread))
    if step is None:
        step = _build(len(x), unread)
    return step(rhs, x, u, signal, t0, dt, substeps, d_start)


def _unrolled_source(n: int, unread: tuple[int, ...] = ()) -> str:
    """Source of the RK4 for states of ``n`` components: the one template, with every
    component-wise expression (``{j}`` the component index) written out for ``j = 0..n-1``;
    a stage value of a component in ``unread`` is its start value ``x{j}``."""

    def each(expr: str) -> str:
        return ", ".join(expr.replace("{j}", str(j)) for j in range(n))

    def stage(c: str, k: str) -> str:
        return ", ".join(f"x{j}" if j in unread else f"x{j} + {c} * {k}{j}" for j in range(n))

    x = each("x{j}")
    return "\n".join(
        [
            f"def rk4_{n}(rhs, x, u, signal, t0, dt, substeps, d_start):",
            f"    {x}, = x",
            "    h = dt / substeps",
            "    h2 = 0.5 * h",
            "    h6 = h / 6.0",
            "    da = signal(t0) if d_start is None else d_start",
            "    for i in range(substeps):",
            "        t = t0 + i * h",
            "        dm = signal(t + h2)",
            "        db = signal(t + h)",
            f"        {each('a{j}')}, = rhs({x}, u, da)",
            f"        {each('b{j}')}, = rhs({stage('h2', 'a')}, u, dm)",
            f"        {each('c{j}')}, = rhs({stage('h2', 'b')}, u, dm)",
            f"        {each('e{j}')}, = rhs({stage('h', 'c')}, u, db)",
            f"        {x} = {each('x{j} + h6 * (a{j} + 2.0 * (b{j} + c{j}) + e{j})')}",
            "        da = db",
            f"    return {x},",
            "",
        ]
    )


def _build(n: int, unread: tuple[int, ...]) -> Callable[..., tuple[Any, ...]]:
    """Compile the RK4 for ``n`` components (``unread`` as in :func:`rk4`) and cache it; its
    source is registered with ``linecache``, so tracebacks and profilers show the lines."""
    if n < 1:
        raise ValueError(f"the state must have at least one component, got {n}")
    if list(unread) != sorted(set(unread)) or not all(0 <= j < n for j in unread):
        raise ValueError(f"unread must be sorted distinct indices in [0, {n}), got {unread!r}")
    src = _unrolled_source(n, unread)
    filename = f"<esor_gym.integrate rk4_{n} unread={unread}>"
    linecache.cache[filename] = (len(src), None, src.splitlines(True), filename)
    namespace: dict[str, Any] = {}
    exec(compile(src, filename, "exec"), namespace)
    _UNROLLED[n, unread] = namespace[f"rk4_{n}"]
    return _UNROLLED[n, unread]
