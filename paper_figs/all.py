"""Every figure from committed result files (no simulation).

    python -m paper_figs.all [--results docs/results/suite] [--metrics paper_figs/n2_flat_w2048/metrics.csv]
        [--out paper_figs/out]

Figs. 4/6 from a training run's ``metrics.csv`` (``paper_figs.learning_curve``), Fig. 5 from
``tracking.json``, Figs. 7/8 from ``disturbance.json`` and the grid's heat maps from
``generalization.json`` (``eval.suite``'s files). A figure whose input is missing is skipped
with one line.
"""

from __future__ import annotations

import argparse
import os

from paper_figs import disturbance, generalization, learning_curve, tracking


def main(argv=None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="docs/results/suite", help="eval.suite's output folder")
    p.add_argument("--metrics", default="paper_figs/n2_flat_w2048/metrics.csv", help="a training run's metrics.csv")
    p.add_argument("--out", default="paper_figs/out")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    figures = [  # (input file, the figure's main, its arguments)
        (args.metrics, learning_curve.main, ["--out", os.path.join(args.out, "fig4_6_learning_curve.png")]),
        (os.path.join(args.results, "tracking.json"), tracking.main, ["--out", args.out]),
        (os.path.join(args.results, "disturbance.json"), disturbance.main, ["--out", args.out]),
        (os.path.join(args.results, "generalization.json"), generalization.main, ["--out", args.out]),
    ]
    done = []
    for path, draw, extra in figures:
        if not os.path.exists(path):
            print(f"skipped {draw.__module__}: no {path}")
            continue
        done.append(path)
        draw([path, *extra])
    return done


if __name__ == "__main__":
    main()
