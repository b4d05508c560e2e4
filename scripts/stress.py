"""Stress the shields.

Usage:
    python scripts/stress.py --campaign --out results/campaign [--episodes 150] [--quick]
    python scripts/stress.py [--seeds 50]

``--campaign`` (SPEC section 7): every named scenario of both envs x five policies (full +1,
full -1, uniform random, bang-bang with random switching, a PPO attacker trained behind the
shield with reward -h) x noise and parameter mismatch x dt in {0.005, 0.01, 0.02}, on the
vector envs behind the batched default shield. Prints the table (episodes, steps, violations,
worst true h, infeasible steps, interventions per row) and writes ``campaign.csv`` (resumable:
a rerun continues where it stopped). About 100,000 episodes with the defaults.

Without ``--campaign``: the worst true h of every shield method (the paper's modes and
baselines uncertified) over aggressive policies and ``--seeds`` random admissible
disturbances, from the paper's start.
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np

import esor_gym  # noqa: F401  (registers the environments)
from esor_gym.disturbances import RandomStopAndGo
from shields import make_shield
from shields.campaign import format_table, iterate, run_campaign, totals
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", action="store_true", help="run the stress campaign")
    ap.add_argument("--out", default="results/campaign", help="campaign output directory")
    ap.add_argument("--episodes", type=int, default=150, help="episodes per policy and config")
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length [s]")
    ap.add_argument("--attacker-decisions", type=int, default=200_000)
    ap.add_argument("--quick", action="store_true", help="three configurations (seconds)")
    ap.add_argument("--seeds", type=int, default=50, help="without --campaign: random seeds")
    args = ap.parse_args()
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
    )
    print(format_table(rows))
    t = totals(rows)["certified"]
    print(f"written: {args.out}/campaign.csv")
    if t["violations"] or t["infeasible"]:
        raise SystemExit("certified rows with violations or infeasible steps: see the table")


if __name__ == "__main__":
    main()
