"""The figures that eval's command lines draw beside their results files (the generalization
grid's heat maps), and the PNG writer every figure shares; ``paper_figs`` redraws them from the
files."""

from __future__ import annotations

import os

import numpy as np

METRICS = (("survival", "survival", "RdYlGn", (0.0, 1.0)), ("xy_vel_rmse", "xy velocity RMSE [m/s]", "viridis", None))
"""(cell key, panel title, colour map, colour limits or None) of each panel."""
COST_OF_TRANSPORT = ("cost_of_transport", "cost of transport", "magma_r", None)


def axis_values(grid: dict, factor: str, cells: list) -> list:
    """The factor's grid values that ran, its nominal value among them (in order where numeric):
    the one-factor cells sit at the other factor's nominal value, which need not be a grid value."""
    values = list(grid["factors"][factor])
    if grid["nominal"][factor] not in values:
        values.append(grid["nominal"][factor])
        if all(isinstance(v, (int, float)) for v in values):
            values.sort()
    return [v for v in values if any(c["factors"][factor] == v for c in cells)]


def pair_table(grid: dict, a: str, b: str, metric: str):
    """(values of a, values of b, [len a, len b] array) over the cells where only a and b may
    differ from nominal; NaN where no such cell ran."""
    nominal, others = grid["nominal"], [f for f in grid["nominal"] if f not in (a, b)]
    cells = [c for c in grid["cells"] if all(c["factors"][f] == nominal[f] for f in others)]
    va, vb = (axis_values(grid, f, cells) for f in (a, b))
    table = np.full((len(va), len(vb)), np.nan)
    for c in cells:
        if c["factors"][a] in va and c["factors"][b] in vb and c.get(metric) is not None:
            table[va.index(c["factors"][a]), vb.index(c["factors"][b])] = c[metric]
    return va, vb, table


def plot_heatmaps(grid: dict, out_dir: str, metrics: tuple = METRICS, title: str | None = None) -> list[str]:
    """One figure per factor pair of ``grid`` (``heatmap_<a>_x_<b>.png`` in ``out_dir``), a panel
    per metric of :data:`METRICS` form, titled ``title`` (default: the grid's policy); the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patheffects import withStroke

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for a, b in grid["pairs"]:
        fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 4))
        for ax, (metric, heading, cmap, limits) in zip(np.atleast_1d(axes), metrics):
            va, vb, table = pair_table(grid, a, b, metric)
            vmin, vmax = limits if limits else (None, None)
            image = ax.imshow(table, cmap=cmap, vmin=vmin, vmax=vmax, origin="lower", aspect="auto")
            ax.set(xticks=range(len(vb)), xticklabels=[str(v) for v in vb], yticks=range(len(va)),
                   yticklabels=[str(v) for v in va], xlabel=b, ylabel=a, title=heading)
            for i, j in np.ndindex(table.shape):
                ax.text(j, i, "-" if np.isnan(table[i, j]) else f"{table[i, j]:.2f}", ha="center", va="center",
                        fontsize=8, path_effects=[withStroke(linewidth=2, foreground="w")])  # legible on dark cells
            fig.colorbar(image, ax=ax)
        if title or grid.get("policy"):
            fig.suptitle(title or grid["policy"], fontsize=10)
        paths.append(save_figure(fig, os.path.join(out_dir, f"heatmap_{a}_x_{b}.png")))
    return paths


def save_figure(fig, path: str, tight_layout: bool = True) -> str:
    """Write ``fig`` as a PNG of at most 256 colours and close it (``tight_layout=False`` for a
    figure with its own layout engine)."""
    import io

    import matplotlib.pyplot as plt

    if tight_layout:
        fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=110, format="png")
    plt.close(fig)
    write_palette_png(buffer, path)
    return path


def write_palette_png(source, path: str) -> None:
    """Re-encode the PNG ``source`` (a path or file object) with a 256-colour palette: line plots
    look the same at about a third of the bytes, which matters in a repository that carries many."""
    from PIL import Image

    with Image.open(source) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    palette.save(path, optimize=True)
