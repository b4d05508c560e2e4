"""Training configuration: YAML defaults per env and algorithm, user files and CLI overrides.

Resolution order (later wins): :data:`BASE_DEFAULTS`, ``agents/configs/<env>_<algo>.yaml``,
the user's YAML file, ``key=value`` overrides (dotted keys reach into mappings, values are
parsed as YAML). Unknown keys, algorithms, env ids and shield methods raise
:class:`~agents.errors.ConfigError` here, before any environment or model is built.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from agents.envs import ENV_ALIASES, EnvConfig, resolve_env_id
from agents.errors import ConfigError

__all__ = [
    "ALGOS",
    "BASE_DEFAULTS",
    "CONFIG_DIR",
    "RESUMABLE_KEYS",
    "TrainConfig",
    "algo_class",
    "load_config",
    "parse_overrides",
]

#: Folder of the packaged default configs.
CONFIG_DIR = Path(__file__).resolve().parent / "configs"
#: Supported Stable-Baselines3 algorithms.
ALGOS: tuple[str, ...] = ("ppo", "ppo_lagrangian", "sac", "td3")
_OFF_POLICY = ("sac", "td3")
#: What a resume may change: the budget, checkpoints, evaluation and logging, never what is
#: trained (env, shield, algorithm, hyperparameters, seed).
RESUMABLE_KEYS: frozenset[str] = frozenset(
    {
        "total_timesteps",
        "checkpoint_freq",
        "keep_checkpoints",
        "eval_episodes",
        "eval_seed",
        "eval_shields",
        "eval_env_kwargs",
        "step_log",
        "tensorboard",
        "torch_threads",
        "out",
    }
)


def algo_class(algo: str) -> Any:
    """The SB3 class for ``algo`` (imported lazily: SB3 and torch are the ``rl`` extra)."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    import stable_baselines3 as sb3

    if algo == "ppo_lagrangian":
        from agents.lagrangian import PPOLagrangian

        return PPOLagrangian
    return {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[algo]


def _init_parameters(cls: type) -> set[str]:
    """Keyword arguments ``cls(...)`` accepts, following ``**kwargs`` up the class hierarchy."""
    params: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        sig = inspect.signature(init)
        params |= {
            n for n, p in sig.parameters.items() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        }
        if not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
            break
    return params


@dataclass(frozen=True)
class TrainConfig:
    """One training run. All fields are YAML-friendly; see ``agents/configs/*.yaml``.

    Attributes:
        env, shield, shield_kwargs, action_repeat, features, env_kwargs,
            intervention_penalty, observer_kwargs: the env
            (:class:`agents.envs.EnvConfig`; ``observer_kwargs``, the ESO settings of the
            features where no ``esor`` shield supplies them, is set by a grid for its unshielded
            and privileged arms, so that every arm sees the features of the same ESO).
        shield_imitation: with ``algo=ppo`` behind a shield, the weight of a supervised step
            of the policy's mean action towards the shield's corrections after each PPO update
            (:class:`agents.imitation.ShieldImitationPPO`); 0 (default) is off.
        algo: ``ppo``, ``ppo_lagrangian`` (:class:`agents.lagrangian.PPOLagrangian`, the
            constrained-RL baseline: ``algo_kwargs.cost_budget`` etc.), ``sac`` or ``td3``.
        seed: seeds SB3 (torch, numpy, the envs).
        total_timesteps: number of decisions (policy steps, each ``action_repeat`` periods).
        n_envs: parallel copies of the env in one process (``DummyVecEnv``).
        policy: SB3 policy name.
        policy_kwargs: e.g. ``{"net_arch": [64, 64]}``.
        algo_kwargs: keyword arguments of the SB3 algorithm (checked against its signature).
        action_noise_std: Gaussian exploration noise for TD3 (fraction of the action range).
        reward_scale: factor on the reward the algorithm learns from (> 0; the logged and
            evaluated returns stay unscaled). The Segway's returns are hundreds per
            episode horizon; at 0.01 its value function can reach them.
        checkpoint_freq: decisions between checkpoints (model, and replay buffer off-policy).
        keep_checkpoints: how many checkpoints to keep (older ones are deleted).
        eval_episodes: episodes of the final evaluation, with and without the shield (0: none).
        eval_seed: seed of the first evaluation episode (episode i uses ``eval_seed + i``).
        eval_shields: shield settings at test time (``none`` and/or methods).
        eval_env_kwargs: env kwargs of the evaluation (``None``: randomised admissible ones).
        eval_shield_kwargs: settings of a test-time method of its own, by method (e.g.
            ``{"nominal": {"certify": "warn"}}``: test the uncertified baseline anyway).
        step_log: also write one CSV row per decision (``steps.csv``).
        tensorboard: log to TensorBoard (if it is installed).
        torch_threads: ``torch.set_num_threads`` in the training process.
        out: run directory.
    """

    env: str = "esor_gym/ACC-v0"
    algo: str = "ppo"
    shield: str = "esor"
    shield_kwargs: Mapping[str, Any] = field(default_factory=dict)
    action_repeat: int = 1
    features: str = "estimates"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    intervention_penalty: float = 0.0
    observer_kwargs: Mapping[str, Any] = field(default_factory=dict)
    shield_imitation: float = 0.0
    seed: int = 0
    total_timesteps: int = 10_000
    n_envs: int = 1
    policy: str = "MlpPolicy"
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    algo_kwargs: Mapping[str, Any] = field(default_factory=dict)
    action_noise_std: float | None = None
    reward_scale: float = 1.0
    checkpoint_freq: int = 10_000
    keep_checkpoints: int = 2
    eval_episodes: int = 5
    eval_seed: int = 10_000
    eval_shields: tuple[str, ...] = ("none", "esor")
    eval_env_kwargs: Mapping[str, Any] | None = None
    eval_shield_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    step_log: bool = False
    tensorboard: bool = True
    torch_threads: int = 1
    out: str = "runs/default"

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ConfigError(f"unknown algorithm {self.algo!r}; valid: {', '.join(ALGOS)}")
        self.env_config()  # validates env id, shield method, features, action repeat
        for name in ("seed", "total_timesteps", "n_envs", "checkpoint_freq", "keep_checkpoints"):
            _check_int(name, getattr(self, name), minimum=0 if name == "seed" else 1)
        _check_int("eval_episodes", self.eval_episodes, minimum=0)
        _check_int("torch_threads", self.torch_threads, minimum=1)
        if isinstance(self.eval_shields, str) or not isinstance(self.eval_shields, Iterable):
            raise ConfigError(
                f"eval_shields must be a list of shield settings (e.g. [none, esor]), got "
                f"{self.eval_shields!r}"
            )
        object.__setattr__(self, "eval_shields", tuple(self.eval_shields))
        for s in self.eval_shields:
            EnvConfig(env=self.env, shield=s)
        esk = self.eval_shield_kwargs
        if not isinstance(esk, Mapping) or not all(isinstance(v, Mapping) for v in esk.values()):
            raise ConfigError(
                "eval_shield_kwargs must map test-time methods to settings, e.g. "
                f"{{nominal: {{certify: warn}}}}, got {esk!r}"
            )
        rs = self.reward_scale
        if isinstance(rs, bool) or not isinstance(rs, int | float) or not (0 < rs < math.inf):
            raise ConfigError(f"reward_scale must be a finite number > 0, got {rs!r}")
        if self.action_noise_std is not None and not self.off_policy:
            raise ConfigError("action_noise_std is for the off-policy algorithms (sac, td3)")
        for name in ("policy_kwargs", "algo_kwargs"):
            if not isinstance(getattr(self, name), Mapping):
                raise ConfigError(f"{name} must be a mapping, got {getattr(self, name)!r}")
        si = self.shield_imitation
        if isinstance(si, bool) or not isinstance(si, int | float) or not 0 <= si < math.inf:
            raise ConfigError(f"shield_imitation must be a finite number >= 0, got {si!r}")
        if si > 0 and (self.algo != "ppo" or self.shield == "none"):
            raise ConfigError(
                "shield_imitation learns from the shield's corrections: it needs algo=ppo and a "
                f"training shield, got algo={self.algo!r}, shield={self.shield!r}"
            )
        self._check_algo_kwargs()

    @property
    def off_policy(self) -> bool:
        return self.algo in _OFF_POLICY

    def env_config(self, **overrides: Any) -> EnvConfig:
        """The :class:`~agents.envs.EnvConfig` of this run (with ``overrides``)."""
        fields = {f.name for f in dataclasses.fields(EnvConfig)}
        return EnvConfig(**{**{k: getattr(self, k) for k in fields}, **overrides})

    def to_dict(self) -> dict[str, Any]:
        """Plain YAML-serialisable mapping (tuples as lists)."""
        return _plain(dataclasses.asdict(self))

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with ``changes``."""
        return TrainConfig.from_dict({**self.to_dict(), **changes})

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Build from a mapping; unknown keys raise :class:`ConfigError` naming the valid ones."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"a config must be a mapping, got {type(data).__name__}")
        valid = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - valid)
        if unknown:
            raise ConfigError(
                f"unknown config key(s) {', '.join(unknown)}; valid: {', '.join(sorted(valid))}"
            )
        return cls(**dict(data))

    def _check_algo_kwargs(self) -> None:
        # Reject typos in hyperparameters now: SB3 would only fail once the model is built.
        cls = algo_class(self.algo)
        params = _init_parameters(cls)
        reserved = {"self", "policy", "env", "seed", "device", "policy_kwargs", "tensorboard_log"}
        reserved |= {"action_noise", "verbose"}
        bad = sorted(set(self.algo_kwargs) - (params - reserved))
        if bad:
            raise ConfigError(
                f"unknown or reserved algo_kwargs for {self.algo}: {', '.join(bad)}; "
                f"valid: {', '.join(sorted(params - reserved))}"
            )


def _check_int(name: str, value: Any, *, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


class _Dotted(dict[str, Any]):
    """The mapping a dotted override (``env_kwargs.noise_std=0``) builds: it reaches into the
    mapping it names and changes only its keys, where a whole ``env_kwargs`` mapping (a YAML
    file's, ``env_kwargs={...}``) replaces the one below it."""


def deep_merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``extra`` over ``base``: mappings merge key by key, except that a given ``env_kwargs``
    mapping replaces the one below it (a scenario is meant whole), unless it comes from
    dotted overrides (:class:`_Dotted`), which change only the keys they name."""
    return _merge(base, extra, whole=False)


def _merge(base: dict[str, Any], extra: Mapping[str, Any], *, whole: bool) -> dict[str, Any]:
    """:func:`deep_merge`; ``whole``: inside ``env_kwargs``, where only dotted overrides reach
    into a mapping (a mapping given as a value, ``env_kwargs.lead_profile={...}``, is meant
    whole)."""
    out = copy.deepcopy(base)
    for k, v in extra.items():
        inside = whole or k == "env_kwargs"
        if (
            isinstance(v, Mapping)
            and isinstance(out.get(k), Mapping)
            and (not inside or isinstance(v, _Dotted))
        ):
            out[k] = _merge(dict(out[k]), v, whole=inside)
        else:
            out[k] = _undotted(copy.deepcopy(v))
    return out


def _undotted(value: Any) -> Any:
    """``value`` with every :class:`_Dotted` inside it a plain dict (YAML dumps only those)."""
    if isinstance(value, _Dotted):
        return {k: _undotted(v) for k, v in value.items()}
    return value


def _read_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        reason = str(exc).splitlines()[0]
        raise ConfigError(f"config file {str(path)!r} is not valid YAML ({reason})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping at the top level")
    return data


def as_overrides(overrides: Mapping[str, Any] | Iterable[str] | None) -> Mapping[str, Any]:
    """Overrides given as a mapping, as ``key=value`` strings (:func:`parse_overrides`) or None."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):
        return overrides
    return parse_overrides(overrides)


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["algo=sac", "policy_kwargs.net_arch=[16]"]`` as nested mapping; values parsed as YAML."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key=value")
        value = yaml.safe_load(raw) if raw else None
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, _Dotted())
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r} conflicts with another override")
        node[parts[-1]] = value
    return out


def default_config_path(env: str, algo: str) -> Path | None:
    """``agents/configs/<acc|segway|point_mass>_<algo>.yaml``; ``None`` for a user's env (it
    has no packaged defaults: :data:`BASE_DEFAULTS` and the user's settings apply)."""
    full = resolve_env_id(env)
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    short = {v: k for k, v in ENV_ALIASES.items()}.get(full)
    return None if short is None else CONFIG_DIR / f"{short}_{algo}.yaml"


#: Values used where neither the packaged defaults nor the user say anything.
BASE_DEFAULTS: dict[str, Any] = TrainConfig().to_dict()


def load_config(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | Iterable[str] | None = None,
) -> TrainConfig:
    """Resolve a :class:`TrainConfig` from the packaged defaults, a YAML file and overrides.

    ``env`` and ``algo`` (from the file or the overrides) pick the packaged default file.
    ``overrides`` is a mapping or a list of ``key=value`` strings.
    """
    user = _read_yaml(path) if path is not None else {}
    extra = as_overrides(overrides)
    probe = {**BASE_DEFAULTS, **user, **extra}
    default_path = default_config_path(probe["env"], probe["algo"])
    defaults = _read_yaml(default_path) if default_path is not None else {}
    merged = deep_merge(deep_merge(deep_merge(BASE_DEFAULTS, defaults), user), extra)
    return TrainConfig.from_dict(merged)
