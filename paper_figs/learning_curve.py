"""A run's learning curve from its ``metrics.csv`` (or a kept policy's ``metrics.csv.gz``): the
payload's velocity RMSE against the command [m/s, rad/s] next to what a motionless team scores
on the same commands, the distance travelled along the command against the commanded one (with
the terrain level it promotes, per tile type on a mixed grid), and the paper's Figs. 4 (mean
velocity-tracking reward against its motionless value) and 6 (mean total reward), with the
command level and the episode length, per PPO iteration.

    python -m paper_figs.learning_curve paper_figs/n2_flat_w2048/metrics.csv \
        --out paper_figs/n2_flat_w2048/learning_curve.png

Reads only the metrics file (no simulation, no checkpoint), so it runs anywhere. The
committed run: ``paper_figs/n2_flat_w2048/`` (N = 2, flat, W = 2048 on one H100, two
resumed chunks; its ``config.json`` is the run's PPO configuration).
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re

import numpy as np

from newtoncarry.config import EnvConfig
from newtoncarry.logging import open_metrics, read_columns, rolling_median
from newtoncarry.mdp.metrics import (DISTANCE_RATIO, WALKING_METRICS, XY_RMSE, XY_RMSE_MOTIONLESS, YAW_RMSE,
                                 YAW_RMSE_MOTIONLESS, team_size_prefix)
from newtoncarry.mdp.rewards import motionless_tracking
from paper_figs.results_file import save_figure
from newtoncarry.scenario import SCENARIO_FILE, load_scenario


def run_env_config(metrics_path: str) -> EnvConfig:
    """The run's environment config (its ``scenario.json`` beside the metrics, so that
    ``--set`` overrides such as the tracking sigma count), else the defaults."""
    run_dir = os.path.dirname(os.path.abspath(metrics_path))
    if os.path.exists(os.path.join(run_dir, SCENARIO_FILE)):
        return load_scenario(run_dir)[1]
    return EnvConfig()


COLUMNS = ["step", "tracking", "rollout/reward_mean", "curriculum/command_level", "episode/length_s@done",
           "rollout/terminated_frac", "perf/samples_per_s", "perf/rollout_time_s", "perf/update_time_s"]


TERRAIN_LEVEL = "curriculum/terrain_level"


def terrain_level_series(path: str) -> dict[str, list[float]]:
    """``{label: per-iteration mean terrain level}``: the overall mean, and one per tile type where
    the run logged them (``curriculum/terrain_level/<type>``); empty for a run that never left
    level 0 (flat ground), whose panel would only show a line at zero."""
    with open_metrics(path) as f:
        names = [n for n in (csv.DictReader(f).fieldnames or []) if n.startswith(TERRAIN_LEVEL)]
    cols = read_columns(path, names)
    if not any(np.nan_to_num(v).any() for v in cols.values()):
        return {}
    return {("all tiles" if n == TERRAIN_LEVEL else n[len(TERRAIN_LEVEL) + 1:]): v for n, v in cols.items()}


def team_size_series(path: str, metric: str) -> dict[int, list[float]]:
    """``{N: per-iteration metric}`` for each team size of a mixed-size run (its
    ``n<N>/<metric>`` columns); empty for a run of one size."""
    with open_metrics(path) as f:
        names = csv.DictReader(f).fieldnames or []
    sizes = sorted(int(n[1:].split("/", 1)[0]) for n in names
                   if re.fullmatch(r"n\d+/" + re.escape(metric), n))
    cols = read_columns(path, [team_size_prefix(n) + metric for n in sizes])
    return {n: cols[team_size_prefix(n) + metric] for n in sizes}


def size_color(n: int):
    """One colour per team size 2..6, apart from the pooled lines' blue, green and purple."""
    import matplotlib

    return matplotlib.colormaps["autumn"]((n - 2) / 5)


def plot_defined(ax, x, y, *args, **kwargs):
    """``ax.plot`` over the points where ``y`` is defined (episode metrics are NaN in
    iterations where no episode finished, which would break the line)."""
    x, y = np.asarray(x), np.asarray(y)
    keep = ~np.isnan(y)
    return ax.plot(x[keep], y[keep], *args, **kwargs)


def throughput(cols: dict[str, list[float]]) -> dict[str, float]:
    """Median samples/s and update share over the iterations (the median leaves out the
    first iteration of each chunk, which includes compilation)."""
    roll, upd = np.nanmedian(cols["perf/rollout_time_s"]), np.nanmedian(cols["perf/update_time_s"])
    return {"samples_per_s": float(np.nanmedian(cols["perf/samples_per_s"])), "update_share": float(upd / (roll + upd))}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("metrics", help="metrics.csv of a run")
    p.add_argument("--out", default="paper_figs/learning_curve.png")
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    if not os.path.isfile(args.metrics):
        p.error(f"no metrics file {args.metrics!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = read_columns(args.metrics, COLUMNS + list(WALKING_METRICS))
    cols.update({k: rolling_median(cols[k]) for k in WALKING_METRICS})
    it = cols["step"]
    if not it:
        p.error(f"{args.metrics} has no iterations (no rows under its header)")
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    # Walking in physical units: a team that stands still scores the dashed lines.
    ax = axes[0, 0]
    plot_defined(ax, it, cols[XY_RMSE], color="tab:blue", label="payload xy velocity RMSE [m/s]")
    plot_defined(ax, it, cols[XY_RMSE_MOTIONLESS], "--", color="tab:blue", lw=1, label="motionless team, xy")
    plot_defined(ax, it, cols[YAW_RMSE], color="tab:green", label="yaw-rate RMSE [rad/s]")
    plot_defined(ax, it, cols[YAW_RMSE_MOTIONLESS], "--", color="tab:green", lw=1, label="motionless team, yaw")
    for n, rmse in team_size_series(args.metrics, XY_RMSE).items():  # a mixed-size run: each size's own
        plot_defined(ax, it, rolling_median(rmse), ":", lw=1.2, color=size_color(n), label=f"xy, N = {n}")
    # log scale: a solver blow-up in one world (runs before the ``diverged`` termination) puts
    # an iteration at up to 10^9 m/s; the walking range stays readable under it
    ax.set_yscale("log")
    ax.set(xlabel="PPO iteration", ylabel="RMSE against the command", ylim=(0.03, None),
           title="velocity tracking error (finished episodes, median of 15 it.)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[0, 1]
    plot_defined(ax, it, cols[DISTANCE_RATIO], color="tab:purple", label="all worlds")
    sizes = team_size_series(args.metrics, DISTANCE_RATIO)
    for n, ratio in sizes.items():
        plot_defined(ax, it, rolling_median(ratio), ":", lw=1.2, color=size_color(n), label=f"N = {n}")
    if sizes:
        ax.legend(loc="upper left", fontsize=7)
    ax.axhline(1.0, color="k", ls=":", lw=1)
    ax.set(xlabel="PPO iteration", ylabel="distance along the command / commanded", ylim=(-0.1, 1.2),
           title="distance travelled against commanded (median of 15 it.)")
    terrain = terrain_level_series(args.metrics)
    if terrain:  # covering most of the commanded distance is what promotes a team a row
        rows = ax.twinx()
        for label, levels in terrain.items():
            plot_defined(rows, it, levels, lw=2 if label == "all tiles" else 1, label=label,
                         color="k" if label == "all tiles" else None, alpha=0.8)
        rows.set_ylabel("mean terrain level (row)")
        rows.legend(loc="lower right", fontsize=7, title="terrain level", title_fontsize=7)
    ax = axes[1, 0]
    ax.plot(it, cols["tracking"], label="tracking")
    # What a team that never moves scores at the logged mean command level (exact while
    # all worlds share one level).
    env_cfg = run_env_config(args.metrics)
    commands, sigma = env_cfg.commands, env_cfg.rewards.tracking_sigma
    ax.plot(it, [motionless_tracking(lvl, commands, sigma) if not math.isnan(lvl) else float("nan")
                 for lvl in cols["curriculum/command_level"]], "k--", lw=1, label="motionless team")
    ax.legend(loc="lower right", fontsize=8)
    ax.set(xlabel="PPO iteration", ylabel="mean velocity tracking (max 1)", ylim=(0, 1.02),
           title="Fig. 4: velocity tracking")
    level = ax.twinx()
    level.plot(it, cols["curriculum/command_level"], color="tab:orange", lw=1, label="command level")
    level.set_ylabel("mean command level", color="tab:orange")
    ax = axes[1, 1]
    ax.plot(it, cols["rollout/reward_mean"])
    ax.set(xlabel="PPO iteration", ylabel="mean reward per step", title="Fig. 6: total reward")
    length = ax.twinx()
    plot_defined(length, it, cols["episode/length_s@done"], color="tab:red", lw=1)
    length.set_ylabel("length of finished episodes [s]", color="tab:red")
    for a in axes.flat:
        a.grid(alpha=0.3)
    perf = throughput(cols)
    fig.suptitle(f"{args.title}  {perf['samples_per_s']:,.0f} samples/s, update share {perf['update_share']:.0%}",
                 fontsize=9)
    save_figure(fig, args.out)
    print(f"wrote {args.out}; median samples/s {perf['samples_per_s']:.0f}, update share {perf['update_share']:.3f}")


if __name__ == "__main__":
    main()
