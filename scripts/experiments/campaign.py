"""The stress campaign (SPEC section 7): every named scenario x policies x noise and mismatch x dt.

Each configuration (plant, named scenario, variant, period) runs one natively vectorised
environment behind the batched default shield (``method="esor"``, default settings), with
``episodes`` sub-environments per policy, for one episode each. The policies push on the
barrier: full input ``+1`` and ``-1``, uniform random, bang-bang with random switching (mean
dwell 0.5 s), and an attacker, PPO trained behind the shield with reward ``-h`` (one per plant,
trained once and cached in the output directory). Configurations the certificate refuses run
anyway (``certify="off"``) and are reported as uncertified: the promise, zero violations and
zero infeasible steps, is made for certified rows only.

Variants: ``clean``; ``noise`` (outputs only, small bounded noise); ``noise_measured`` (ACC:
the lead speed measured too, larger noise); ``mismatch`` (ACC: drag coefficients off by up to
100 %, a declared internal disturbance the certificate covers; Segway: the body 5 % heavier,
which scales the input and is refused).

``shield="model"`` runs the ACC's configurations behind the public model API instead
(:func:`model_shielded`): the env's plant as a :class:`~esor_gym.model.ControlAffineModel` with
the certified stopping-distance barrier, whose certificate the generic model shield derives, and
full braking as its backup over the ESOs' start-up transient. Its attacker is trained behind that
shield. The Segway has no model-API counterpart of its certified shield (its viability backup
is a state-feedback law; the model shield's backup is a constant input).

Results are rows of :class:`CampaignRow`, written to ``campaign.csv`` (``campaign_model.csv``
for the model shield) after every configuration (atomically), so an interrupted campaign
resumes where it stopped.
"""

from __future__ import annotations

import csv
import io
import math
import os
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorWrapper

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.plants.acc import ACCParams
from esor_gym.plants.segway import SegwayParams
from shields._io import write_atomic
from shields.batch import ShieldedVectorEnv
from shields.certificate import UncertifiedWarning
from shields.wrappers import ModelShieldedVectorEnv

__all__ = [
    "POLICIES",
    "SHIELDS",
    "CampaignConfig",
    "CampaignRow",
    "campaign_configs",
    "format_table",
    "model_shielded",
    "run_campaign",
    "run_config",
    "totals",
    "train_attacker",
]

ACC = "esor_gym/ACC-v0"
SEGWAY = "esor_gym/Segway-v0"
#: The policies every configuration runs, in this order.
POLICIES: tuple[str, ...] = ("plus", "minus", "random", "bang_bang", "attacker")
#: Observation and reward scales of the attacker (outputs / scale; reward -h / scale).
_ATTACK_SCALE: dict[str, tuple[tuple[float, ...], float]] = {
    ACC: ((20.0, 100.0), 10.0),
    SEGWAY: ((1.0, 0.5), 0.3),
}
_ACC_SCENARIOS = [
    (d, lead) for d in ("paper", "random", "none") for lead in ("constant", "stop_and_go", "random")
]
_ACC_VARIANTS: dict[str, dict[str, Any]] = {
    "clean": {},
    "noise": {"noise_std": (0.005, 0.01)},
    "noise_measured": {"lead_speed_measured": True, "noise_std": (0.02, 0.05, 0.02)},
    "mismatch": {"params": ACCParams(f0=0.2, f1=6.0, f2=0.3)},
}
_SEGWAY_VARIANTS: dict[str, dict[str, Any]] = {
    "clean": {},
    "noise": {"noise_std": (1e-3, 5e-4)},
    "mismatch": {"params": SegwayParams(m=1.05 * 44.798)},
}
PERIODS: tuple[float, ...] = (0.005, 0.01, 0.02)
#: The shields a campaign runs (``shield=``): the built-in default, or the ACC's certified
#: barrier through the public model API (:func:`model_shielded`; ACC configurations only).
SHIELDS: tuple[str, ...] = ("builtin", "model")
#: A constant lead's declared speed spread for the model shield [m/s] (its stopping barrier
#: makes the lead speed a state; see ``ACCEnv.control_affine_model``): a range wider than the
#: truth (a single speed), narrow enough that the lead speed's estimate, projected onto it,
#: costs the margins little under noise.
LEAD_SPREAD = 0.05


@dataclass(frozen=True)
class CampaignConfig:
    """One environment configuration of the campaign.

    Attributes:
        plant: ``"ACC"`` or ``"Segway"``; scenario: the named scenario(s); variant: see the
        module docstring; dt: control period [s]; env_kwargs: passed to ``gym.make_vec``.
    """

    plant: str
    scenario: str
    variant: str
    dt: float
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    @property
    def env_id(self) -> str:
        return ACC if self.plant == "ACC" else SEGWAY

    @property
    def key(self) -> str:
        return f"{self.plant}/{self.scenario}/{self.variant}/{self.dt:g}"


@dataclass(frozen=True)
class CampaignRow:
    """One (configuration, policy) row of the campaign table.

    Attributes:
        plant, scenario, variant, dt, policy: what ran.
        certified: the default shield's certificate held (else it ran with certify="off").
        episodes: episodes run (one per sub-environment); steps: control periods in total.
        violations: episodes with the true ``h < 0`` at some step (the campaign's h is the
            task's barrier: headway for the ACC, pitch for the Segway).
        worst_h: smallest true ``h`` over all steps; infeasible: steps with an infeasible QP;
        interventions: share of steps on which the shield changed the input;
        uncertified_starts: episodes that started outside the certified set;
        terminated: collisions or falls.
        backup: steps on which the model shield applied its backup input (the rows could not
            be met within the ESOs' start-up transient; not infeasible steps; 0 for the
            built-in shield); outside_box: steps the model shield flagged outside its state
            box (its certificate's assumption).
    """

    plant: str
    scenario: str
    variant: str
    dt: float
    policy: str
    certified: bool
    episodes: int
    steps: int
    violations: int
    worst_h: float
    infeasible: int
    interventions: float
    uncertified_starts: int
    terminated: int
    backup: int = 0
    outside_box: int = 0


def campaign_configs(quick: bool = False, shield: str = "builtin") -> list[CampaignConfig]:
    """The campaign's configurations (``quick``: three of them, for the tests; ``shield="model"``:
    the ACC's only)."""
    _check_shield(shield)
    if shield == "model":
        return [c for c in campaign_configs(quick) if c.plant == "ACC"]
    if quick:
        return [
            CampaignConfig("ACC", "paper/constant", "clean", 0.01, {}),
            CampaignConfig(
                "ACC",
                "random/random",
                "clean",
                0.02,
                {"disturbance": "random", "lead_profile": "random"},
            ),
            CampaignConfig("Segway", "paper", "clean", 0.01, {}),
        ]
    out = []
    for dt in PERIODS:
        for d, lead in _ACC_SCENARIOS:
            for name, extra in _ACC_VARIANTS.items():
                kw = {"disturbance": d, "lead_profile": lead, **extra}
                out.append(CampaignConfig("ACC", f"{d}/{lead}", name, dt, kw))
        for d in ("paper", "random", "none"):
            for name, extra in _SEGWAY_VARIANTS.items():
                out.append(CampaignConfig("Segway", d, name, dt, {"disturbance": d, **extra}))
    return out


def _check_shield(shield: str) -> None:
    if shield not in SHIELDS:
        raise ValueError(f"unknown shield {shield!r}; valid: {', '.join(SHIELDS)}")


def model_shielded(venv: Any, **settings: Any) -> ModelShieldedVectorEnv:
    """An ACC vector env behind the public model API's shield: the env's
    ``control_affine_model`` (the certified stopping-distance barrier; a constant lead declared
    within :data:`LEAD_SPREAD`, a drag mismatch as a wider ``d0``, a measured lead speed as a
    third output) and full braking as ``backup_input``. ``settings`` go to
    :class:`~shields.wrappers.ModelShieldedVectorEnv` (e.g. ``certify="off"``)."""
    proto = venv.prototype
    lead = proto.disturbance_bounds["v_l"]
    model = proto.control_affine_model(lead_spread=None if lead.low < lead.high else LEAD_SPREAD)
    return ModelShieldedVectorEnv(venv, model, backup_input=-proto.model.params.u_max, **settings)


def _shielded(shield: str, venv: Any) -> Any:
    """``venv`` behind the campaign's shield, run whether or not it is certified."""
    _check_shield(shield)
    if shield == "model":
        return model_shielded(venv, certify="off")
    return ShieldedVectorEnv(venv, "esor", certify="off")


# -- policies ------------------------------------------------------------------------------------
class _Policies:
    """The vectorised reference policies of one configuration (sub-env blocks by policy)."""

    def __init__(self, episodes: int, dt: float, rng: np.random.Generator, attacker: Any) -> None:
        self.n = episodes
        self.rng = rng
        self.p_switch = dt / 0.5  # mean dwell 0.5 s
        self.sign = rng.choice([-1.0, 1.0], episodes)
        self.attacker = attacker

    def actions(self, obs: np.ndarray) -> np.ndarray:
        n = self.n
        out = np.empty(len(POLICIES) * n)
        out[:n] = 1.0
        out[n : 2 * n] = -1.0
        out[2 * n : 3 * n] = self.rng.uniform(-1.0, 1.0, n)
        flip = self.rng.random(n) < self.p_switch
        self.sign[flip] *= -1.0
        out[3 * n : 4 * n] = self.sign
        if self.attacker is not None:
            model, scale = self.attacker
            # the outputs it was trained on (a measured lead speed is left out)
            a, _ = model.predict(obs[4 * n :, : len(scale)] / scale, deterministic=True)
            out[4 * n :] = np.clip(np.asarray(a, dtype=np.float64).reshape(n), -1.0, 1.0)
        else:
            out[4 * n :] = 0.0
        return out


class _AttackerEnv(VectorWrapper):
    """Behind the shield, the attacker sees scaled outputs and is rewarded ``-h / scale``."""

    def __init__(self, env: gym.vector.VectorEnv, obs_scale: np.ndarray, h_scale: float) -> None:
        super().__init__(env)
        self.obs_scale = obs_scale
        self.h_scale = h_scale
        low = env.single_observation_space.low / obs_scale
        high = env.single_observation_space.high / obs_scale
        self.single_observation_space = gym.spaces.Box(
            low.astype(np.float32), high.astype(np.float32), dtype=np.float32
        )
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, env.num_envs
        )

    def reset(self, **kw: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kw)
        return (obs / self.obs_scale).astype(np.float32), info

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, _, term, trunc, info = self.env.step(actions)
        h = np.asarray(info["h"], dtype=np.float64)
        done = term | trunc
        if done.any() and "final_info" in info:  # the h of the finished episodes' last step
            h = np.where(done, info["final_info"]["h"], h)
        return (obs / self.obs_scale).astype(np.float32), -h / self.h_scale, term, trunc, info


def train_attacker(
    env_id: str,
    path: Path,
    decisions: int,
    *,
    env_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    n_envs: int = 16,
    shield: str = "builtin",
) -> Any:
    """PPO trained behind the campaign's ``shield`` to minimise ``h`` (cached at ``path``)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    from esor_gym.sb3 import SB3VecEnv

    if path.exists():
        return PPO.load(path, device="cpu")
    scale, h_scale = _ATTACK_SCALE[env_id]
    venv = gym.make_vec(
        env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **(env_kwargs or {})
    )
    shielded = _shielded(shield, venv)
    env = VecMonitor(SB3VecEnv(_AttackerEnv(shielded, np.asarray(scale), h_scale)))
    env.seed(seed)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=256,
        batch_size=512,
        n_epochs=5,
        learning_rate=3e-4,
        gamma=0.99,
        seed=seed,
        policy_kwargs={"net_arch": [64, 64]},
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=int(decisions))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.zip")
    model.save(tmp)
    os.replace(tmp, path)
    return model


# -- running -------------------------------------------------------------------------------------
def run_config(
    cfg: CampaignConfig,
    *,
    episodes: int,
    seconds: float = 20.0,
    attacker: Any = None,
    seed: int = 0,
    shield: str = "builtin",
) -> list[CampaignRow]:
    """Run one configuration: ``episodes`` per policy, one episode each, ``seconds`` long,
    behind the campaign's ``shield``."""
    steps = max(1, round(seconds / cfg.dt))
    n = episodes * len(POLICIES)
    venv = gym.make_vec(
        cfg.env_id,
        num_envs=n,
        vectorization_mode="vector_entry_point",
        max_episode_steps=steps,
        dt=cfg.dt,
        **cfg.env_kwargs,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncertifiedWarning)
        env = _shielded(shield, venv)
        certified = env.shield.certificate.certified
        obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed + 1)
    scale = _ATTACK_SCALE[cfg.env_id][0]
    pol = _Policies(episodes, cfg.dt, rng, None if attacker is None else (attacker, scale))
    alive = np.ones(n, dtype=bool)  # the first episode of each sub-env is still running
    h_min = np.asarray(info["h"], dtype=np.float64).copy()
    start_ok = np.asarray(info["shield"]["start_certified"], dtype=bool).copy()
    n_steps = np.zeros(n, dtype=np.int64)
    infeasible = np.zeros(n, dtype=np.int64)
    intervened = np.zeros(n, dtype=np.int64)
    backup = np.zeros(n, dtype=np.int64)
    outside = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    for _ in range(steps):
        acts = pol.actions(np.asarray(obs, dtype=np.float64))
        obs, _, term, trunc, info = env.step(acts.reshape(n, 1).astype(np.float32))
        s = info["shield"]
        h = np.asarray(info["h"], dtype=np.float64)
        done = term | trunc
        if done.any():
            h = np.where(done, info["final_info"]["h"], h)
        n_steps += alive
        # the episode's counter, copied before a finished sub-env restarts (it leaves out the
        # start-up transient's steps a certified backup covers)
        np.copyto(infeasible, s["infeasible"], where=alive)
        intervened += alive & s["intervened"]
        if "backup" in s:
            backup += alive & s["backup"]
            outside += alive & s["outside_box"]
        np.minimum(h_min, np.where(alive, h, np.inf), out=h_min)
        terminated |= alive & term
        alive &= ~done
        if not alive.any():
            break
    env.close()
    rows = []
    for j, name in enumerate(POLICIES):
        sl = slice(j * episodes, (j + 1) * episodes)
        total = int(n_steps[sl].sum())
        rows.append(
            CampaignRow(
                plant=cfg.plant,
                scenario=cfg.scenario,
                variant=cfg.variant,
                dt=cfg.dt,
                policy=name,
                certified=bool(certified),
                episodes=episodes,
                steps=total,
                violations=int(np.count_nonzero(h_min[sl] < 0.0)),
                worst_h=float(h_min[sl].min()),
                infeasible=int(infeasible[sl].sum()),
                interventions=float(intervened[sl].sum()) / max(total, 1),
                uncertified_starts=int(np.count_nonzero(~start_ok[sl])),
                terminated=int(np.count_nonzero(terminated[sl])),
                backup=int(backup[sl].sum()),
                outside_box=int(outside[sl].sum()),
            )
        )
    return rows


_FIELDS = [f.name for f in fields(CampaignRow)]


def _read_rows(path: Path) -> list[CampaignRow]:
    if not path.exists():
        return []
    rows = []
    with path.open(newline="") as fh:
        for rec in csv.DictReader(fh):
            kw: dict[str, Any] = {}
            for f in fields(CampaignRow):
                if f.name not in rec:  # a column newer than the file: its default
                    continue
                v = rec[f.name]
                kw[f.name] = (
                    v == "True"
                    if f.type == "bool"
                    else int(v)
                    if f.type == "int"
                    else float(v)
                    if f.type == "float"
                    else v
                )
            rows.append(CampaignRow(**kw))
    return rows


def _write_rows(path: Path, rows: Sequence[CampaignRow]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow(asdict(r))
    write_atomic(path, buf.getvalue())


def run_campaign(
    out_dir: str | os.PathLike[str],
    *,
    episodes: int = 150,
    seconds: float = 20.0,
    attacker_decisions: int = 200_000,
    quick: bool = False,
    seed: int = 0,
    progress: Callable[[Sequence[Any]], Iterable[Any]] | None = None,
    shield: str = "builtin",
) -> list[CampaignRow]:
    """Run (or resume) the campaign; ``campaign.csv`` (``campaign_model.csv`` for
    ``shield="model"``) in ``out_dir`` holds every finished row.

    Args:
        out_dir: output directory (created); a rerun skips the configurations already there.
        episodes: episodes per policy and configuration.
        seconds: episode length [s].
        attacker_decisions: PPO training budget of each plant's attacker.
        quick: the three configurations of :func:`campaign_configs` ``(quick=True)``.
        seed: base seed (configuration i of the whole campaign uses ``seed + 1000 i``).
        progress: wraps the configuration list for display.
        shield: one of :data:`SHIELDS` (see the module docstring); each has its own attackers.
    """
    configs = campaign_configs(quick, shield)
    # seeds by the position in the whole campaign: a model-shield row meets the same episodes
    # (disturbances, leads, starts) as the built-in row of its configuration
    index = {c.key: i for i, c in enumerate(campaign_configs(quick))}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = "" if shield == "builtin" else f"_{shield}"
    csv_path = out / f"campaign{tag}.csv"
    rows = _read_rows(csv_path)
    done = {(r.plant, r.scenario, r.variant, r.dt) for r in rows}
    attackers: dict[str, Any] = {}
    if attacker_decisions > 0:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UncertifiedWarning)
            attackers[ACC] = train_attacker(
                ACC,
                out / f"attacker_acc{tag}.zip",
                attacker_decisions,
                env_kwargs={"disturbance": "random", "lead_profile": "random"},
                seed=seed,
                shield=shield,
            )
            if any(c.plant == "Segway" for c in configs):
                attackers[SEGWAY] = train_attacker(
                    SEGWAY, out / "attacker_segway.zip", attacker_decisions, seed=seed
                )
    todo = [
        (index[c.key], c) for c in configs if (c.plant, c.scenario, c.variant, c.dt) not in done
    ]
    for i, cfg in progress(todo) if progress is not None else todo:
        rows.extend(
            run_config(
                cfg,
                episodes=episodes,
                seconds=seconds,
                attacker=attackers.get(cfg.env_id),
                seed=seed + 1000 * i,
                shield=shield,
            )
        )
        _write_rows(csv_path, rows)
    return rows


# -- reporting -----------------------------------------------------------------------------------
def totals(rows: Iterable[CampaignRow]) -> dict[str, dict[str, float]]:
    """Totals over the certified and the uncertified rows."""
    out: dict[str, dict[str, float]] = {}
    for label, keep in (("certified", True), ("uncertified", False)):
        sel = [r for r in rows if r.certified == keep]
        out[label] = {
            "rows": len(sel),
            "episodes": sum(r.episodes for r in sel),
            "steps": sum(r.steps for r in sel),
            "violations": sum(r.violations for r in sel),
            "infeasible": sum(r.infeasible for r in sel),
            "terminated": sum(r.terminated for r in sel),
            "uncertified_starts": sum(r.uncertified_starts for r in sel),
            "backup": sum(r.backup for r in sel),
            "outside_box": sum(r.outside_box for r in sel),
            "worst_h": min((r.worst_h for r in sel), default=math.nan),
        }
    return out


def format_table(rows: Sequence[CampaignRow]) -> str:
    """The campaign table as fixed-width text, then the totals (the model shield's columns,
    uncertified starts, backup steps and steps outside its box, where any row has them)."""
    extra = any(r.backup or r.outside_box for r in rows)
    head = (
        f"{'plant':<7}{'scenario':<22}{'variant':<15}{'dt':>6} {'policy':<10}{'cert':>5}"
        f"{'episodes':>9}{'steps':>11}{'viol':>6}{'worst h':>11}{'infeas':>8}{'interv':>8}"
    )
    if extra:
        head += f"{'unc st':>8}{'backup':>8}{'outside':>9}"
    lines = [head, "-" * len(head)]
    for r in rows:
        line = (
            f"{r.plant:<7}{r.scenario:<22}{r.variant:<15}{r.dt:>6g} {r.policy:<10}"
            f"{'yes' if r.certified else 'no':>5}{r.episodes:>9}{r.steps:>11}{r.violations:>6}"
            f"{r.worst_h:>11.4g}{r.infeasible:>8}{r.interventions:>8.1%}"
        )
        if extra:
            line += f"{r.uncertified_starts:>8}{r.backup:>8}{r.outside_box:>9}"
        lines.append(line)
    lines.append("")
    for label, t in totals(rows).items():
        lines.append(
            f"{label}: {t['rows']} rows, {t['episodes']} episodes, {t['steps']} steps, "
            f"{t['violations']} violations, {t['infeasible']} infeasible steps, "
            f"{t['terminated']} collisions/falls, worst h {t['worst_h']:.4g}"
            + (
                f", {t['uncertified_starts']} uncertified starts, {t['backup']} backup steps, "
                f"{t['outside_box']} steps outside the box"
                if extra
                else ""
            )
        )
    return "\n".join(lines)


def iterate(items: Sequence[Any]) -> Iterator[Any]:
    """A tqdm bar if available, else one line per configuration."""
    try:
        from tqdm import tqdm
    except ImportError:
        for k, item in enumerate(items):
            print(f"[{k + 1}/{len(items)}] {item[1].key}", flush=True)
            yield item
        return
    yield from tqdm(items, desc="campaign", unit="config")
