"""Heat maps of the scaling study from ``scenarios.scaling``'s ``scaling.json``: per policy and
terrain, survival, xy velocity RMSE and cost of transport over team size x payload mass.

    python -m paper_figs.scaling docs/results/scaling_set_mixed_cpu_w8/scaling.json \
        --out docs/results/scaling_set_mixed_cpu_w8

Writes ``<policy>_<terrain>/heatmap_robots_x_payload_mass_kg.png`` (a cell a policy cannot run,
another N for the paper's one-N network, shows "-").
"""

from __future__ import annotations

import os

from eval.figures import COST_OF_TRANSPORT, METRICS, plot_heatmaps
from paper_figs.results_file import draw_from_results


def plot_entry(entry: dict, out_dir: str) -> list[str]:
    """The heat maps of one policy's entry of ``scaling.json``, one per terrain."""
    name = os.path.basename(os.path.normpath(entry["policy"]))
    return [path for terrain, grid in entry["grids"].items()
            for path in plot_heatmaps(grid, os.path.join(out_dir, f"{name}_{terrain}"), METRICS + (COST_OF_TRANSPORT,),
                                      title=f"{entry['policy']} on {terrain} ground")]


def plot_scaling(result: dict, out_dir: str) -> list[str]:
    return [path for entry in result["policies"] for path in plot_entry(entry, out_dir)]


def main(argv=None) -> list[str]:
    return draw_from_results(argv, __doc__, "scaling.json", plot_scaling)


if __name__ == "__main__":
    main()
