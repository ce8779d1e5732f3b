"""A policy's learning curve over its whole training history (``paper_figs.history``: every run,
resume and recipe stage, each new run's start marked and labelled): the payload's velocity RMSE
against the command [m/s, rad/s] next to what a motionless team scores on the same commands, the
distance travelled along the command against the commanded one (with the terrain level it
promotes, per tile type on a mixed grid), and the paper's Figs. 4 (mean velocity-tracking reward
against its motionless value) and 6 (mean total reward), with the command level and the episode
length, per PPO iteration.

    python -m paper_figs.learning_curve policies/n4_rough --out policies/n4_rough/learning_curve.png
    python -m paper_figs.learning_curve runs/n4/metrics.csv --out curve.png

The source is a policy folder (``policy.json`` and ``metrics.csv.gz``) or a run's ``metrics.csv``
(a bare log: no boundaries). Reads only those files (no simulation, no checkpoint), so it runs
anywhere.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re

import numpy as np

from newtoncarry.config import EnvConfig
from newtoncarry.logging import rolling_median
from newtoncarry.mdp.metrics import (DISTANCE_RATIO, WALKING_METRICS, XY_RMSE, XY_RMSE_MOTIONLESS, YAW_RMSE,
                                     YAW_RMSE_MOTIONLESS, team_size_prefix)
from newtoncarry.mdp.rewards import motionless_tracking
from newtoncarry.scenario import SCENARIO_FILE, load_scenario
from paper_figs.history import POLICY_FILE, History, log_history, policy_history, short_name
from paper_figs.results_file import save_figure


def run_env_config(metrics_path: str) -> EnvConfig:
    """The run's environment config (its ``scenario.json`` beside the metrics, so that
    ``--set`` overrides such as the tracking sigma count), else the defaults."""
    run_dir = os.path.dirname(os.path.abspath(metrics_path))
    if os.path.exists(os.path.join(run_dir, SCENARIO_FILE)):
        return load_scenario(run_dir)[1]
    return EnvConfig()


COLUMNS = ["tracking", "rollout/reward_mean", "curriculum/command_level", "episode/length_s@done",
           "rollout/terminated_frac", "perf/samples_per_s", "perf/rollout_time_s", "perf/update_time_s"]


TERRAIN_LEVEL = "curriculum/terrain_level"


def as_history(source) -> History:
    """A :class:`History` as given, or that of a log file's path."""
    return source if isinstance(source, History) else log_history(source)


def terrain_level_series(source) -> dict[str, list[float]]:
    """``{label: per-iteration mean terrain level}`` of a log (path or history): the overall mean,
    and one per tile type where the run logged them (``curriculum/terrain_level/<type>``); empty
    for a run that never left level 0 (flat ground), whose panel would only show a line at zero."""
    history = as_history(source)
    names = [n for n in history.header() if n.startswith(TERRAIN_LEVEL)]
    cols = history.columns(names)
    if not any(np.nan_to_num(cols[n]).any() for n in names):
        return {}
    return {("all tiles" if n == TERRAIN_LEVEL else n[len(TERRAIN_LEVEL) + 1:]): cols[n].tolist() for n in names}


def team_size_series(source, metric: str) -> dict[int, list[float]]:
    """``{N: per-iteration metric}`` for each team size of a mixed-size run (its
    ``n<N>/<metric>`` columns); empty for a run of one size."""
    history = as_history(source)
    sizes = sorted(int(n[1:].split("/", 1)[0]) for n in history.header()
                   if re.fullmatch(r"n\d+/" + re.escape(metric), n))
    cols = history.columns([team_size_prefix(n) + metric for n in sizes])
    return {n: cols[team_size_prefix(n) + metric].tolist() for n in sizes}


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


def throughput(cols: dict) -> dict[str, float]:
    """Median samples/s and update share over the iterations (the median leaves out the
    first iteration of each chunk, which includes compilation)."""
    roll, upd = np.nanmedian(cols["perf/rollout_time_s"]), np.nanmedian(cols["perf/update_time_s"])
    return {"samples_per_s": float(np.nanmedian(cols["perf/samples_per_s"])), "update_share": float(upd / (roll + upd))}


def run_median(y, steps, starts: list[int]) -> np.ndarray:
    """The rolling median within each run (``starts``: each run's first step), so that no window
    mixes the end of one run with the fresh episodes of the next."""
    y, steps = np.asarray(y, dtype=float), np.asarray(steps)
    cuts = sorted({int(i) for i in np.searchsorted(steps, starts) if 0 < i < len(steps)})
    return np.concatenate([rolling_median(piece) for piece in np.split(y, cuts) if len(piece)] or [np.empty(0)])


def motionless_tracking_series(history: History) -> np.ndarray:
    """What a team that never moves scores at each row's mean command level (exact while all
    worlds share one level), with the tracking sigma of the folder each segment's log is in."""
    parts = []
    for segment, cols in history.segment_columns(["curriculum/command_level"]):
        env_cfg = run_env_config(segment.path)
        parts.append([motionless_tracking(lvl, env_cfg.commands, env_cfg.rewards.tracking_sigma)
                      if not math.isnan(lvl) else float("nan") for lvl in cols["curriculum/command_level"]])
    return np.concatenate([np.asarray(p, dtype=float) for p in parts])


def mark_boundaries(axes, numbered, history: History, steps) -> tuple[list, str]:
    """Vertical lines where each run or stage (solid, numbered on the ``numbered`` axes) and each
    resumed call (dotted) began, within the log's steps; the boundaries drawn and the key to the
    numbers."""
    from matplotlib.transforms import blended_transform_factory

    shown = [m for m in history.boundaries if steps[0] <= m.step <= steps[-1]]
    runs = [m for m in shown if m.kind != "resume"]
    for ax in axes:
        for m in shown:
            ax.axvline(m.step, color="0.25", lw=0.9, alpha=0.6) if m.kind != "resume" else ax.axvline(
                m.step, color="0.5", ls=":", lw=0.8)
    for ax in numbered:
        where = blended_transform_factory(ax.transData, ax.transAxes)
        for k, m in enumerate(runs, 1):
            ax.text(m.step, 0.02, f" {k}", transform=where, ha="left", va="bottom", fontsize=7, color="0.2")
    key = "; ".join(f"{k}: it. {m.step}, {m.label}" for k, m in enumerate(runs, 1))
    resumes = "; dotted: a resumed call" if len(runs) < len(shown) else ""
    return shown, f"solid lines, the start of each run or stage: {key}{resumes}" if runs else ""


def team(policy_dir: str) -> str:
    """``": N = 4, mixed, W = 2048"`` from the policy's ``scenario.json`` (empty without one)."""
    path = os.path.join(policy_dir, SCENARIO_FILE)
    if not os.path.isfile(path):
        return ""
    with open(path) as f:
        scenario = json.load(f)
    robots = scenario.get("robots")
    sizes = ", ".join(map(str, robots)) if isinstance(robots, list) else robots
    parts = [f"N = {sizes}" if sizes else "", scenario.get("terrain") or "",
             f"W = {scenario['envs']}" if scenario.get("envs") else ""]
    return ": " + ", ".join(p for p in parts if p) if any(parts) else ""


def default_title(history: History, steps) -> str:
    """The policy, its samples and runs, and which log holds which steps."""
    if history.policy is None:
        return history.segments[0].path
    runs = sum(m.kind != "resume" for m in history.boundaries)
    members = team(history.policy)
    samples = f" {history.samples / 1e6:.1f} M samples," if history.samples else ""
    title = f"{short_name(history.policy)}{members}{';' if members else ','}{samples} {runs} run{'s' * (runs != 1)}"
    if len(history.segments) > 1:  # the earlier runs' rows come from the policy they started from
        earlier = ", ".join(dict.fromkeys(short_name(os.path.dirname(s.path)) for s in history.segments[:-1]))
        title += f"; iterations {int(steps[0])}-{history.segments[-2].last} from {earlier}'s log (the same calls)"
    return title


def plot_learning_curve(history: History, out: str, title: str = "") -> dict:
    """Draw ``history``'s learning curve to ``out``; returns the boundaries drawn, the files read
    and the throughput."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = history.columns(COLUMNS + list(WALKING_METRICS))
    it = cols["step"]
    starts = history.run_starts()
    cols.update({k: run_median(cols[k], it, starts) for k in WALKING_METRICS})
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5))
    xlabel = "PPO iteration" + (" (numbered on across runs)" if len(starts) > 1 else "")
    # Walking in physical units: a team that stands still scores the dashed lines.
    ax = axes[0, 0]
    plot_defined(ax, it, cols[XY_RMSE], color="tab:blue", label="payload xy velocity RMSE [m/s]")
    plot_defined(ax, it, cols[XY_RMSE_MOTIONLESS], "--", color="tab:blue", lw=1, label="motionless team, xy")
    plot_defined(ax, it, cols[YAW_RMSE], color="tab:green", label="yaw-rate RMSE [rad/s]")
    plot_defined(ax, it, cols[YAW_RMSE_MOTIONLESS], "--", color="tab:green", lw=1, label="motionless team, yaw")
    for n, rmse in team_size_series(history, XY_RMSE).items():  # a mixed-size run: each size's own
        plot_defined(ax, it, run_median(rmse, it, starts), ":", lw=1.2, color=size_color(n), label=f"xy, N = {n}")
    # log scale: a solver blow-up in one world (runs before the ``diverged`` termination) puts
    # an iteration at up to 10^9 m/s; the walking range stays readable under it
    ax.set_yscale("log")
    ax.set(xlabel=xlabel, ylabel="RMSE against the command", ylim=(0.03, None),
           title="velocity tracking error (finished episodes, median of 15 it.)")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[0, 1]
    plot_defined(ax, it, cols[DISTANCE_RATIO], color="tab:purple", label="all worlds")
    sizes = team_size_series(history, DISTANCE_RATIO)
    for n, ratio in sizes.items():
        plot_defined(ax, it, run_median(ratio, it, starts), ":", lw=1.2, color=size_color(n), label=f"N = {n}")
    if sizes:
        ax.legend(loc="upper left", fontsize=7)
    ax.axhline(1.0, color="k", ls=":", lw=1)
    ax.set(xlabel=xlabel, ylabel="distance along the command / commanded", ylim=(-0.1, 1.2),
           title="distance travelled against commanded (median of 15 it.)")
    terrain = terrain_level_series(history)
    if terrain:  # covering most of the commanded distance is what promotes a team a row
        rows = ax.twinx()
        for label, levels in terrain.items():
            plot_defined(rows, it, levels, lw=2 if label == "all tiles" else 1, label=label,
                         color="k" if label == "all tiles" else None, alpha=0.8)
        rows.set_ylabel("mean terrain level (row)")
        rows.legend(loc="lower right", fontsize=7, title="terrain level", title_fontsize=7)
    ax = axes[1, 0]
    ax.plot(it, cols["tracking"], label="tracking")
    ax.plot(it, motionless_tracking_series(history), "k--", lw=1, label="motionless team")
    ax.legend(loc="lower right", fontsize=8)
    ax.set(xlabel=xlabel, ylabel="mean velocity tracking (max 1)", ylim=(0, 1.02),
           title="Fig. 4: velocity tracking")
    level = ax.twinx()
    level.plot(it, cols["curriculum/command_level"], color="tab:orange", lw=1, label="command level")
    level.set_ylabel("mean command level", color="tab:orange")
    ax = axes[1, 1]
    ax.plot(it, cols["rollout/reward_mean"])
    ax.set(xlabel=xlabel, ylabel="mean reward per step", title="Fig. 6: total reward")
    length = ax.twinx()
    plot_defined(length, it, cols["episode/length_s@done"], color="tab:red", lw=1)
    length.set_ylabel("length of finished episodes [s]", color="tab:red")
    for a in axes.flat:
        a.grid(alpha=0.3)
    shown, key = mark_boundaries(axes.flat, axes.flat, history, it)
    perf = throughput(cols)
    fig.suptitle(f"{title or default_title(history, it)}\n{perf['samples_per_s']:,.0f} samples/s, "
                 f"update share {perf['update_share']:.0%}", fontsize=9)
    if key:
        import textwrap

        fig.text(0.01, 0.005, "\n".join(textwrap.wrap(key, 190)), fontsize=7, va="bottom")
        fig.tight_layout(rect=(0, 0.012 * (1 + len(key) // 190) + 0.01, 1, 1))
    save_figure(fig, out, tight_layout=not key)
    return {"out": out, "inputs": history.inputs, "boundaries": shown, **perf}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a policy folder, or a run's metrics.csv")
    p.add_argument("--out", default="paper_figs/learning_curve.png")
    p.add_argument("--title", default="", help="the figure's title (default: the policy, its samples and runs)")
    args = p.parse_args(argv)
    if os.path.isdir(args.source):
        if not os.path.isfile(os.path.join(args.source, POLICY_FILE)):
            p.error(f"{args.source} is not a policy folder: no {POLICY_FILE}")
        history = policy_history(args.source)
        if not history.segments:
            p.error(f"{args.source} has no metrics.csv.gz or metrics.csv")
    elif os.path.isfile(args.source):
        history = log_history(args.source)
    else:
        p.error(f"no metrics file {args.source!r}")
    if not len(history.columns([])["step"]):
        p.error(f"{args.source} has no iterations (no rows under its header)")
    drawn = plot_learning_curve(history, args.out, args.title)
    print(f"wrote {args.out} from {', '.join(drawn['inputs'])}; median samples/s {drawn['samples_per_s']:.0f}, "
          f"update share {drawn['update_share']:.3f}")
    return drawn


if __name__ == "__main__":
    main()
