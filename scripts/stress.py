"""Stress the shields.

Usage:
    python scripts/stress.py --campaign --out results/campaign [--episodes 150] [--quick]
        [--shield model]
    python scripts/stress.py --conservatism
    python scripts/stress.py --point-mass [--episodes 25] [--method esor]
    python scripts/stress.py --acc-stopping [--episodes 10]
    python scripts/stress.py [--seeds 50]

``--campaign`` (SPEC section 7): every named scenario of both envs x five policies (full +1,
full -1, uniform random, bang-bang with random switching, a PPO attacker trained behind the
shield with reward -h) x noise and parameter mismatch x dt in {0.005, 0.01, 0.02}, on the
vector envs behind the batched default shield. Prints the table (episodes, steps, violations,
worst true h, infeasible steps, interventions per row) and writes ``campaign.csv`` (resumable:
a rerun continues where it stopped). About 100,000 episodes with the defaults. ``--shield
model``: the ACC's configurations behind the public model API's shield instead (the certified
stopping barrier derived by the generic certificate, full braking as backup; its own attacker),
written to ``campaign_model.csv`` with the backup steps and the steps outside its box.

``--conservatism``: the price of the certificate on the ACC: mean and smallest h, speed RMSE
and intervention rate, certified default against the paper's settings, on the paper scenario
and the RL comparison's env.

``--point-mass``: ``esor_gym/PointMass-v0`` behind ``SafetyShield.from_model`` (the public model
API), every wind x four policies (straight at the goal through the obstacle, full +x, uniform
random, bang-bang switching every 0.5 s): episodes, violations, worst true h, smallest true HOCBF
row, infeasible steps, interventions. ``--method`` picks the model shield's method (``esor``,
or the privileged ``oracle``, ``dob``, ``ar``, given the truth from the env's info); ``--dt``
its control period (default: the env's).

``--acc-stopping``: the ACC's stopping-distance barrier through the public model API
(``ACCModel.as_control_affine(barrier="stopping")``, ``SafetyShield.from_model`` with full
braking as ``backup_input`` where its rows cannot be met), against the built-in
certified shield, on both braking-lead profiles x three policies (full throttle, uniform
random, bang-bang switching every 0.5 s), from the env's default starts: episodes, steps,
violations, smallest task h and stopping-barrier value, infeasible steps, interventions,
whether the certificate and every start held, the steps the model shield flags outside its box
(the env's brakes reverse a stopped car, below the model's ``v_f >= 0``; the built-in box has
``|v_f| <= 40``) and the steps it applied the backup (the infeasible steps of the start-up
transient, which its certificate leaves to the backup and the counts leave out).

Without any: the worst true h of every shield method (the paper's modes and
baselines uncertified) over aggressive policies and ``--seeds`` random admissible
disturbances, from the paper's start.
"""

from __future__ import annotations

import argparse
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from experiments.campaign import SHIELDS, format_table, iterate, run_campaign

import esor_gym  # noqa: F401  (registers the environments)
from agents.envs import resolve_env_kwargs
from agents.evaluation import ACC_FOLLOWABLE_LEAD
from esor_gym.disturbances import RandomStopAndGo
from shields import make_shield
from shields.certificate import UncertifiedWarning
from shields.evaluation import rollout

METHODS = [
    ("esor", None),
    ("esor", "steady_state"),
    ("esor", "rigorous"),
    ("dob", None),
    ("oracle", None),
    ("ar", None),
    ("nominal", None),
]


def policies(env: gym.Env, seed: int) -> dict:
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    if "Segway" in type(base).__name__:
        return {
            "+1": lambda o, i: 1.0,
            "-1": lambda o, i: -1.0,
            "random": lambda o, i: rng.uniform(-1, 1),
            "nominal": lambda o, i: base.model.nominal_law(i["state"]) / base.u_max,
        }
    return {"full throttle": lambda o, i: 1.0}


def episodes(seeds: int):
    lead = RandomStopAndGo(accel=(0.2, 0.9), v_low_fraction=(0.0, 0.5))
    start = {"initial_state": (20.0, 100.0)}  # the paper's start, for the paper's barrier
    for measured in (True, False):
        yield "ACC", {"lead_speed_measured": measured, **start}, 0
        for s in range(seeds):
            kw = {"lead_speed_measured": measured, "disturbance": "random", "lead_profile": lead}
            yield "ACC", {**kw, **start}, s
    yield "Segway", {}, 0
    for s in range(seeds):
        yield "Segway", {"disturbance": "random"}, s


def settings(plant: str, method: str, margin: str | None) -> dict:
    out: dict = {"certify": "off"}
    if margin:
        out["margin"] = margin
    if plant == "ACC" and (margin or method in ("dob", "ar")):
        out.update(barrier="headway", alpha=0.25)
    return out


def methods_table(seeds: int) -> None:
    stats: dict[tuple[str, str], list[float]] = {}
    for plant, kw, seed in episodes(seeds):
        env = gym.make(f"esor_gym/{plant}-v0", **kw)
        for method, margin in METHODS:
            if method == "nominal" and plant == "ACC" and not kw.get("lead_speed_measured"):
                continue
            name = method + (f" ({margin})" if margin else " (default)")
            shield = make_shield(env, method, **settings(plant, method, margin))
            for pol in policies(env, seed).values():
                ro = rollout(env, pol, shield, seed=seed)
                s = stats.setdefault((plant, name), [np.inf, 0, 0, 0])
                s[0] = min(s[0], ro.h_min)
                s[1] += int((~ro.feasible).sum())
                s[2] += int(ro.intervened.sum())
                s[3] += ro.steps
    print(f"{'plant':<7} {'method':<24} {'worst h':>10} {'infeasible':>11} {'intervened':>11}")
    for (plant, name), (h, inf, itv, n) in stats.items():
        print(f"{plant:<7} {name:<24} {h:>10.4f} {inf / n:>10.2%} {itv / n:>10.2%}")


# -- conservatism: the certified default against the paper's settings --------------------------
#: The paper's ACC shield as the project's default was before the certificate: headway
#: barrier, steady-state margin, alpha 0.25 /s, from the paper's start (100 m).
PAPER_DEFAULT: dict[str, Any] = {
    "barrier": "headway",
    "margin": "steady_state",
    "alpha": 0.25,
    "omega_c": 20.0,
    "certify": "off",
}


def conservatism(episodes: int = 20) -> list[dict[str, Any]]:
    """Mean and smallest true h, speed RMSE to ``v_d`` and intervention rate of the ACC shield,
    certified default against :data:`PAPER_DEFAULT`, for two reference policies (a speed
    tracker and full throttle), on the paper scenario and on the RL comparison's env (random
    ``d0``, the followable random lead), each from its default start (the paper's settings
    from the paper's 100 m, which the certified set does not contain behind a braking lead)."""
    rl_env = resolve_env_kwargs({"disturbance": "random", "lead_profile": ACC_FOLLOWABLE_LEAD})
    out = []
    for env_name, kw in (("paper", {}), ("rl_env", rl_env)):
        for shield_name, settings in (("paper settings", PAPER_DEFAULT), ("certified", {})):
            start = {"initial_state": (20.0, 100.0)} if settings else {}
            env = gym.make("esor_gym/ACC-v0", **kw, **start)
            sh = make_shield(env, "esor", **settings)
            m = env.unwrapped.model
            u_max = float(env.unwrapped.u_max)

            def tracker(o: Any, i: Any, m: Any = m, u_max: float = u_max) -> float:
                v = float(o[0])
                return (m.drag(v) + 300.0 * (m.params.v_d - v)) / u_max

            for pol_name, pol in (("speed tracker", tracker), ("full throttle", lambda o, i: 1.0)):
                rs = [rollout(env, pol, sh, seed=s) for s in range(episodes)]
                out.append(
                    {
                        "env": env_name,
                        "shield": shield_name,
                        "policy": pol_name,
                        "mean_h": float(np.mean([r.h.mean() for r in rs])),
                        "min_h": float(min(r.h_min for r in rs)),
                        "speed_rmse": float(
                            np.mean([np.sqrt(np.mean((r.state[:, 0] - 24.0) ** 2)) for r in rs])
                        ),
                        "intervention_rate": float(np.mean([r.intervened.mean() for r in rs])),
                        "start_gap": float(np.mean([r.state[0, 1] for r in rs])),
                    }
                )
    return out


def _bar(items: range, desc: str) -> Any:
    try:
        from tqdm import tqdm
    except ImportError:
        print(desc, flush=True)
        return items
    return tqdm(items, desc=desc, unit="episode", leave=False)


def point_mass_stress(
    episodes: int, method: str = "esor", dt: float | None = None
) -> list[dict[str, Any]]:
    """The ``--point-mass`` table (see the module docstring)."""
    from esor_gym.envs.point_mass import GOAL, WIND_SCENARIOS
    from shields import SafetyShield

    def goal(obs: np.ndarray, rng: Any, k: int, hold: np.ndarray) -> np.ndarray:
        d = np.asarray(GOAL) - obs
        return np.clip(3.0 * d / max(float(np.linalg.norm(d)), 1e-9), -1.0, 1.0)

    pols = {
        "to goal": goal,
        "+x": lambda o, rng, k, hold: np.array([1.0, 0.0]),
        "random": lambda o, rng, k, hold: rng.uniform(-1.0, 1.0, 2),
        "bang-bang": lambda o, rng, k, hold: hold,
    }
    out = []
    for wind in WIND_SCENARIOS:
        env = gym.make("esor_gym/PointMass-v0", wind=wind, **({} if dt is None else {"dt": dt}))
        model = env.unwrapped.model
        sh = SafetyShield.from_model(
            env,
            model,
            method=method,
            start_at_rest=True,
            true_state=lambda env, info: info["state"],
            true_disturbance=lambda env, info: info["disturbance"],
        )
        for name, pol in pols.items():
            rng = np.random.default_rng(0)
            r = {"method": method, "wind": wind, "policy": name, "episodes": episodes, "steps": 0}
            r.update(violations=0, min_h=np.inf, min_row=np.inf, infeasible=0, interventions=0)
            for ep in _bar(range(episodes), f"{wind}/{name}"):
                obs, info = sh.reset(seed=ep)
                hold = rng.choice([-1.0, 1.0], 2)
                for k in range(10**9):
                    if k % 50 == 0:
                        hold = rng.choice([-1.0, 1.0], 2)
                    x, d = info["state"], info["disturbance"]
                    a = np.asarray(pol(obs, rng, k, hold), dtype=np.float32)
                    obs, _, term, trunc, info = sh.step(a)
                    r["min_row"] = min(r["min_row"], min(model.row_values(x, info["u"], d)))
                    r["min_h"] = min(r["min_h"], info["h"])
                    r["violations"] += info["cost"] > 0.0
                    r["infeasible"] += not info["shield"]["feasible"]
                    r["interventions"] += info["shield"]["intervened"]
                    r["steps"] += 1
                    if term or trunc:
                        break
            out.append(r)
    return out


def acc_stopping_stress(episodes: int) -> list[dict[str, Any]]:
    """The ``--acc-stopping`` table (see the module docstring)."""
    from esor_gym.plants.acc import guaranteed_braking
    from shields import SafetyShield

    pols = {
        "+1": lambda rng, k, hold: 1.0,
        "random": lambda rng, k, hold: float(rng.uniform(-1.0, 1.0)),
        "bang-bang": lambda rng, k, hold: hold,
    }
    out = []
    for profile in ("stop_and_go", "random"):
        env = gym.make("esor_gym/ACC-v0", lead_profile=profile)
        acc, b = env.unwrapped.model, env.unwrapped.disturbance_bounds
        model = env.unwrapped.control_affine_model(barrier="stopping")
        b_f = guaranteed_braking(acc.params, b["d0"].high)
        b_L, tau = max(b["v_l"].rate, b_f), acc.params.tau_d
        shields = {
            # the env's default start (20 m/s behind the lead): full braking, which keeps the
            # stopping set by itself, where the rows cannot be met over the ESOs' transient
            "model": SafetyShield.from_model(env, model, backup_input=-acc.params.u_max),
            "built-in": SafetyShield(gym.make("esor_gym/ACC-v0", lead_profile=profile)),
        }
        for name, pol in pols.items():
            for kind, sh in shields.items():
                rng = np.random.default_rng(0)
                r = {"profile": profile, "policy": name, "shield": kind, "episodes": episodes}
                r.update(steps=0, violations=0, min_h=np.inf, min_stop=np.inf, infeasible=0)
                r.update(interventions=0, certified=sh.shield.certificate.certified, outside=0)
                r["backup"] = 0
                for ep in _bar(range(episodes), f"{profile}/{name}/{kind}"):
                    _, info = sh.reset(seed=ep)
                    starts_certified = info["shield"]["start_certified"]
                    r["certified"] = r["certified"] and bool(starts_certified)
                    hold = 1.0
                    for k in range(10**9):
                        if k % 50 == 0:
                            hold = float(rng.choice([-1.0, 1.0]))
                        a = np.array([pol(rng, k, hold)], dtype=np.float32)
                        _, _, term, trunc, info = sh.step(a)
                        v, gap = info["state"][:2]
                        v_l = info["disturbance"][1]
                        stop = gap - tau * v - v * v / (2 * b_f) + v_l * v_l / (2 * b_L)
                        r["min_stop"] = min(r["min_stop"], stop)
                        r["min_h"] = min(r["min_h"], info["h"])
                        r["violations"] += info["h"] < 0.0
                        r["interventions"] += info["shield"]["intervened"]
                        # the model's box has v_f >= 0; the env's brakes reverse a stopped car
                        r["outside"] += bool(info["shield"].get("outside_box", False))
                        r["backup"] += bool(info["shield"].get("backup", False))
                        r["steps"] += 1
                        if term or trunc:
                            break
                    # the episode's count: the model shield's backup covers the infeasible
                    # steps of the ESOs' start-up transient, which it does not count
                    r["infeasible"] += int(info["shield"]["infeasible"])
                out.append(r)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", action="store_true", help="run the stress campaign")
    ap.add_argument("--conservatism", action="store_true", help="certified vs paper settings")
    ap.add_argument("--out", default="results/campaign", help="campaign output directory")
    ap.add_argument("--episodes", type=int, default=150, help="episodes per policy and config")
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    ap.add_argument("--attacker-decisions", type=int, default=200_000)
    ap.add_argument("--quick", action="store_true", help="three configurations (seconds)")
    ap.add_argument(
        "--shield", choices=SHIELDS, default="builtin", help="--campaign: the shield to stress"
    )
    ap.add_argument("--point-mass", action="store_true", help="PointMass-v0 via the model API")
    ap.add_argument(
        "--acc-stopping", action="store_true", help="the ACC's stopping barrier via the model API"
    )
    ap.add_argument("--method", default="esor", help="--point-mass: the model shield's method")
    ap.add_argument("--dt", type=float, default=None, help="--point-mass: the control period [s]")
    ap.add_argument("--seeds", type=int, default=50, help="without --campaign: random seeds")
    args = ap.parse_args()
    if args.point_mass:
        episodes = 25 if args.episodes == 150 else args.episodes
        print(f"method: {args.method}" + ("" if args.dt is None else f", dt = {args.dt:g} s"))
        print(
            f"{'wind':<8}{'policy':<11}{'episodes':>9}{'steps':>9}{'viol':>6}{'min h':>8}", end=""
        )
        print(f"{'min row':>9}{'infeas':>8}{'interv':>8}")
        for r in point_mass_stress(episodes, args.method, args.dt):
            print(
                f"{r['wind']:<8}{r['policy']:<11}{r['episodes']:>9}{r['steps']:>9}"
                f"{r['violations']:>6}{r['min_h']:>8.3f}{r['min_row']:>9.3f}{r['infeasible']:>8}"
                f"{r['interventions'] / r['steps']:>8.1%}"
            )
        return
    if args.acc_stopping:
        episodes = 10 if args.episodes == 150 else args.episodes
        print(f"{'profile':<13}{'policy':<11}{'shield':<10}{'cert':>5}{'episodes':>9}", end="")
        print(
            f"{'steps':>8}{'viol':>6}{'min h':>9}{'min stop':>10}{'infeas':>8}{'interv':>8}", end=""
        )
        print(f"{'outside':>9}{'backup':>8}")
        for r in acc_stopping_stress(episodes):
            print(
                f"{r['profile']:<13}{r['policy']:<11}{r['shield']:<10}{r['certified']!s:>5}"
                f"{r['episodes']:>9}{r['steps']:>8}{r['violations']:>6}{r['min_h']:>9.2f}"
                f"{r['min_stop']:>10.2f}{r['infeasible']:>8}{r['interventions'] / r['steps']:>8.1%}"
                f"{r['outside']:>9}{r['backup']:>8}"
            )
        return
    if args.conservatism:
        head = f"{'env':<8}{'shield':<16}{'policy':<15}{'mean h':>9}{'min h':>9}"
        print(head + f"{'v rmse':>9}{'interv':>8}{'start D':>9}")
        for r in conservatism():
            print(
                f"{r['env']:<8}{r['shield']:<16}{r['policy']:<15}{r['mean_h']:>9.2f}"
                f"{r['min_h']:>9.3f}{r['speed_rmse']:>9.3f}{r['intervention_rate']:>8.1%}"
                f"{r['start_gap']:>9.1f}"
            )
        return
    if not args.campaign:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UncertifiedWarning)
            methods_table(args.seeds)
        return
    rows = run_campaign(
        args.out,
        episodes=args.episodes,
        seconds=args.seconds,
        attacker_decisions=args.attacker_decisions,
        quick=args.quick,
        progress=iterate,
        shield=args.shield,
    )
    print(format_table(rows))
    tag = "" if args.shield == "builtin" else f"_{args.shield}"
    print(f"written: {args.out}/campaign{tag}.csv")
    bad = [r for r in rows if r.certified and (r.violations or r.infeasible)]
    if bad:
        # a start outside the certified set is not covered by the certificate
        covered = sum(r.uncertified_starts == 0 for r in bad)
        raise SystemExit(
            f"{len(bad)} certified rows with violations or infeasible steps, {covered} of them "
            "with every start certified: see the table"
        )


if __name__ == "__main__":
    main()
