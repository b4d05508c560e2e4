"""``oracle``: the true state and the true disturbance (privileged), no estimation margin.

The paper's true-d QP, the reference every estimator is compared with. On the certified ACC
barrier its intervals are points; at the first decision of an episode, before the env has
reported a disturbance, the declared ranges stand in for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from shields.methods.base import BatchMethod, PrivilegedMethod, ShieldError, register

__all__ = ["BatchOracleMethod", "OracleMethod"]

_NEEDS_D = "method 'oracle' needs the true disturbance (info['disturbance'])"


class BatchOracleMethod(BatchMethod):
    """:class:`OracleMethod` on columns."""

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        b = self.batch
        ad = self.adapter
        xs = b._check_state(state)
        x = tuple(xs[:, j] for j in range(ad.n_state))  # columns, not sub-envs
        d = b._check_disturbance(disturbance)
        d_true = [d[:, i] for i in ad.channel_states]
        v_l = ad.exogenous(ycols, d)
        return x, d_true, v_l

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        b = self.batch
        ad = self.adapter
        xs = b._check_state(state)
        if disturbance is None and first:
            ranges = ad.channel_ranges()
            d_lo, d_hi = [r[0] for r in ranges], [r[1] for r in ranges]
            u_lo, u_hi, h_lo, sd, x = ad.exact_rows(xs, d_lo, d_hi)
            # (the start check reads h_lo only) the declared middles, the measured outputs
            d_hat = [
                np.full(b.num_envs, 0.5 * (lo + hi)) if out is None else ycols[out]
                for (lo, hi), out in zip(ranges, ad.channel_outputs, strict=True)
            ]
            return u_lo, u_hi, h_lo, sd, x, d_hat
        d = b._check_disturbance(disturbance)
        d_true = [d[:, i] for i in ad.channel_states]
        return (*ad.exact_rows(xs, d_true, d_true), d_true)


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
        return x, [float(d[i]) for i in self.adapter.channel_states], v_l

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """The true state and disturbance (the declared ranges before the first report)."""
        ad = self.adapter
        xs = self._check_state(state)
        if disturbance is None:
            if not first:
                raise ShieldError(_NEEDS_D)
            ranges = ad.channel_ranges()
            d_lo, d_hi = [r[0] for r in ranges], [r[1] for r in ranges]
            # (the start check reads h_lo only) the declared middles, the measured outputs
            d_hat = [
                0.5 * (lo + hi) if out is None else y[out]
                for (lo, hi), out in zip(ranges, ad.channel_outputs, strict=True)
            ]
            return (*ad.exact_rows(xs, d_lo, d_hi), d_hat)
        d = np.asarray(disturbance, dtype=float)
        d_true = [float(d[i]) for i in ad.channel_states]
        return (*ad.exact_rows(xs, d_true, d_true), d_true)
