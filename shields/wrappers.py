"""The shield as a Gymnasium wrapper and as a filter around any policy.

Both speak the environment's normalised action units (``[-1, 1]``, scaled by ``u_max``); the
shield works in physical units inside. The ESOR shield sees only the observation (the measured
outputs); a privileged baseline (``nominal``, ``oracle``, ``dob``, ``ar``) is handed the true
state from ``info["state"]`` (and the oracle ``info["disturbance"]``), and says so in its name.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from shields.core import Shield, ShieldError, float32_action, privileged_inputs
from shields.factory import make_shield

__all__ = [
    "TRANSPARENT_WRAPPERS",
    "ModelSafetyShield",
    "ModelShieldedVectorEnv",
    "SafetyShield",
    "ShieldedPolicy",
    "check_inner_wrappers",
    "with_rounding",
]


#: Wrappers the shield sees through: they change neither the input the plant receives nor the
#: outputs the shield reads, nor when episodes start (rewards, statistics, rendering, limits;
#: ``ClipAction`` is the identity on the shield's actions, which lie in [-1, 1]).
TRANSPARENT_WRAPPERS: tuple[type, ...] = (
    gym.wrappers.TimeLimit,
    gym.wrappers.OrderEnforcing,
    gym.wrappers.PassiveEnvChecker,
    gym.wrappers.RecordEpisodeStatistics,
    gym.wrappers.RecordVideo,
    gym.wrappers.HumanRendering,
    gym.wrappers.RenderCollection,
    gym.wrappers.ClipReward,
    gym.wrappers.NormalizeReward,
    gym.wrappers.TransformReward,
    gym.wrappers.ClipAction,
)


def check_inner_wrappers(env: gym.Env) -> None:
    """Refuse wrappers between the shield and the ``esor_gym`` env that it cannot see through.

    The shield must know the physical input the plant receives and the physical outputs it
    reads: a wrapper that rescales actions, transforms observations, repeats actions or resets
    episodes by itself would make it certify the wrong thing. Allowed are
    :data:`TRANSPARENT_WRAPPERS`, SB3's ``Monitor`` and any wrapper class with
    ``shield_transparent = True`` (a promise that it changes neither). Raises
    :class:`~shields.core.ShieldError` naming the wrapper and where to put it instead.
    """
    e = env
    while isinstance(e, gym.Wrapper):
        ok = isinstance(e, TRANSPARENT_WRAPPERS) or getattr(e, "shield_transparent", False)
        if not ok and type(e).__module__.startswith("stable_baselines3.common.monitor"):
            ok = True
        if not ok:
            name = type(e).__name__
            raise ShieldError(
                f"the shield cannot see through {name} below it: it would filter actions and "
                "read observations in units the plant does not use. Put it outside: "
                f"{name}(SafetyShield(env, ...), ...) (only {', '.join(_transparent_names())} "
                "and SB3's Monitor may sit between the shield and the esor_gym env)"
            )
        e = e.env


def _transparent_names() -> list[str]:
    return [w.__name__ for w in TRANSPARENT_WRAPPERS]


def _reference(action: Any, u_max: float) -> float:
    """The policy's action as a physical reference; raises on a wrong type or shape, keeps
    non-finite numbers (the shield counts them and filters with no reference)."""
    if isinstance(action, np.ndarray) and action.shape == (1,) and action.dtype.kind in "fiu":
        return float(action[0]) * u_max  # float() copies: SB3 reuses the array it passed
    if action is None:
        raise TypeError("action is None: pass a float array of shape (1,) in [-1, 1]")
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(
            f"action must be a number or a float array of shape (1,), got {action!r}"
        ) from None
    if arr.size != 1 or arr.ndim > 1:
        raise ValueError(f"action must have shape (1,) (one input), got shape {arr.shape}")
    return float(arr.reshape(())) * u_max


def _reset_info(shield: Any) -> dict[str, Any]:
    """``info["shield"]`` at a reset: the certificate and whether this start is inside."""
    return {
        "certified": shield.certificate.certified,
        "start_certified": shield.start_certified,
        "uncertified_starts": shield.n_uncertified_starts,
    }


def _add_counters(sinfo: dict[str, Any], shield: Any) -> dict[str, Any]:
    """The episode's counters and the certificate flags, added to a step's shield info."""
    sinfo["interventions"] = shield.n_interventions
    sinfo["infeasible"] = shield.n_infeasible
    sinfo["nonfinite"] = shield.n_nonfinite
    sinfo["steps"] = shield.n_steps
    sinfo["certified"] = shield.certificate.certified
    sinfo["start_certified"] = shield.start_certified
    return sinfo


class SafetyShield(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action of the wrapped ``esor_gym`` environment through a shield.

    ``SafetyShield(env, method="esor", **settings)``: the shield is built by
    :func:`shields.make_shield` from the environment (model, disturbance bounds, ``dt``);
    ``settings`` override its defaults. Each ``step`` receives the policy's action, filters it,
    applies the safe action and adds ``info["shield"]``:

    ==================  ==================================================================
    key                 meaning
    ==================  ==================================================================
    u_ref, u_safe       the policy's and the applied action (normalised units)
    intervened          the shield changed the (clipped) action
    feasible            the QP was feasible (else the documented backup was applied)
    slack               CLF relaxation, or the constraint violation of the backup
    h_hat, margin       barrier value at the estimate; total margin subtracted
    estimates           the shield's state and disturbance estimates
    solve_time          seconds spent in the QP (only with ``timing=True``)
    nonfinite_ref       the policy's action was NaN/inf (treated as no reference)
    override            the viability backup law replaced the reference (Segway)
    certified           the shield's certificate holds (``shield.certificate``)
    start_certified     this episode started inside the certified set (also in ``reset``'s
                        info, with ``uncertified_starts``, the count so far)
    interventions, ...  per-episode counters: interventions, infeasible, nonfinite, steps
    ==================  ==================================================================
    """

    def __init__(self, env: gym.Env, method: str = "esor", **settings: Any) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, method=method, **settings)
        gym.Wrapper.__init__(self, env)
        check_inner_wrappers(env)
        if settings.get("dt") is not None and settings["dt"] != env.unwrapped.dt:  # type: ignore[attr-defined]
            raise ShieldError(
                f"SafetyShield decides at every step of the env (dt = "
                f"{env.unwrapped.dt:g} s); leave dt unset, or use make_shield(env, dt=k * dt) "  # type: ignore[attr-defined]
                "in a loop that holds each decision for k steps"
            )
        self.shield: Shield = make_shield(env, method, **settings)
        self.u_max = float(env.unwrapped.u_max)  # type: ignore[attr-defined]
        # the observers absorb the input the env applies for the float32 action it gets
        self.shield.applied_input = float32_action(self.u_max)
        # The policy's actions are references in the plant's normalised units (a ClipAction
        # below widens the space it shows to the reals; the shield's stays [-1, 1]).
        self.action_space = env.unwrapped.action_space
        self._obs: Any = None
        self._info: dict[str, Any] = {}

    @classmethod
    def from_model(cls, env: gym.Env, model: Any, **kwargs: Any) -> ModelSafetyShield:
        """Shield any env from its outputs, given its plant as a ``ControlAffineModel``.

        ``SafetyShield.from_model(env, model, outputs=..., action_to_input=...,
        input_to_action=..., method="esor", **settings)``; see :class:`ModelSafetyShield`.
        """
        return ModelSafetyShield(env, model, **kwargs)

    @property
    def method(self) -> str:
        return self.shield.method

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        sh = self.shield
        sh.reset(obs, **self._privileged(info))
        info["shield"] = _reset_info(sh)
        self._obs, self._info = obs, info
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise ShieldError("SafetyShield.step called before reset()")
        u_ref = _reference(action, self.u_max)  # copies: SB3 reuses the array it passed
        u, sinfo = self.shield.filter(self._obs, u_ref, **self._privileged(self._info))
        a_safe = u / self.u_max
        obs, reward, terminated, truncated, info = self.env.step(
            np.array((a_safe,), dtype=np.float32)
        )
        sh = self.shield
        sinfo["u_ref"] = sinfo["u_ref"] / self.u_max
        sinfo["u_safe"] = a_safe
        info["shield"] = _add_counters(sinfo, sh)
        self._obs, self._info = obs, info
        return obs, reward, terminated, truncated, info

    def _privileged(self, info: dict[str, Any]) -> dict[str, Any]:
        return privileged_inputs(self.shield.privileged, info)


class ShieldedPolicy:
    """A policy with the shield in front of its output: works around any callable or SB3 model.

    ``policy`` is a callable ``obs -> action`` or an object with SB3's
    ``predict(obs, deterministic=...) -> (action, state)``. ``act(obs)`` (or ``predict``)
    returns the safe action in normalised units, for one environment.

    Episode boundaries, which restart the shield's observers on the episode's first
    observation, are taken from (in this order): an explicit :meth:`reset`; the
    ``episode_start`` flags SB3 passes to ``predict`` (``evaluate_policy`` does); the first
    call ever. In a plain loop, call ``reset(obs)`` after every ``env.reset()``, or pass
    ``episode_start=True`` with its first observation.

    ``predict`` accepts SB3's batched observations of one environment (shape ``(1, n)``) and
    then returns actions of shape ``(1, 1)``, so the object is a drop-in policy for
    ``stable_baselines3.common.evaluation.evaluate_policy``. Privileged baselines need
    ``true_state=`` (and the oracle ``disturbance=``) on every ``act`` call, from the
    environment's ``info``; ``predict`` has no info and refuses them.

    Example::

        shield = make_shield(env, "esor")
        safe = ShieldedPolicy(model, shield)
        obs, info = env.reset(seed=0)
        safe.reset(obs)
        obs, *_ = env.step(safe.act(obs))
    """

    def __init__(self, policy: Any, shield: Shield, *, deterministic: bool = True) -> None:
        if hasattr(policy, "predict"):
            self._act: Callable[[Any], Any] = lambda o: policy.predict(
                o, deterministic=deterministic
            )[0]
        elif callable(policy):
            self._act = policy
        else:
            raise TypeError("policy must be callable or have an SB3-style predict()")
        self.shield = shield
        # act() hands the env a float32 action: the observers absorb what it applies
        shield.applied_input = float32_action(shield.u_max)
        self.last_info: dict[str, Any] = {}
        self._started = False

    def reset(self, obs: Any, *, true_state: Any = None, disturbance: Any = None) -> None:
        """Restart the shield's observers from the episode's first observation."""
        self.shield.reset(obs, state=true_state, disturbance=disturbance)
        self._started = True

    def act(
        self,
        obs: Any,
        *,
        true_state: Any = None,
        disturbance: Any = None,
        episode_start: bool = False,
    ) -> np.ndarray:
        """The safe action for ``obs`` (normalised, shape (1,), float32).

        ``episode_start=True`` (or the first call ever) restarts the observers with ``obs``.
        """
        if episode_start or not self._started:
            self.reset(obs, true_state=true_state, disturbance=disturbance)
        u_max = self.shield.u_max
        u_ref = _reference(self._act(obs), u_max)
        u, info = self.shield.filter(obs, u_ref, state=true_state, disturbance=disturbance)
        self.last_info = info
        return np.array([u / u_max], dtype=np.float32)

    def predict(
        self, obs: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, None]:
        """SB3-compatible ``predict`` for one environment (``state`` is SB3's RNN state).

        ``obs`` of shape ``(n,)`` or SB3's batched ``(1, n)``; ``episode_start`` a bool or
        SB3's array of one flag. Returns the action in the same layout.
        """
        if self.shield.privileged:
            raise ShieldError(
                f"method {self.shield.method!r} is privileged and predict() has no info with "
                "the true state: use SafetyShield around the env, or act(obs, true_state=...)"
            )
        arr = np.asarray(obs)
        n = self.shield.adapter.n_outputs
        batched = arr.ndim == 2
        if batched and arr.shape[0] != 1:
            raise ShieldError(
                f"ShieldedPolicy filters one environment; got {arr.shape[0]} observations. "
                "For a vector env use shields.batch.ShieldedVectorEnv"
            )
        single = arr[0] if batched else arr
        if single.shape != (n,):
            raise ShieldError(f"observation must have shape ({n},) or (1, {n}), got {arr.shape}")
        start = False
        if episode_start is not None:
            start = bool(np.asarray(episode_start).reshape(-1)[0])
        action = self.act(single, episode_start=start)
        return (action.reshape(1, 1) if batched else action), None


def _affine_maps(
    space: gym.Space, low: np.ndarray, high: np.ndarray, num_envs: int | None = None
) -> tuple[Callable[[Any], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
    """The affine maps between a Box action space and the model's input box (both ways), for
    one env's actions or, with ``num_envs``, a vector env's ``(N, m)`` rows; an action of
    another shape or type is refused by name."""
    if not isinstance(space, gym.spaces.Box) or space.shape != low.shape:
        raise ShieldError(
            f"the env's action space {space} is not a Box of shape {low.shape}: pass "
            "action_to_input= and input_to_action= to say how actions and inputs relate"
        )
    a_lo, a_hi = space.low.astype(np.float64), space.high.astype(np.float64)
    if not (np.all(np.isfinite(a_lo)) and np.all(np.isfinite(a_hi))):
        raise ShieldError(
            "the action space is unbounded: pass action_to_input= and input_to_action="
        )
    scale = (high - low) / (a_hi - a_lo)
    dtype = space.dtype

    m = low.shape[0]
    shape = low.shape if num_envs is None else (num_envs, m)
    # one input: a scalar per env passes too (a single env's number, a vector env's (N,))
    loose = (() if num_envs is None else (num_envs,)) if m == 1 else None

    def to_input(action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError(f"action must be numbers of shape {shape}, got {action!r}") from None
        if a.shape != shape:
            if a.shape != loose:
                raise ValueError(
                    f"action must have shape {shape} (the env's action space), got {a.shape}"
                )
            a = a.reshape(shape)
        return low + (a - a_lo) * scale

    def to_action(u: np.ndarray) -> np.ndarray:
        return (a_lo + (u - low) / scale).astype(dtype)

    return to_input, to_action


def _control_period(given: Any, declared: Any, holder: str) -> float:
    """The shield's period: the env's declared ``dt``, or ``dt=`` where it declares none. A
    ``dt=`` that differs from the declared one is refused: the certificate and the observers
    would describe a period the plant does not run at."""
    if declared is None:
        if given is None:
            raise ShieldError(
                f"the {holder} declares no dt: pass dt= (the control period the shield runs at)"
            )
        return float(given)
    if given is not None and not math.isclose(float(given), float(declared), rel_tol=1e-12):
        raise ShieldError(
            f"dt={given!r} differs from the {holder}'s control period {declared!r}: the shield "
            "must run at the plant's period; drop dt= (it is read from the env)"
        )
    return float(declared)


def _action_rounding(space: gym.Space, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Bound of ``|u_applied - u|`` per input for :func:`_affine_maps`' round trip: the
    action's rounding to the Box's dtype (half an ulp of its largest value, times the map's
    scale; a whole action step for an integer Box, whose cast truncates) plus a few float64
    ulps of the input."""
    assert isinstance(space, gym.spaces.Box)
    a_lo, a_hi = space.low.astype(np.float64), space.high.astype(np.float64)
    scale = np.abs((high - low) / (a_hi - a_lo))
    tiny = 2.0**-50 * np.maximum(np.abs(low), np.abs(high))
    if space.dtype.kind != "f":  # the cast to an integer truncates: up to one action step
        return scale + tiny
    half_ulp = 0.5 * float(np.finfo(space.dtype).eps)
    biggest = np.maximum(np.abs(a_lo), np.abs(a_hi))
    return scale * half_ulp * biggest + tiny


def _action_maps(
    space: gym.Space,
    model: Any,
    num_envs: int | None,
    action_to_input: Callable[[Any], Any] | None,
    input_to_action: Callable[[Any], Any] | None,
    settings: dict[str, Any],
) -> tuple[Callable[[Any], Any], Callable[[Any], Any]]:
    """The maps between the env's actions and the model's inputs: the user's pair, or the
    default affine ones (:func:`_affine_maps`), whose rounding then becomes the shield's
    ``input_rounding`` unless ``settings`` give one."""
    if (action_to_input is None) != (input_to_action is None):
        raise ShieldError("give both action_to_input= and input_to_action=, or neither")
    if action_to_input is not None and input_to_action is not None:
        return action_to_input, input_to_action
    to_input, to_action = _affine_maps(space, model.input_low, model.input_high, num_envs)
    settings.setdefault(
        "input_rounding", _action_rounding(space, model.input_low, model.input_high)
    )
    return to_input, to_action


def _model_start(
    shield: Any, start: Any, start_state: Callable[[Any], Any] | None, rows: str
) -> Any:
    """The model state of a start asked for with ``reset(options={"initial_state": ...})``:
    ``start_state(start)`` where given; the start itself where it has the model's ``n``
    entries; a start the model's state does not match is refused where the shield would
    check it (``start_at_rest`` with ``esor``; a model with more states than the env, such as
    the ACC's lead speed as a state, needs the map). For a vector env ``start`` is what the
    option holds, one start or an ``(N, n_env)`` array, and the map returns ``(n,)`` or
    ``(N, n)``."""
    if start is None:
        return None
    if start_state is not None:
        return start_state(start)
    n = shield.model.n
    shape = np.shape(start)
    if shield.checks_start and (not shape or shape[-1] != n):
        names = ", ".join(shield.model.state_names)
        raise ShieldError(
            f"reset's initial_state has shape {shape}, but the model {shield.model.name!r} has "
            f"{n} states ({names}){rows}: pass start_state= (initial_state -> the model's "
            "state), which start_at_rest checks"
        )
    return start


def _check_settings(settings: dict[str, Any]) -> None:
    """Refuse settings :class:`~shields.model_shield.ModelShield` does not take, naming the
    valid ones (its own TypeError names neither the wrapper nor the alternatives)."""
    import inspect

    from shields.model_shield import ModelShield

    valid = [
        name
        for name in inspect.signature(ModelShield.__init__).parameters
        if name not in ("self", "model", "dt", "noise_bound")
    ]
    unknown = sorted(set(settings) - set(valid))
    if unknown:
        raise ShieldError(
            f"unknown setting(s) {', '.join(map(repr, unknown))}; valid: {', '.join(valid)}, "
            "and the wrapper's own (outputs, action_to_input, input_to_action, true_state, "
            "true_disturbance, noise_bound, dt, start_state)"
        )


def _truth_functions(
    shield: Any,
    true_state: Callable[[Any, dict[str, Any]], Any] | None,
    true_disturbance: Callable[[Any, dict[str, Any]], Any] | None,
    rows: str,
) -> tuple[Any, Any]:
    """The functions a model wrapper calls for the truth, checked against its shield's method:
    a privileged method needs ``true_state`` (the oracle also ``true_disturbance``); an
    output-only one gets neither, even where the caller gave them."""
    method, p = shield.method, shield.model.p
    if shield.privileged and true_state is None:
        raise ShieldError(
            f"method {method!r} is privileged: pass true_state=lambda env, info: ... "
            f"(the true state{rows})"
        )
    if shield.reads_disturbance and p and true_disturbance is None:
        raise ShieldError(
            f"method {method!r} reads the true disturbance: pass "
            f"true_disturbance=lambda env, info: ... (the true disturbance{rows})"
        )
    if not shield.privileged:
        return None, None
    return true_state, true_disturbance


def _privileged_args(
    true_state: Callable[[Any, dict[str, Any]], Any] | None,
    true_disturbance: Callable[[Any, dict[str, Any]], Any] | None,
    env: Any,
    info: dict[str, Any],
) -> dict[str, Any]:
    """The ``state=`` (and ``disturbance=``) keywords of a privileged shield's call, from the
    user's functions of ``(env, info)``; none for an output-only method (``true_state`` None:
    the wrappers refuse a privileged method without it)."""
    if true_state is None:
        return {}
    out = {"state": true_state(env, info)}
    if true_disturbance is not None:
        out["disturbance"] = true_disturbance(env, info)
    return out


def with_rounding(
    noise: Any,
    model: Any,
    space: gym.Space[Any] | None,
    outputs: Callable[[Any], Any] | None = None,
) -> Any:
    """The outputs' noise bound widened by the observation's rounding, where the outputs are
    the observation itself (no ``outputs=`` map) stored in a float type coarser than float64
    (the esor_gym envs' float32): rounding to nearest moves each entry by at most half an ulp,
    ``2^-24 |y|`` for float32, with ``|y|`` at most its largest value over the model's box plus
    its noise. A user's ``outputs=`` map owns its arithmetic: its ``noise_bound`` must cover
    the rounding of what it reads. Returned unchanged where the bound has the wrong shape (the
    shield refuses it by name)."""
    from shields._validation import per_entry
    from shields.intervals import Interval, interval_function

    dtype = getattr(space, "dtype", None)
    if outputs is not None or dtype is None or not np.issubdtype(dtype, np.floating):
        return noise
    half_ulp = 0.5 * float(np.finfo(dtype).eps)
    if half_ulp <= 0.5 * float(np.finfo(np.float64).eps):
        return noise
    try:
        nu = per_entry("noise_bound", noise, len(model.output_exprs))
    except ValueError:
        return noise
    box = [Interval(a, b) for a, b in zip(model.state_low, model.state_high, strict=True)]
    y_max = np.array(
        [float(v.abs_max()) for v in interval_function(model.x, model.output_exprs)(*box)]
    )
    return nu + half_ulp * (y_max + np.abs(nu))


class ModelSafetyShield(gym.Wrapper):
    """A shield for any Gymnasium env whose plant is a :class:`esor_gym.model.ControlAffineModel`.

    Made by :meth:`SafetyShield.from_model`; the maps between the env and the model are explicit:

    * ``outputs(obs) -> y``: the measured outputs in the model's units and order (default: the
      observation itself);
    * ``action_to_input(action) -> u`` and ``input_to_action(u) -> action``: between the env's
      actions and the model's physical inputs (default: the affine map between the env's Box
      action space and the model's input bounds, whose round trip moves an input by at most
      half an ulp of the action's dtype times the map's scale: the rows budget that,
      ``input_rounding``; with your own maps, pass ``input_rounding=`` for theirs);
    * privileged methods only: ``true_state(env, info) -> x`` and, for the oracle,
      ``true_disturbance(env, info) -> d``, never guessed from an info layout.

    The outputs' noise bound is the env's ``noise_bound`` (or ``noise_bound=``), widened by the
    observation's rounding where the observation is the output and is stored as float32
    (half an ulp of each output's largest value over the model's box); an ``outputs=`` map owns
    its arithmetic, and its ``noise_bound`` must cover it.

    ``info["shield"]`` holds ``u_ref``/``u_safe`` (action units), ``intervened``, ``feasible``
    (the rows were met), ``backup`` (they were not, and the ``backup_input`` was applied),
    ``slack``, ``margin``, the estimates, ``certified``, ``start_certified`` and the episode's
    counters (``infeasible`` leaves out the start-up transient's steps a certified backup
    covers). Settings (``omega_c``, ``certify``, ``start_at_rest``, ...) go to
    :class:`shields.model_shield.ModelShield`. A start asked for with
    ``reset(options={"initial_state": x0})`` is checked against ``start_at_rest``: a moving one
    makes the episode uncertified (``start_certified`` False and an ``UncertifiedWarning``).
    Where the env's start is not the model's state (a model with more states, such as
    ``ACCModel.as_control_affine(barrier="stopping")``), ``start_state(x0) -> x`` maps it; that
    map states what the env's start means for the model (for the ACC's lead speed, a claim).
    """

    def __init__(
        self,
        env: gym.Env,
        model: Any,
        *,
        method: str = "esor",
        outputs: Callable[[Any], Any] | None = None,
        action_to_input: Callable[[Any], Any] | None = None,
        input_to_action: Callable[[Any], Any] | None = None,
        true_state: Callable[[gym.Env, dict[str, Any]], Any] | None = None,
        true_disturbance: Callable[[gym.Env, dict[str, Any]], Any] | None = None,
        noise_bound: Any = None,
        start_state: Callable[[Any], Any] | None = None,
        **settings: Any,
    ) -> None:
        from shields.model_shield import ModelShield

        gym.Wrapper.__init__(self, env)
        check_inner_wrappers(env)
        base = env.unwrapped
        dt = _control_period(settings.pop("dt", None), getattr(base, "dt", None), "env")
        _check_settings(settings)
        if noise_bound is None:
            noise_bound = getattr(base, "noise_bound", None)
            if noise_bound is None:
                raise ShieldError(
                    "the env declares no noise_bound: pass noise_bound= (0 for exact outputs)"
                )
        noise_bound = with_rounding(noise_bound, model, env.observation_space, outputs)
        action_to_input, input_to_action = _action_maps(
            env.action_space, model, None, action_to_input, input_to_action, settings
        )
        self.shield = ModelShield(
            model, dt=float(dt), method=method, noise_bound=noise_bound, **settings
        )
        self._start_state = start_state
        self._true_state, self._true_disturbance = _truth_functions(
            self.shield, true_state, true_disturbance, ""
        )
        self._outputs = outputs if outputs is not None else (lambda obs: obs)
        self._to_input = action_to_input
        self._to_action = input_to_action
        # the observers absorb the input the env receives, after the action's rounding
        self.shield.applied_input = lambda u: self._to_input(self._to_action(u))
        self._obs: Any = None
        self._info: dict[str, Any] = {}

    @property
    def method(self) -> str:
        return self.shield.method

    @property
    def certificate(self) -> Any:
        return self.shield.certificate

    def _privileged(self, info: dict[str, Any]) -> dict[str, Any]:
        return _privileged_args(self._true_state, self._true_disturbance, self.env, info)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        sh = self.shield
        start = _model_start(
            sh, None if options is None else options.get("initial_state"), self._start_state, ""
        )
        sh.reset(self._outputs(obs), initial_state=start, **self._privileged(info))
        info["shield"] = _reset_info(sh)
        self._obs, self._info = obs, info
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise ShieldError("ModelSafetyShield.step called before reset()")
        if action is None:
            raise TypeError("action is None: pass the env's action (a float array)")
        u_ref = self._to_input(action)
        u, sinfo = self.shield.filter(
            self._outputs(self._obs), u_ref, **self._privileged(self._info)
        )
        a_safe = self._to_action(u)
        obs, reward, terminated, truncated, info = self.env.step(a_safe)
        sh = self.shield
        sinfo["u_ref"] = np.asarray(action, dtype=np.float64).copy()
        sinfo["u_safe"] = a_safe
        info["shield"] = _add_counters(sinfo, sh)
        self._obs, self._info = obs, info
        return obs, reward, terminated, truncated, info


def _vector_attr(env: gym.vector.VectorEnv, name: str) -> Any:
    """A setting the sub-envs of ``env`` share: the vector env's own attribute (esor_gym's
    native vector envs, or their ``prototype`` env), else the sub-envs' (gymnasium's
    ``SyncVectorEnv``/``AsyncVectorEnv`` through ``get_attr``), which must agree; None if none
    declares it."""
    base = env.unwrapped
    for holder in (base, getattr(base, "prototype", None)):
        value = getattr(holder, name, None) if holder is not None else None
        if value is not None:
            return value
    get_attr = getattr(env, "get_attr", None)  # SyncVectorEnv, AsyncVectorEnv and wrappers
    if get_attr is None:
        return None
    try:
        values = get_attr(name)
    except (AttributeError, NotImplementedError):
        return None
    if values is None or len(values) == 0 or any(v is None for v in values):
        return None
    first = np.asarray(values[0], dtype=np.float64)
    if any(not np.array_equal(np.asarray(v, dtype=np.float64), first) for v in values[1:]):
        raise ShieldError(f"the sub-envs declare different {name} values: {list(values)!r}")
    return values[0]


class ModelShieldedVectorEnv(gym.vector.VectorWrapper):
    """Filter every action of a vector env through a :class:`shields.model_shield.BatchModelShield`
    of its plant's ``ControlAffineModel`` (the vector counterpart of :class:`ModelSafetyShield`).

    ``ModelShieldedVectorEnv(venv, model, method=..., **settings)``: the env's single action
    space is a Box mapped affinely onto the model's input bounds and the observations are the
    outputs, unless ``outputs(obs) -> Y`` (the batch of observations to the ``(N, n_y)``
    outputs) and ``action_to_input(actions) -> U`` with ``input_to_action(U) -> actions`` (on
    ``(N, m)`` rows) say otherwise; ``dt`` and ``noise_bound`` come from the env or its sub-envs
    (gymnasium's ``SyncVectorEnv`` with ``autoreset_mode=SAME_STEP`` works), or are passed as
    ``dt=`` (only where the env declares none: a different one is refused) and
    ``noise_bound=``. Privileged methods take the true states through
    ``true_state(env, info) -> (N, n)`` and, the oracle, the disturbances through
    ``true_disturbance(env, info) -> (N, p)``, as the single wrapper does. Needs
    ``AutoresetMode.SAME_STEP``: a sub-env that ends restarts its observers on the next
    episode's first observation (and state) in the same step. ``info["shield"]`` holds the
    single wrapper's entries as per-env arrays (``u_ref``, ``u_safe`` in action units; the
    batched shield and the single one write them with one step function). A start requested
    with ``reset(options={"initial_state": X0})`` that is not the model's state needs
    ``start_state(X0) -> X``, which gets what the option holds (one start or ``(N, n_env)``
    rows) and returns the model's ``(n,)`` or ``(N, n)``.
    """

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        model: Any,
        *,
        outputs: Callable[[Any], Any] | None = None,
        action_to_input: Callable[[Any], Any] | None = None,
        input_to_action: Callable[[Any], Any] | None = None,
        true_state: Callable[[gym.vector.VectorEnv, dict[str, Any]], Any] | None = None,
        true_disturbance: Callable[[gym.vector.VectorEnv, dict[str, Any]], Any] | None = None,
        start_state: Callable[[Any], Any] | None = None,
        **settings: Any,
    ) -> None:
        from shields.model_shield import BatchModelShield, ModelShield

        super().__init__(env)
        if env.metadata.get("autoreset_mode") != gym.vector.AutoresetMode.SAME_STEP:
            raise ShieldError(
                "ModelShieldedVectorEnv needs a vector env with AutoresetMode.SAME_STEP"
            )
        given_dt = settings.pop("dt", None)
        declared_dt = _vector_attr(env, "dt")
        noise = settings.pop("noise_bound", None)
        if noise is None:
            noise = _vector_attr(env, "noise_bound")
        missing = [
            k
            for k, v in (
                ("dt", given_dt if given_dt is not None else declared_dt),
                ("noise_bound", noise),
            )
            if v is None
        ]
        if missing:
            raise ShieldError(
                f"the vector env declares no {' and no '.join(missing)}: pass dt= (the control "
                "period) and noise_bound= (0 for exact outputs)"
            )
        dt = _control_period(given_dt, declared_dt, "vector env")
        _check_settings(settings)
        noise = with_rounding(noise, model, env.single_observation_space, outputs)
        action_to_input, input_to_action = _action_maps(
            env.single_action_space, model, env.num_envs, action_to_input, input_to_action, settings
        )
        single = ModelShield(model, dt=dt, noise_bound=noise, **settings)
        self._true_state, self._true_disturbance = _truth_functions(
            single, true_state, true_disturbance, " (N rows)"
        )
        self.shield = BatchModelShield(single, env.num_envs)
        self.certificate = single.certificate
        self._start_state = start_state
        self._outputs = outputs if outputs is not None else (lambda obs: obs)
        self._to_input, self._to_action = action_to_input, input_to_action
        self.shield.applied_input = lambda U: self._to_input(self._to_action(U))
        self._obs: Any = None
        self._truth: dict[str, Any] = {}  # the privileged keywords of the next filter

    @property
    def method(self) -> str:
        return self.shield.method

    def _privileged(self, info: dict[str, Any]) -> dict[str, Any]:
        return _privileged_args(self._true_state, self._true_disturbance, self.env, info)

    def reset(
        self, *, seed: Any = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        mask = None if options is None else options.get("reset_mask")
        obs, info = self.env.reset(seed=seed, options=options)
        start = _model_start(
            self.shield.single,
            None if options is None else options.get("initial_state"),
            self._start_state,
            " (one row per sub-env)",
        )
        truth = self._privileged(info)
        if mask is not None and self._truth:
            # a partial reset's info may hold only the restarted rows (gymnasium's vector envs
            # leave the others empty): the continuing sub-envs keep their last true values
            rows = np.asarray(mask, dtype=bool)
            for key, new in truth.items():
                merged = np.array(self._truth[key], dtype=np.float64)
                merged[rows] = np.asarray(new, dtype=np.float64)[rows]
                truth[key] = merged
        self.shield.reset(self._outputs(obs), mask, initial_state=start, **truth)
        info["shield"] = {
            "certified": self.certificate.certified,
            "start_certified": self.shield.start_certified.copy(),
        }
        self._obs, self._truth = obs, truth
        return obs, info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        if self._obs is None:
            raise ShieldError("ModelShieldedVectorEnv.step called before reset()")
        if actions is None:
            raise TypeError("actions is None: pass the vector env's (N, m) actions")
        u_ref = self._to_input(actions)
        a = np.array(actions, dtype=np.float64)  # a copy: callers reuse their action buffers
        if a.ndim == 1 and u_ref.shape == (a.shape[0], 1):
            a = a[:, None]  # one input given as (N,): reported as (N, 1) rows, like u_safe
        u, sinfo = self.shield.filter(self._outputs(self._obs), u_ref, **self._truth)
        a_safe = self._to_action(u)
        obs, reward, terminated, truncated, info = self.env.step(a_safe)
        sh = self.shield
        sinfo["u_ref"], sinfo["u_safe"] = a, a_safe
        sinfo["interventions"] = sh.n_interventions.copy()
        sinfo["infeasible"] = sh.n_infeasible.copy()
        sinfo["nonfinite"] = sh.n_nonfinite.copy()
        sinfo["steps"] = sh.n_steps.copy()
        sinfo["certified"] = self.certificate.certified
        sinfo["start_certified"] = sh.start_certified.copy()
        info["shield"] = sinfo
        done = terminated | truncated
        self._truth = self._privileged(info)  # a step's info holds every sub-env's row
        if done.any():
            sh.reset(self._outputs(obs), done, **self._truth)
        self._obs = obs
        return obs, reward, terminated, truncated, info
