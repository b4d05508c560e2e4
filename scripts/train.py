"""Train an SB3 agent with or without the ESOR shield.

Examples::

    python scripts/train.py --env acc --algo ppo --shield esor --out runs/acc-ppo
    python scripts/train.py --config my.yaml --set total_timesteps=50000 policy_kwargs.net_arch=[32]
    python scripts/train.py --resume runs/acc-ppo --set total_timesteps=200000
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.config import load_config
from agents.errors import AgentsError, TrainingInterrupted
from agents.training import resume_config, train


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", help="YAML config (merged over agents/configs/<env>_<algo>.yaml)")
    ap.add_argument(
        "--env", help="acc, segway, point_mass, an env id, or module:id for a user's env"
    )
    ap.add_argument("--algo", help="ppo, ppo_lagrangian, sac or td3")
    ap.add_argument("--shield", help="none, esor, nominal, oracle, dob, ar")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--steps", type=int, help="total_timesteps (decisions)")
    ap.add_argument("--out", help="run directory")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    flags = {"env": args.env, "algo": args.algo, "shield": args.shield, "seed": args.seed,
             "total_timesteps": args.steps, "out": args.out}  # fmt: skip
    overrides = [f"{k}={v}" for k, v in flags.items() if v is not None] + list(args.set)
    try:
        if args.resume:
            cfg = resume_config(args.resume, overrides)
        else:
            cfg = load_config(args.config, overrides)
        result = train(cfg, resume=bool(args.resume), overwrite=args.overwrite,
                       progress_bar=not args.no_progress)  # fmt: skip
    except TrainingInterrupted as exc:
        print(str(exc), file=sys.stderr)
        return 130 if exc.signal_name == "SIGINT" else 143
    except AgentsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"run_dir": str(result.run_dir), **result.summary["training"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
