"""Build a shield from an environment: model, declared bounds and ``dt`` come from the env.

Every setting can be overridden by keyword; an unknown keyword raises ``TypeError`` naming the
valid ones, an unknown method or margin mode raises :class:`shields.ShieldError`. The shield's
:class:`~shields.certificate.Certificate` is computed here and enforced by ``certify``:
``"raise"`` (default) raises :class:`~shields.certificate.UncertifiedError` naming every
violated condition and its fix, ``"warn"`` warns, ``"off"`` is silent.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym

from esor_gym.disturbances import Bound
from esor_gym.envs.acc import ACCEnv
from esor_gym.envs.segway import SegwayEnv
from esor_gym.plants.acc import SPEED_LIMIT, ACCParams, drag_mismatch
from shields.certificate import CERTIFY_MODES, Check, enforce
from shields.core import Shield, ShieldError
from shields.methods import method_class
from shields.plants import ACCAdapter, SegwayAdapter

__all__ = ["ACC_DEFAULTS", "SEGWAY_DEFAULTS", "SHIELD_DEFAULTS", "make_shield"]

#: Shield settings common to both plants (see :class:`shields.core.Shield`).
SHIELD_DEFAULTS: dict[str, Any] = {
    "margin": None,
    "omega_c": None,
    "k_b": 10.0,
    "ar_gain": 10.0,
    "sampled_data": True,
    "clf": False,
    "clf_weight": 1e-3,
    "qp_backend": "exact",
    "record": False,
    "bound_T": None,
    "timing": False,
}
#: ACC adapter settings. The internal parts of the ESOs' total disturbances are bounded by
#: the adapter itself (``ESOChannel.internal_rate``), so ``rate_scale`` stays 1.
ACC_DEFAULTS: dict[str, Any] = {
    "alpha": None,
    "barrier": "certified",
    "v_max": SPEED_LIMIT,
    "lead_jerk_bound": 2.0,
    "clf_rate": 5.0,
    "rate_scale": 1.0,
    "alpha_cap": 1.0,
}
#: Segway adapter settings. ``rate_scale`` 1.1: each ESO's total disturbance adds to d1/d2 the
#: model evaluated at the estimate instead of the state, f(x) - f(xhat); with the known part
#: evaluated mid-period (see ``SegwayAdapter.known_parts``) the estimation errors stay near
#: 0.01 m/s and rad/s and this part changes slowly; on the paper scenario the measured errors
#: reach 0.94 of the bound at scale 1.0, and 1.1 leaves room for the random families.
SEGWAY_DEFAULTS: dict[str, Any] = {
    "alpha1": 5.0,
    "alpha2": 5.0,
    "omega_max": 3.0,
    "v_max": 6.0,
    "phi_slack": 0.05,
    "v_on": None,
    "v_off": None,
    "viability_backup": True,
    "backup_weight": 1.0,
    "samples": 200_000,
    "safety_factor": 1.2,
    "rate_scale": 1.1,
}


def make_shield(
    env: gym.Env, method: str = "esor", *, certify: str = "raise", **settings: Any
) -> Shield:
    """A :class:`~shields.core.Shield` for ``env`` (an ``esor_gym`` env, wrapped or not).

    Args:
        env: ``esor_gym/ACC-v0`` or ``esor_gym/Segway-v0`` (any wrappers around it).
        method: one of ``esor``, ``nominal``, ``oracle``, ``dob``, ``ar`` or a method added with
            :func:`shields.methods.register`.
        certify: ``"raise"`` (default): an uncertifiable configuration raises
            :class:`~shields.certificate.UncertifiedError`; ``"warn"``: it warns and runs;
            ``"off"``: it runs silently. The certificate is ``shield.certificate`` either way.
        **settings: overrides of :data:`SHIELD_DEFAULTS` and of the plant's defaults
            (:data:`ACC_DEFAULTS` or :data:`SEGWAY_DEFAULTS`); ``bounds`` overrides the
            disturbance bounds (a mapping channel -> :class:`esor_gym.Bound`); ``dt`` the
            shield's period: the env's (default) or a whole multiple ``k`` of it, for a loop
            that holds each decision for ``k`` env steps (:class:`shields.SafetyShield`
            decides every step and takes the env's).
    """
    method_class(method)  # an unknown name raises, listing the registered ones
    if certify not in CERTIFY_MODES:
        raise ShieldError(f"unknown certify mode {certify!r}; valid: {', '.join(CERTIFY_MODES)}")
    base = env.unwrapped
    if isinstance(base, ACCEnv):
        plant_defaults = ACC_DEFAULTS
    elif isinstance(base, SegwayEnv):
        plant_defaults = SEGWAY_DEFAULTS
    else:
        from esor_gym.model import ControlAffineModel

        hint = (
            "; its plant is a ControlAffineModel: use SafetyShield.from_model(env, "
            "env.unwrapped.model, ...) or shields.model_shield.ModelShield"
            if isinstance(getattr(base, "model", None), ControlAffineModel)
            else ""
        )
        raise TypeError(
            f"make_shield needs an esor_gym ACC or Segway environment, got "
            f"{type(base).__name__}{hint}"
        )
    valid = {**SHIELD_DEFAULTS, **plant_defaults, "bounds": None, "dt": None}
    unknown = sorted(set(settings) - set(valid))
    if unknown:
        raise TypeError(
            f"unknown shield setting(s) {', '.join(unknown)}; valid: {', '.join(sorted(valid))}"
        )
    cfg = {**SHIELD_DEFAULTS, **plant_defaults, "bounds": None, "dt": None, **settings}
    bounds: dict[str, Bound] = dict(cfg.pop("bounds") or base.disturbance_bounds)
    dt = _shield_period(cfg.pop("dt"), float(base.dt))
    rate_scale = cfg.pop("rate_scale")
    shield_cfg = {k: cfg.pop(k) for k in SHIELD_DEFAULTS}
    noise = tuple(float(v) for v in base.noise_bound)
    mismatch: list[Check] = []
    if isinstance(base, ACCEnv):
        internal, mismatch = _acc_mismatch(
            base.model.params, base.true_model.params, cfg, bounds["d0"].magnitude
        )
        adapter: ACCAdapter | SegwayAdapter = ACCAdapter(
            base.model,
            bounds,
            dt,
            lead_speed_measured=base.lead_speed_measured,
            noise=noise,
            internal=internal,
            **cfg,
        )
    else:
        if base.model.params != base.true_model.params:
            mismatch = [_mismatch_check(base.model.params, base.true_model.params)]
        adapter = SegwayAdapter(
            base.model, bounds, dt, noise=noise, norm_bound=base.disturbance_norm_bound, **cfg
        )
    shield = Shield(adapter, method, rate_scale=rate_scale, **shield_cfg)
    if mismatch:
        shield.add_checks(mismatch)
    enforce(shield.certificate, certify)
    return shield


def _shield_period(dt: Any, env_dt: float) -> float:
    """The shield's period: the env's, or a whole multiple of it (the caller holds the input).

    Raises :class:`ShieldError` for a non-positive period or one that is no whole multiple of
    the env's: the shield's observers and margins are built for the period at which they run.
    """
    if dt is None:
        return env_dt
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ShieldError(f"dt must be a number of seconds, got {dt!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ShieldError(f"dt must be a positive period [s], got {dt!r}")
    k = round(value / env_dt)
    if k < 1 or abs(value - k * env_dt) > 1e-9 * value:
        raise ShieldError(
            f"dt = {value:g} s is no whole multiple of the environment's period {env_dt:g} s; "
            "leave dt unset (the shield decides every env step) or use a multiple k * dt and "
            "hold each decision for k env steps"
        )
    return k * env_dt


def _differing(nominal: Any, true: Any) -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(nominal)
        if getattr(nominal, f.name) != getattr(true, f.name)
    ]


def _mismatch_check(nominal: Any, true: Any, allowed: tuple[str, ...] = ()) -> Check:
    names = [n for n in _differing(nominal, true) if n not in allowed]
    detail = ", ".join(
        f"{n}: {getattr(true, n)!r} vs nominal {getattr(nominal, n)!r}" for n in names
    )
    return Check(
        "model_mismatch",
        not names,
        math.nan,
        math.nan,
        "the true parameters must equal the nominal ones"
        + (f" except {', '.join(allowed)}" if allowed else "")
        + (f" ({detail})" if detail else "")
        + ": a mismatch in a parameter that scales the input puts (g - g_nominal) u into the "
        "total disturbance, whose rate the input's jumps leave unbounded",
        "use nominal_params=params, or certify='warn' for a mismatch study",
    )


def _acc_mismatch(
    nominal: ACCParams, true: ACCParams, cfg: dict[str, Any], d0_max: float
) -> tuple[Bound | None, list[Check]]:
    """The declared drag mismatch of the ACC as a :class:`Bound` of the speed channel's internal
    disturbance ``(F_nominal(v) - F_true(v)) / m`` over ``|v| <= v_max``, and a check that
    nothing else differs (drag does not scale the input; its rate is ``|dF/dv| |dv/dt| / m``)."""
    drag = ("f0", "f1", "f2")
    names = _differing(nominal, true)
    if not names:
        return None, []
    check = _mismatch_check(nominal, true, allowed=drag)
    if not check.passed:
        return None, [check]
    internal = drag_mismatch(nominal, true, d0_max, float(cfg.get("v_max", SPEED_LIMIT)))
    return internal, [check]
