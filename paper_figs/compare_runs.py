"""Side-by-side learning curves of several training runs (the arms of an A/B), each from its
``metrics.csv`` or ``metrics.csv.gz``, against samples: the payload's velocity RMSE against the
command [m/s, rad/s] next to a motionless team's, the length of finished episodes [s], value loss,
policy entropy, clip fraction, update time and samples/s, and the curriculum's terrain row; one
colour per arm, a rolling median over ``--window`` iterations over the faint per-iteration values.
A terminal table gives each arm's medians over its last 20 iterations, ``--at-samples`` one per
sample count, over the 20 iterations around it (arms compared at equal samples), and
``--at-iterations`` one after each iteration count (equal updates: arms whose W differs), and
``--at-seconds`` one after each number of seconds of training iterations (equal card time).

    python -m paper_figs.compare_runs \\
        recipe=docs/results/recipe/ab_run11/recipe_metrics.csv.gz \\
        bf16=docs/results/recipe/ab_run11/bf16_metrics.csv.gz \\
        critic_on_actor=docs/results/recipe/ab_run11/critic_on_actor_metrics.csv.gz \\
        --out docs/results/recipe/ab_run11/learning_curves.png \\
        --title "Run 11: three arms from policies/n4_rough on one H100 (N = 4, W = 2048, mixed terrain)"

The training curves pool every terrain row the curriculum has the worlds on, and the rows climb
during a run: a training RMSE that rises with the terrain row (panel i) is harder ground, not a
regression. Compare the arms at equal samples, not a curve against its own start. Run 11's arms
shared one card until the first stopped, so its times (g, h) are the shared card's.
"""

from __future__ import annotations

import argparse
import csv
import os
from typing import NamedTuple

import numpy as np

from newtoncarry.logging import read_columns
from newtoncarry.mdp.metrics import (DISTANCE_RATIO, XY_RMSE, XY_RMSE_MOTIONLESS, YAW_RMSE, YAW_RMSE_MOTIONLESS,
                                 episode_mean)
from newtoncarry.logging import rolling_median
from paper_figs.learning_curve import TERRAIN_LEVEL, plot_defined
from paper_figs.results_file import save_figure

SAMPLES = "perf/total_samples"
EPISODE_LENGTH = episode_mean("length_s")
UPDATE_TIME = "perf/update_time_s"
ROLLOUT_TIME = "perf/rollout_time_s"
SAMPLES_PER_S = "perf/samples_per_s"
HINGE_GAP = "hinge_error_m"  # each team's worst hinge gap, averaged over the rollout [m]
TABLE_ITERATIONS = 20
COMPILING = (ROLLOUT_TIME, UPDATE_TIME, SAMPLES_PER_S)
SECONDS = "seconds of training iterations"
#: An iteration that took this many times the median compiled at a start or a resume.
COMPILED = 3.0


class Panel(NamedTuple):
    title: str
    ylabel: str
    column: str
    motionless: str | None = None  # the same metric for a team that stands still, dashed
    log: bool = False


PANELS = (
    Panel("(a) training xy velocity RMSE", "payload xy velocity RMSE [m/s]", XY_RMSE, XY_RMSE_MOTIONLESS),
    Panel("(b) training yaw-rate RMSE", "payload yaw-rate RMSE [rad/s]", YAW_RMSE, YAW_RMSE_MOTIONLESS),
    Panel("(c) episode length at done (survival proxy)", "length of finished episodes [s]", EPISODE_LENGTH),
    Panel("(d) value loss", "value loss (log)", "train/value_loss", log=True),
    Panel("(e) policy entropy", "action distribution entropy [nats]", "train/entropy"),
    Panel("(f) clip fraction", "fraction of ratios clipped", "train/clip_frac"),
    Panel("(g) update time per iteration", "PPO update [s]", UPDATE_TIME),
    Panel("(h) throughput", "samples/s", SAMPLES_PER_S),
    Panel("(i) curriculum terrain row (mean over tiles)", "mean terrain level (row)", TERRAIN_LEVEL),
)
PLOTTED = [c for panel in PANELS for c in (panel.column, panel.motionless) if c]


class BadRun(ValueError):
    """An argument or metrics file that cannot be plotted; its message is the one line shown."""


def read_run(item: str) -> tuple[str, dict[str, np.ndarray]]:
    """``LABEL=PATH`` -> (label, {column: per-iteration values}); a column the file does not log
    (or never fills) is left out, so that its curve is skipped."""
    label, sep, path = item.partition("=")
    if not sep or not label or not path:
        raise BadRun(f"{item!r} is not LABEL=PATH")
    if not os.path.isfile(path):
        raise BadRun(f"{label}: no metrics file {path!r}")
    try:
        cols = read_columns(path, [SAMPLES] + PLOTTED + [DISTANCE_RATIO, HINGE_GAP, ROLLOUT_TIME])
    except (OSError, EOFError, UnicodeDecodeError, ValueError, csv.Error) as e:  # not a (gzipped) CSV of numbers
        raise BadRun(f"{label}: cannot read {path}: {e}") from None
    if not cols[SAMPLES]:
        raise BadRun(f"{label}: {path} has no iterations (no rows under its header)")
    logged = {n: np.asarray(v) for n, v in cols.items() if np.isfinite(v).any()}
    if SAMPLES not in logged:
        raise BadRun(f"{label}: {path} has no {SAMPLES} column (the x axis)")
    if len(logged) == 1:
        raise BadRun(f"{label}: {path} logs none of the plotted columns ({', '.join(PLOTTED)})")
    if ROLLOUT_TIME in logged and UPDATE_TIME in logged:
        logged[SECONDS] = training_seconds(logged[ROLLOUT_TIME] + logged[UPDATE_TIME])
    for column in COMPILING:  # the first iteration's times include XLA's compilation (20-25 s)
        if column in logged:
            logged[column] = np.concatenate([[np.nan], logged[column][1:].astype(float)])
    return label, logged


def training_seconds(iteration_s: np.ndarray) -> np.ndarray:
    """The seconds of rollouts and updates after each iteration, the card time an arm has had.
    Iterations longer than ``COMPILED`` times the median (XLA's compilation at a start, and again
    at a resume) count as the median, so a run resumed in another call is not charged twice."""
    t = np.asarray(iteration_s, dtype=float)
    median = np.nanmedian(t)
    return np.cumsum(np.where(np.isfinite(t) & (t <= COMPILED * median), t, median))


def read_runs(items: list[str]) -> dict[str, dict[str, np.ndarray]]:
    runs = {}
    for item in items:
        label, cols = read_run(item)
        if label in runs:
            raise BadRun(f"label {label!r} given twice")
        runs[label] = cols
    return runs


def samples_axis(runs: dict[str, dict[str, np.ndarray]]) -> tuple[dict[str, np.ndarray], str]:
    """Each arm's x [M samples] and the axis label. A log resumed from an earlier run counts its
    samples on: its first row holds more than one iteration's worth. Then every arm counts from its
    first row, so that arms continuing one policy start together."""
    totals = {label: cols[SAMPLES] for label, cols in runs.items()}
    resumed = any(len(s) > 1 and s[0] > 1.5 * (s[1] - s[0]) for s in totals.values())
    if resumed:
        return ({label: (s - s[0]) / 1e6 for label, s in totals.items()},
                "samples since each log's first iteration [M] (perf/total_samples counts on from an earlier run)")
    return {label: s / 1e6 for label, s in totals.items()}, "samples [M]"


def fit_y(ax, raw: list[np.ndarray], medians: list[np.ndarray], log: bool):
    """The y range of the medians and of the 1st..99th percentile of the raw values: each run's
    first iteration (compilation) and a rare blow-up would otherwise flatten every curve."""
    raw_values = np.concatenate([r[np.isfinite(r)] for r in raw] + [np.empty(0)])
    median_values = np.concatenate([m[np.isfinite(m)] for m in medians] + [np.empty(0)])
    if log:  # a non-positive value cannot sit on a log axis
        raw_values, median_values = raw_values[raw_values > 0], median_values[median_values > 0]
    if not raw_values.size and not median_values.size:
        return
    values = np.concatenate([np.percentile(raw_values, [1, 99]) if raw_values.size else [], median_values])
    lo, hi = values.min(), values.max()
    if log:
        ax.set_ylim(lo / 1.3, hi * 1.3)
    else:
        pad = 0.06 * (hi - lo) or 0.05 * abs(hi) or 1.0
        ax.set_ylim(lo - pad, hi + pad)


def plot_runs(runs: dict[str, dict[str, np.ndarray]], out: str, title: str, window: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    x, xlabel = samples_axis(runs)
    colors = {label: f"C{i}" for i, label in enumerate(runs)}
    fig, axes = plt.subplots(3, 3, figsize=(16, 11), sharex=True, layout="constrained")
    for ax, panel in zip(axes.flat, PANELS):
        raw, medians = [], []
        for label, cols in runs.items():
            if panel.column in cols:
                raw.append(cols[panel.column])
                medians.append(rolling_median(raw[-1], window))
                plot_defined(ax, x[label], raw[-1], color=colors[label], lw=0.6, alpha=0.25)
                plot_defined(ax, x[label], medians[-1], color=colors[label], lw=1.6)
            if panel.motionless in cols:
                medians.append(rolling_median(cols[panel.motionless], window))
                plot_defined(ax, x[label], medians[-1], "--", color=colors[label], lw=1)
        if not raw and not medians:
            ax.text(0.5, 0.5, f"no run logs {panel.column}", ha="center", va="center", transform=ax.transAxes)
        if panel.log:
            ax.set_yscale("log")
        fit_y(ax, raw, medians, panel.log)
        ax.set(title=panel.title, ylabel=panel.ylabel)
        ax.grid(alpha=0.3, which="both" if panel.log else "major")
    for ax in axes[-1]:
        ax.set_xlabel(xlabel, fontsize=8 if len(xlabel) > 20 else None)
    handles = [Line2D([], [], color=colors[label], lw=2, label=label) for label in runs] + [
        Line2D([], [], color="0.3", lw=1.6, label=f"median of {window} iterations"),
        Line2D([], [], color="0.3", lw=0.6, alpha=0.4, label="per iteration"),
        Line2D([], [], color="0.3", ls="--", lw=1, label="motionless team (a, b)")]
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    save_figure(fig, out, tight_layout=False)  # the legend sits "outside", by the figure's own layout


def window_median(cols: dict[str, np.ndarray], column: str, rows: slice) -> float:
    values = cols.get(column, np.empty(0))[rows]
    return float(np.nanmedian(values)) if np.isfinite(values).any() else float("nan")


TABLE = (  # header, column, format[, scale]
    ("xy RMSE", XY_RMSE, "{:.3f}"), ("xy still", XY_RMSE_MOTIONLESS, "{:.3f}"),
    ("yaw RMSE", YAW_RMSE, "{:.3f}"), ("yaw still", YAW_RMSE_MOTIONLESS, "{:.3f}"),
    ("length s", EPISODE_LENGTH, "{:.1f}"), ("rollout s", ROLLOUT_TIME, "{:.3f}"), ("update s", UPDATE_TIME, "{:.3f}"),
    ("samples/s", SAMPLES_PER_S, "{:.0f}"), ("terrain", TERRAIN_LEVEL, "{:.2f}"),
    ("hinge mm", HINGE_GAP, "{:.2f}", 1e3))
AT_SAMPLES_TABLE = (("xy RMSE", XY_RMSE, "{:.3f}"), ("xy still", XY_RMSE_MOTIONLESS, "{:.3f}"),
                    ("distance", DISTANCE_RATIO, "{:.2f}"), ("length s", EPISODE_LENGTH, "{:.1f}"))


def cells(cols: dict[str, np.ndarray], rows: slice, table=TABLE) -> str:
    """The ``table``'s medians over ``rows`` of one arm's iterations, formatted ("-": not logged)."""
    out = []
    for _, column, fmt, *scale in table:
        value = window_median(cols, column, rows) * (scale[0] if scale else 1.0)
        out.append(f"{fmt.format(value) if np.isfinite(value) else '-':>9}")
    return " ".join(out)


def summary_table(runs: dict[str, dict[str, np.ndarray]]) -> str:
    """Per arm: iterations, samples, and the medians of its last iterations (RMSE in m/s and rad/s;
    "still" is the motionless team's)."""
    x, _ = samples_axis(runs)
    width = max(len("arm"), *map(len, runs))
    lines = [f"median of the last {TABLE_ITERATIONS} iterations",
             f"{'arm':<{width}} {'iters':>6} {'samples M':>9} " + " ".join(f"{h:>9}" for h, *_ in TABLE)]
    for label, cols in runs.items():
        lines.append(f"{label:<{width}} {len(cols[SAMPLES]):>6} {x[label][-1]:>9.2f} "
                     + cells(cols, slice(-TABLE_ITERATIONS, None)))
    return "\n".join(lines)


def at_points_table(runs: dict[str, dict[str, np.ndarray]], points: list[float], axis: str = "samples") -> str:
    """Per point and arm: the medians of the ``TABLE_ITERATIONS`` iterations around the first row
    that reaches it ("-" for an arm that never did). ``axis``: ``"samples"`` (points in millions
    of samples: arms compared at equal samples), ``"iterations"`` (at equal PPO iterations: equal
    updates, whatever the batch) or ``"seconds"`` (``training_seconds``: at equal card time)."""
    if axis == "samples":
        x, header = samples_axis(runs)[0], "samples M"
    elif axis == "seconds":
        missing = [label for label, cols in runs.items() if SECONDS not in cols]
        if missing:
            raise BadRun(f"{', '.join(missing)}: no {ROLLOUT_TIME} and {UPDATE_TIME} columns to count seconds by")
        x, header = {label: cols[SECONDS] for label, cols in runs.items()}, "seconds"
    else:
        x, header = {label: np.arange(1, len(cols[SAMPLES]) + 1) for label, cols in runs.items()}, "iteration"
    width = max(len("arm"), *map(len, runs))
    around = {"samples": "sample count", "iterations": "iteration", "seconds": "second of training iterations"}
    lines = [f"median of the {TABLE_ITERATIONS} iterations around each {around[axis]}",
             f"{header:>9} {'arm':<{width}} " + " ".join(f"{h:>9}" for h, *_ in AT_SAMPLES_TABLE)]
    for point in points:
        for label, cols in runs.items():
            i = int(np.searchsorted(x[label], point))
            rows = slice(max(0, i - TABLE_ITERATIONS // 2), i + TABLE_ITERATIONS // 2)
            row = cells(cols, rows, AT_SAMPLES_TABLE) if i < len(x[label]) else " ".join(
                f"{'-':>9}" for _ in AT_SAMPLES_TABLE)
            lines.append(f"{point:>9g} {label:<{width}} {row}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m paper_figs.compare_runs", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=PATH", help="a run's metrics.csv or metrics.csv.gz and its label")
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--title", default="")
    p.add_argument("--window", type=int, default=15, help="iterations of the rolling median (default 15)")
    p.add_argument("--at-samples", type=float, nargs="+", default=[], metavar="M",
                   help="also tabulate every arm at these sample counts [millions]")
    p.add_argument("--at-iterations", type=int, nargs="+", default=[], metavar="K",
                   help="also tabulate every arm after these PPO iterations (equal updates, whatever W)")
    p.add_argument("--at-seconds", type=float, nargs="+", default=[], metavar="S",
                   help="also tabulate every arm after these seconds of training iterations (rollouts and "
                   "updates, compilations left out: equal card time)")
    args = p.parse_args(argv)
    try:
        if args.window < 1:
            raise BadRun(f"--window {args.window}: needs at least 1 iteration")
        runs = read_runs(args.runs)
        tables = [at_points_table(runs, points, axis) for points, axis in
                  ((args.at_samples, "samples"), (args.at_iterations, "iterations"), (args.at_seconds, "seconds"))
                  if points]
    except BadRun as e:  # one line, no usage: the message names what to fix
        p.exit(2, f"{p.prog}: error: {e}\n")
    plot_runs(runs, args.out, args.title, args.window)
    print(summary_table(runs))
    for table in tables:
        print(table)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
