"""``nominal``: the nominal CBF-QP of the paper, true state (privileged), ``d = 0``.

No disturbance estimate and no margin for it; on the ACC the lead speed must be measured
(the headway barrier's row holds it). Certified only where every unmeasured disturbance is
declared zero (run it with ``certify="warn"`` as the uncertified baseline).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shields.certificate import Check
from shields.methods.base import BatchMethod, PrivilegedMethod, ShieldError, register
from shields.plants import ACCAdapter, PlantAdapter

__all__ = ["BatchNominalMethod", "NominalMethod"]


class BatchNominalMethod(BatchMethod):
    """:class:`NominalMethod` on columns."""

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        b = self.batch
        xs = b._check_state(state)
        x = tuple(xs[:, j] for j in range(self.adapter.n_state))  # columns, not sub-envs
        measured = self.adapter.measured_channels[1]
        v_l: Any = ycols[2] if b._is_acc and measured else 0.0
        return x, [0.0, v_l if measured else 0.0], v_l

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        xs = self.batch._check_state(state)
        v, gap = xs[:, 0], xs[:, 1]
        d0, vl = np.zeros(self.batch.num_envs), ycols[2]
        rb = self.single.shield._cons.bounds(v, v, gap, d0, d0, vl, vl)
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [d0, vl]


@register
class NominalMethod(PrivilegedMethod):
    """The true state, ``d = 0`` and the measured lead speed (module docstring)."""

    name = "nominal"
    certifiable = True
    batch = BatchNominalMethod

    @classmethod
    def validate(cls, adapter: PlantAdapter, *, interval: bool) -> None:
        super().validate(adapter, interval=interval)
        if isinstance(adapter, ACCAdapter) and not adapter.lead_speed_measured:
            raise ShieldError("method 'nominal' on the ACC needs lead_speed_measured=True")

    def checks(self) -> list[Check]:
        ad = self.adapter
        zero = all(
            b.magnitude == 0.0
            for name, b in ad.bounds.items()
            if not ad.measured_channels[ad.channel_names.index(name)]
        )
        return [
            Check(
                "nominal_d",
                zero,
                math.nan,
                math.nan,
                "method 'nominal' assumes d = 0: every unmeasured disturbance must be "
                "declared zero",
                "use method='esor'",
            )
        ]

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        x = self._state(state)
        v_l = self._lead(y, None)
        return x, self._measured(v_l), v_l

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """The true state, ``d0 = 0`` and the measured lead speed."""
        xs = self._check_state(state)
        v, gap = float(xs[0]), float(xs[1])
        d0, vl = 0.0, y[2]
        rb = self.shield._cons.bounds(v, v, gap, 0.0, 0.0, vl, vl)
        return rb.lo, rb.hi, rb.h_lo, rb.margin, (v, gap), [d0, vl]
