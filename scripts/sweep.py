"""Run a grid env x shield method x algorithm x seed, locally (default) or on a Ray cluster.

    python scripts/sweep.py --envs acc segway --methods esor none --algos ppo sac \\
        --seeds 0 1 2 --out results/sweep --set total_timesteps=50000
    python scripts/sweep.py ... --ray-address auto        # needs the 'ray' extra

Each cell trains into OUT/<env>-<algo>-<method>-s<seed>; ``--report`` also writes the
comparison report (learning curves and table) into OUT.
"""

from __future__ import annotations

import argparse
import sys

from agents.compare import report
from agents.config import parse_overrides
from agents.errors import AgentsError
from agents.sweep import make_grid, run_grid


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--envs", nargs="+", default=["acc", "segway"])
    ap.add_argument("--methods", nargs="+", default=["esor", "none"])
    ap.add_argument("--algos", nargs="+", default=["ppo"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--out", default="results/sweep")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes")
    ap.add_argument("--ray-address", help="run on this Ray cluster (e.g. auto)")
    ap.add_argument("--report", action="store_true", help="write the comparison report too")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="retrain cells already finished in --out")
    args = ap.parse_args(argv)
    try:
        cells = make_grid(
            envs=args.envs,
            methods=args.methods,
            algos=args.algos,
            seeds=args.seeds,
            out=args.out,
            overrides=parse_overrides(args.set),
        )
        wall = run_grid(
            cells,
            workers=args.workers,
            ray_address=args.ray_address,
            progress_bar=not args.no_progress,
            fresh=args.fresh,
        )
        if args.report:
            report(cells, args.out)
    except AgentsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(cells)} cells in {wall:.1f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
