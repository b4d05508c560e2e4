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
from shields.plants import PlantAdapter

__all__ = ["BatchNominalMethod", "NominalMethod"]


class BatchNominalMethod(BatchMethod):
    """:class:`NominalMethod` on columns."""

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        b = self.batch
        xs = b._check_state(state)
        x = tuple(xs[:, j] for j in range(self.adapter.n_state))  # columns, not sub-envs
        v_l = self.adapter.exogenous(ycols, None)
        return x, self.single._measured(ycols), v_l

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        d = self.single._measured(ycols, np.zeros(self.batch.num_envs))
        return (*self.adapter.exact_rows(self.batch._check_state(state), d, d), d)


@register
class NominalMethod(PrivilegedMethod):
    """The true state, ``d = 0`` and the measured lead speed (module docstring)."""

    name = "nominal"
    certifiable = True
    batch = BatchNominalMethod

    @classmethod
    def validate(cls, adapter: PlantAdapter, *, interval: bool) -> None:
        super().validate(adapter, interval=interval)
        ch = adapter.exogenous_channel
        if ch is not None and not adapter.measured_channels[ch]:
            raise ShieldError(
                f"method 'nominal' needs the row's exogenous channel {adapter.channel_names[ch]!r} "
                "measured (on the ACC: lead_speed_measured=True)"
            )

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
        return x, self._measured(y), v_l

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """The true state, ``d0 = 0`` and the measured lead speed."""
        d = self._measured(y)
        return (*self.adapter.exact_rows(self._check_state(state), d, d), d)
