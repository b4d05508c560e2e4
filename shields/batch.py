"""The shield for N environments at once: N observers in one numpy update, N QPs in closed form.

:class:`BatchShield` runs the per-step filter of :class:`shields.core.Shield` on arrays: the
same decision, :func:`shields.pipeline.decide`, with its QP, counters and info on columns. It is
built from one single :class:`~shields.core.Shield` (``make_shield(env, method, **settings)``)
and reads every constant from it and from its plant adapter: ESO gains and bounds
(``eso_gamma``, ``eso_hsum``, ``eso_state_error``), the steady-state margin terms, the
sampled-data margin and its Segway look-up table, the barrier and CLF, the viability backup. The
constraint pieces come from the same :mod:`shields.barriers` functions (they are plain
arithmetic, valid on arrays), so the batch and the single shield agree to rounding (tested to
1e-9 relative over full episodes).

The QP has one input (plus the CLF slack on the ACC): its solution is the reference clipped to
the interval where the robust CBF row and the input box hold, with the CLF's penalised slack
handled by the same closed form as the single shield's exact backend. An empty interval gets the
adapter's documented backup input (``PlantAdapter.backup``), evaluated for those sub-envs only.

Methods: every registered method with a batch counterpart (its ``batch`` class,
:class:`shields.methods.BatchMethod`): ``esor`` (outputs only), ``oracle`` and ``nominal``
(privileged: the true state from ``info["state"]``, the oracle also ``info["disturbance"]``).
``dob`` and ``ar`` are not batched.
The ACC's certified barrier runs on arrays through the same
:meth:`shields.acc_certified.ACCStoppingConstraint.bounds` as the single shield; the paper's
braking-distance barrier is not batched (its terms branch per state).

:class:`ShieldedVectorEnv` puts a :class:`BatchShield` in front of an ``esor_gym`` vector env
(:mod:`esor_gym.vector`, ``AutoresetMode.SAME_STEP``): sub-envs that finish an episode get their
observers restarted on the first observation of the next one in the same step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from numpy.typing import NDArray

from shields.core import Shield, ShieldError, float32_action, privileged_inputs
from shields.factory import make_shield
from shields.methods import SHIELD_METHODS, BatchMethod
from shields.pipeline import ArrayOps, decide

__all__ = [
    "BATCH_METHODS",
    "BatchShield",
    "ShieldedVectorEnv",
    "make_batch_shield",
    "prototype_of",
]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: The built-in methods the batch shield runs (a registered method is batched when its class
#: names a ``batch`` counterpart).
BATCH_METHODS: tuple[str, ...] = tuple(
    name for name, cls in SHIELD_METHODS.items() if cls.batch_class() is not None
)


class BatchShield:
    """N shields of one configuration, stepped together on arrays.

    Args:
        shield: a single shield whose configuration and constants are used (never stepped).
        num_envs: batch size N.

    Attributes:
        n_steps, n_interventions, n_infeasible, n_nonfinite, n_overrides: per-env episode
            counters, shape (N,), zeroed for a sub-env when it is reset.
    """

    def __init__(self, shield: Shield, num_envs: int) -> None:
        batch_cls = type(shield._method).batch_class()
        if batch_cls is None:
            batched = [n for n, cls in SHIELD_METHODS.items() if cls.batch_class() is not None]
            raise ShieldError(
                f"method {shield.method!r} is not batched; valid: {', '.join(batched)}"
            )
        ad = shield.adapter
        if ad.unknown_rate_term:
            raise ShieldError(
                "the batch shield supports the ACC's certified and headway barriers only"
            )
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ShieldError(f"num_envs must be a positive int, got {num_envs!r}")
        self.single = shield
        self.adapter = ad
        #: as :attr:`shields.core.Shield.applied_input`, on ``(N,)`` columns
        self.applied_input: Callable[[Any], Any] | None = None
        self.method = shield.method
        self.privileged = shield.privileged
        self.num_envs = N = num_envs
        self.u_max = shield.u_max
        self._half_dt = shield._half_dt
        self._omega_err = shield._omega_err
        self._interval = shield._interval
        self._lead_accel_term = False  # refused above (the braking barrier)
        self.certificate = shield.certificate
        self.start_certified = np.ones(N, dtype=bool)
        self.n_uncertified_starts = 0
        self._ops = ArrayOps(N)  # shields.pipeline's primitives, on columns
        self._solver = None  # the closed forms only
        self.record = False
        self.records: list[dict[str, Any]] = []
        self._override = np.zeros(N, dtype=bool)
        self._ready = np.zeros(N, dtype=bool)
        self._n_outputs = ad.n_outputs
        self.reset_counters()
        self._method: BatchMethod = batch_cls(self, shield._method)

    # The configuration is the single shield's, read through (a change to it reaches the batch).
    @property
    def clf(self) -> bool:
        return self.single.clf

    @property
    def sampled_data(self) -> bool:
        return self.single.sampled_data

    @property
    def timing(self) -> bool:
        return self.single.timing

    @timing.setter
    def timing(self, value: bool) -> None:
        self.single.timing = bool(value)

    # -- episodes ------------------------------------------------------------------------------
    def reset_counters(self, mask: BoolArray | None = None) -> None:
        """Zero the per-env episode counters (of the sub-envs in ``mask``, default all)."""
        N = self.num_envs
        if mask is None or not hasattr(self, "n_steps"):
            self.n_steps = np.zeros(N, dtype=np.int64)
            self.n_interventions = np.zeros(N, dtype=np.int64)
            self.n_infeasible = np.zeros(N, dtype=np.int64)
            self.n_nonfinite = np.zeros(N, dtype=np.int64)
            self.n_overrides = np.zeros(N, dtype=np.int64)
            self._override[:] = False
            return
        for c in (
            self.n_steps,
            self.n_interventions,
            self.n_infeasible,
            self.n_nonfinite,
            self.n_overrides,
        ):
            c[mask] = 0
        self._override[mask] = False

    def reset(
        self,
        y0: Any,
        mask: BoolArray | None = None,
        *,
        state: Any = None,
        disturbance: Any = None,
    ) -> None:
        """Start new episodes from the first measurements ``y0`` (N, n_y) of the sub-envs in
        ``mask`` (default all): ESOs at ``(y0, 0, ..., 0)``, counters zeroed."""
        y = self._check_y(y0)
        m = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if self.privileged:
            self._check_state(state)
        self._method.reset(y, m)
        self.reset_counters(m)
        self._ready |= m
        if self._interval:
            ycols = [y[:, j] for j in range(self._n_outputs)]
            h_lo = self._method.interval_bounds(ycols, state, None, first=True)[2]
            ok = np.asarray(h_lo >= 0.0)
            self.start_certified[m] = ok[m]
            self.n_uncertified_starts += int(np.count_nonzero(m & ~ok))

    # -- the per-step filter -------------------------------------------------------------------
    def filter(
        self, y: Any, u_ref: Any, *, state: Any = None, disturbance: Any = None
    ) -> tuple[FloatArray, dict[str, Any]]:
        """Safe inputs (N,) [physical units] for the references ``u_ref`` (N,) and an info dict.

        ``Shield.filter`` per sub-env, on arrays: same estimate, constraint, margins, QP and
        observer update. Non-finite references count as no reference (0) and are flagged.
        """
        if not self._ready.all():
            raise ShieldError("BatchShield.filter called before reset(y0) of every sub-env")
        yv = self._check_y(y)
        ycols = [yv[:, j] for j in range(self._n_outputs)]  # columns, not sub-envs
        r = np.array(u_ref, dtype=np.float64).reshape(self.num_envs)
        nonfinite = ~np.isfinite(r)
        r[nonfinite] = 0.0
        self.n_nonfinite += nonfinite
        return decide(self, ycols, r, nonfinite, state, disturbance)

    def _clf_argmin(self, r: Any, clf_row: tuple[Any, Any]) -> Any:
        """The single shield's CLF-QP minimiser (:func:`shields.core.clf_argmin`), on columns."""
        return self.single._clf_argmin(r, clf_row)

    # -- checks --------------------------------------------------------------------------------
    def _check_y(self, y: Any) -> FloatArray:
        arr = np.asarray(y, dtype=np.float64)
        shape = (self.num_envs, self._n_outputs)
        if arr.shape != shape:
            raise ShieldError(f"measurements y must have shape {shape}, got {arr.shape}")
        if not np.isfinite(arr).all():
            raise ShieldError("measurements y must be finite")
        return arr

    def _check_state(self, state: Any) -> FloatArray:
        if state is None:
            raise ShieldError(
                f"method {self.method!r} is privileged: pass the true states "
                "(state=info['state']); only 'esor' works from outputs alone"
            )
        arr = np.asarray(state, dtype=np.float64)
        shape = (self.num_envs, self.adapter.n_state)
        if arr.shape != shape:
            raise ShieldError(f"state must have shape {shape}, got {arr.shape}")
        return arr

    def _check_disturbance(self, disturbance: Any) -> FloatArray:
        if disturbance is None:
            raise ShieldError("method 'oracle' needs the true disturbances (info['disturbance'])")
        return np.asarray(disturbance, dtype=np.float64)


def prototype_of(env: gym.Env | VectorEnv) -> gym.Env:
    """The single ``esor_gym`` env that configures a batch shield for ``env``.

    ``env``: a single env; an ``esor_gym`` vector env (its ``prototype``); or a gymnasium
    ``SyncVectorEnv`` of ``esor_gym`` envs, which must all be configured alike (plant, period,
    declared bounds, noise, parameters) and wrapped only in wrappers the shield sees through.
    Anything else (e.g. ``AsyncVectorEnv``, whose sub-envs live in other processes) raises
    :class:`ShieldError` naming the supported kinds.
    """
    from shields.wrappers import check_inner_wrappers

    if not isinstance(env, VectorEnv):
        return env
    proto = getattr(env.unwrapped, "prototype", None)
    if proto is not None:
        return proto
    if isinstance(env.unwrapped, gym.vector.SyncVectorEnv):
        subs = env.unwrapped.envs
        for e in subs:
            check_inner_wrappers(e)
        keys = [_config_key(e.unwrapped) for e in subs]
        if any(k != keys[0] for k in keys[1:]):
            raise ShieldError(
                "the SyncVectorEnv's sub-envs are configured differently (plant, dt, declared "
                "bounds, noise or parameters); one batch shield serves identical plants only"
            )
        return subs[0]
    raise ShieldError(
        f"the batch shield supports esor_gym's native vector envs (gym.make_vec(..., "
        f"vectorization_mode='vector_entry_point')) and gymnasium's SyncVectorEnv; got "
        f"{type(env.unwrapped).__name__}"
    )


def _config_key(base: Any) -> tuple[Any, ...]:
    """What a shield is built from, to compare the sub-envs of a SyncVectorEnv."""
    return (
        type(base),
        base.dt,
        tuple(sorted(base.disturbance_bounds.items())),
        tuple(base.noise_bound),
        base.model.params,
        base.true_model.params,
        getattr(base, "lead_speed_measured", None),
        getattr(base, "disturbance_norm_bound", None),
    )


def make_batch_shield(
    env: gym.Env | VectorEnv, num_envs: int, method: str = "esor", **settings: Any
) -> BatchShield:
    """A :class:`BatchShield` of ``num_envs`` shields configured as ``make_shield(env, ...)``.

    ``env`` is a single ``esor_gym`` env or a vector env (see :func:`prototype_of`).
    """
    return BatchShield(make_shield(prototype_of(env), method, **settings), num_envs)


class ShieldedVectorEnv(VectorWrapper):
    """Filter every action of an ``esor_gym`` vector env through a :class:`BatchShield`.

    ``ShieldedVectorEnv(venv, method="esor", **settings)``; the settings are those of
    :func:`shields.make_shield`. Like :class:`shields.SafetyShield` per sub-env: actions are
    normalised, ``info["shield"]`` holds the per-env records as arrays (``u_ref`` and
    ``u_safe`` normalised) and the counters ``interventions``, ``infeasible``, ``nonfinite``,
    ``steps`` (values before an autoreset zeroes them). Needs ``AutoresetMode.SAME_STEP``.
    """

    def __init__(self, env: VectorEnv, method: str = "esor", **settings: Any) -> None:
        super().__init__(env)
        if env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ShieldError(
                "ShieldedVectorEnv needs a vector env with AutoresetMode.SAME_STEP (the "
                "observers restart on the first observation of the next episode in the same "
                "step), e.g. gym.vector.SyncVectorEnv(fns, autoreset_mode="
                "gym.vector.AutoresetMode.SAME_STEP); esor_gym's native vector envs use it"
            )
        proto = prototype_of(env)
        self.shield = BatchShield(make_shield(proto, method, **settings), env.num_envs)
        self.u_max = float(proto.unwrapped.u_max)  # type: ignore[attr-defined]
        self.shield.applied_input = float32_action(self.u_max)
        self._obs: Any = None
        self._info: dict[str, Any] = {}
        self._action = np.empty((env.num_envs, 1), dtype=np.float32)

    def reset(
        self, *, seed: Any = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        mask = None if options is None else options.get("reset_mask")
        obs, info = self.env.reset(seed=seed, options=options)
        sh = self.shield
        sh.reset(obs, mask, **self._privileged(info))
        info["shield"] = {
            "certified": sh.certificate.certified,
            "start_certified": sh.start_certified.copy(),
        }
        self._obs, self._info = obs, info
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._obs is None:
            raise ShieldError("ShieldedVectorEnv.step called before reset()")
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(
                f"actions must be a float array of shape ({self.num_envs}, 1), got {actions!r}"
            ) from None
        if a.shape not in ((self.num_envs, 1), (self.num_envs,)):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, 1) or ({self.num_envs},), got {a.shape}"
            )
        a = a.reshape(self.num_envs)
        u, sinfo = self.shield.filter(self._obs, a * self.u_max, **self._privileged(self._info))
        a_safe = u / self.u_max
        self._action[:, 0] = a_safe  # float32, as SafetyShield hands the action to the env
        obs, reward, terminated, truncated, info = self.env.step(self._action)
        sh = self.shield
        sinfo["u_ref"] = sinfo["u_ref"] / self.u_max
        sinfo["u_safe"] = a_safe
        sinfo["interventions"] = sh.n_interventions.copy()
        sinfo["infeasible"] = sh.n_infeasible.copy()
        sinfo["nonfinite"] = sh.n_nonfinite.copy()
        sinfo["steps"] = sh.n_steps.copy()
        sinfo["certified"] = sh.certificate.certified
        sinfo["start_certified"] = sh.start_certified.copy()
        info["shield"] = sinfo
        done = terminated | truncated
        if done.any():  # SAME_STEP: obs rows of finished sub-envs start their next episode
            sh.reset(obs, done, **self._privileged(info))
        self._obs, self._info = obs, info
        return obs, reward, terminated, truncated, info

    def _privileged(self, info: dict[str, Any]) -> dict[str, Any]:
        return privileged_inputs(self.shield.privileged, info)
