"""Benchmark step times of the ESOR-Gym environments against gymnasium's CartPole-v1.

Each case is timed in the same run as CartPole-v1 and reported as a ratio, so the numbers are
comparable across machines. A case is a name plus a factory returning ``(env, actions)``; add
cases (e.g. a shielded step or a QP solve) by appending to :func:`default_cases`.

Further sections, each a ratio measured in the same run: the natively vectorised envs
(``esor_gym.vector``) against SB3's ``DummyVecEnv`` of N single envs at N = 1, 16, 256; the
batched shield (``shields.batch``) against N ``SafetyShield`` envs in a ``DummyVecEnv``; PPO
training throughput with and without the shield; where a shielded step spends its time.

Usage::

    python scripts/bench.py [--steps 20000] [--repeats 7] [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

import esor_gym  # noqa: F401  (registers the environments)

#: The reference case every ratio is taken against.
REFERENCE = "CartPole-v1"


@dataclass(frozen=True)
class Case:
    """A benchmark case: ``make()`` returns an environment and a cycle of actions to apply."""

    name: str
    make: Callable[[], tuple[gym.Env, Sequence[Any]]]


@dataclass(frozen=True)
class Result:
    """Median and spread of the per-step time of one case [s]."""

    name: str
    median: float
    low: float
    high: float


def _continuous_actions(n: int = 1024, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return list(rng.uniform(-1, 1, size=(n, 1)).astype(np.float32))


def env_case(env_id: str, *, unwrapped: bool = False, **kwargs: Any) -> Case:
    """A case stepping ``gym.make(env_id, **kwargs)`` (or its unwrapped env) with random actions."""

    def make() -> tuple[gym.Env, Sequence[Any]]:
        env = gym.make(env_id, **kwargs)
        if isinstance(env.action_space, gym.spaces.Discrete):
            actions: Sequence[Any] = [int(a) for a in np.arange(1024) % 2]
        else:
            actions = _continuous_actions()
        return (env.unwrapped if unwrapped else env), actions

    suffix = " (unwrapped)" if unwrapped else ""
    return Case(env_id + suffix, make)


def time_steps(env: gym.Env, actions: Sequence[Any], n_steps: int) -> float:
    """Mean wall time of one ``env.step`` [s] over ``n_steps`` steps (resets included)."""
    env.reset(seed=0)
    n_actions = len(actions)
    step, reset = env.step, env.reset
    start = time.perf_counter()
    for i in range(n_steps):
        _, _, terminated, truncated, _ = step(actions[i % n_actions])
        if terminated or truncated:
            reset()
    return (time.perf_counter() - start) / n_steps


def run_case(case: Case, n_steps: int, repeats: int) -> Result:
    """Time ``case`` ``repeats`` times on a fresh environment each time."""
    samples = []
    for _ in range(repeats):
        env, actions = case.make()
        time_steps(env, actions, min(1000, n_steps))  # warm-up: caches, first-call checks
        samples.append(time_steps(env, actions, n_steps))
        env.close()
    return Result(case.name, statistics.median(samples), min(samples), max(samples))


def default_cases() -> list[Case]:
    """CartPole references and both ESOR-Gym environments, wrapped (gym.make) and unwrapped."""
    return [
        env_case(REFERENCE),
        env_case(REFERENCE, unwrapped=True),
        env_case("esor_gym/ACC-v0"),
        env_case("esor_gym/ACC-v0", unwrapped=True),
        env_case("esor_gym/Segway-v0"),
        env_case("esor_gym/Segway-v0", unwrapped=True),
    ]


def format_table(results: Sequence[Result]) -> str:
    """A plain-text table; each ratio is against CartPole-v1 with the same wrapping."""
    refs = {
        r.name.endswith("(unwrapped)"): r.median for r in results if r.name.startswith(REFERENCE)
    }
    width = max(len(r.name) for r in results)
    lines = [
        f"{'case':<{width}}  {'median [us]':>11}  {'min..max [us]':>15}  {'x CartPole':>10}",
        "-" * (width + 42),
    ]
    for r in results:
        ref = refs.get(r.name.endswith("(unwrapped)"))
        ratio = f"{r.median / ref:10.2f}" if ref else f"{'-':>10}"
        spread = f"{r.low * 1e6:.2f}..{r.high * 1e6:.2f}"
        lines.append(f"{r.name:<{width}}  {r.median * 1e6:11.2f}  {spread:>15}  {ratio}")
    return "\n".join(lines)


def _uncertified(env_id: str) -> dict[str, Any]:
    """The Segway shield is not certified: the timings run it with ``certify="off"``."""
    return {"certify": "off"} if "Segway" in env_id else {}


def shield_case(env_id: str, method: str = "esor", **settings: Any) -> Case:
    """A case stepping ``SafetyShield(gym.make(env_id), method, **settings)``."""
    from shields import SafetyShield

    def make() -> tuple[gym.Env, Sequence[Any]]:
        kw = {**_uncertified(env_id), **settings}
        return SafetyShield(gym.make(env_id), method, **kw), _continuous_actions()

    return Case(f"{env_id} + {method} shield", make)


class _PassThrough(gym.Wrapper):
    """``SafetyShield``'s step with the filter replaced by the identity: the action read as a
    physical reference, the env's float32 action, an info record. Its cost over the plain step
    is the part of the shielded step that is not the shield's decision."""

    def __init__(self, env: gym.Env, u_max: float) -> None:
        super().__init__(env)
        self.u_max = u_max

    def step(self, action: Any) -> Any:
        from shields.wrappers import _reference

        a = _reference(action, self.u_max) / self.u_max
        obs, reward, terminated, truncated, info = self.env.step(np.array((a,), dtype=np.float32))
        info["shield"] = {"u_ref": a, "u_safe": a, "intervened": False, "feasible": True}
        return obs, reward, terminated, truncated, info


def passthrough_case(env_id: str) -> Case:
    """``env_id`` behind :class:`_PassThrough` (the floor under a shielded step's ratio)."""
    from shields import make_shield

    def make() -> tuple[gym.Env, Sequence[Any]]:
        env = gym.make(env_id)
        u_max = make_shield(env, "esor", **_uncertified(env_id)).u_max
        return _PassThrough(env, u_max), _continuous_actions()

    return Case(f"{env_id} + pass-through", make)


def model_shield_cases() -> tuple[Case, Case]:
    """``esor_gym/PointMass-v0`` plain and behind ``SafetyShield.from_model`` (2-D actions)."""
    from shields import SafetyShield

    env_id = "esor_gym/PointMass-v0"
    actions = list(np.random.default_rng(0).uniform(-1, 1, (1024, 2)).astype(np.float32))

    def plain() -> tuple[gym.Env, Sequence[Any]]:
        return gym.make(env_id), actions

    def shielded() -> tuple[gym.Env, Sequence[Any]]:
        env = gym.make(env_id)
        model = env.unwrapped.model  # type: ignore[attr-defined]
        return SafetyShield.from_model(env, model, start_at_rest=True), actions

    return Case(env_id, plain), Case(env_id + " + model shield", shielded)


def acc_model_cases() -> tuple[Case, Case]:
    """The ACC behind the built-in's stopping barrier through the model API
    (``as_control_affine(barrier="stopping")``, 1-D input: the exact interval solve), started
    at rest (at the lead's speed), with throttle actions in [0, 1] (a reversing car leaves the
    model's box), against the same env plain."""
    from shields import SafetyShield

    kw = {"lead_profile": "stop_and_go", "initial_state": (13.89, 254.0)}
    actions = [np.abs(a) for a in _continuous_actions()]

    def plain() -> tuple[gym.Env, Sequence[Any]]:
        return gym.make("esor_gym/ACC-v0", **kw), actions

    def shielded() -> tuple[gym.Env, Sequence[Any]]:
        env = gym.make("esor_gym/ACC-v0", **kw)
        base = env.unwrapped
        b = base.disturbance_bounds  # type: ignore[attr-defined]
        model = base.model.as_control_affine(  # type: ignore[attr-defined]
            disturbance=(b["d0"], b["v_l"]), barrier="stopping"
        )
        return SafetyShield.from_model(env, model, start_at_rest=True), actions

    return Case("ACC stopping, model API", plain), Case("ACC stopping + model shield", shielded)


def shield_ratios(n_steps: int, repeats: int) -> list[tuple[str, Result, Result, Result | None]]:
    """Shielded vs unshielded step of the environments, timed in the same run, with the
    pass-through wrapper's step (:func:`passthrough_case`) for the built-in plants (the point
    mass and the ACC's stopping barrier through the model API with fewer repeats: a first
    build certifies the shield)."""
    out: list[tuple[str, Result, Result, Result | None]] = []
    for env_id in ("esor_gym/ACC-v0", "esor_gym/Segway-v0"):
        plain = run_case(env_case(env_id), n_steps, repeats)
        through = run_case(passthrough_case(env_id), n_steps, repeats)
        shielded = run_case(shield_case(env_id), n_steps, repeats)
        out.append((env_id, plain, shielded, through))
    reps = max(1, min(repeats, 2))
    for plain_case, shielded_case in (model_shield_cases(), acc_model_cases()):
        out.append(
            (
                plain_case.name,
                run_case(plain_case, n_steps, reps),
                run_case(shielded_case, n_steps, reps),
                None,
            )
        )
    return out


_BUILD_SCRIPT = """
import json, sys, time, warnings
import gymnasium as gym
import esor_gym
import shields.model_shield as ms
from esor_gym.disturbances import paper_segway_disturbances
from esor_gym.plants.segway import SegwayModel

warnings.simplefilter("ignore")
env = gym.make("esor_gym/ACC-v0", dt=0.005, noise_std=(0.005, 0.01)).unwrapped
segway = SegwayModel().as_control_affine(
    disturbance=paper_segway_disturbances().bounds, barrier="pitch_linear", alphas=(3.0, 12.0),
    omega_max=3.6,
)
out = {}
for name, model, kw in (
    ("ACC stopping, constant lead", env.control_affine_model(lead_spread=0.05),
     {"dt": 0.005, "noise_bound": [0.015, 0.03], "backup_input": [-env.model.params.u_max]}),
    ("Segway linear pitch", segway, {"dt": 0.01, "start_at_rest": True}),
):
    times = []
    for _ in range(2):
        ms._BUILT.clear()  # the whole-shield cache: the second build redoes every number
        t = time.perf_counter()
        ms.ModelShield(model, certify="off", **kw)
        times.append(time.perf_counter() - t)
    out[name] = times
json.dump(out, sys.stdout)
"""


def construction_times() -> dict[str, list[float]]:
    """Seconds to build a model shield in a fresh interpreter: the first shield of a model and
    the same shield again with the whole-shield cache emptied, which reuses the model's
    derivations and compiled functions and redoes every number (bounds, tables, certificate)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", _BUILD_SCRIPT], capture_output=True, text=True, check=True
    )
    return dict(json.loads(proc.stdout))


def _median_per_item(fn: Callable[[], int], repeats: int) -> float:
    """Median over ``repeats`` of ``fn``'s wall time divided by the item count it returns."""
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        n = fn()
        samples.append((time.perf_counter() - t0) / n)
    return statistics.median(samples)


@dataclass(frozen=True)
class QPTimes:
    """Per-solve QP times [s] on one recorded episode (see :func:`qp_times`)."""

    n: int
    m: int
    exact: float  # the shield's exact backend, through the shield
    shield: float  # the shield's proxsuite backend, through the shield (builds the matrices)
    dense: float  # DenseQP.solve alone on the recorded matrices (all seven passed, as the shield)
    proxsuite: float  # proxsuite's own update + solve on the same data (the floor under DenseQP)
    fresh: float  # a fresh qpsolvers.solve_qp(..., solver="proxqp") per step
    dense_p50: float  # median of the individual DenseQP.solve times


def _interleaved_medians(fns: Sequence[Callable[[], int]], repeats: int) -> list[float]:
    """Like :func:`_median_per_item` for several functions, their repeats taken in turn.

    On a shared machine a burst of load then hits every function alike instead of one of
    them, which keeps the ratios of one run meaningful.
    """
    for fn in fns:
        fn()  # warm-up
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, store in zip(fns, samples, strict=True):
            t0 = time.perf_counter()
            n = fn()
            store.append((time.perf_counter() - t0) / n)
    return [statistics.median(store) for store in samples]


def qp_times(env_id: str, repeats: int, **shield_settings: Any) -> QPTimes:
    """Per-step QP time of the shield (exact, proxsuite backends) and of a fresh solve_qp [s].

    The QPs are recorded from a shielded episode with random actions; each is then solved by
    the shield's own solver path, by :class:`~shields.qp.DenseQP` alone, by proxsuite's
    ``update`` + ``solve`` alone, and by ``qpsolvers.solve_qp`` called afresh, as a per-step
    user of a general QP layer would. Times are the mean per solve (outliers such as
    proxsuite's rare iteration-limit stops included), median over at least 5 interleaved
    repeats; ``dense_p50`` is the median single DenseQP solve.
    """
    import qpsolvers

    from shields import make_shield
    from shields.evaluation import rollout
    from shields.qp import DenseQP

    env = gym.make(env_id)
    settings = {**_uncertified(env_id), **shield_settings}
    rec = make_shield(env, "esor", record=True, **settings)
    rng = np.random.default_rng(0)
    rollout(env, lambda o, i: rng.uniform(-1, 1), rec, seed=0, max_steps=1000)
    recs = [r for r in rec.records if r["feasible"]]
    prox = make_shield(env, "esor", qp_backend="proxsuite", **settings)
    mats = [rec.record_matrices(r) for r in recs]
    n, m = mats[0]["q"].size, mats[0]["l"].size
    dense = DenseQP(n, m, box=True, check=False)  # as the shield builds it
    raw = DenseQP(n, m, box=True, check=False)
    raw.solve(**mats[0])
    raw_qp = raw.solver

    def exact() -> int:
        for r in recs:
            rec.solve_record(r)
        return len(recs)

    def proxsuite_path() -> int:
        for r in recs:
            prox.solve_record(r)
        return len(recs)

    def dense_solve() -> int:
        for mat in mats:
            dense.solve(**mat)
        return len(mats)

    def proxsuite_only() -> int:
        update, solve = raw_qp.update, raw_qp.solve
        for mat in mats:
            update(None, mat["q"], None, None, mat["C"], mat["l"], mat["u"], None, None)
            solve()
        return len(mats)

    def fresh() -> int:
        for mat in mats:  # l <= C x <= u  as  [C; -C] x <= [u; -l] (finite rows only)
            G = np.vstack([mat["C"], -mat["C"]])
            h = np.concatenate([mat["u"], -mat["l"]])
            keep = np.isfinite(h)
            qpsolvers.solve_qp(
                mat["P"], mat["q"], G[keep], h[keep], lb=mat["lb"], ub=mat["ub"], solver="proxqp"
            )
        return len(mats)

    fns = (exact, proxsuite_path, dense_solve, proxsuite_only, fresh)
    t = _interleaved_medians(fns, max(repeats, 5))
    singles = []
    for mat in mats:
        t0 = time.perf_counter()
        dense.solve(**mat)
        singles.append(time.perf_counter() - t0)
    exact_t, shield_t, dense_t, prox_t, fresh_t = t
    return QPTimes(
        n, m, exact_t, shield_t, dense_t, prox_t, fresh_t, dense_p50=statistics.median(singles)
    )


# -- vectorised envs, batched shield, training, profile ----------------------------------------
def _vec_actions(n_envs: int, n: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, n_envs, 1)).astype(np.float32)


def vec_steps_per_second(step: Callable[[Any], Any], actions: np.ndarray, n_steps: int) -> float:
    """Sub-env steps per second of ``step`` over ``n_steps`` batched steps (after a warm-up)."""
    n_envs, n_act = actions.shape[1], len(actions)
    for i in range(min(50, n_steps)):
        step(actions[i % n_act])
    t0 = time.perf_counter()
    for i in range(n_steps):
        step(actions[i % n_act])
    return n_envs * n_steps / (time.perf_counter() - t0)


def native_vec(env_id: str, n: int, shield: str | None = None) -> Callable[[Any], Any]:
    """``step`` of the natively vectorised env (optionally behind the batched shield)."""
    from shields.batch import ShieldedVectorEnv

    venv: Any = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    if shield is not None:
        venv = ShieldedVectorEnv(venv, shield, **_uncertified(env_id))
    venv.reset(seed=0)
    return venv.step


def dummy_vec(env_id: str, n: int, shield: str | None = None) -> Callable[[Any], Any]:
    """``step`` of SB3's ``DummyVecEnv`` of N ``gym.make`` envs (optionally SafetyShield each)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from shields import SafetyShield

    def make() -> gym.Env:
        env = gym.make(env_id)
        return SafetyShield(env, shield, **_uncertified(env_id)) if shield is not None else env

    venv = DummyVecEnv([make] * n)
    venv.reset()
    return venv.step


def vector_ratios(
    n_steps: int, sizes: Sequence[int] = (1, 16, 256)
) -> list[tuple[str, int, float, float]]:
    """Steps/s of the native vector env and of DummyVecEnv at each N, both envs."""
    out = []
    for env_id in ("esor_gym/ACC-v0", "esor_gym/Segway-v0"):
        for n in sizes:
            steps = max(20, n_steps // n)
            acts = _vec_actions(n)
            native = vec_steps_per_second(native_vec(env_id, n), acts, steps)
            dummy = vec_steps_per_second(dummy_vec(env_id, n), acts, steps)
            out.append((env_id, n, native, dummy))
    return out


def shielded_vector_ratio(n_steps: int, n: int = 256) -> tuple[float, float]:
    """Steps/s of the batched ESOR shield on the vector ACC vs N SafetyShield envs (DummyVecEnv)."""
    acts = _vec_actions(n)
    steps = max(20, n_steps // n)
    native = vec_steps_per_second(native_vec("esor_gym/ACC-v0", n, "esor"), acts, steps)
    dummy = vec_steps_per_second(dummy_vec("esor_gym/ACC-v0", n, "esor"), acts, max(5, steps // 4))
    return native, dummy


def model_shielded_vector_ratio(n_steps: int, n: int = 256) -> tuple[float, float]:
    """Steps/s of the batched model shield (ESOR) on the vector point mass vs N
    ``SafetyShield.from_model`` envs in SB3's DummyVecEnv (random 2-D actions)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from shields import SafetyShield
    from shields.wrappers import ModelShieldedVectorEnv

    env_id = "esor_gym/PointMass-v0"
    acts = np.random.default_rng(0).uniform(-1, 1, (64, n, 2)).astype(np.float32)
    steps = max(20, n_steps // n)
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    model = venv.unwrapped.model  # type: ignore[attr-defined]
    native = ModelShieldedVectorEnv(venv, model, start_at_rest=True)
    native.reset(seed=0)

    def make() -> gym.Env:
        env = gym.make(env_id)
        return SafetyShield.from_model(env, env.unwrapped.model, start_at_rest=True)  # type: ignore[attr-defined]

    dummy = DummyVecEnv([make] * n)
    dummy.reset()
    return (
        vec_steps_per_second(native.step, acts, steps),
        vec_steps_per_second(dummy.step, acts, max(5, steps // 4)),
    )


def ppo_rates(total: int, n_envs: int = 16) -> tuple[float, float]:
    """PPO timesteps/s on the vector ACC without and with the batched ESOR shield (tiny nets)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor

    from esor_gym.sb3 import SB3VecEnv
    from shields.batch import ShieldedVectorEnv

    torch.set_num_threads(1)  # tiny nets: threads cost more than they save, and add noise
    rates = []
    for shielded in (False, True):
        venv: Any = gym.make_vec(
            "esor_gym/ACC-v0", num_envs=n_envs, vectorization_mode="vector_entry_point"
        )
        if shielded:
            venv = ShieldedVectorEnv(venv, "esor")
        model = PPO(
            "MlpPolicy",
            VecMonitor(SB3VecEnv(venv)),
            n_steps=64,
            batch_size=256,
            n_epochs=2,
            policy_kwargs={"net_arch": [16, 16]},
            seed=0,
            device="cpu",
        )
        model.learn(n_envs * 64)  # warm-up: first-call costs
        t0 = time.perf_counter()
        model.learn(total, reset_num_timesteps=True)
        rates.append(total / (time.perf_counter() - t0))
    return rates[0], rates[1]


def profile_shielded_step(n_steps: int, top: int = 12) -> str:
    """cProfile summary (by own time) of a shielded single ACC env stepping with random actions."""
    import cProfile
    import io
    import pstats

    env, actions = shield_case("esor_gym/ACC-v0").make()
    time_steps(env, actions, 200)
    prof = cProfile.Profile()
    prof.enable()
    time_steps(env, actions, n_steps)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).strip_dirs().sort_stats("tottime").print_stats(top)
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls"))
    return "\n".join(lines[start : start + top + 1])


def batch_phases(n_steps: int, n: int = 256) -> dict[str, float]:
    """Per-step time [s] of the shielded vector ACC's phases: shield filter, env step, rest."""
    from shields.batch import ShieldedVectorEnv

    venv = ShieldedVectorEnv(
        gym.make_vec("esor_gym/ACC-v0", num_envs=n, vectorization_mode="vector_entry_point"),
        "esor",
    )
    venv.reset(seed=0)
    acts = _vec_actions(n)
    totals = {"shield.filter": 0.0, "env.step": 0.0, "total": 0.0}
    filt, inner = venv.shield.filter, venv.env.step

    def timed(store: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            out = fn(*a, **k)
            totals[store] += time.perf_counter() - t0
            return out

        return wrapper

    venv.shield.filter = timed("shield.filter", filt)  # type: ignore[method-assign]
    venv.env.step = timed("env.step", inner)  # type: ignore[method-assign]
    for i in range(n_steps):
        t0 = time.perf_counter()
        venv.step(acts[i % len(acts)])
        totals["total"] += time.perf_counter() - t0
    return {k: v / n_steps for k, v in totals.items()}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="steps per repeat")
    parser.add_argument("--repeats", type=int, default=7, help="repeats per case (median)")
    parser.add_argument("--quick", action="store_true", help="short runs: about 3 min on 2 cores")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.repeats = min(args.steps, 3000), min(args.repeats, 3)
    results = [run_case(case, args.steps, args.repeats) for case in default_cases()]
    print(format_table(results))
    print("\nShielded step (ESOR, gym.make + SafetyShield) vs unshielded step, same run")
    print(
        "pass-through = the wrapper's step with the filter replaced by the identity; filter =\n"
        "shielded - pass-through, the decision itself; the goal's budget for it = goal x plain -\n"
        "pass-through"
    )
    print(
        f"{'env':<30} {'plain':>7} {'pass':>7} {'shielded':>9} {'ratio':>6} {'filter':>7} "
        f"{'budget':>7}  [us]  goal <= 1.5 (ACC), <= 2 (Segway)"
    )
    for env_id, bare, shielded_step, through in shield_ratios(args.steps // 4, args.repeats):
        ratio = shielded_step.median / bare.median
        row = f"{env_id:<30} {bare.median * 1e6:7.2f} "
        if through is None:
            row += f"{'':>7} {shielded_step.median * 1e6:9.2f} {ratio:6.2f}"
        else:
            goal = 1.5 if "ACC" in env_id else 2.0
            row += (
                f"{through.median * 1e6:7.2f} {shielded_step.median * 1e6:9.2f} {ratio:6.2f} "
                f"{(shielded_step.median - through.median) * 1e6:7.2f} "
                f"{(goal * bare.median - through.median) * 1e6:7.2f}"
            )
        print(row)
    print("\nShield QP per step vs a fresh qpsolvers.solve_qp (proxqp) per step, recorded QPs")
    print(
        "mean per solve [us], median over repeats; shield = the shield's proxsuite path (builds\n"
        "the matrices), DenseQP = DenseQP.solve alone, proxsuite = its update+solve alone,\n"
        "p50 = median single DenseQP.solve; ratios against fresh, goal <= 0.2"
    )
    print(
        f"{'case':<24} {'n':>1} {'m':>1} {'exact':>7} {'shield':>7} {'DenseQP':>8} "
        f"{'proxsuite':>9} {'fresh':>7} {'p50':>6}  {'exact/':>6} {'shield/':>7} {'Dense/':>6}"
    )
    for label, env_id, extra in (
        ("ACC-v0", "esor_gym/ACC-v0", {}),
        ("ACC-v0 + CLF", "esor_gym/ACC-v0", {"clf": True}),
        ("Segway-v0", "esor_gym/Segway-v0", {}),
    ):
        qt = qp_times(env_id, args.repeats, **extra)
        us = [v * 1e6 for v in (qt.exact, qt.shield, qt.dense, qt.proxsuite, qt.fresh)]
        print(
            f"{label:<24} {qt.n:>1} {qt.m:>1} {us[0]:7.2f} {us[1]:7.2f} {us[2]:8.2f} "
            f"{us[3]:9.2f} {us[4]:7.2f} {qt.dense_p50 * 1e6:6.2f}  {qt.exact / qt.fresh:6.3f} "
            f"{qt.shield / qt.fresh:7.3f} {qt.dense / qt.fresh:6.3f}"
        )
    vec_budget = 20_000 if args.quick else 200_000  # sub-env steps per measurement
    print("\nNative vector env vs SB3 DummyVecEnv of N gym.make envs [sub-env steps/s]")
    print(f"{'env':<22} {'N':>4} {'native':>11} {'DummyVecEnv':>12} {'ratio':>7}")
    for env_id, n, native, dummy in vector_ratios(vec_budget):
        print(f"{env_id:<22} {n:4d} {native:11.0f} {dummy:12.0f} {native / dummy:7.1f}")
    native, dummy = shielded_vector_ratio(vec_budget)
    print("\nShielded vector ACC (ESOR, N = 256) vs 256 SafetyShield envs in DummyVecEnv")
    print(f"{'batched [steps/s]':>18} {'DummyVecEnv [steps/s]':>22} {'ratio':>7}  goal >= 40")
    print(f"{native:18.0f} {dummy:22.0f} {native / dummy:7.1f}")
    native, dummy = model_shielded_vector_ratio(vec_budget)
    print("\nShielded vector PointMass (model shield, ESOR, N = 256) vs 256 envs in DummyVecEnv")
    print(f"{'batched [steps/s]':>18} {'DummyVecEnv [steps/s]':>22} {'ratio':>7}")
    print(f"{native:18.0f} {dummy:22.0f} {native / dummy:7.1f}")
    plain, shielded = ppo_rates(4096 if args.quick else 32_768)
    print("\nPPO on the vector ACC (N = 16, MLP 16x16), with and without the batched ESOR shield")
    print(f"{'plain [steps/s]':>16} {'shielded [steps/s]':>19} {'ratio':>7}  goal >= 0.7")
    print(f"{plain:16.0f} {shielded:19.0f} {shielded / plain:7.2f}")
    print("\nModel shield construction in a fresh interpreter [s]; second = the same shield")
    print("again, its numbers redone, the model's derivations and compiled functions reused")
    print(f"{'model':<28} {'first':>7} {'second':>7} {'ratio':>7}")
    for name, (first, second) in construction_times().items():
        print(f"{name:<28} {first:7.2f} {second:7.2f} {first / second:7.1f}")
    print("\nWhere a shielded step spends its time")
    print("single ACC + SafetyShield (cProfile, by own time):")
    print(profile_shielded_step(2000 if args.quick else 10_000))
    phases = batch_phases(50 if args.quick else 400)
    print("\nbatched shielded ACC, N = 256, per batched step:")
    rest = phases["total"] - phases["shield.filter"] - phases["env.step"]
    for name, value in (*phases.items(), ("wrapper rest", rest)):
        share = 100.0 * value / phases["total"]
        print(f"  {name:<14} {value * 1e6:9.1f} us  {share:5.1f} %")


if __name__ == "__main__":
    main()
