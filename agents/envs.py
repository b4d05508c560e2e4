"""Environment factory for training and evaluation: env id, shield, action repeat, features.

The stack built by :func:`make_env`, innermost first::

    gym.make(env_id, **env_kwargs)       # outputs-only plant env with TimeLimit (dt steps)
    SafetyShield(method, **shield_kwargs)  # only if shield != "none"; filters every dt step
    InterventionPenalty(weight)          # only if intervention_penalty > 0 (shielded runs)
    EstimateObservation(features)        # appends the ESO's state and disturbance estimates
    ActionRepeat(action_repeat)          # one decision per action_repeat control periods
    Monitor                              # SB3's episode return and length (optional)

On a plant defined through the public model API (``esor_gym/PointMass-v0``, a user's
:class:`esor_gym.model.ControlAffineModel` env) the shield is
:meth:`shields.SafetyShield.from_model` of the env's model, with the env's documented
``info["state"]`` and ``info["disturbance"]`` as the privileged baselines' truth, and the
observation's scales come from the model's state box and disturbance ranges.

The shield sits below the action repeat on purpose: it must filter every control period ``dt``
(its sampled-data margin is for one period), while the policy decides every
``action_repeat * dt`` seconds. Both arms of a comparison see the same observation: without a
shield an ESOR shield runs in observer-only mode (:meth:`shields.Shield.observe`).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import esor_gym
from agents.errors import ConfigError
from esor_gym import disturbances as dist
from esor_gym.model import ControlAffineModel
from shields import METHODS, SafetyShield, Shield, UncertifiedError, make_shield
from shields.model_methods import MODEL_METHODS
from shields.model_shield import ModelShield
from shields.wrappers import ModelSafetyShield, with_rounding

__all__ = [
    "ENV_ALIASES",
    "ENV_IDS",
    "ENV_SHIELD_DEFAULTS",
    "FEATURES",
    "SHIELD_CHOICES",
    "USER_ENV_CONTRACT",
    "ActionRepeat",
    "EnvConfig",
    "EstimateObservation",
    "InterventionPenalty",
    "find_safety_shield",
    "make_env",
    "plant_model",
    "resolve_env_id",
    "resolve_env_kwargs",
    "shield_defaults",
    "shield_env",
]

#: Registered environment ids this package trains on.
ENV_IDS: tuple[str, ...] = ("esor_gym/ACC-v0", "esor_gym/Segway-v0", "esor_gym/PointMass-v0")
#: Short names accepted wherever an env id is.
ENV_ALIASES: dict[str, str] = {
    "acc": "esor_gym/ACC-v0",
    "segway": "esor_gym/Segway-v0",
    "point_mass": "esor_gym/PointMass-v0",
}
#: ``shield=`` choices: no shield, or one of the shield methods (a plant of the model API takes
#: the model shield's methods, :data:`shields.model_methods.MODEL_METHODS`).
SHIELD_CHOICES: tuple[str, ...] = ("none", *dict.fromkeys((*METHODS, *MODEL_METHODS)))
#: ``features=`` choices: the measured outputs only, or outputs plus the ESO estimates.
FEATURES: tuple[str, ...] = ("outputs", "estimates")

# Per observation entry: (centre, scale, physical min, physical max). The policy sees
# (value - centre) / scale, clipped to the scaled range, so that every entry is O(1) for the
# default networks; the ranges are far outside what a 20 s episode reaches.
_ACC_ENTRIES: dict[str, tuple[float, float, float, float]] = {
    "v_f": (20.0, 10.0, -20.0, 80.0),  # m/s
    "D": (50.0, 50.0, -50.0, 2000.0),  # m
    "v_l": (15.0, 10.0, -20.0, 80.0),  # m/s
    "d0": (0.0, 2.0, -50.0, 50.0),  # m/s^2
}
_SEGWAY_ENTRIES: dict[str, tuple[float, float, float, float]] = {
    "p": (1.0, 2.0, -100.0, 100.0),  # m
    "phi": (0.0, 0.5, -math.pi, math.pi),  # rad
    "v": (0.0, 2.0, -100.0, 100.0),  # m/s
    "omega": (0.0, 3.0, -100.0, 100.0),  # rad/s
    "d1": (0.0, 2.0, -100.0, 100.0),  # m/s^2
    "d2": (0.0, 2.0, -100.0, 100.0),  # rad/s^2
}


def resolve_env_id(env_id: str) -> str:
    """The registered id for ``env_id`` or an alias; :class:`ConfigError` if unknown.

    Besides the packaged envs, any id registered with Gymnasium is accepted here: a user's env
    whose plant is a :class:`~esor_gym.model.ControlAffineModel` (``make_env`` checks that,
    see :data:`USER_ENV_CONTRACT`). Gymnasium's ``module:id`` form imports ``module`` (which
    registers the env) first, here and in every process that builds the env, so a grid's
    worker processes find it too.
    """
    if not isinstance(env_id, str):
        raise ConfigError(f"env must be a string, got {env_id!r}")
    full = ENV_ALIASES.get(env_id.lower(), env_id)
    if full in ENV_IDS:
        return full
    module, sep, name = full.rpartition(":")
    if sep:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise ConfigError(f"env {env_id!r}: cannot import {module!r} ({exc})") from None
    if (name if sep else full) not in gym.registry:
        raise ConfigError(
            f"unknown env id {env_id!r}; valid: {', '.join(ENV_IDS)} (or {', '.join(ENV_ALIASES)}),"
            " or the id of a registered Gymnasium env whose plant is an "
            "esor_gym.model.ControlAffineModel"
        )
    return full


#: What a user's env (not one of :data:`ENV_IDS`) must provide to be trained here.
USER_ENV_CONTRACT = (
    "env.unwrapped.model (the plant, an esor_gym.model.ControlAffineModel), dt [s] and "
    "noise_bound (per output); the observation is the model's outputs; step's info holds "
    "'h' (the true barrier value), 'cost' (1.0 on a period with h < 0) and 'u' (the applied "
    "physical input), and, for the privileged shields, 'state' and 'disturbance'"
)


def _check_user_env(env: gym.Env, env_id: str) -> None:
    """A user's env has what :func:`make_env` reads (:data:`USER_ENV_CONTRACT`)."""
    base = env.unwrapped
    missing = [
        name
        for name, ok in (
            ("model (a ControlAffineModel)", plant_model(env) is not None),
            ("dt", isinstance(getattr(base, "dt", None), int | float)),
            ("noise_bound", getattr(base, "noise_bound", None) is not None),
        )
        if not ok
    ]
    if missing:
        raise ConfigError(
            f"env {env_id!r} lacks {', '.join(missing)}; agents trains the packaged envs and "
            f"envs that provide {USER_ENV_CONTRACT}"
        )


def resolve_env_kwargs(env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """Env keyword arguments with YAML-friendly disturbance specs turned into families.

    A mapping with a ``class`` key names a class of :mod:`esor_gym.disturbances` and its
    arguments, e.g. ``{"class": "RandomStopAndGo", "accel": [0.2, 1.0]}``; a list of such
    mappings (the Segway's ``(d1, d2)``) becomes a tuple of families. Lists of numbers become
    tuples. Everything else is passed through unchanged.
    """
    if env_kwargs is None:
        return {}
    if not isinstance(env_kwargs, Mapping):
        raise ConfigError(f"env_kwargs must be a mapping, got {env_kwargs!r}")
    return {str(k): _resolve_value(str(k), v) for k, v in env_kwargs.items()}


def _resolve_value(key: str, value: Any) -> Any:
    if isinstance(value, Mapping):
        spec = dict(value)
        name = spec.pop("class", None)
        cls = getattr(dist, str(name), None) if name is not None else None
        if not (isinstance(cls, type) and issubclass(cls, dist.DisturbanceFamily)):
            raise ConfigError(
                f"env_kwargs.{key}: a mapping must name a disturbance family in 'class' "
                f"(e.g. RandomStopAndGo, RandomSinusoid, Sinusoid), got {name!r}"
            )
        args = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()}
        try:
            return cls(**args)
        except TypeError as exc:
            raise ConfigError(f"env_kwargs.{key}: {exc}") from None
    if isinstance(value, list | tuple):
        items = [_resolve_value(key, v) for v in value]
        return tuple(items)
    return value


#: Shield settings the experiments add per env unless the config sets them: the Segway's
#: shield is not certified (its HOCBF set is not control invariant, see
#: ``shields.plants.SegwayAdapter.certificate_checks``), so its runs state ``certify="warn"``.
#: An env's own ``shield_defaults`` come first (the point mass declares that its episodes start
#: at rest, which its certificate needs).
ENV_SHIELD_DEFAULTS: dict[str, dict[str, Any]] = {"esor_gym/Segway-v0": {"certify": "warn"}}


def shield_defaults(env_id: str, env: gym.Env) -> dict[str, Any]:
    """The shield settings an env's runs get unless the config sets them: the env's own
    ``shield_defaults`` mapping if it declares one (an env whose episodes start at rest
    declares ``{"start_at_rest": True}``), then :data:`ENV_SHIELD_DEFAULTS` for its id."""
    own = getattr(env.unwrapped, "shield_defaults", None) or {}
    if not isinstance(own, Mapping):
        raise ConfigError(f"env {env_id!r}: shield_defaults must be a mapping, got {own!r}")
    return {**own, **ENV_SHIELD_DEFAULTS.get(env_id, {})}


def plant_model(env: gym.Env) -> ControlAffineModel | None:
    """The env's :class:`~esor_gym.model.ControlAffineModel` if its plant is defined through the
    public model API (the point mass, a user's plant), else ``None`` (the ACC and the Segway)."""
    model = getattr(env.unwrapped, "model", None)
    return model if isinstance(model, ControlAffineModel) else None


def _info_truth(env: gym.Env, info: dict[str, Any], key: str) -> Any:
    if key not in info:
        raise ConfigError(
            f"a privileged shield reads the true {key} from the env's info[{key!r}] at every "
            f"reset and step, and {type(env.unwrapped).__name__}'s info has none (keys: "
            f"{sorted(info)}); add it, or use method 'esor' (outputs only)"
        )
    return info[key]


def _info_state(env: gym.Env, info: dict[str, Any]) -> Any:
    """The true state an ``esor_gym`` env documents in ``info["state"]`` (privileged only)."""
    return _info_truth(env, info, "state")


def _info_disturbance(env: gym.Env, info: dict[str, Any]) -> Any:
    """The true disturbance an ``esor_gym`` env documents in ``info["disturbance"]``."""
    return _info_truth(env, info, "disturbance")


def shield_env(env: gym.Env, method: str, **settings: Any) -> SafetyShield | ModelSafetyShield:
    """``env`` behind the ``method`` shield: :class:`~shields.SafetyShield` for the ACC and the
    Segway, :meth:`~shields.SafetyShield.from_model` of the env's model for a model-API plant."""
    model = plant_model(env)
    if model is None:
        if method not in METHODS:
            raise ConfigError(
                f"unknown shield method {method!r} for {type(env.unwrapped).__name__}; "
                f"valid: {', '.join(METHODS)}"
            )
        return SafetyShield(env, method=method, **settings)
    if method not in MODEL_METHODS:
        raise ConfigError(
            f"shield method {method!r} is not available for a plant of the model API "
            f"({model.name}); valid: {', '.join(MODEL_METHODS)}"
        )
    return SafetyShield.from_model(
        env,
        model,
        method=method,
        true_state=_info_state,
        true_disturbance=_info_disturbance,
        **settings,
    )


@dataclass(frozen=True)
class EnvConfig:
    """Everything :func:`make_env` needs, in YAML-friendly types.

    Attributes:
        env: registered id or alias (``acc``, ``segway``).
        shield: ``"none"`` or a shield method (``esor``, ``nominal``, ``oracle``, ``dob``, ``ar``).
        shield_kwargs: settings passed to :class:`shields.SafetyShield`.
        action_repeat: control periods per decision; the decision period is
            ``action_repeat * dt`` [s].
        features: ``"outputs"`` or ``"estimates"`` (outputs plus ESO state and disturbance).
        env_kwargs: keyword arguments of the env (see :func:`resolve_env_kwargs`).
        intervention_penalty: weight ``w`` of the reward term
            ``-w ((u_safe - u_ref) / u_max)^2`` per control period (:class:`InterventionPenalty`),
            so that a policy trained behind the shield learns to need it less; 0 (default) is
            off, and it needs a shield.
        observer_kwargs: the ESO settings (:data:`OBSERVER_KEYS`) of the features' observer
            where no ``esor`` shield supplies them (no shield, or a privileged one): an
            evaluation without the training shield passes the training shield's, so the policy
            sees the features it was trained on.
    """

    env: str = "esor_gym/ACC-v0"
    shield: str = "esor"
    shield_kwargs: Mapping[str, Any] = field(default_factory=dict)
    action_repeat: int = 1
    features: str = "estimates"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    intervention_penalty: float = 0.0
    observer_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "env", resolve_env_id(self.env))
        if self.shield not in SHIELD_CHOICES:
            raise ConfigError(
                f"unknown shield method {self.shield!r}; valid: {', '.join(SHIELD_CHOICES)}"
            )
        if self.features not in FEATURES:
            raise ConfigError(f"unknown features {self.features!r}; valid: {', '.join(FEATURES)}")
        if (
            isinstance(self.action_repeat, bool)
            or not isinstance(self.action_repeat, int)
            or self.action_repeat < 1
        ):
            raise ConfigError(f"action_repeat must be an integer >= 1, got {self.action_repeat!r}")
        for name in ("shield_kwargs", "env_kwargs", "observer_kwargs"):
            if not isinstance(getattr(self, name), Mapping):
                raise ConfigError(f"{name} must be a mapping, got {getattr(self, name)!r}")
        if self.shield == "none" and self.shield_kwargs:
            raise ConfigError("shield_kwargs given but shield is 'none'")
        if "method" in self.shield_kwargs:
            raise ConfigError(
                f"shield_kwargs.method: the method is the config's shield= ('{self.shield}'); "
                f"set shield={self.shield_kwargs['method']} instead"
            )
        valid = observer_keys(self.env)
        bad = sorted(set(self.observer_kwargs) - set(valid))
        if bad:
            raise ConfigError(
                f"observer_kwargs {bad} are not ESO settings of this env; valid: {', '.join(valid)}"
            )
        w = self.intervention_penalty
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w) or w < 0:
            raise ConfigError(f"intervention_penalty must be a finite number >= 0, got {w!r}")
        if w > 0 and self.shield == "none":
            raise ConfigError(
                "intervention_penalty penalises the shield's corrections, but shield is 'none'; "
                "set a shield (e.g. shield=esor) or intervention_penalty=0"
            )


def make_env(
    config: EnvConfig | None = None,
    *,
    seed: int | None = None,
    monitor: bool = True,
    **overrides: Any,
) -> gym.Env:
    """Build the training/evaluation env described by ``config`` (plus keyword overrides).

    ``seed`` seeds the first ``reset`` and the action space. Bad input (unknown env id, method,
    feature set, env or shield keyword) raises :class:`ConfigError` here, before any training.
    """
    if config is None:
        config = EnvConfig(**overrides)
    elif overrides:
        config = EnvConfig(**{**config.__dict__, **overrides})
    kwargs = resolve_env_kwargs(config.env_kwargs)
    try:
        env: gym.Env = gym.make(config.env, disable_env_checker=True, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"bad env_kwargs for {config.env}: {exc}") from None
    if config.env not in ENV_IDS:
        _check_user_env(env, config.env)
    if config.shield != "none":
        settings = {**shield_defaults(config.env, env), **dict(config.shield_kwargs)}
        try:
            env = shield_env(env, config.shield, **settings)
        except UncertifiedError as exc:
            first = exc.certificate.reasons[0] if exc.certificate.reasons else str(exc)
            raise ConfigError(
                f"the {config.shield} shield is not certified for this env ({first}); set "
                "shield_kwargs.certify=warn to train with it anyway"
            ) from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad shield_kwargs: {exc}") from None
        if config.intervention_penalty > 0:
            env = InterventionPenalty(env, config.intervention_penalty)
    env = EstimateObservation(env, features=config.features, observer_kwargs=config.observer_kwargs)
    env = ActionRepeat(env, config.action_repeat)
    if monitor:
        from stable_baselines3.common.monitor import Monitor

        env = Monitor(env)
    if seed is not None:
        env.action_space.seed(seed)
        env.observation_space.seed(seed)
        env.reset(seed=seed)
    return env


def _model_entries(
    model: ControlAffineModel, output_names: Sequence[str]
) -> tuple[dict[str, tuple[float, float, float, float]], tuple[str, ...], tuple[str, ...]]:
    """Observation entries of a model-API plant, scaled by what the model declares.

    A state is centred on its box and scaled by the box's half-width; a disturbance on its
    declared range and scaled by its half-width (at least its magnitude); the clip range is
    five scales either side. An output takes the entry of the state it equals, else its own
    unit scale.
    """
    table: dict[str, tuple[float, float, float, float]] = {}
    for name, lo, hi in zip(model.state_names, model.state_low, model.state_high, strict=True):
        table[name] = _entry(float(lo), float(hi))
    dist_names = tuple(d.name for d in model.disturbances)
    for d in model.disturbances:
        lo, hi = d.range
        half = max(0.5 * (hi - lo), d.magnitude, 1e-12)
        mid = 0.5 * (lo + hi)
        table[d.name] = _entry(mid - half, mid + half)
    for name, expr in zip(output_names, model.output_exprs, strict=True):
        if name not in table:
            states = [i for i, xi in enumerate(model.x) if expr == xi]
            table[name] = table[model.state_names[states[0]]] if states else (0.0, 1.0, -1e6, 1e6)
    return table, tuple(model.state_names), dist_names


#: The shield settings that shape the ESO's estimates (the features): the bandwidth, and for a
#: model-API plant the declared start, the grid of its bounds and how its ESOs take the drift.
OBSERVER_KEYS: tuple[str, ...] = ("omega_c", "start_at_rest", "cells", "drift")


def observer_keys(env_id: str) -> tuple[str, ...]:
    """:data:`OBSERVER_KEYS` an env's ESO takes: the bandwidth alone for the ACC and the Segway
    (their shields have no declared start or grid), all of them for a model-API plant."""
    full = resolve_env_id(env_id)
    return ("omega_c",) if full in ENV_IDS[:2] else OBSERVER_KEYS


def _observer_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """Of a shield's settings, those an observer-only shield takes (no ``certify``)."""
    return {k: v for k, v in settings.items() if k in OBSERVER_KEYS}


def _obs_names(base: Any, model: ControlAffineModel | None) -> tuple[str, ...]:
    """The env's ``obs_names``, or a model-API plant's output names."""
    names = getattr(base, "obs_names", None)
    if names is None:
        if model is None:
            raise ConfigError(f"{type(base).__name__} declares no obs_names")
        return tuple(model.output_names)
    return tuple(names)


def _entry(lo: float, hi: float) -> tuple[float, float, float, float]:
    centre, scale = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-12)
    return centre, scale, centre - 5.0 * scale, centre + 5.0 * scale


def find_safety_shield(env: gym.Env) -> SafetyShield | ModelSafetyShield | None:
    """The shield wrapper (:class:`~shields.SafetyShield` or, on a model-API plant,
    :class:`~shields.wrappers.ModelSafetyShield`) inside ``env``'s wrapper chain, if any."""
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if isinstance(e, SafetyShield | ModelSafetyShield):
            return e
        e = e.env
    return None


class EstimateObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Scaled observation of the measured outputs, optionally with the ESO's estimates appended.

    With ``features="estimates"`` the observation is ``(y, x_hat, d_hat)``: the measured outputs,
    the ESO state estimate for this step (outputs measured, the rest estimated) and the
    disturbance-channel estimates, i.e. :meth:`shields.Shield.estimate`. If the wrapped env has
    an ``esor`` :class:`~shields.SafetyShield`, its shield is reused; otherwise (no shield, or a
    privileged baseline) an ESOR shield with default settings runs in observer-only mode, fed
    with the applied input ``info["u"]``, so shielded and unshielded arms see the same features.

    Every entry is shifted and scaled to O(1) (``(value - centre) / scale``) and clipped to a
    physical range far beyond a 20 s episode; non-finite estimates become the range's ends.
    ``obs_names`` names the entries.
    """

    def __init__(
        self,
        env: gym.Env,
        features: str = "estimates",
        observer_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, features=features, observer_kwargs=observer_kwargs
        )
        gym.Wrapper.__init__(self, env)
        if features not in FEATURES:
            raise ConfigError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
        self.features = features
        base: Any = env.unwrapped
        model = plant_model(env)
        state_names: tuple[str, ...]
        dist_names: tuple[str, ...]
        if isinstance(base, esor_gym.ACCEnv):
            table, state_names, dist_names = _ACC_ENTRIES, ("v_f", "D"), ("d0", "v_l")
        elif isinstance(base, esor_gym.SegwayEnv):
            table, state_names, dist_names = (
                _SEGWAY_ENTRIES,
                ("p", "phi", "v", "omega"),
                ("d1", "d2"),
            )
        elif model is not None:
            table, state_names, dist_names = _model_entries(model, _obs_names(base, model))
        else:
            raise ConfigError(
                f"EstimateObservation needs an esor_gym env, got {type(base).__name__}"
            )
        obs_names = _obs_names(base, model)
        names = [f"y.{n}" for n in obs_names]
        keys = list(obs_names)
        self.observer: Shield | ModelShield | None = None
        self._observer_only = False
        self._vector_input = model is not None
        if features == "estimates":
            wrapper = find_safety_shield(env)
            if wrapper is not None and wrapper.method == "esor":
                self.observer = wrapper.shield
            elif model is not None:
                # An observer only (it filters nothing): its certificate does not apply.
                own = shield_defaults(base.spec.id if base.spec else "", env)
                self.observer = ModelShield(
                    model,
                    dt=float(base.dt),
                    # the shield wrapper's bound (the float32 rounding included): the same ESOs
                    noise_bound=with_rounding(base.noise_bound, model, env.observation_space),
                    certify="off",
                    **_observer_settings({**own, **dict(observer_kwargs or {})}),
                )
                self._observer_only = True
            else:
                given = dict(observer_kwargs or {})
                self.observer = make_shield(
                    env,
                    "esor",
                    certify="off",
                    **({"omega_c": given["omega_c"]} if "omega_c" in given else {}),
                )
                self._observer_only = True
            names += [f"x_hat.{n}" for n in state_names] + [f"d_hat.{n}" for n in dist_names]
            keys += [*state_names, *dist_names]
        self.obs_names: tuple[str, ...] = tuple(names)
        rows = np.array([table[k] for k in keys], dtype=np.float64)
        self._centre, self._scale = rows[:, 0], rows[:, 1]
        low = (rows[:, 2] - self._centre) / self._scale
        high = (rows[:, 3] - self._centre) / self._scale
        self._low, self._high = low, high
        self.observation_space = spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self._y: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        y, info = self.env.reset(seed=seed, options=options)
        if self._observer_only:
            assert self.observer is not None
            self.observer.reset(y)
        self._y = y
        return self._features(y), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        y, reward, terminated, truncated, info = self.env.step(action)
        if self._observer_only:
            assert self.observer is not None
            # The observer absorbs the measurement it would have filtered with and the input
            # that was actually applied over the period (after clipping by the env).
            try:
                u = info["u"]
            except KeyError:
                raise ConfigError(
                    "features='estimates' without a shield needs the applied input in the "
                    f"step's info['u'] (the envs need {USER_ENV_CONTRACT})"
                ) from None
            self.observer.observe(self._y, u if self._vector_input else float(u))
        self._y = y
        return self._features(y), reward, terminated, truncated, info

    def _features(self, y: Any) -> np.ndarray:
        values = [float(v) for v in y]
        if isinstance(self.observer, ModelShield):
            # the ESOs' predictions (the observation may not be the model's outputs: a
            # wrapper's outputs= map reads them from it)
            x_arr, d_arr = self.observer.estimate()
            values += [*x_arr.tolist(), *d_arr.tolist()]
        elif self.observer is not None:
            x_hat, d_hat = self.observer.estimate(y)
            values += [*x_hat, *d_hat]
        arr = (np.asarray(values, dtype=np.float64) - self._centre) / self._scale
        arr = np.nan_to_num(arr, nan=0.0, posinf=np.inf, neginf=-np.inf)
        return np.clip(arr, self._low, self._high).astype(np.float32)


class InterventionPenalty(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Subtract ``weight * (u_safe - u_ref)^2`` (normalised actions) from each period's reward.

    Sits directly on a :class:`~shields.SafetyShield` and reads its ``info["shield"]``; the term
    is reported as ``info["intervention_penalty"]``. The evaluation envs never carry it, so
    evaluated returns stay in the task's reward.
    """

    def __init__(self, env: gym.Env, weight: float) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, weight=weight)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env, SafetyShield | ModelSafetyShield):
            raise ConfigError(
                f"InterventionPenalty must wrap a SafetyShield directly, got {type(env).__name__}"
            )
        if not (math.isfinite(weight) and weight > 0):
            raise ConfigError(f"intervention penalty weight must be > 0, got {weight!r}")
        self.weight = float(weight)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        sh = info["shield"]
        u_safe, u_ref = sh["u_safe"], sh["u_ref"]
        if isinstance(u_safe, float):
            penalty = self.weight * (u_safe - float(u_ref)) ** 2
        else:  # several inputs: the squared distance
            diff = np.asarray(u_safe, dtype=np.float64) - np.asarray(u_ref, dtype=np.float64)
            penalty = self.weight * float(diff @ diff)
        info["intervention_penalty"] = penalty
        return obs, float(reward) - penalty, terminated, truncated, info


class ActionRepeat(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Hold each action for ``repeat`` control periods; one decision every ``repeat * dt`` s.

    The reward is the sum over the held periods (stopping at termination or truncation). The
    returned ``info`` is the last period's, with the safety quantities of the whole decision:
    ``cost`` (number of periods with ``h < 0``), ``h_min``, ``periods``, and with a shield
    ``period_interventions`` and ``period_infeasible`` (and ``intervention_penalty``, summed,
    with :class:`InterventionPenalty`), and after a decision the shield corrected,
    ``u_safe_corrected``: the mean applied action over its corrected periods (normalised).
    """

    def __init__(self, env: gym.Env, repeat: int = 1) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, repeat=repeat)
        gym.Wrapper.__init__(self, env)
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ConfigError(f"action_repeat must be an integer >= 1, got {repeat!r}")
        self.repeat = repeat
        self.decision_period = repeat * float(env.unwrapped.dt)  # type: ignore[attr-defined]

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        action = np.array(action, dtype=np.float32, copy=True)  # SB3 reuses the array it passed
        total = 0.0
        cost = penalty = 0.0
        h_min = math.inf
        interventions = infeasible = periods = 0
        corrected: Any = 0.0
        for _ in range(self.repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            try:
                cost += float(info["cost"])
                h_min = min(h_min, float(info["h"]))
            except KeyError:
                raise ConfigError(
                    f"the env's step info lacks 'cost' or 'h' (the envs need {USER_ENV_CONTRACT})"
                ) from None
            penalty += float(info.get("intervention_penalty", 0.0))
            periods += 1
            sh = info.get("shield")
            if sh is not None:
                interventions += bool(sh["intervened"])
                infeasible += not bool(sh["feasible"])
                if sh["intervened"]:
                    u_safe = sh["u_safe"]
                    corrected = corrected + (
                        u_safe if isinstance(u_safe, float) else np.asarray(u_safe, np.float64)
                    )
            if terminated or truncated:
                break
        info = dict(info)
        info.update(cost=cost, h_min=h_min, periods=periods)
        if "intervention_penalty" in info:
            info["intervention_penalty"] = penalty
        if "shield" in info:
            info.update(period_interventions=interventions, period_infeasible=infeasible)
            if interventions:
                info["u_safe_corrected"] = corrected / interventions
        return obs, total, terminated, truncated, info


def space_summary(env: gym.Env) -> dict[str, Any]:
    """Names and shape of the observation (for run metadata)."""
    e: Any = env
    while isinstance(e, gym.Wrapper) and not isinstance(e, EstimateObservation):
        e = e.env
    names: Sequence[str] = e.obs_names if isinstance(e, EstimateObservation) else ()
    return {"obs_names": list(names), "obs_dim": int(np.prod(env.observation_space.shape or ()))}
