"""Reproduce the paper's ACC and Segway comparisons (Figs. 1, 2, 4, 5) and report on its claims.

Usage::

    python scripts/reproduce_paper.py --out DIR [--horizon SECONDS]

Writes ``DIR/fig1_acc_speed_input.png``, ``fig2_acc_h.png``, ``fig4_segway_p_phi.png``,
``fig5_segway_h.png``, ``summary.json`` and ``report.md``, each atomically. The experiments,
metrics and claim checks are in :mod:`experiments.paper` (``scripts/experiments/``), the figures
in :mod:`experiments.plots`.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from experiments import paper, plots


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line arguments: ``--out`` directory, ``--horizon`` [s]."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--horizon", type=float, default=20.0, help="episode length [s] (paper: 20)"
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run every scenario, write the figures, ``summary.json`` and ``report.md``; return 0."""
    args = parse_args(argv)
    if not args.horizon > 0:
        raise SystemExit(f"--horizon must be positive, got {args.horizon}")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    results = paper.run_all(args.horizon, progress=paper.default_progress)
    figures = {
        "Fig. 1: ACC speeds and input": (plots.fig1_acc, "acc", "fig1"),
        "Fig. 2: ACC safety function": (plots.fig2_acc_h, "acc", "fig2"),
        "Fig. 4: Segway position and pitch": (plots.fig4_segway, "segway", "fig4"),
        "Fig. 5: Segway safety function": (plots.fig5_segway_h, "segway", "fig5"),
    }
    links: dict[str, str] = {}
    for caption, (draw, scenario, key) in figures.items():
        name = plots.FIGURE_FILES[key]
        plots.save_figure(draw(results[scenario]), out / name)
        links[caption] = name
    summary = paper.summary(results)
    paper.write_atomic(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    claims = paper.evaluate_claims(results)
    paper.write_atomic(
        out / "report.md", paper.report_markdown(results, claims, links, args.horizon)
    )
    held = sum(c.reproduced for c in claims)
    print(
        f"wrote {out}: 4 figures, summary.json, report.md ({held}/{len(claims)} claim checks hold)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
