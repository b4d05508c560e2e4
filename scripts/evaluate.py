"""Evaluate a trained run (or any saved SB3 model) with and without the shield at test time.

    python scripts/evaluate.py runs/acc-ppo --episodes 20
    python scripts/evaluate.py runs/acc-ppo --model runs/acc-ppo/checkpoints/model_20000.zip

Writes ``eval.json`` and ``eval.csv`` (atomically) into ``--out`` (default: ``RUN_DIR/evaluate``;
the run's own ``eval.json``, which its ``result.json`` summarises, stays as it is). Episodes,
seed and test-time settings default to the run's own evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys

from agents.errors import AgentsError
from agents.evaluation import evaluate_run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dir", help="a run directory written by scripts/train.py")
    ap.add_argument("--model", help="model zip (default: RUN_DIR/final_model.zip)")
    ap.add_argument("--episodes", type=int, help="default: the run's eval_episodes")
    ap.add_argument("--seed", type=int, help="seed of the first episode (default: the run's)")
    ap.add_argument("--shields", nargs="+", help="test-time settings (default: the run's)")
    ap.add_argument("--out", help="output folder (default: RUN_DIR/evaluate)")
    args = ap.parse_args(argv)
    try:
        report = evaluate_run(
            args.run_dir,
            model_path=args.model,
            episodes=args.episodes,
            seed=args.seed,
            shields=args.shields,
            out_dir=args.out,
        )
    except AgentsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
