"""Heat maps of the generalization grid from ``eval.suite``'s ``generalization.json``.

    python -m paper_figs.generalization docs/results/suite/generalization.json --out paper_figs/out

One figure per factor pair of the grid (``eval.conditions.GRID_PAIRS``): survival and xy
velocity RMSE over the pair's values, the other factors at their nominal values.
"""

from __future__ import annotations

from eval.figures import plot_heatmaps
from paper_figs.results_file import draw_from_results


def main(argv=None) -> list[str]:
    return draw_from_results(argv, __doc__, "generalization.json", plot_heatmaps)


if __name__ == "__main__":
    main()
