"""``esor``: ESOR-QP, this paper's method: ESOs on the measured outputs, nothing privileged.

One discrete ESO per channel of the plant adapter (:class:`shields.plants.ESOChannel`); the
outputs are used directly, their derivatives and the total disturbances come from the ESOs. The
margin is eq_33 in the mode the shield was built with: ``rigorous`` (Lemma 2's norm sum and the
plant's gradient-mismatch terms), ``steady_state`` (the paper's remark) or ``certified`` (the
per-step error schedules of SPEC section 7: rate, noise, known-part error and the start-up
transient). On the certified ACC barrier the same schedules bound the intervals of ``d0`` and
``v_l``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from shields.bounds import (
    best_bandwidth,
    discrete_error_bounds,
    eq_33_margin,
    eso_error_schedule,
    eso_gains,
    state_error_gains,
    steady_state_margin,
)
from shields.certificate import Check
from shields.methods.base import BatchMethod, ShieldMethod, register
from shields.observers.eso import DiscreteESO
from shields.plants import ESOChannel

if TYPE_CHECKING:
    from shields.batch import BatchShield
    from shields.core import Shield

__all__ = ["BatchESOMethod", "ESOMethod"]


class BatchESOMethod(BatchMethod):
    """:class:`ESOMethod` on columns: N ESOs per channel in one batched observer."""

    single: ESOMethod

    def __init__(self, batch: BatchShield, single: ShieldMethod) -> None:
        super().__init__(batch, single)
        assert isinstance(single, ESOMethod)
        self.single = single
        N = batch.num_envs
        self.esos = [
            DiscreteESO(e.r, e.omega_c, e.T, discretization=e.discretization, batch_size=N)
            for e in single.esos
        ]
        channels = self.adapter.eso_channels[: len(self.esos)]
        self._eso_outputs = [(ch.output, eso) for ch, eso in zip(channels, self.esos, strict=True)]
        # Per-step ESO error bounds as arrays: row min(k, K) for a sub-env at step k.
        self._tables = [np.array(t) for t in single.eso_tables]
        self._f0 = [ch.f0 for ch in channels]

    def reset(self, y: np.ndarray, mask: np.ndarray) -> None:
        for (out, eso), f0 in zip(self._eso_outputs, self._f0, strict=True):
            xh = eso.xhat  # live view of the batch
            xh[mask] = 0.0
            xh[mask, 0] = y[mask, out]
            xh[mask, -1] = f0  # the middle of the declared range, as the single shield

    def estimate(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any
    ) -> tuple[tuple[Any, ...], list[Any], Any]:
        # The adapter indexes states[k][j]: transposed views make j a column.
        return self.adapter.esor_estimate(ycols, [eso.xhat.T for eso in self.esos])

    def margin(self, x: tuple[Any, ...], terms: Any) -> Any:
        """:meth:`ESOMethod.margin` on arrays."""
        single = self.single
        mode = single.shield.margin_mode
        if mode == "steady_state":
            return steady_state_margin((terms.bd0, terms.bd1), single.steady_terms)
        if mode == "certified":
            k = self.batch.n_steps
            rows = [tab[np.minimum(k, len(tab) - 1)].T for tab in self._tables]
            return self.adapter.certified_margin(x, rows, single.eso_channels_known)
        grads = self.adapter.rigorous_gradient(x, terms)
        total = eq_33_margin(grads, single.eso_hsum, single.eso_gamma)
        return total + self.adapter.rigorous_extra(x, single.eso_state_error)

    def absorb(
        self,
        ycols: list[np.ndarray],
        u: np.ndarray,
        x: tuple[Any, ...],
        d_hat: list[Any],
        terms: Any = None,
    ) -> None:
        known = self.adapter.known_parts(ycols, x, d_hat, u)
        for (out, eso), kv in zip(self._eso_outputs, known, strict=True):
            eso.update(ycols[out], known=kv)

    def interval_bounds(
        self, ycols: list[np.ndarray], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[Any, Any, Any, Any, tuple[Any, ...], list[Any]]:
        k = np.zeros(self.batch.num_envs, dtype=np.intp) if first else self.batch.n_steps
        centres: list[Any] = [None] * len(self.adapter.channel_names)
        errors: list[Any] = [None] * len(centres)
        for ch, eso, tab in zip(self.single.channels, self.esos, self._tables, strict=True):
            # a copy: the ESO updates in place, the estimate is reported after that
            centres[ch.channel] = eso.xhat[:, ch.r].copy()
            errors[ch.channel] = tab[np.minimum(k, len(tab) - 1), ch.r]
        return self.adapter.estimated_rows(ycols, centres, errors)


@register
class ESOMethod(ShieldMethod):
    """ESOR-QP (module docstring): the ESOs, their Lemma 1-2 bounds and per-step schedules.

    Attributes:
        esos: one :class:`~shields.observers.eso.DiscreteESO` per adapter channel.
        eso_omegas: their bandwidths [rad/s] (``omega_c``, else the channel's best bandwidth).
        eso_gamma: Lemma 1's ``|f - fhat|`` bound per channel (at ``bound_T`` if given).
        eso_state_error: Lemma 2's state-error bounds per chain state (0 for the measured one).
        eso_hsum: ``||H|| + ||L0 C0 G||`` per channel (eq_33's norm sum).
        eso_schedules, eso_tables: the per-step error schedules (SPEC section 7) and their rows.
        eso_channels_known: each channel's known-part error bound ``delta``.
        steady_terms: ``(disturbance channel, gamma)`` of the steady-state margin.
    """

    name = "esor"
    certifiable = True
    batch = BatchESOMethod

    def __init__(self, shield: Shield) -> None:
        super().__init__(shield)
        ad = self.adapter
        dt = shield.dt
        self._eso_outputs: list[tuple[int, DiscreteESO]] = []
        for ch in ad.eso_channels:
            l_f = ch.rate * shield.rate_scale + ch.internal_rate
            w = shield.omega_c
            if w is None:
                w = best_bandwidth(ch.r, ch.rate, ch.noise, dt, known=ch.known)
            self.eso_omegas.append(w)
            self.esos.append(DiscreteESO(ch.r, w, dt, discretization="zoh"))
            if shield.bound_T is None:
                b = discrete_error_bounds(ch.r, w, dt, l_f, "zoh")
                # |f(t_k) - fhat(k)|: the held-f model's bound plus the in-period drift.
                self.eso_gamma.append(float(b[-1]) + l_f * dt / 2.0)
            else:
                # The paper's setting: Lemma 1 at a fine T (eq_add2), not the ESO as run.
                b = discrete_error_bounds(ch.r, w, shield.bound_T, l_f)
                self.eso_gamma.append(float(b[-1]))
            # The first chain state is measured: zero error; the others from the ESO.
            self.eso_state_error.append([0.0, *(float(v) for v in b[1:-1])])
            self._eso_outputs.append((ch.output, self.esos[-1]))
            gains = state_error_gains(ch.r, w)
            self.eso_hsum.append(float(np.linalg.norm(gains.H) + np.linalg.norm(gains.LCG)))
        self._build_schedules()
        self.steady_terms = [
            (ch.channel, g) for ch, g in zip(ad.eso_channels, self.eso_gamma, strict=False)
        ]
        self.rate_error = ad.sd_state_error(self.eso_state_error)

    @property
    def channels(self) -> tuple[ESOChannel, ...]:
        """The adapter's ESO channels, one per ESO (their current known-part bounds)."""
        return self.adapter.eso_channels[: len(self.esos)]

    def _build_schedules(self) -> None:
        """Per-step error bounds of every ESO (SPEC section 7): the rate, noise and known-part
        terms, and the decaying start-up error from the declared ranges and start."""
        sh = self.shield
        self.eso_schedules, self.eso_tables = [], []
        self.eso_channels_known = [ch.known for ch in self.adapter.eso_channels]
        for ch, eso in zip(self.adapter.eso_channels, self.esos, strict=True):
            gains = eso_gains(ch.r, eso.omega_c, sh.dt, "zoh")
            sched = eso_error_schedule(
                gains,
                rate=ch.rate + ch.internal_rate if not sh._interval else ch.rate,
                noise=ch.noise,
                known=ch.known,
                initial=ch.initial_error(),
            )
            self.eso_schedules.append(sched)
            self.eso_tables.append(sched.table())
        # What interval_bounds reads per ESO: its channel, its f entry, the ESO, its table.
        self._interval_reads = [
            (ch.channel, ch.r, eso, tab)
            for ch, eso, tab in zip(
                self.adapter.eso_channels, self.esos, self.eso_tables, strict=True
            )
        ]
        n_ch = len(self.adapter.channel_names)
        self._centres: list[Any] = [None] * n_ch  # refilled every step
        self._errors: list[Any] = [None] * n_ch

    def channel_widths(self) -> list[float]:
        """Twice each ESO's steady error bound; a measured channel's noise band.

        First the adapter couples the channels whose known parts read another channel's
        estimate (:meth:`shields.plants.PlantAdapter.couple_known`), with every ESO's
        largest error bound, and the schedules are rebuilt if that changed any channel.
        """
        ad = self.adapter
        errors = [
            float(np.max(sc.transient[:, -1], initial=0.0) + sc.steady[-1])
            for sc in self.eso_schedules
        ]
        if ad.couple_known(errors):
            self._build_schedules()
        noise = ad.effective_noise()
        widths = [0.0] * len(ad.channel_names)
        for j, out in enumerate(ad.channel_outputs):
            if out is not None:
                widths[j] = 2.0 * noise[out]
        for ch, sc in zip(self.channels, self.eso_schedules, strict=True):
            widths[ch.channel] = 2.0 * float(sc.steady[-1])
        return widths

    def checks(self) -> list[Check]:
        mode = self.shield.margin_mode
        return [
            Check(
                "margin",
                mode == "certified",
                math.nan,
                math.nan,
                f"margin {mode!r} covers noise, start-up and declared ranges",
                "use margin='certified' (the default)",
            )
        ]

    def numbers(self) -> dict[str, float]:
        if not self.shield._interval:
            return {}
        out = {"omega_c_speed": self.eso_omegas[0]}
        out["speed_error_steady"] = float(self.eso_schedules[0].steady[-1])
        if len(self.eso_omegas) > 1:
            out["omega_c_gap"] = self.eso_omegas[1]
            out["lead_error_steady"] = float(self.eso_schedules[1].steady[-1])
        return out

    def reset(self, y: list[float], x: np.ndarray | None) -> None:
        for ch, eso in zip(self.channels, self.esos, strict=True):
            # The first measurement for the output, the declared start for its derivatives
            # (at rest), the middle of the declared range for the total disturbance: the
            # start-up error that the schedules bound (SPEC section 7).
            eso.reset(float(y[ch.output]), f0=ch.f0)

    def estimate(
        self, y: list[float], state: Any, disturbance: Any
    ) -> tuple[tuple[float, ...], list[float], float]:
        return self.adapter.esor_estimate(y, [eso.values() for eso in self.esos])

    def margin(self, x: tuple[float, ...], terms: Any) -> float:
        """eq_33's margin (``rigorous``), the paper's steady-state remark or the certified
        schedules' margin.

        Steady state: ``sum_k |bd_k| gamma_k`` over the ESO channels, ``bd_k`` being the
        coefficient of channel k's disturbance, i.e. the last entry of the barrier gradient
        with respect to that channel's chain. Rigorous: ``||grad_k|| (||H B0|| +
        ||L0 C0 G B0||) gamma_k`` plus the plant's gradient-mismatch terms.
        """
        sh = self.shield
        mode = sh.margin_mode
        if mode == "steady_state":
            return steady_state_margin((terms.bd0, terms.bd1), self.steady_terms)
        ad = self.adapter
        if mode == "certified":
            k = sh.n_steps
            rows = [tab[k if k < len(tab) else -1] for tab in self.eso_tables]
            return ad.certified_margin(x, rows, self.eso_channels_known)
        grads = ad.rigorous_gradient(x, terms)
        total = eq_33_margin(grads, self.eso_hsum, self.eso_gamma)
        return total + ad.rigorous_extra(x, self.eso_state_error)

    def absorb(
        self, y: list[float], u: float, x: tuple[float, ...], d_hat: list[float], terms: Any
    ) -> None:
        known = self.adapter.known_parts(y, x, d_hat, u)
        for (out, eso), kv in zip(self._eso_outputs, known, strict=True):
            eso.update(y[out], known=kv)

    def interval_bounds(
        self, y: list[float], state: Any, disturbance: Any, *, first: bool = False
    ) -> tuple[float, float, float, float, tuple[float, ...], list[float]]:
        """From the outputs, their noise bounds and the ESO estimates with this step's error
        bounds, intersected with the declared ranges (the adapter's ``estimated_rows``)."""
        k = 0 if first else self.shield.n_steps
        centres, errors = self._centres, self._errors
        for j, r, eso, tab in self._interval_reads:
            centres[j] = eso.values()[r]
            errors[j] = tab[k if k < len(tab) else -1][r]
        return self.adapter.estimated_rows(y, centres, errors)
