"""The certified ACC constraint: a stopping-distance barrier enforced over interval estimates.

Barrier (SPEC section 7, :func:`esor_gym.plants.acc.certified_gap`):
``h_c = D - certified_gap(v_f, v_l)``, ``"rss"`` or ``"relative"`` form, with the guaranteed
braking ``b_f`` and the lead's declared braking ``b_l``. Under full braking every piece of
``h_c`` rises at ``tau b_f`` or faster, so full braking is a witness that the set
``{h_c >= 0}`` is control invariant; the shield keeps it with a one-input QP whose rows are::

    h2 (rss) or h_r (relative):  dh/dt + alpha h            >= M dt / 2
    h1 = D - tau v  (rss only):   dh1/dt + beta(h1)           >= M1 dt / 2
    speed caps |v| <= v_max:      -+dv/dt + alpha_c (v_max -+ v) >= M_c dt / 2

Robust evaluation. Nothing is taken at face value: the shield knows intervals
``v in [v_lo, v_hi]`` (the measured speed -+ its noise bound), ``D >= D_lo``, the speed
channel's total disturbance ``f in [f_lo, f_hi]`` and the lead speed ``v_l in [vl_lo, vl_hi]``
(the ESO estimates -+ their error bounds, intersected with the declared ranges), and the lead
acceleration only as ``a_l >= -b_l``. Each row is replaced by its minimum over these intervals.
With ``q = dv/dt = u/m - F_r(v)/m + f`` (worst: ``q_hi = u/m - min F_r/m + f_hi``), every row
is affine and decreasing in ``q`` and the minimum over ``v`` (or ``w = v - v_l``) of each row
is at an interval end or at 0 (each row is concave in ``v`` on either side of 0), so a row
becomes ``min_j (B_j - s_j u/m) >= b``: the upper bound ``u <= min_j m (B_j - b)/s_j``. The
reverse cap gives a lower bound. The QP's solution is the reference clipped to
``[max lower, min upper]`` (with the CLF row, as before).

Why the rows are feasible, whatever the estimation error (the certificate's argument):

* at ``u = -u_max``, ``q_hi <= -b_f`` because ``f_hi`` never exceeds the declared maximum, and
  at each candidate ``v``: ``-v - (tau + v+/b_f) q_hi >= tau b_f + v+ - v >= tau b_f`` (rss;
  the lead's terms ``v_l (1 + a_l/b_L) >= 0`` for every ``a_l >= -b_l``), so the ``h2`` row
  holds at full braking when ``tau b_f + alpha h2_lo >= M2 dt/2``;
* the relative form likewise: ``-w - (tau + w+/b_r) q_hi - w+ b_l/b_r >= tau b_f``;
* ``beta(h) = alpha h + min(sqrt(2 b_f h), (1 - alpha dt) h / dt)``: in the set,
  ``h2 >= 0`` gives ``h1 >= (v - v_l)^2 / (2 b_f)`` where ``v > v_l``, hence
  ``v_l - v + beta(h1) >= -2 b_f dt / (1 - alpha dt)`` and the ``h1`` row holds at full
  braking when ``tau b_f - 2 b_f dt/(1 - alpha dt) >= M1 dt / 2``; ``beta(h) <= h / dt``
  keeps the sampled-data argument (``h(t_k + s) >= h_k - s beta(h_k) >= 0``);
* so the QP is feasible as long as the lower estimate ``h_lo`` of the true ``h`` is above
  ``-(slack)/alpha`` with ``slack = tau b_f - M dt/2 (- the h1 term)``. The gap between the
  true ``h`` and ``h_lo`` is bounded by the interval widths (noise, ESO error bounds), and
  ``alpha`` must satisfy ``alpha * gap <= slack``: the largest such rate is checked (and used
  by default).

Should the QP be infeasible anyway (a start outside the set, a violated declaration), the
backup is full braking, under which every piece of ``h_c`` rises (see ``certified_gap``).

Sampled data (SPEC section 5): ``M`` bounds ``|d^2 h/dt^2|`` over the coming period with ``u``
held, from the declared bounds: ``|dv/dt| <= A1``, ``|d^2 v/dt^2| <= vdd``, the lead's
acceleration and jerk. Then ``c_k >= M dt/2`` keeps ``h >= 0`` between decisions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from esor_gym.disturbances import Bound
from esor_gym.plants.acc import (
    SPEED_LIMIT,
    ACCModel,
    certified_gap,
    guaranteed_braking,
    stopping_form,
)
from shields.certificate import Check

__all__ = ["ACCStoppingConstraint", "RowBounds", "intersect"]


def intersect(center: Any, err: Any, low: float, high: float) -> tuple[Any, Any]:
    """``[center - err, center + err]`` intersected with the declared ``[low, high]``.

    Floats or arrays. An empty intersection means a premise failed (the estimate left the
    declared range by more than its bound); the declared range is returned there, which the
    declaration alone still justifies.
    """
    if isinstance(center, np.ndarray) or isinstance(err, np.ndarray):
        lo, hi = np.maximum(center - err, low), np.minimum(center + err, high)
        bad = lo > hi
        return np.where(bad, low, lo), np.where(bad, high, hi)
    lo, hi = max(center - err, low), min(center + err, high)
    return (low, high) if lo > hi else (lo, hi)


class RowBounds(NamedTuple):
    """One step's result: the input interval ``[lo, hi]`` [N] and what the info reports.

    ``h_lo`` is the lower estimate of ``h_c`` [m]; ``margin`` the sampled-data margin of the
    stopping row [m/s]. (A NamedTuple: it is built every step.)
    """

    lo: Any
    hi: Any
    h_lo: Any
    margin: Any


def _float_ops() -> tuple[Callable[..., Any], Callable[..., Any], Callable[[Any], Any]]:
    return min, max, math.sqrt


def _array_ops() -> tuple[Callable[..., Any], Callable[..., Any], Callable[[Any], Any]]:
    return np.minimum, np.maximum, np.sqrt


class ACCStoppingConstraint:
    """Constants and per-step evaluation of the certified ACC constraint (module docstring).

    Args:
        model: nominal ACC model (``u_max``, mass, drag, ``tau_d``).
        d0: declared bound of the speed channel's total disturbance (external ``d0`` plus any
            declared drag mismatch): range ``[low, high]``, rate.
        lead: declared bound of the lead speed: range ``[low, high]``, rate (its braking
            ``b_l``), ``rate2`` (its jerk).
        dt: control period [s].
        alpha: class-K rate of the stopping and headway rows [1/s].
        alpha_cap: class-K rate of the speed caps [1/s].
        v_max: speed box ``|v_f| <= v_max`` [m/s].
        form: ``"rss"``, ``"relative"`` or None (chosen by
            :func:`esor_gym.plants.acc.stopping_form`).
    """

    def __init__(
        self,
        model: ACCModel,
        d0: Bound,
        lead: Bound,
        dt: float,
        *,
        alpha: float,
        alpha_cap: float = 1.0,
        v_max: float = SPEED_LIMIT,
        form: str | None = None,
    ) -> None:
        p = model.params
        self.model = model
        self.dt = float(dt)
        self.alpha = float(alpha)
        self.alpha_cap = float(alpha_cap)
        self.v_max = float(v_max)
        self.tau = p.tau_d
        self.m = p.m
        self.u_max = p.u_max
        self.f_low, self.f_high, self.f_rate = d0.low, d0.high, d0.rate
        self.vl_low, self.vl_high = max(0.0, lead.low), lead.high
        self.b_l = lead.rate
        self.lead_rate2 = lead.rate2
        self.b_f = guaranteed_braking(p, self.f_high, self.v_max)
        b_f = max(self.b_f, 1e-9)  # the certificate refuses b_f <= 0; keep the algebra finite
        self.form = form if form is not None else stopping_form(b_f, self.b_l)
        if self.form not in ("rss", "relative"):
            raise ValueError(f"unknown stopping form {self.form!r}; valid: 'rss', 'relative'")
        if self.form == "relative" and self.b_l >= b_f:
            raise ValueError(
                f"the relative form needs b_l < b_f, got b_l = {self.b_l:.4g}, b_f = {b_f:.4g}"
            )
        self._bf = b_f
        self.b_L = max(self.b_l, b_f)
        self.b_r = b_f - self.b_l if self.form == "relative" else math.inf
        # Drag F_r(v) = f0 + f1 v + f2 v^2 over the box: vertex, extremes, slope.
        self._f0, self._f1, self._f2 = p.f0, p.f1, p.f2
        self._v_star = -p.f1 / (2.0 * p.f2) if p.f2 > 0.0 else -math.inf
        vm = self.v_max
        drag_abs = max(
            abs(model.drag(vm)),
            abs(model.drag(-vm)),
            abs(model.drag(min(max(self._v_star, -vm), vm))),
        )
        slope = max(abs(p.f1 + 2.0 * p.f2 * vm), abs(p.f1 - 2.0 * p.f2 * vm))
        f_abs = max(abs(self.f_low), abs(self.f_high))
        #: |dv/dt| and |d^2 v/dt^2| (u held) over the box [m/s^2, m/s^3].
        self.A1 = (self.u_max + drag_abs) / self.m + f_abs
        self.vdd = slope * self.A1 / self.m + self.f_rate
        rl = self.b_l
        self.M1 = rl + self.A1 + self.tau * self.vdd
        self.Mc = self.vdd
        # Sampled-data margins M dt / 2 of the constant rows.
        self._b1 = 0.5 * self.M1 * self.dt
        self._bc = 0.5 * self.Mc * self.dt
        self._beta_lin = (1.0 - self.alpha * self.dt) / self.dt
        self._two_bf = 2.0 * b_f
        # Per-step coefficients of the state-dependent M (floats).
        if self.form == "rss":
            jerk = self.lead_rate2 if math.isfinite(self.lead_rate2) else 0.0
            self._m2_const = self.M1 + self.A1**2 / b_f + rl * rl / self.b_L
            self._m2_v = self.vdd / b_f
            self._m2_vl = jerk / self.b_L
        else:
            jerk = self.lead_rate2 if math.isfinite(self.lead_rate2) else 0.0
            rel = self.A1 + rl
            self._m2_const = self.M1 + rel * rel / self.b_r
            self._m2_v = (self.vdd + jerk) / self.b_r
            self._m2_vl = 0.0
        self._dt_speed = self.A1 * self.dt

    # -- barrier values --------------------------------------------------------------------------
    def value(self, v: Any, gap: Any, v_l: Any) -> Any:
        """``h_c`` at a state [m] (floats or arrays)."""
        return gap - certified_gap(v, v_l, tau=self.tau, b_f=self._bf, b_l=self.b_l, form=self.form)

    def max_sd_margin(self) -> float:
        """The largest sampled-data margin of the stopping row over the box [m/s]."""
        return 0.5 * self.dt * self._m2(self.v_max, self.vl_high, self.v_max - self.vl_low)

    def _m2(self, v_abs: Any, vl_hi: Any, w_hi: Any) -> Any:
        """``M`` of the stopping row from the state intervals (u held over the period)."""
        if self.form == "rss":
            return self._m2_const + self._m2_v * (v_abs + self._dt_speed) + self._m2_vl * vl_hi
        return self._m2_const + self._m2_v * (w_hi + (self.A1 + self.b_l) * self.dt)

    # -- per step --------------------------------------------------------------------------------
    def bounds(
        self,
        v_lo: Any,
        v_hi: Any,
        D_lo: Any,
        f_lo: Any,
        f_hi: Any,
        vl_lo: Any,
        vl_hi: Any,
    ) -> RowBounds:
        """Input interval from the state intervals (floats, or arrays for a batch).

        The intervals must already be intersected with the declared ranges (``f`` within
        ``[f_low, f_high]``, ``v_l`` within ``[vl_low, vl_high]``).
        """
        arrays = isinstance(v_lo, np.ndarray) or isinstance(f_lo, np.ndarray)
        mn, mx, sqrt = _array_ops() if arrays else _float_ops()
        m, tau, a, dt = self.m, self.tau, self.alpha, self.dt
        f0, f1, f2 = self._f0, self._f1, self._f2
        # drag extremes over [v_lo, v_hi] (F convex): min at the clamped vertex, max at an end
        vs = mn(mx(self._v_star, v_lo), v_hi)
        F_min = f0 + (f1 + f2 * vs) * vs
        F_max = mx(f0 + (f1 + f2 * v_lo) * v_lo, f0 + (f1 + f2 * v_hi) * v_hi)
        Q_hi = f_hi - F_min / m  # q_hi(u) = u/m + Q_hi
        Q_lo = f_lo - F_max / m
        v_abs = mx(-v_lo, v_hi)
        v_mid = mn(mx(0.0, v_lo), v_hi)  # 0 if inside [v_lo, v_hi], else the nearer end
        if self.form == "rss":
            bf, bL = self._bf, self.b_L
            b2 = 0.5 * dt * self._m2(v_abs, mn(vl_hi + self.b_l * dt, self.vl_high), 0.0)
            base = vl_lo * (1.0 - self.b_l / bL) + a * (D_lo + vl_lo * vl_lo / (2.0 * bL)) - b2
            hi: Any = None
            for v in (v_lo, v_hi, v_mid):
                vp = mx(v, 0.0)
                s = tau + vp / bf
                B = base - (1.0 + a * tau) * v - a * vp * vp / (2.0 * bf) - s * Q_hi
                ub = m * B / s
                hi = ub if hi is None else mn(hi, ub)
            vp_hi = mx(v_hi, 0.0)
            h2_lo = D_lo - tau * v_hi - vp_hi * vp_hi / (2.0 * bf) + vl_lo * vl_lo / (2.0 * bL)
            h1_lo = D_lo - tau * v_hi
            beta = a * h1_lo + mn(sqrt(self._two_bf * mx(h1_lo, 0.0)), self._beta_lin * h1_lo)
            ub1 = m * ((vl_lo - v_hi + beta - self._b1) / tau - Q_hi)
            hi = mn(hi, ub1)
            h_lo = mn(h1_lo, h2_lo)
        else:
            br, bl = self.b_r, self.b_l
            w_lo, w_hi = v_lo - vl_hi, v_hi - vl_lo
            b2 = 0.5 * dt * self._m2(v_abs, vl_hi, mx(w_hi, 0.0))
            base = a * (D_lo - tau * v_hi) - b2
            w_mid = mn(mx(0.0, w_lo), w_hi)
            hi = None
            for w in (w_lo, w_hi, w_mid):
                wp = mx(w, 0.0)
                s = tau + wp / br
                B = base - w - s * Q_hi - wp * bl / br - a * wp * wp / (2.0 * br)
                ub = m * B / s
                hi = ub if hi is None else mn(hi, ub)
            wp_hi = mx(w_hi, 0.0)
            h_lo = D_lo - tau * v_hi - wp_hi * wp_hi / (2.0 * br)
        ac, vm = self.alpha_cap, self.v_max
        hi = mn(hi, m * (ac * (vm - v_hi) - self._bc - Q_hi))
        lo = m * (self._bc - ac * (v_lo + vm) - Q_lo)
        return RowBounds(lo=lo, hi=hi, h_lo=h_lo, margin=b2)

    # -- certificate -----------------------------------------------------------------------------
    def gap_bound(self, nu_v: float, nu_D: float, vl_width: float) -> float:
        """Largest ``h_true - h_lo`` [m] of the stopping row the interval widths allow.

        ``vl_width`` is the width of the lead-speed interval (twice its error bound, at most
        the declared range). The speed enters ``h`` with slope at most
        ``tau + v_max / b_f`` (rss) or ``tau + (v_max - v_l) / b_r`` (relative).
        """
        width_v = 2.0 * nu_v
        vl_width = min(vl_width, self.vl_high - self.vl_low)
        if self.form == "rss":
            return (
                nu_D
                + width_v * (self.tau + self.v_max / self._bf)
                + (self.vl_high * vl_width / self.b_L)
            )
        w_max = self.v_max - self.vl_low
        return nu_D + width_v * self.tau + (width_v + vl_width) * w_max / self.b_r

    def slack(self, dt: float | None = None) -> tuple[float, float]:
        """Full-braking slack [m/s] of the stopping row and of the headway row (rss; else inf).

        ``tau b_f`` minus the largest sampled-data margin over the box, and for the headway row
        also minus ``2 b_f dt / (1 - alpha dt)`` (the linear branch of ``beta``), with the
        estimates exact; :meth:`checks` subtracts the estimation terms.
        """
        dt = self.dt if dt is None else dt
        if self.form == "rss":
            m2 = (
                self._m2_const
                + self._m2_v * (self.v_max + self.A1 * dt)
                + (self._m2_vl * self.vl_high)
            )
        else:
            m2 = self._m2_const + self._m2_v * (
                self.v_max - self.vl_low + (self.A1 + self.b_l) * dt
            )
        brake = self.tau * self._bf
        s2 = brake - 0.5 * m2 * dt
        s1 = math.inf
        if self.form == "rss":
            s1 = (
                brake - 0.5 * self.M1 * dt - 2.0 * self._bf * dt / max(1.0 - self.alpha * dt, 1e-12)
            )
        return s2, s1

    def largest_dt(self) -> float:
        """The largest period [s] with a positive :meth:`slack` (bisection; 0 if none)."""
        if self.tau * self._bf <= 0.0 or self.b_f <= 0.0:
            return 0.0
        lo, hi = 0.0, 1.0
        if min(self.slack(hi)) > 0.0:
            return hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if min(self.slack(mid)) > 0.0:
                lo = mid
            else:
                hi = mid
        return lo

    def checks(
        self, *, nu_v: float, nu_D: float, vl_width: float
    ) -> tuple[list[Check], dict[str, float]]:
        """The certificate's conditions (see the module docstring) and their numbers."""
        out: list[Check] = []
        bf = self.b_f
        out.append(
            Check(
                "braking",
                bf > 0.0,
                bf,
                0.0,
                "guaranteed braking b_f = (u_max + min F_r)/m - max d0 must be > 0 m/s^2",
                "lower the declared d0 bound or raise the input limit u_max_g",
            )
        )
        needs_jerk = self.b_l > 0.0
        out.append(
            Check(
                "lead_jerk",
                (not needs_jerk) or math.isfinite(self.lead_rate2),
                self.lead_rate2 if needs_jerk else 0.0,
                math.inf,
                "a braking lead must declare a bound on |d^2 v_l/dt^2| (Bound.rate2) for the "
                "sampled-data margin",
                "give the lead family a finite rate2_bound",
            )
        )
        out.append(
            Check(
                "alpha_dt",
                self.alpha * self.dt <= 1.0 and self.alpha_cap * self.dt <= 1.0,
                max(self.alpha, self.alpha_cap) * self.dt,
                1.0,
                "alpha dt <= 1 (the sampled-data argument)",
                f"use alpha <= {1.0 / self.dt:.4g} /s",
            )
        )
        s2, s1 = self.slack() if bf > 0.0 else (-math.inf, -math.inf)
        dt_max = self.largest_dt()
        out.append(
            Check(
                "dt",
                min(s2, s1) > 0.0,
                self.dt,
                dt_max,
                f"dt = {self.dt:.4g} s within the largest certified period {dt_max:.4g} s for "
                f"the ACC (full braking, tau b_f = {self.tau * max(bf, 0.0):.4g} m/s, must beat "
                "the sampled-data margin)",
                f"use dt <= {dt_max:.4g} s" if dt_max > 0.0 else "no period works: see braking",
            )
        )
        gap = self.gap_bound(nu_v, nu_D, vl_width)
        alpha_max = s2 / gap if gap > 0.0 else math.inf
        out.append(
            Check(
                "alpha_feasible",
                s2 > 0.0 and self.alpha <= alpha_max * (1.0 + 1e-12),
                self.alpha,
                max(alpha_max, 0.0),
                f"alpha times the estimation gap of h ({gap:.4g} m, from the noise and ESO "
                "bounds) must not exceed the full-braking slack, or the QP can become infeasible",
                f"use alpha <= {max(alpha_max, 0.0):.4g} /s (or reduce the noise)",
            )
        )
        numbers_extra: dict[str, float] = {}
        if self.form == "rss":
            # v_l - v enters the headway row directly; its h1 lower estimate loses G1.
            g1 = nu_D + 2.0 * nu_v * self.tau
            w_l = min(vl_width, self.vl_high - self.vl_low)
            loss = w_l + 2.0 * nu_v + math.sqrt(2.0 * max(bf, 0.0) * g1) + self.alpha * g1
            out.append(
                Check(
                    "headway_row",
                    s1 - loss > 0.0,
                    loss,
                    s1,
                    "the headway row must stay feasible at full braking under the lead-speed "
                    f"uncertainty ({w_l:.4g} m/s wide) and the noise",
                    "measure the lead speed, lower the noise or use a smaller dt",
                )
            )
            numbers_extra = {"headway_slack": s1, "headway_loss": loss}
        # Speed caps: where the reverse cap binds (v near -v_max) the stopping rows allow u_max.
        v_act = -self.v_max + (self.A1 + self._bc) / self.alpha_cap
        need = self.tau * self.A1 + self.max_sd_margin() + self._b1
        out.append(
            Check(
                "speed_caps",
                -v_act >= need,
                need,
                -v_act,
                "the reverse-speed cap binds only where the stopping rows leave full throttle",
                "raise v_max or alpha_cap",
            )
        )
        numbers = {
            "b_f": bf,
            "b_l": self.b_l,
            "tau_b_f": self.tau * bf,
            "slack": s2,
            "dt_max": dt_max,
            "sd_margin_max": self.max_sd_margin(),
            "estimation_gap": gap,
            "alpha": self.alpha,
            "alpha_max": alpha_max,
            "A1": self.A1,
            "vdd": self.vdd,
            "v_max": self.v_max,
            **numbers_extra,
        }
        return out, numbers
