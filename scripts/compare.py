"""Shielded vs unshielded learning curves over seeds, on both envs, with a Markdown table.

    python scripts/compare.py --preset quick --out results/compare          # ~10 min, 2 cores
    python scripts/compare.py --preset quick --out results/compare --ray-address auto

Writes ``OUT/report.md``, ``OUT/learning_curves_<env>.png``, ``OUT/summary.json`` and one run
directory per cell under ``OUT/runs``. Presets: agents/configs/presets.yaml.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.compare import run_compare
from agents.config import parse_overrides
from agents.errors import AgentsError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    import yaml

    from agents.compare import PRESETS

    names = ", ".join(yaml.safe_load(PRESETS.read_text(encoding="utf-8")))
    ap.add_argument(
        "--preset",
        default="quick",
        help=f"{names} (agents/configs/presets.yaml); a grid on an env of your own: "
        "scripts/sweep.py --envs module:id",
    )
    ap.add_argument("--out", default="results/compare")
    ap.add_argument("--workers", type=int, default=2, help="local worker processes")
    ap.add_argument("--ray-address", help="run the grid on this Ray cluster instead")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="retrain cells already finished in --out")
    args = ap.parse_args(argv)
    try:
        run_compare(
            args.preset,
            args.out,
            workers=args.workers,
            ray_address=args.ray_address,
            overrides=parse_overrides(args.set),
            progress_bar=not args.no_progress,
            fresh=args.fresh,
        )
    except AgentsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print((Path(args.out) / "report.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
