"""``oracle``: the true state and the true disturbance (privileged), no estimation margin.

The paper's true-d QP, the reference every estimator is compared with. On the certified ACC
barrier its intervals are points; at the first decision of an episode, before the env has
reported a disturbance, the declared ranges stand in for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shields.methods.base import BatchMethod, PrivilegedMethod, ShieldError, register
from shields.plants import ACCAdapter

__all__ = ["BatchOracleMethod", "OracleMethod"]

_NEEDS_D = "method 'oracle' needs the true disturbance (info['disturbance'])"


class BatchOracleMethod(BatchMethod):
    """:class:`OracleMethod` on columns."""

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        b = self.batch
        xs = b._check_state(state)
        x = tuple(xs[:, j] for j in range(self.adapter.n_state))  # columns, not sub-envs
        v_l: Any = 0.0
        if b._is_acc:
            v_l = (
                ycols[2]
                if self.adapter.measured_channels[1]
                else b._check_disturbance(disturbance)[:, 1]
            )
        d = b._check_disturbance(disturbance)
        return x, ([d[:, 0], d[:, 1]] if b._is_acc else [d[:, 2], d[:, 3]]), v_l

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        b = self.batch
        sh = self.single.shield
        xs = b._check_state(state)
        v, gap = xs[:, 0], xs[:, 1]
        if disturbance is None and first:
            f_low, f_high = sh._f_range
            vl_low, vl_high = sh._vl_range
            d0 = np.full(b.num_envs, 0.5 * (f_low + f_high))
            vl = ycols[2] if self.adapter.lead_speed_measured else np.zeros(b.num_envs)  # type: ignore[attr-defined]
            rb = sh._cons.bounds(v, v, gap, f_low, f_high, vl_low, vl_high)
            return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [d0, vl]
        d = b._check_disturbance(disturbance)
        d0, vl = d[:, 0], d[:, 1]
        rb = sh._cons.bounds(v, v, gap, d0, d0, vl, vl)
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [d0, vl]


@register
class OracleMethod(PrivilegedMethod):
    """The true state and the true disturbance channels (module docstring)."""

    name = "oracle"
    certifiable = True
    batch = BatchOracleMethod

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        x = self._state(state)
        v_l = self._lead(y, disturbance)
        if disturbance is None:
            raise ShieldError(_NEEDS_D)
        d = np.asarray(disturbance, dtype=float)
        if isinstance(self.adapter, ACCAdapter):
            return x, [float(d[0]), float(d[1])], v_l
        return x, [float(d[2]), float(d[3])], v_l

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """The true state and disturbance (the declared ranges before the first report)."""
        sh = self.shield
        xs = self._check_state(state)
        v, gap = float(xs[0]), float(xs[1])
        f_low, f_high = sh._f_range
        vl_low, vl_high = sh._vl_range
        if disturbance is None:
            if not first:
                raise ShieldError(_NEEDS_D)
            d0 = 0.5 * (f_low + f_high)
            vl = y[2] if self.adapter.lead_speed_measured else 0.0  # type: ignore[attr-defined]
            f_lo, f_hi, vl_lo, vl_hi = f_low, f_high, vl_low, vl_high
        else:
            d = np.asarray(disturbance, dtype=float)
            d0, vl = float(d[0]), float(d[1])
            f_lo = f_hi = d0
            vl_lo = vl_hi = vl
        rb = sh._cons.bounds(v, v, gap, f_lo, f_hi, vl_lo, vl_hi)
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [d0, vl]
